"""What every command group shares: the consoles, bad input (exit 2), option types, and
how a run that started ends badly."""
from __future__ import annotations

import contextlib
import keyword
import math
import signal
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape

from module_node.core import PHASE_RULES
from module_node.core.direction import DEFAULT_OUTLIER_MARGIN
from module_node.core.rules import DIRECTION_RULES
from module_node.protocol import MODES, SEED_LIMIT
from module_node.rounds import GAITS
from orchestrator.config import ConfigError
from orchestrator.output import remove_if_empty

# No emoji codes (":ID:" would print as 🆔) and no highlighting: what is printed is what a
# user copies.
err = Console(stderr=True, highlight=False, soft_wrap=True, emoji=False)
say = Console(highlight=False, soft_wrap=True, emoji=False)


def choice_enum(name: str, values: tuple[str, ...]) -> type[Enum]:
    """A typer choice for one of ``values`` (the module's own list of them): a member
    each, named by its value (a Python keyword with a trailing underscore: Mode.async_)."""
    return Enum(name, [(v + "_" if keyword.iskeyword(v) else v, v) for v in values], type=str, module=__name__)


Mode = choice_enum("Mode", MODES)
Direction = choice_enum("Direction", DIRECTION_RULES)


DIRECTION_HELP = ("The direction rule. paper: §IV-B's max-consensus, right while nothing moves (the "
                  "paper's figures); adaptive: forgets a value nobody senses any more, keeps distrusting "
                  "a sensor that was an outlier while it reads the same, and settles before it turns "
                  "(docs/phototaxis.md).")


PhaseRule = choice_enum("PhaseRule", PHASE_RULES)


Gait = choice_enum("Gait", GAITS)
GAIT_HELP = ("How the modules keep their phases. paper: one phase whose offsets follow the direction "
             "walked (Eqs. 4–5: a turn starts the phases over); heading: two phase fields, φx and φy, "
             "each coordinated every round with fixed offsets, so both stay in step whichever way the "
             "robot walks (docs/protocol.md §7.3). Then t_min is that of the slower field.")


PHASE_RULE_HELP = ("The phase rule. paper: Alg. 1, about 1.2·N updates on squares (the paper's "
                   "figures); accelerated: Alg. 1 plus momentum whose size each module learns from "
                   "a diameter estimate flooded over the robot, about √N (docs/phase_accelerated.md).")


class Engine(str, Enum):
    batch = "batch"
    processes = "processes"


def bad_input(message: str) -> typer.Exit:
    """Report bad input on stderr; the caller raises the returned Exit (code 2)."""
    err.print(f"[bold red]error:[/] {escape(message)}")
    return typer.Exit(2)


def refuse_given(given, why: str) -> None:
    """Exit 2 naming the first option of ``given`` ((option, given?) pairs) that was given:
    "OPTION ``why``"."""
    for option, was_given in given:
        if was_given:
            raise bad_input(f"{option} {why}")


def on_command_line(ctx: typer.Context, *names: str) -> list[tuple[str, bool]]:
    """(option, given on the command line?) for the command's parameters ``names`` (a
    value equal to the default counts as given too)."""
    sources = [ctx.get_parameter_source(n) for n in names]  # click's ParameterSource
    return [("--" + n.replace("_", "-"), getattr(s, "name", None) == "COMMANDLINE")
            for n, s in zip(names, sources)]


@contextlib.contextmanager
def config_errors():
    """Bad input found while building a config: exit 2 with what was wrong and where."""
    try:
        yield
    except ConfigError as exc:
        raise bad_input(str(exc)) from None


