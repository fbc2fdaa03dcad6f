"""`amorph launch`: start some of a running robot's modules on this host.

The orchestrator (on another host, or another network namespace) answers its ``run``
queryable with the run's parameters; this starts the asked-for modules with exactly those,
connected to the given endpoints, and stops them when the orchestrator's liveliness token
goes away (or on Ctrl-C / SIGTERM)."""
from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import zenoh

from module_node.shapes import ShapeError, parse_shape
from module_node.transport import ZenohOptions, open_session
from module_node.wire.keys import ORCHESTRATOR, Keys, WireKeyError, check_robot
from module_node.wire.messages import RunMsg, WireError
from orchestrator.config import ConfigError, check_processes_fit
from orchestrator.supervision.launch import ModuleLaunch, ProcessGroup


class LaunchFailed(RuntimeError):
    pass


def fetch_run(session, keys: Keys, wait: float) -> RunMsg:
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        for reply in session.get(keys.run(), timeout=1.0):
            if reply.ok is not None:
                try:
                    return RunMsg.from_wire(reply.ok.payload.to_bytes())
                except WireError as exc:
                    raise LaunchFailed(f"the orchestrator's run description is invalid: {exc}") from None
        time.sleep(0.2)
    raise LaunchFailed(f"no orchestrator of robot {keys.robot} answered within {wait:g} s")


def _alive_keys(session, keys: Keys, timeout: float = 1.0) -> set[str]:
    """The robot's liveliness tokens up now (every module process declares its own)."""
    return {str(reply.ok.key_expr) for reply in session.liveliness().get(keys.all_alive(), timeout=timeout)
            if reply.ok is not None}


def launch_remote(robot: str, endpoints: tuple[str, ...], ids: str, logs: Path, wait: float,
                  parse_ids, say=print) -> int:
    try:
        check_robot(robot)
    except WireKeyError as exc:
        raise LaunchFailed(str(exc)) from None
    keys = Keys(robot)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(ZenohOptions(mode="client", connect=endpoints))
    except ConnectionError as exc:
        raise LaunchFailed(str(exc)) from None
    with session:
        run = fetch_run(session, keys, wait)
        try:
            shape = parse_shape(run.shape, run.shape_name)
        except ShapeError as exc:
            raise LaunchFailed(f"the orchestrator's shape is invalid: {exc}") from None
        chosen = parse_ids(ids, shape.n, option="--ids")
        alive = _alive_keys(session, keys)
        running = sorted(i for i in chosen if keys.alive(i) in alive)
        if running:
            raise LaunchFailed(f"--ids {ids}: module{'s' * (len(running) > 1)} "
                               f"{', '.join(map(str, running))} of robot {robot} already run (on this host "
                               "or another); start only the others")
        try:
            check_processes_fit(len(chosen), option="--ids")
        except ConfigError as exc:
            raise LaunchFailed(str(exc)) from None
        configs = {i: run.config(i) for i in chosen}  # RunMsg.from_wire checked every setting
        gone = threading.Event()

        def on_orchestrator(sample):
            if sample.kind == zenoh.SampleKind.DELETE:
                gone.set()

        watch = session.liveliness().declare_subscriber(keys.alive(ORCHESTRATOR), on_orchestrator,
                                                        history=True)
        launch = ModuleLaunch(robot=robot, connect=endpoints, template=run.config(0), lease_ms=run.lease_ms)
        with ProcessGroup(logs) as group:
            for i in sorted(chosen):
                group.start(i, launch.command(shape, i, configs[i].faults))
            say(f"started modules {sorted(chosen)} of robot {robot} ({shape.name}); "
                "they stop when the orchestrator does")
            while not (stop.is_set() or gone.is_set()):
                if group.crashed():
                    c = group.crashed()[0]
                    say(f"module {c.module} exited with code {c.proc.returncode} (log {c.log})")
                    break
                stop.wait(0.1)
        watch.undeclare()
    return len(chosen)
