"""Starting and stopping module processes: each its own OS process, in its own session
(process group), stopped by signal with a wait timeout, so nothing outlives the command."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from module_node.cli import node_args
from module_node.faults import SensorFault
from module_node.link import LinkFaults
from module_node.node import NodeConfig
from module_node.protocol import ProtocolConfig
from module_node.shapes import Shape
from module_node.transport import DEFAULT_LEASE_MS, ZenohOptions
from orchestrator.supervision.secure import Credentials, module_user


@dataclass(frozen=True)
class ModuleLaunch:
    """How to start the module processes of one robot: what every module is told
    (``template``, a protocol config whose module id and faults each module replaces) and
    how it joins zenoh."""

    robot: str
    connect: tuple[str, ...]
    template: ProtocolConfig = ProtocolConfig(module=0)
    lease_ms: int = DEFAULT_LEASE_MS
    zenoh_config: Path | None = None
    prefix: tuple[str, ...] = ()  # e.g. ("ip", "netns", "exec", "hostB")
    link: LinkFaults = LinkFaults()
    credentials: Credentials | None = None  # --secure: each module logs in as its own user

    def node(self, shape: Shape, module: int, faults: tuple[SensorFault, ...] = ()) -> NodeConfig:
        """Module ``module``'s config: its faces from ``shape`` and its own sensor faults."""
        proto = self.template.for_module(module, faults)
        zopts = ZenohOptions(mode="client", connect=self.connect, config_file=self.zenoh_config,
                             lease_ms=self.lease_ms)
        faces, touching = shape.told(module)
        return NodeConfig(robot=self.robot, zenoh=zopts, protocol=proto, link=self.link,
                          faces=faces, touching=touching)

    def command(self, shape: Shape, module: int, faults: tuple[SensorFault, ...] = ()) -> list[str]:
        cmd = [*self.prefix, sys.executable, "-m", "module_node", *node_args(self.node(shape, module, faults))]
        if self.credentials is not None:
            cmd += self.credentials.args(module_user(module))
        return cmd

    def external_args(self, shape: Shape, modules, faults: tuple[SensorFault, ...] = ()) -> dict[str, list[str]]:
        """For each module id of ``modules`` (started by someone else: ``--external``), the
        arguments ``python -m module_node`` would be started with in its place, by id as a
        string (``run.json``'s ``external``): whoever starts a foreign module reads what to
        tell it there, written by the same encoder as every local module's command line."""
        return {str(m): node_args(self.node(shape, m, faults)) for m in sorted(modules)}


def wait_for_modules(host, expected: set, timeout: float, external=frozenset(), external_wait: float = 60.0) -> float:
    """Block until every liveliness name of ``expected`` (the processes this command started)
    is up within ``timeout`` s, then every ``external`` module's within ``external_wait`` s
    more; seconds taken (:meth:`Host.wait_ready`). A missing external module is named as
    such, with where its arguments are (:class:`RunFailed`)."""
    from orchestrator.supervision.host import RunFailed  # (host imports this module)

    ready = host.wait_ready(set(expected), timeout)
    if not external:
        return ready
    try:
        return host.wait_ready(set(external), external_wait)
    except RunFailed:
        missing = sorted(set(external) - host.live_modules())
        raise RunFailed(f"external module{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} "
                        f"did not come up within {external_wait:g} s of the others (--external-wait): "
                        f"start {'each' if len(missing) > 1 else 'it'}, while the run waits, with the "
                        f"arguments {host.out / 'run.json'} gives it (external)") from None


@dataclass
class Child:
    module: int | str  # a module id, or a name such as "bridge"
    proc: subprocess.Popen
    log: Path
    stopping: bool = False

    @property
    def label(self) -> str:
        return f"module {self.module}" if isinstance(self.module, int) else str(self.module)


@dataclass
class ProcessGroup:
    """The module processes this command started. Use as a context manager: leaving it
    stops every child (SIGTERM, then SIGKILL after ``grace`` seconds)."""

    log_dir: Path
    grace: float = 3.0
    children: dict[int | str, Child] = field(default_factory=dict)
    retired: list[Child] = field(default_factory=list)  # replaced by a restart

    def start(self, module: int | str, cmd: list[str], env: dict | None = None) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = self.log_dir / (f"module-{module}.log" if isinstance(module, int) else f"{module}.log")
        with open(log, "ab") as fh:  # a restarted module's log goes on after its predecessor's
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                    start_new_session=True, env=env, close_fds=True)
        child = Child(module, proc, log)
        self.children[module] = child
        return child

    def pids(self) -> dict[int, int]:
        return {m: c.proc.pid for m, c in self.children.items()}

    def crashed(self) -> list[Child]:
        """Children that exited although nobody asked them to."""
        return [c for c in self.children.values() if not c.stopping and c.proc.poll() is not None]

    def signal(self, module: int, sig: int, expected_exit: bool = False) -> None:
        """Send ``sig`` to a child's process group; ``expected_exit``: its end is no crash."""
        c = self.children[module]
        c.stopping = c.stopping or expected_exit
        if c.proc.poll() is None:
            try:
                os.killpg(c.proc.pid, sig)
            except ProcessLookupError:
                pass

    def restart(self, module: int | str, cmd: list[str]) -> Child:
        """Kill the child (if it still runs) and start a fresh one in its place."""
        old = self.children[module]
        self.signal(module, signal.SIGKILL, expected_exit=True)
        old.proc.wait()
        self.retired.append(old)
        return self.start(module, cmd)

    def stop(self) -> None:
        for c in self.retired:
            if c.proc.poll() is None:
                c.proc.kill()
            c.proc.wait()
        for c in self.children.values():
            c.stopping = True
            if c.proc.poll() is None:
                try:
                    os.killpg(c.proc.pid, signal.SIGCONT)  # a stopped child cannot handle SIGTERM
                    os.killpg(c.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + self.grace
        for c in self.children.values():
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for c in self.children.values():
            if c.proc.poll() is None:
                try:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                c.proc.wait()
            # Also reap anything left in the child's session (a prefix like `ip netns exec`).
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        return False


@contextmanager
def physics_on_own_cpu(cpu: int | None):
    """While the block runs, this thread keeps off CPU ``cpu``, and so does every process it
    starts (a child inherits its CPUs): the module processes, the bridge until it is moved.
    Yields ``place(pid)``, which gives the physics process ``pid`` that CPU alone. None: no
    placement (``place`` does nothing). See ``amorph run --physics-cpu``."""
    if cpu is None:
        yield lambda pid: None
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, before - {cpu})
    try:
        yield lambda pid: os.sched_setaffinity(pid, {cpu})
    finally:
        os.sched_setaffinity(0, before)


def cpus_of(pids) -> list[int]:
    """The CPUs any of the live processes ``pids`` may run on (sorted; [] where unknown)."""
    out: set[int] = set()
    for pid in pids:
        try:
            out |= os.sched_getaffinity(pid)
        except (OSError, AttributeError):
            pass
    return sorted(out)


def log_tail(path: Path, lines: int = 20) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


def pid_alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def processes_of(robot: str, program: str) -> list[int]:
    """PIDs of ``python -m program`` processes (``module_node``, ``sim_bridge``) of this robot
    still running anywhere on the machine."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if program.encode() in cmd and robot.encode() in cmd and pid_alive(int(entry.name)):
            out.append(int(entry.name))
    return out


def module_processes(robot: str) -> list[int]:
    """PIDs of module processes of this robot still running anywhere on the machine."""
    return processes_of(robot, "module_node")
