"""Starting and stopping module processes: each its own OS process, in its own session
(process group), stopped by signal with a wait timeout, so nothing outlives the command."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from module_node.faults import SensorFault
from module_node.link import LinkFaults
from module_node.shapes import Shape
from orchestrator.secure import Credentials, module_user


@dataclass(frozen=True)
class ModuleLaunch:
    """How to start the module processes of one robot (what each module may know)."""

    robot: str
    connect: tuple[str, ...]
    mode: str = "sync"
    period: float = 0.05
    seed: int = 0
    alpha: float = 0.2
    outlier_margin: float = 0.4
    phases: str = "coordinated"
    lease_ms: int = 1000
    zenoh_config: Path | None = None
    prefix: tuple[str, ...] = ()  # e.g. ("ip", "netns", "exec", "hostB")
    clocked: bool = False
    link: LinkFaults = LinkFaults()
    gait_L: float = 0.06
    cycle_seconds: float = 4 * 0.06 / 0.023
    credentials: Credentials | None = None  # --secure: each module logs in as its own user
    extra: tuple[str, ...] = ()

    def command(self, shape: Shape, module: int, faults: tuple[SensorFault, ...] = ()) -> list[str]:
        faces = ",".join(str(f) for f in shape.neighbours[module])
        cmd = [*self.prefix, sys.executable, "-m", "module_node", "--robot", self.robot,
               "--id", str(module), f"--faces={faces}", "--mode", self.mode,
               "--period", repr(self.period), "--seed", str(self.seed), "--alpha", repr(self.alpha),
               "--outlier-margin", repr(self.outlier_margin), "--phases", self.phases,
               "--lease-ms", str(self.lease_ms)]
        for e in self.connect:
            cmd += ["--connect", e]
        if self.zenoh_config is not None:
            cmd += ["--zenoh-config", str(self.zenoh_config)]
        if self.credentials is not None:
            cmd += self.credentials.args(module_user(module))
        for f in faults:
            if f.module == module:
                cmd += ["--fault", f.spec()]
        if not self.link.none:
            cmd += ["--loss", repr(self.link.loss), "--delay-ms", repr(self.link.delay * 1000.0),
                    "--reorder", repr(self.link.reorder)]
        if self.clocked:
            cmd += ["--clocked", "--gait-l", repr(self.gait_L), "--cycle-seconds", repr(self.cycle_seconds)]
        return cmd + list(self.extra)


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


def module_processes(robot: str) -> list[int]:
    """PIDs of module processes of this robot still running anywhere on the machine."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"module_node" in cmd and robot.encode() in cmd and pid_alive(int(entry.name)):
            out.append(int(entry.name))
    return out
