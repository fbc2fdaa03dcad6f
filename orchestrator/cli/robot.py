"""A running robot: `amorph status`, `amorph inject`, and `amorph launch` (some of its
modules on this host)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from module_node.faults import FaultSpecError, parse_fault
from orchestrator.output import modules
from orchestrator.cli.common import (
    ConnectOpt, bad_input, check_robot_id, check_secure, endpoints, err, parse_ids, say,
)


def _client_session(robot: str, connect: list[str] | None):
    from module_node.transport import ZenohOptions, open_session
    from orchestrator.supervision.registry import find_endpoint, find_run

    check_robot_id(robot)
    if find_run(robot).get("secure"):
        raise bad_input(f"--robot {robot}: runs with --secure, which admits only its own processes")
    given = endpoints(connect, "--connect")
    if not given:
        found = find_endpoint(robot)
        if found is None:
            raise bad_input(f"--robot {robot}: no running robot of that id on this machine; "
                            "give --connect ENDPOINT (see its DIR/run.json)")
        given = (found.replace("0.0.0.0", "127.0.0.1"),)
    try:
        return open_session(ZenohOptions(mode="client", connect=given))
    except ConnectionError as exc:
        err.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from None


def status(
    robot: Annotated[str, typer.Option(help="Run id of the robot (see DIR/run.json).")],
    connect: ConnectOpt = None,
    timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for answers.")] = 3.0,
):
    """Print every module's current state of a running robot (asks each module; no pause)."""
    from module_node.core.compass import direction_name
    from module_node.wire.keys import Keys
    from orchestrator.supervision.host import query_states

    with _client_session(robot, connect) as session:
        states = query_states(session, Keys(robot), timeout)
    if not states:
        err.print(f"no module of robot {robot} answered within {timeout:g} s")
        raise typer.Exit(1)
    say.print(f"{'id':>4} {'direction':>9} {'conf':>6} {'sensed':>6} {'phase':>9} {'updates':>8}")
    for i in sorted(states):
        s = states[i]
        sensed = "—" if s.sensed is None else f"{s.sensed:.2f}"
        say.print(f"{i:>4} {direction_name(s.direction):>9} {s.confidence:>6.2f} {sensed:>6} "
                  f"{s.phase:>9.3f} {s.seq:>8}")


def inject(
    faults: Annotated[list[str], typer.Argument(help="Sensor fault specs: sensor:ID:stuck:VALUE[:DIR], sensor:ID:nan, sensor:ID:noise:SIGMA, sensor:ID:clear.")],
    robot: Annotated[str, typer.Option(help="Run id of the robot (see DIR/run.json).")],
    connect: ConnectOpt = None,
):
    """Inject sensor faults into a running robot."""
    from module_node.transport import put_reliably
    from module_node.wire.keys import Keys
    from module_node.wire.messages import FaultMsg
    from orchestrator.supervision.host import query_states

    try:
        specs = [parse_fault(f) for f in faults]
    except FaultSpecError as exc:
        raise bad_input(str(exc)) from None
    from module_node.faults import SensorFault

    for f in specs:
        if not isinstance(f, SensorFault):
            raise bad_input(f"inject takes sensor faults; {f.spec()} is a process fault (use --fault at start)")
    keys = Keys(robot)
    with _client_session(robot, connect) as session:
        present = query_states(session, keys)
        missing = sorted({f.module for f in specs} - set(present))
        if missing:
            raise bad_input(f"robot {robot} has no running module {missing} "
                            f"(answering: {modules(len(present))})")
        for f in specs:
            put_reliably(session, keys.fault(f.module), FaultMsg(f.module, f.spec()).to_wire())
    for f in specs:
        say.print(f"injected {f.spec()} into robot {robot}")


def launch(
    robot: Annotated[str, typer.Option(help="Run id of the robot to join.")],
    connect: Annotated[list[str], typer.Option("--connect", help="The orchestrator's zenoh endpoint (repeatable).")],
    ids: Annotated[str, typer.Option(help="Module ids to start on this host, e.g. 8-15.")],
    logs: Annotated[Path, typer.Option(help="Directory for the modules' logs.")] = Path("amorph-logs"),
    wait: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for the orchestrator.")] = 30.0,
    secure: Annotated[bool, typer.Option("--secure", help="Not supported: a robot across hosts runs unsecured.")] = False,
):
    """Start some of a running robot's modules on this host (a robot across several hosts).

    The run's parameters come from the orchestrator; the modules stop when it does.
    """
    from orchestrator.supervision.remote import LaunchFailed, launch_remote

    check_secure(secure, **{"amorph launch": True})
    given = endpoints(connect, "--connect")
    if not given:
        raise bad_input("--connect: give the orchestrator's endpoint")
    try:
        n = launch_remote(robot, given, ids, logs, wait, parse_ids=parse_ids, say=say.print)
    except LaunchFailed as exc:
        err.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from None
    say.print(f"{modules(n)} of robot {robot} ran here and stopped")
