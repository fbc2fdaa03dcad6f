"""Settings every test shares, and the suite's two tiers.

A test is ``e2e`` when it starts a process, opens a zenoh session or connects to PyBullet.
``scripts/test --fast`` (``pytest -m "not e2e and not slow"``) runs every other test and
answers in minutes; ``scripts/test`` runs both tiers, as CI does.

Nobody has to remember the mark where the code shows it: at collection a test is marked
``e2e`` when its body, its fixtures or the test helpers they call (followed through
``tests/``) refer to something that starts a process, a session or physics (``STARTERS``).
A test that starts one by a path the code does not show (a CLI command run in-process)
carries ``@pytest.mark.e2e`` itself. Either way it is checked, in every run: a test not
marked ``e2e`` that starts a process (``subprocess``, ``os.fork``/``posix_spawn``/``exec``,
``multiprocessing``), a zenoh session or a PyBullet client, in its setup or its body, is
stopped there and fails, so the fast tier never starts one.
"""
from __future__ import annotations

import dis
import importlib
import importlib.abc
import importlib.util
import multiprocessing.process
import sys
import types

import pytest
from hypothesis import settings

# No per-example deadline: an example's wall time on a busy machine (two cores shared with
# the processes other tests start) says nothing about correctness, and a deadline there
# fails tests that are right. pytest-timeout still stops a test that hangs.
settings.register_profile("amorph", deadline=None)
settings.load_profile("amorph")

# What starts a process, a zenoh session or physics: modules, with the names in them that
# do (None: any), and the project's own entry points to them, as "module:qualname".
STARTER_MODULES = {"subprocess": None, "multiprocessing": None, "concurrent.futures.process": None, "pty": None,
                   "distributed": None, "dask.distributed": None, "dask_jobqueue": None,
                   "zenoh": {"open"}, "pybullet": {"connect"}}
STARTERS = {
    "module_node.transport:open_session",
    "sim_bridge.world:connect",
    "orchestrator.api:run",  # physics, in this process or in others
    "orchestrator.engines.inprocess:run_in_process",
    "orchestrator.engines.physics:run_robot",
    "orchestrator.engines.processes:run_processes",
    "orchestrator.experiments.trials:run_trials",  # in worker processes, or on a cluster's
    "orchestrator.experiments.cluster:LoopbackCluster",
    "orchestrator.supervision.launch:ProcessGroup",
    "orchestrator.supervision.host:Host",
}
# Audit events (PEP 578) that start a process.
_SPAWN_EVENTS = {"subprocess.Popen", "os.posix_spawn", "os.fork", "os.forkpty", "os.exec", "os.spawn",
                 "os.system"}


# ---------------------------------------------------------------------------- the marking

def _starts_from(module: str, names) -> bool:
    """Does using ``names`` of ``module`` start something?"""
    return any((module == m or module.startswith(m + ".")) and (which is None or which & set(names))
               for m, which in STARTER_MODULES.items())


def _is_starter(obj, names) -> bool:
    """Does ``obj`` start something (a module: used for ``names``)?"""
    if isinstance(obj, types.ModuleType):
        return _starts_from(obj.__name__, names)
    module = getattr(obj, "__module__", None)
    if not isinstance(module, str):
        return False
    return f"{module}:{getattr(obj, '__qualname__', '')}" in STARTERS \
        or _starts_from(module, {getattr(obj, "__name__", "")})


def _is_test_code(obj) -> bool:
    module = getattr(obj, "__module__", None)
    return isinstance(getattr(obj, "__code__", None), types.CodeType) and isinstance(module, str) \
        and (module == "tests" or module.startswith("tests.") or module == "conftest"
             or module.startswith("test_"))


def _imports(code: types.CodeType):
    """(module, name) for each ``from module import name``; (module, None) for ``import``."""
    last = None
    for ins in dis.get_instructions(code):
        if ins.opname == "IMPORT_NAME":
            last = ins.argval
            yield last, None
        elif ins.opname == "IMPORT_FROM" and last is not None:
            yield last, ins.argval


