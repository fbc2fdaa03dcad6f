"""Independent physics trials of an experiment: run in parallel over the machine's cores,
each written to ``OUT/trials/<key>.json`` as it finishes, so a repeated command with the
same ``--out`` runs only what is missing.

A kept result is used again only if it carries the same :func:`stamp`: the same code made it
from the same parameters (a shape file's contents included). Anything else (an edited model,
another seed, a shape file rewritten under the same name) runs again and replaces it.

Trials run on this machine's cores, or, given a Dask scheduler's address (``cluster=``,
:func:`sent_to`, or the environment variable :data:`CLUSTER_ENV`), on its workers
(:mod:`orchestrator.experiments.cluster`, which alone imports Dask)."""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import multiprocessing as mp
import os
from contextlib import contextmanager
from contextvars import ContextVar
from importlib import metadata
from pathlib import Path
from typing import Callable

from orchestrator.output import write_json

#: The packages whose source decides what a trial gives.
PACKAGES = ("module_node", "sim_bridge", "orchestrator")
#: The libraries whose version does.
LIBRARIES = ("pybullet", "numpy", "eclipse-zenoh", "msgpack")
#: The environment variable that stands in for ``--cluster`` (a Dask scheduler's address).
CLUSTER_ENV = "AMORPH_CLUSTER"