def finite(value: float | None) -> float | None:
    """An option's callback: refuse inf (typer's bounds let it through) and NaN, exit 2."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"expected a finite number, got {value}")
    return value


def check_out(path: Path) -> None:
    """Exit 2 if OUT exists and is not a directory (nothing is made)."""
    if path.exists() and not path.is_dir():
        raise bad_input(f"--out {path}: exists and is not a directory")


def out_dir(path: Path) -> Path:
    """Make OUT (exit 2 if it cannot be a directory)."""
    check_out(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise bad_input(f"--out {path}: cannot create it ({exc.strerror})") from None
    return path


ShapeOpt = Annotated[str, typer.Option("--shape", "-s", help="Built-in shape name (see `amorph shapes`) or a shape file; "
                                                            "either may end in +turns:SEED to turn every module at random.")]
LIGHT_HELP = "Light as X,Y in module units (module row 0, col 0 at the origin, x east, y north) or east|west|north|south (far away)."
LightOpt = Annotated[str, typer.Option(help=LIGHT_HELP)]
FaultOpt = Annotated[Optional[list[str]], typer.Option("--fault", help="Fault, repeatable: sensor:ID:stuck:VALUE[:DIR], sensor:ID:nan, sensor:ID:noise:SIGMA, sensor:ID:clear; with module processes also kill:ID@T, stop:ID@T, cont:ID@T, restart:ID@T (T seconds after start: wall seconds for consensus, sim seconds for run).")]
SeedOpt = Annotated[int, typer.Option(min=0, max=SEED_LIMIT - 1, help="Seed of every random draw of the run (≥ 0).")]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output directory (created if missing).")]
MarginOpt = Annotated[float, typer.Option(help="How much higher a sensed confidence must be than its neighbours' to count as an outlier (§IV-B).")]
AlphaOpt = Annotated[Optional[float], typer.Option(help="Phase gain α, 0 < α < 1/max degree (default 1/(max degree + 1)).")]
EndpointsOpt = Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint the hosting zenoh session listens on, repeatable (default a free port on 127.0.0.1).")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="zenoh endpoint to connect to, repeatable.")]
ZConfOpt = Annotated[Optional[Path], typer.Option("--zenoh-config", help="A zenoh JSON5 config file as the base of the hosting session.")]
RobotOpt = Annotated[Optional[str], typer.Option(help="Run id (default a fresh random one).")]
SecureOpt = Annotated[bool, typer.Option("--secure", help="Per-run credentials for every process (random passwords, private files) and access rules on the router: a module may publish only its own keys and hear only its neighbours and its own inputs; only the bridge and the orchestrator publish sense, faces and clock; a session without credentials cannot connect. One host only (not with --spawn, --connect, --zenoh-config or `amorph launch`).")]
QuickOpt = Annotated[bool, typer.Option(help="A small, fast, seeded version (the test suite runs it).")]
DEFAULT_MARGIN = DEFAULT_OUTLIER_MARGIN


def check_secure(secure: bool, **unsupported) -> None:
    """Exit 2 when --secure meets an option it cannot secure (multi-host set-ups)."""
    for option, given in unsupported.items():
        if secure and given:
            raise bad_input(f"--secure is not supported with {option}: "
                            "a robot across hosts (or on a custom zenoh config) runs unsecured")


def check_robot_id(robot: str | None) -> str | None:
    from module_node.wire.keys import WireKeyError, check_robot

    if robot is not None:
        try:
            check_robot(robot)
        except WireKeyError as exc:
            raise bad_input(f"--robot: {exc}") from None
    return robot


def parse_ids(text: str | None, n: int, option: str = "--spawn") -> frozenset[int] | None:
    """'0-7,9' -> {0..7, 9}; None stays None (all)."""
    if text is None:
        return None
    ids: set[int] = set()
    for part in text.split(","):
        try:
            lo, _, hi = part.partition("-")
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise bad_input(f"{option} {text!r}: expected ids like 0-7,9") from None
        if a > b:
            raise bad_input(f"{option} {text!r}: {part} runs backwards (give LOW-HIGH)")
        if not 0 <= a <= b < n:
            raise bad_input(f"{option} {text!r}: ids must lie in 0..{n - 1}")
        ids.update(range(a, b + 1))
    return frozenset(ids)


def endpoints(values, option: str) -> tuple[str, ...]:
    from module_node.transport import EndpointError, check_endpoint

    try:
        return tuple(check_endpoint(v) for v in values or [])
    except EndpointError as exc:
        raise bad_input(f"{option}: {exc}") from None


def zenoh_config_file(path: Path | None) -> Path | None:
    if path is None:
        return None
    from module_node.transport import ZenohOptions, zenoh_config

    if not path.is_file():
        raise bad_input(f"--zenoh-config {path}: no such file")
    try:
        zenoh_config(ZenohOptions(mode="router", config_file=path))
    except ValueError as exc:
        raise bad_input(f"--zenoh-config {path}: {exc}") from None
    return path


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be: the command unwinds the same way, and every
    process it started is stopped on the way out."""

    received = False  # whether this process got one (its exit code is then 143, not 130)


def terminate_as_interrupt() -> None:
    """From now on SIGTERM (``kill``, ``timeout``, a batch scheduler) ends this command as
    Ctrl-C does, instead of killing it before it can stop its children."""
    def raise_terminated(*_):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the clean-up short
        Terminated.received = True
        raise Terminated()

    signal.signal(signal.SIGTERM, raise_terminated)


@contextlib.contextmanager
def run_errors(made: Path | None = None):
    """How a run that started ends badly: 1 if it failed, 2 if zenoh refused, 130 on Ctrl-C,
    143 on SIGTERM. Every child process is already stopped when these reach here. ``made``:
    the OUT this command created, removed again on exit 2 if nothing was written to it."""
    from orchestrator.supervision.host import RunFailed

    def drop_made():
        if made is not None:
            remove_if_empty(made)

    try:
        yield
    except ConfigError as exc:  # found before anything started
        drop_made()
        raise bad_input(str(exc)) from None
    except RunFailed as exc:
        err.print(f"[bold red]run failed:[/] {escape(str(exc))}")
        raise typer.Exit(1) from None
    except ConnectionError as exc:
        drop_made()
        err.print(f"[bold red]error:[/] {escape(str(exc))}")
        raise typer.Exit(2) from None
    except Terminated:
        err.print("terminated: every process was stopped")
        raise typer.Exit(143) from None
    except KeyboardInterrupt:
        err.print("interrupted: every process was stopped")
        raise typer.Exit(130) from None


def progress_bar():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description:<10}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=err, transient=False)


def tracked(progress):
    """A ``progress(label, done, total, note="")`` callback drawing one bar per label, the
    note (a cluster's trials running and waiting) after the label."""
    tasks = {}

    def update(label: str, done: int, total: int, note: str = ""):
        if label not in tasks:
            tasks[label] = progress.add_task(label, total=total)
        progress.update(tasks[label], completed=done, total=total,
                        description=f"{label} ({note})" if note else label)

    return update