def _starts_something(fn, seen: set) -> str | None:
    """What ``fn`` (or a test helper it refers to, followed through tests/) refers to that
    starts a process, a session or physics; None if nothing."""
    fn = getattr(fn, "__wrapped__", fn)
    code = getattr(fn, "__code__", None)
    if not isinstance(code, types.CodeType) or code in seen:
        return None
    seen.add(code)
    glob = getattr(fn, "__globals__", {})
    codes = [code]
    while codes:
        c = codes.pop()
        codes += [k for k in c.co_consts if isinstance(k, types.CodeType)]
        referred = []
        for name in c.co_names:
            obj = glob.get(name)
            if obj is None:
                continue
            referred.append(obj)
            if isinstance(obj, types.ModuleType):  # module.attr: the attribute too
                referred += [getattr(obj, attr) for attr in c.co_names if attr != name and hasattr(obj, attr)]
        for module, name in _imports(c):
            if _starts_from(module, c.co_names if name is None else {name}):
                return module if name is None else f"{module}.{name}"
            if name is not None:
                try:
                    referred.append(getattr(importlib.import_module(module), name))
                except Exception:  # not ours to judge here: the test itself will say
                    pass
        for obj in referred:
            if _is_starter(obj, c.co_names):
                return f"{getattr(obj, '__module__', None) or obj.__name__}.{getattr(obj, '__qualname__', '')}" \
                    .rstrip(".")
            if _is_test_code(obj) or isinstance(obj, type) and obj.__module__.startswith("tests"):
                for f in ([obj] if not isinstance(obj, type) else list(vars(obj).values())):
                    why = _starts_something(f, seen)
                    if why:
                        return why
    return None


def _why_e2e(item) -> str | None:
    seen: set = set()
    why = _starts_something(getattr(item, "function", None), seen)
    if why:
        return why
    fixtures = getattr(item, "_fixtureinfo", None)
    for name in getattr(item, "fixturenames", ()):
        for fdef in (fixtures.name2fixturedefs.get(name, ()) if fixtures else ()):
            why = _starts_something(fdef.func, seen)
            if why:
                return f"fixture {name}: {why}"
    return None


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("e2e") is None and _why_e2e(item):
            item.add_marker(pytest.mark.e2e)


# ---------------------------------------------------------------------------- the check

class StartedSomething(RuntimeError):
    """A test not marked e2e started a process, a zenoh session or PyBullet."""


_guard: dict = {"on": False, "seen": []}


def _refuse(what: str) -> None:
    if _guard["on"]:
        _guard["seen"].append(what)
        raise StartedSomething(f"{what}: a test not marked e2e starts no process, zenoh session or PyBullet")


def _audit(event: str, args: tuple) -> None:
    if event in _SPAWN_EVENTS and _guard["on"]:
        _refuse(f"{event} {' '.join(map(str, args[1] if event == 'subprocess.Popen' and args[1:] else args[:1]))}"
                [:200])


sys.addaudithook(_audit)
_start_process = multiprocessing.process.BaseProcess.start


def _guarded_start(self):
    _refuse(f"multiprocessing {type(self).__name__}")
    return _start_process(self)


multiprocessing.process.BaseProcess.start = _guarded_start
_OPENERS = {"zenoh": "open", "pybullet": "connect"}  # module: the function that opens one


def _guard_opener(module) -> None:
    name = _OPENERS[module.__name__]
    real = getattr(module, name)

    def opener(*args, **kwargs):
        _refuse(f"{module.__name__}.{name}")
        return real(*args, **kwargs)

    setattr(module, name, opener)


class _GuardOpeners(importlib.abc.MetaPathFinder):
    """Wraps zenoh.open and pybullet.connect as those modules are imported (importing
    either here would change what every test starts from)."""

    def find_spec(self, name, path=None, target=None):
        if name not in _OPENERS:
            return None
        sys.meta_path.remove(self)
        try:
            spec = importlib.util.find_spec(name)
        finally:
            sys.meta_path.insert(0, self)
        if spec is None or spec.loader is None:
            return spec
        load = spec.loader.exec_module

        def exec_module(module):
            load(module)
            _guard_opener(module)

        spec.loader.exec_module = exec_module
        return spec


for _name in _OPENERS:
    if _name in sys.modules:
        _guard_opener(sys.modules[_name])
sys.meta_path.insert(0, _GuardOpeners())


def _checked(item):
    if item.get_closest_marker("e2e") is not None:
        return (yield)
    _guard.update(on=True, seen=[])
    try:
        result = yield
    except BaseException:
        if not _guard["seen"]:
            raise
    finally:
        _guard["on"] = False
    if _guard["seen"]:
        pytest.fail(f"{item.nodeid} is not marked e2e but starts {_guard['seen'][0]}: mark it "
                    "@pytest.mark.e2e (tests/conftest.py says which tests are)", pytrace=False)
    return result


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item):
    return (yield from _checked(item))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    return (yield from _checked(item))