def library_versions() -> dict[str, str]:
    """The installed version of each of :data:`LIBRARIES` ("none" where one is missing)."""
    versions = {}
    for lib in LIBRARIES:
        try:
            versions[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            versions[lib] = "none"
    return versions


@functools.cache
def code_fingerprint() -> str:
    """16 hex digits of this checkout's source (every ``.py`` of :data:`PACKAGES`) and of the
    versions of :data:`LIBRARIES`."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]
    for package in PACKAGES:
        for f in sorted((root / package).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    for lib, version in library_versions().items():
        h.update(f"{lib}={version}\0".encode())
    return h.hexdigest()[:16]


def _plain(value):
    """``value`` as JSON-able data: dataclasses as dicts, arrays as lists, and a string that
    names a file together with a hash of what the file holds."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    if isinstance(value, str) and value and Path(value).is_file():
        return [value, hashlib.sha256(Path(value).read_bytes()).hexdigest()]
    return value if value is None or isinstance(value, (bool, int, float, str)) else repr(value)


def stamp(what) -> str:
    """What made a kept result: the code (:func:`code_fingerprint`) and ``what`` (a trial,
    or the parameters of a run), as 16 hex digits."""
    text = json.dumps([code_fingerprint(), _plain(what)], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_kept(path: Path, want: str) -> dict | None:
    """The result kept in ``path`` (without its stamp) if it carries the stamp ``want``; None
    if there is none, it is torn (a killed run) or something else made it."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.pop("stamp", None) != want:
        return None
    return data


def keep(path: Path, result: dict, made_by: str) -> None:
    """Keep ``result`` in ``path`` with the stamp ``made_by`` (:func:`load_kept` reads it)."""
    write_json(path, {**result, "stamp": made_by})


def kept_or_made(path: Path, what, make: Callable[[], dict]) -> dict:
    """The result kept in ``path`` if the same code made it from ``what`` (see :func:`stamp`);
    else ``make()``, kept there."""
    made_by = stamp(what)
    result = load_kept(path, made_by)
    if result is None:
        result = make()
        keep(path, result, made_by)
    return result


def body_fingerprint() -> str:
    """8 hex digits of the default body parameters (all but the ground friction): part of
    every trial's key, so a changed model never resumes from trials of another."""
    from sim_bridge.params import BodyParams

    d = BodyParams().to_dict()
    d.pop("ground_friction")
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


def walk_suffix(gait: str, phase_rule: str) -> str:
    """What a trial's key says of the gait and phase rule it walks: nothing for the paper's
    (so the keys of trials made before the heading gait still match), else
    ``-GAIT-RULE``."""
    return "" if (gait, phase_rule) == ("paper", "paper") else f"-{gait}-{phase_rule}"


def _import_pybullet_quietly() -> None:
    """A worker's first step: import PyBullet with its "pybullet build time" line (printed
    by its C code, once per worker, through the progress bar) silenced."""
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            import pybullet  # noqa: F401
    finally:
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)


_cluster: ContextVar[str | None] = ContextVar("cluster", default=None)


@contextmanager
def sent_to(address: str | None):
    """Within it, :func:`run_trials` sends its trials to the Dask scheduler at ``address``
    (None: this machine, unless :data:`CLUSTER_ENV` names a scheduler)."""
    token = _cluster.set(address)
    try:
        yield
    finally:
        _cluster.reset(token)


def cluster_address(given: str | None = None) -> str | None:
    """Where trials go: ``given``, else the address :func:`sent_to` set, else
    :data:`CLUSTER_ENV`'s; None (or empty) for this machine's cores."""
    return given or _cluster.get() or os.environ.get(CLUSTER_ENV) or None


class ClusterError(RuntimeError):
    """The cluster stopped answering mid-experiment; what finished is kept."""


def run_trials(trials: list, out: Path, run_one: Callable[[object], dict],
               progress: Callable[[str, int, int], None] | None = None, label: str = "trials",
               workers: int | None = None, cluster: str | None = None) -> dict:
    """Run ``run_one`` on every trial (each with a ``key``) not already in ``out/trials``
    with its :func:`stamp`; returns {key: result}. ``run_one`` must be a module-level
    function (it runs in a fresh interpreter, or on a cluster's worker) and return a dict
    holding the trial's ``key``. ``cluster``: see :func:`cluster_address`; ``workers`` is
    the local pool's size."""
    tdir = out / "trials"
    tdir.mkdir(parents=True, exist_ok=True)
    stamps = {t.key: stamp(t) for t in trials}
    results, todo = {}, []
    for t in trials:
        kept = load_kept(tdir / f"{t.key}.json", stamps[t.key])
        if kept is None:
            todo.append(t)
        else:
            results[t.key] = kept
    note = ""

    def show(new_note: str | None = None) -> None:
        nonlocal note
        note = note if new_note is None else new_note
        if progress:
            _report(progress, label, len(results), len(trials), note)

    show()
    if not todo:
        return results
    address = cluster_address(cluster)
    if address:
        from orchestrator.experiments.cluster import run_on_cluster

        arriving = run_on_cluster(address, todo, run_one, stamps, show)
    else:
        arriving = _on_this_machine(todo, run_one, workers)
    try:
        for res in arriving:
            keep(tdir / f"{res['key']}.json", res, stamps[res["key"]])
            results[res["key"]] = res
            show()
    except ClusterError as exc:
        raise ClusterError(f"{exc}; every finished trial is kept in {tdir}, and the same command "
                           "resumes from them") from None
    return results


def _on_this_machine(todo: list, run_one: Callable[[object], dict], workers: int | None):
    """``run_one`` of each trial in a pool of fresh interpreters; the results as they finish."""
    workers = workers or max(1, min(len(todo), os.cpu_count() or 1))
    ctx = mp.get_context("spawn")  # a clean interpreter per worker (PyBullet, zenoh threads)
    with ctx.Pool(workers, initializer=_import_pybullet_quietly) as pool:
        yield from pool.imap_unordered(run_one, todo)


def _report(progress: Callable, label: str, done: int, total: int, note: str) -> None:
    """``progress(label, done, total)``, and ``note`` (a cluster's trials running and
    waiting, its workers) as a fourth argument to a callback that takes one."""
    if note:
        try:
            inspect.signature(progress).bind(label, done, total, note)
        except (TypeError, ValueError):
            pass
        else:
            progress(label, done, total, note)
            return
    progress(label, done, total)
