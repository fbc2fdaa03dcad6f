"""The ``amorph`` command line. Parsing lives here; each command builds a frozen config and
calls a function that knows nothing of typer. Bad input exits 2 with what was wrong and
where, before anything starts."""
from __future__ import annotations

import contextlib
import json
import os
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from module_node.core import AlphaError, DirectionParams
from module_node.core.direction import DEFAULT_OUTLIER_MARGIN
from module_node.faults import FaultSpecError, parse_fault
from module_node.sensing import parse_light
from module_node.shapes import ShapeError, builtin_catalogue, resolve_shape

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="Decentralized direction agreement, phase coordination and crawling "
                       "for amorphous 2D modular robots.")
experiment_app = typer.Typer(no_args_is_help=True, help="The paper's figures as seeded experiments.")
app.add_typer(experiment_app, name="experiment")

err = Console(stderr=True, highlight=False, soft_wrap=True)
say = Console(highlight=False, soft_wrap=True)


class Mode(str, Enum):
    sync = "sync"
    async_ = "async"


class Engine(str, Enum):
    batch = "batch"
    processes = "processes"


def bad_input(message: str) -> typer.Exit:
    """Report bad input on stderr; the caller raises the returned Exit (code 2)."""
    err.print(f"[bold red]error:[/] {message}")
    return typer.Exit(2)


def _shape(spec: str):
    try:
        return resolve_shape(spec)
    except ShapeError as exc:
        raise bad_input(f"--shape {exc}") from None


def _out_dir(path: Path) -> Path:
    if path.exists() and not path.is_dir():
        raise bad_input(f"--out {path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise bad_input(f"--out {path}: cannot create it ({exc.strerror})") from None
    return path


ShapeOpt = Annotated[str, typer.Option("--shape", "-s", help="Built-in shape name (see `amorph shapes`) or a shape file.")]
LightOpt = Annotated[str, typer.Option(help="Light as X,Y in module units (module row 0, col 0 at the origin, x east, y north) or east|west|north|south (far away).")]
FaultOpt = Annotated[Optional[list[str]], typer.Option("--fault", help="Fault, repeatable: sensor:ID:stuck:VALUE[:DIR], sensor:ID:nan, sensor:ID:noise:SIGMA, sensor:ID:clear; with module processes also kill:ID@T, stop:ID@T, cont:ID@T, restart:ID@T (T seconds after start: wall seconds for consensus, sim seconds for run).")]
SeedOpt = Annotated[int, typer.Option(help="Seed of every random draw of the run.")]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output directory (created if missing).")]
MarginOpt = Annotated[float, typer.Option(help="How much higher a sensed confidence must be than its neighbours' to count as an outlier (§IV-B).")]


def build_consensus_config(shape: str, mode: Mode, light: str, faults: list[str] | None,
                           alpha: float | None, seed: int, outlier_margin: float, out: Path):
    from orchestrator.config import ConsensusConfig

    s = _shape(shape)
    try:
        lt = parse_light(light)
    except ValueError as exc:
        raise bad_input(f"--light: {exc}") from None
    try:
        fs = tuple(parse_fault(f, s.n) for f in faults or [])
    except FaultSpecError as exc:
        raise bad_input(f"--fault: {exc}") from None
    try:
        params = DirectionParams(outlier_margin=outlier_margin)
    except ValueError as exc:
        raise bad_input(f"--outlier-margin: {exc}") from None
    try:
        return ConsensusConfig(shape=s, mode=mode.value, light=lt, faults=fs, alpha=alpha,
                               seed=seed, params=params, out=out)
    except AlphaError as exc:
        raise bad_input(f"--alpha: {exc}") from None


EndpointsOpt = Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint the hosting zenoh session listens on, repeatable (default a free port on 127.0.0.1).")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="zenoh endpoint to connect to, repeatable.")]
ZConfOpt = Annotated[Optional[Path], typer.Option("--zenoh-config", help="A zenoh JSON5 config file as the base of the hosting session.")]
SecureOpt = Annotated[bool, typer.Option("--secure", help="Per-run credentials for every process (random passwords, private files) and access rules on the router: a module may publish only its own keys and hear only its neighbours and its own inputs; only the bridge and the orchestrator publish sense, faces and clock; a session without credentials cannot connect. One host only (not with --spawn, --connect, --zenoh-config or `amorph launch`).")]


def _check_secure(secure: bool, **unsupported) -> None:
    """Exit 2 when --secure meets an option it cannot secure (multi-host set-ups)."""
    for option, given in unsupported.items():
        if secure and given:
            raise bad_input(f"--secure is not supported with {option}: "
                            "a robot across hosts (or on a custom zenoh config) runs unsecured")


def parse_ids(text: str | None, n: int) -> frozenset[int] | None:
    """'0-7,9' -> {0..7, 9}; None stays None (all)."""
    if text is None:
        return None
    ids: set[int] = set()
    for part in text.split(","):
        try:
            lo, _, hi = part.partition("-")
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise bad_input(f"--spawn {text!r}: expected ids like 0-7,9") from None
        if not 0 <= a <= b < n:
            raise bad_input(f"--spawn {text!r}: ids must lie in 0..{n - 1}")
        ids.update(range(a, b + 1))
    return frozenset(ids)


def _endpoints(values, option: str) -> tuple[str, ...]:
    from module_node.transport import EndpointError, check_endpoint

    try:
        return tuple(check_endpoint(v) for v in values or [])
    except EndpointError as exc:
        raise bad_input(f"{option}: {exc}") from None


def _zenoh_config_file(path: Path | None) -> Path | None:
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


@app.command()
def consensus(
    shape: ShapeOpt,
    out: OutOpt,
    engine: Annotated[Engine, typer.Option(help="batch: all modules in this process, through the same core functions; processes: one OS process per module over zenoh.")] = Engine.batch,
    mode: Annotated[Mode, typer.Option(help="sync: local barrier per round; async: each module on its own timer.")] = Mode.sync,
    light: LightOpt = "east",
    fault: FaultOpt = None,
    alpha: Annotated[Optional[float], typer.Option(help="Phase gain α, 0 < α < 1/max degree (default 1/(max degree + 1)).")] = None,
    seed: SeedOpt = 0,
    outlier_margin: MarginOpt = DEFAULT_OUTLIER_MARGIN,
    timeout: Annotated[float, typer.Option(min=0.1, help="processes: give up after this many seconds (agreed: false).")] = 120.0,
    hold: Annotated[float, typer.Option(min=0.0, help="processes: keep the robot running this long after convergence.")] = 0.0,
    period: Annotated[float, typer.Option(min=0.001, max=10.0, help="processes: seconds between a module's updates (async: mean; sync: at least).")] = 0.05,
    robot: Annotated[Optional[str], typer.Option(help="processes: run id (default a fresh random one).")] = None,
    listen: EndpointsOpt = None,
    connect: ConnectOpt = None,
    zenoh_config: ZConfOpt = None,
    spawn: Annotated[Optional[str], typer.Option(help="processes: module ids to start here, e.g. 0-7 (others are started by `amorph launch` elsewhere).")] = None,
    live: Annotated[Optional[bool], typer.Option("--live/--no-live", help="processes: live terminal view (default when stderr is a terminal).")] = None,
    loss: Annotated[float, typer.Option(min=0.0, max=0.99, help="processes: each module loses this share of the neighbour states it receives.")] = 0.0,
    delay: Annotated[float, typer.Option(min=0.0, max=10_000.0, help="processes: each module receives its neighbours' states this many ms late.")] = 0.0,
    reorder: Annotated[float, typer.Option(min=0.0, max=0.99, help="processes: share of received states overtaken by the next.")] = 0.0,
    secure: SecureOpt = False,
):
    """Agree on a direction, then coordinate phases, without physics; writes OUT/summary.json."""
    from orchestrator.experiments.common import write_json

    config = build_consensus_config(shape, mode, light, fault, alpha, seed, outlier_margin, out)
    if engine is Engine.batch and config.process_faults:
        raise bad_input(f"--fault {config.process_faults[0].spec()}: process faults need --engine processes")
    if engine is Engine.batch and secure:
        raise bad_input("--secure needs --engine processes (the batch engine has no network)")
    _check_secure(secure, **{"--spawn": spawn, "--connect": connect, "--zenoh-config": zenoh_config})
    if engine is Engine.batch:
        from orchestrator.consensus import run_batch

        _out_dir(out)
        summary = run_batch(config)
        write_json(out / "summary.json", summary)
    else:
        summary = _run_processes_cli(config, out, timeout, hold, period, robot, listen, connect,
                                     zenoh_config, spawn, live, (loss, delay, reorder), secure)
    verdict = (f"agreed on {summary['agreed_direction']} after {summary['direction_iterations']} iterations"
               if summary["agreed"] else "no agreement")
    t = summary["phase_t_min"]
    say.print(f"{config.shape.name}: {config.shape.n} modules, {verdict}; phase t_min = "
              f"{t if t is not None else 'not reached'}; wrote {out / 'summary.json'}")


def _run_processes_cli(config, out, timeout, hold, period, robot, listen, connect, zenoh_config,
                       spawn, live, link=(0.0, 0.0, 0.0), secure=False) -> dict:
    from module_node.wire.keys import WireKeyError, check_robot
    from module_node.link import LinkFaults
    from orchestrator.processes import ProcessOptions, run_processes

    if robot is not None:
        try:
            check_robot(robot)
        except WireKeyError as exc:
            raise bad_input(f"--robot: {exc}") from None
    opts = ProcessOptions(robot=robot, listen=_endpoints(listen, "--listen"),
                          connect=_endpoints(connect, "--connect"),
                          zenoh_config=_zenoh_config_file(zenoh_config), timeout=timeout, hold=hold,
                          period=period, spawn=parse_ids(spawn, config.shape.n),
                          link=LinkFaults(link[0], link[1] / 1000.0, link[2]), secure=secure)
    _out_dir(out)
    show = err.is_terminal if live is None else live
    with _run_errors():
        if show:
            from rich.live import Live

            from orchestrator.live import render

            t0 = [None]
            with Live(console=err, refresh_per_second=4, transient=False) as view:
                def tick(obs, judge, status):
                    import time as _t

                    t0[0] = t0[0] or _t.monotonic()
                    view.update(render(config.shape, obs.latest, status, _t.monotonic() - t0[0], judge.ratio))

                return run_processes(config, opts, out, on_tick=tick)
        return run_processes(config, opts, out)


class Phases(str, Enum):
    coordinated = "coordinated"
    synchronized = "synchronized"
    random = "random"


@app.command()
def run(
    shape: ShapeOpt,
    out: OutOpt,
    light: LightOpt = "east",
    cycles: Annotated[int, typer.Option(min=1, max=10_000, help="Gait cycles to measure speed over.")] = 10,
    warmup: Annotated[int, typer.Option(min=0, max=1000, help="Gait cycles walked before measuring (agreement and coordination happen while walking).")] = 1,
    mode: Annotated[Mode, typer.Option(help="sync: a local barrier per round (reproducible from the seed); async: each module on its own schedule of ticks.")] = Mode.sync,
    friction: Annotated[Optional[float], typer.Option(help="Ground friction coefficient (default from the body parameters: 0.6).")] = None,
    phases: Annotated[Phases, typer.Option(help="coordinated: Alg. 1; synchronized: all φ = 0; random: fixed random φ (no coordination).")] = Phases.coordinated,
    fault: FaultOpt = None,
    alpha: Annotated[Optional[float], typer.Option(help="Phase gain α, 0 < α < 1/max degree (default 1/(max degree + 1)).")] = None,
    seed: SeedOpt = 0,
    outlier_margin: MarginOpt = DEFAULT_OUTLIER_MARGIN,
    params: Annotated[Optional[Path], typer.Option(help="JSON file overriding body parameters (see sim_bridge/params.py).")] = None,
    gui: Annotated[bool, typer.Option(help="Open PyBullet's window (needs a display).")] = False,
    timeout: Annotated[float, typer.Option(min=1.0, help="Give up after this many seconds.")] = 3600.0,
    robot: Annotated[Optional[str], typer.Option(help="Run id (default a fresh random one).")] = None,
    listen: EndpointsOpt = None,
    pictures: Annotated[bool, typer.Option("--pictures/--no-pictures", help="Write run.gif and final.png.")] = True,
    secure: SecureOpt = False,
):
    """The main job: the physics and N module processes agree, coordinate and crawl.

    Writes OUT/summary.json, OUT/trajectory.csv, OUT/run.gif and OUT/final.png."""
    from module_node.wire.keys import WireKeyError, check_robot
    from orchestrator.run import RunConfig, run_robot
    from sim_bridge.params import load_params

    config = build_consensus_config(shape, mode, light, fault, alpha, seed, outlier_margin, out)
    try:
        body = load_params(params).with_friction(friction)
    except ValueError as exc:
        raise bad_input(f"--params/--friction: {exc}") from None
    if gui and not os.environ.get("DISPLAY"):
        raise bad_input("--gui needs a display (DISPLAY is not set)")
    if robot is not None:
        try:
            check_robot(robot)
        except WireKeyError as exc:
            raise bad_input(f"--robot: {exc}") from None
    from orchestrator.processes import ProcessOptions

    rc = RunConfig(consensus=config, cycles=cycles, warmup=warmup, phases=phases.value, body=body,
                   params_file=params, gui=gui)
    opts = ProcessOptions(robot=robot, listen=_endpoints(listen, "--listen"), timeout=timeout,
                          secure=secure)
    _out_dir(out)
    with _run_errors(), _progress() as progress:
        task = progress.add_task("crawling", total=rc.ticks)

        def on_progress(st, obs, judge):
            dirs = {m.direction for m in obs.latest.values()}
            agreed = len(dirs) == 1 and 0 not in dirs and len(obs.latest) == config.shape.n
            ratio = judge.current_ratio(obs)
            progress.update(task, completed=st.tick, description=(
                f"t={st.time:6.1f}s dir={'·' if not agreed else next(iter(dirs))} "
                f"ε/ε0={'—' if ratio is None else f'{ratio:.3f}'} x={st.x:+.3f} y={st.y:+.3f}"))

        summary = run_robot(rc, opts, out, on_progress)
    if pictures:
        from orchestrator.render import render_run

        render_run(out / "frames.npz", config.light, out / "run.gif", out / "final.png",
                   title=f"{config.shape.name} ({phases.value})")
    say.print(f"{config.shape.name}: {config.shape.n} modules, direction {summary['travel_direction']}, "
              f"{summary['speed_pct_body_per_cycle']:.1f} % body length per cycle "
              f"(efficiency {summary['efficiency']:.2f}, drift {summary['lateral_drift_m'] * 100:.1f} cm), "
              f"real-time factor {summary['real_time_factor']:.2f}; wrote {out}/summary.json"
              + (", run.gif, final.png" if pictures else ""))


@contextlib.contextmanager
def _run_errors():
    """How a run that started ends badly: 1 if it failed, 2 if zenoh refused, 130 on Ctrl-C.
    Every child process is already stopped when these reach here."""
    from orchestrator.processes import RunFailed

    try:
        yield
    except RunFailed as exc:
        err.print(f"[bold red]run failed:[/] {exc}")
        raise typer.Exit(1) from None
    except ConnectionError as exc:
        err.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        err.print("interrupted: every process was stopped")
        raise typer.Exit(130) from None


def _client_session(robot: str, connect: list[str] | None):
    from module_node.transport import ZenohOptions, open_session
    from module_node.wire.keys import WireKeyError, check_robot
    from orchestrator.processes import find_endpoint, find_run

    try:
        check_robot(robot)
    except WireKeyError as exc:
        raise bad_input(f"--robot: {exc}") from None
    if find_run(robot).get("secure"):
        raise bad_input(f"--robot {robot}: runs with --secure, which admits only its own processes")
    endpoints = _endpoints(connect, "--connect")
    if not endpoints:
        found = find_endpoint(robot)
        if found is None:
            raise bad_input(f"--robot {robot}: no running robot of that id on this machine; "
                            "give --connect ENDPOINT (see its DIR/run.json)")
        endpoints = (found.replace("0.0.0.0", "127.0.0.1"),)
    try:
        return open_session(ZenohOptions(mode="client", connect=endpoints))
    except ConnectionError as exc:
        err.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from None


@app.command()
def status(
    robot: Annotated[str, typer.Option(help="Run id of the robot (see DIR/run.json).")],
    connect: ConnectOpt = None,
    timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for answers.")] = 3.0,
):
    """Print every module's current state of a running robot (asks each module; no pause)."""
    from module_node.core.compass import direction_name
    from module_node.wire.keys import Keys
    from orchestrator.processes import query_states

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


@app.command()
def inject(
    faults: Annotated[list[str], typer.Argument(help="Sensor fault specs: sensor:ID:stuck:VALUE[:DIR], sensor:ID:nan, sensor:ID:noise:SIGMA, sensor:ID:clear.")],
    robot: Annotated[str, typer.Option(help="Run id of the robot (see DIR/run.json).")],
    connect: ConnectOpt = None,
):
    """Inject sensor faults into a running robot."""
    import zenoh

    from module_node.wire.keys import Keys
    from module_node.wire.messages import FaultMsg
    from orchestrator.processes import query_states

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
                            f"(answering: {len(present)} modules)")
        for f in specs:
            session.put(keys.fault(f.module), FaultMsg(f.module, f.spec()).to_wire(),
                        congestion_control=zenoh.CongestionControl.BLOCK)
        session.close()
    for f in specs:
        say.print(f"injected {f.spec()} into robot {robot}")


@app.command()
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
    from orchestrator.remote import LaunchFailed, launch_remote

    _check_secure(secure, **{"amorph launch": True})

    endpoints = _endpoints(connect, "--connect")
    if not endpoints:
        raise bad_input("--connect: give the orchestrator's endpoint")
    try:
        n = launch_remote(robot, endpoints, ids, logs, wait, parse_ids=parse_ids, say=say.print)
    except LaunchFailed as exc:
        err.print(f"[bold red]error:[/] {exc}")
        raise typer.Exit(2) from None
    say.print(f"{n} modules of robot {robot} ran here and stopped")


@app.command()
def shapes(
    name: Annotated[Optional[str], typer.Argument(help="A shape to draw (built-in or file).")] = None,
):
    """List the built-in shapes, or draw one with its module ids."""
    if name is None:
        for key, desc in builtin_catalogue():
            if "-" in key and key[-1].isupper() or "[" in key:
                say.print(f"  {key:<18} {desc}")
                continue
            s = resolve_shape(key)
            say.print(f"  {key:<18} {desc} ({s.n} modules, diameter {s.diameter})")
        say.print("Draw one with `amorph shapes NAME`; a shape file is a text grid: '#' a module, '.' empty.")
        return
    s = _shape(name)
    say.print(f"{s.name}: {s.n} modules, diameter {s.diameter}, max degree {s.max_degree} (north up)")
    index = {rc: i for i, rc in enumerate(s.cells)}
    rows = max(r for r, _ in s.cells) + 1
    cols = max(c for _, c in s.cells) + 1
    width = len(str(s.n - 1)) + 1
    for r in range(rows):
        say.print("".join((f"{index[(r, c)]:>{width}}" if (r, c) in index else " " * (width - 1) + ".")
                          for c in range(cols)))


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description:<10}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=err, transient=False)


def _experiment(out: Path, compute, plot, picture: str) -> dict:
    """Make OUT, run ``compute(progress)`` under a progress bar, and write OUT/results.json
    and the plot OUT/``picture``; returns the results."""
    _out_dir(out)
    with _progress() as progress:
        results = compute(_tracked(progress))
    write_json_out(out / "results.json", results)
    plot(results, out / picture)
    return results


def _tracked(progress):
    tasks = {}

    def update(label: str, done: int, total: int):
        if label not in tasks:
            tasks[label] = progress.add_task(label, total=total)
        progress.update(tasks[label], completed=done, total=total)

    return update


@experiment_app.command("direction-scaling")
def direction_scaling(
    out: OutOpt,
    trials: Annotated[int, typer.Option(min=1, max=1_000_000, help="Random robots per mode.")] = 5000,
    seed: SeedOpt = 0,
    outlier_margin: MarginOpt = DEFAULT_OUTLIER_MARGIN,
    engine: Annotated[Engine, typer.Option(help="batch (both modes), or processes: every trial also as real module processes, asynchronous, beside the batch engine on the same trials.")] = Engine.batch,
    max_modules: Annotated[Optional[int], typer.Option(min=2, max=2000, help="Largest random robot (default 150; 40 with --engine processes).")] = None,
    period: Annotated[float, typer.Option(min=0.001, max=10.0, help="processes: seconds between a module's updates.")] = 0.05,
):
    """Fig. 10: iterations to agree on a direction against graph diameter, sync and async.

    With --engine processes, finished trials in OUT/trials are reused when repeated."""
    from orchestrator.experiments import direction_scaling as ds
    from orchestrator.experiments.common import line_label

    try:
        params = DirectionParams(outlier_margin=outlier_margin)
    except ValueError as exc:
        raise bad_input(f"--outlier-margin: {exc}") from None
    top = max_modules or (40 if engine is Engine.processes else ds.SIZES[1])
    results = _experiment(out, lambda progress: ds.run(trials, seed, params, progress=progress,
                                                       engine=engine.value, sizes=(2, top), out=out,
                                                       period=period),
                          ds.plot, "direction_scaling.png")
    if engine is Engine.processes:
        bf = results["batch_fits"]["async"]
        say.print(f"batch async on the same trials: n = {line_label(bf['slope'], bf['intercept'], 'd')}")
    for mode in results["modes"]:
        f = results["fits"][mode]
        p = results["paper_fits"][mode]
        say.print(f"{mode:>5}: n = {line_label(f['slope'], f['intercept'], 'd')} "
                  f"(paper {line_label(p['slope'], p['intercept'], 'd')})")
    say.print(f"correct: {results['correct_fraction']:.4f} of {trials} trials per mode; "
                           f"wrote {out / 'results.json'} and {out / 'direction_scaling.png'}")


@experiment_app.command("phase-scaling")
def phase_scaling(
    out: OutOpt,
    inits: Annotated[int, typer.Option(min=1, max=100_000, help="Initialisations per size and connectivity.")] = 100,
    seed: SeedOpt = 0,
    mode: Annotated[Mode, typer.Option(help="Update mode of Alg. 1.")] = Mode.sync,
    max_modules: Annotated[int, typer.Option(min=4, max=400, help="Largest N (sizes 4, 8, … up to it).")] = 100,
):
    """Fig. 11: phase-coordination iterations t_min against the number of modules."""
    from orchestrator.experiments import phase_scaling as ps
    from orchestrator.experiments.common import line_label

    results = _experiment(out, lambda progress: ps.run(inits, seed, tuple(range(4, max_modules + 1, 4)),
                                                       mode.value, progress=progress),
                          ps.plot, "phase_scaling.png")
    for conn, c in results["connectivities"].items():
        f = c["fit_means"]
        say.print(f"{conn:>7}: t_min = {line_label(f['slope'], f['intercept'], 'N')}, "
                  f"R² = {f['r2']:.3f}")
    say.print(f"square below random at {results['square_below_random_fraction']:.0%} of sizes; "
                           f"wrote {out / 'results.json'} and {out / 'phase_scaling.png'}")


def _shape_list(text: str) -> list[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names:
        raise bad_input("--shapes: give at least one shape")
    for n in names:
        _shape(n)  # refused with line and column before anything runs
    return names


def _floats(text: str, option: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise bad_input(f"{option} {text!r}: expected numbers like 0.3,0.6,1.0") from None
    if not vals or not all(v > 0 for v in vals):
        raise bad_input(f"{option} {text!r}: expected positive numbers")
    return vals


CyclesOpt = Annotated[int, typer.Option(min=1, max=1000, help="Gait cycles measured per run.")]
SeedsOpt = Annotated[int, typer.Option(min=1, max=1000, help="Runs per case (different seeds: initial phases).")]


@experiment_app.command("phase-schemes")
def phase_schemes_cmd(
    out: OutOpt,
    shapes: Annotated[str, typer.Option(help="Comma-separated built-in names or shape files.")] = "pair-along,L,ladder,fig4,T,comb",
    cycles: CyclesOpt = 10,
    seeds: SeedsOpt = 5,
    friction: Annotated[float, typer.Option(min=0.01, help="Ground friction.")] = 0.6,
):
    """Fig. 7A / 8A: speed with coordinated (Alg. 1), synchronized and random phases."""
    from orchestrator.experiments import locomotion as lo

    names = _shape_list(shapes)
    res = _experiment(out, lambda progress: lo.phase_schemes(names, cycles, seeds, out, friction=friction,
                                                             progress=progress),
                      lo.plot_phase_schemes, "phase_schemes.png")
    for name, row in res["shapes"].items():
        say.print(f"{name:>12}: coordinated {row['coordinated']['mean']:6.2f} ± {row['coordinated']['std']:.2f}, "
                  f"synchronized {row['synchronized']['mean']:6.2f}, random {row['random']['mean']:6.2f} % body/cycle")
    say.print(f"wrote {out / 'results.json'} and {out / 'phase_schemes.png'}")


@experiment_app.command("shapes")
def shapes_cmd(out: OutOpt, cycles: CyclesOpt = 10, seeds: SeedsOpt = 3,
               friction: Annotated[float, typer.Option(min=0.01, help="Ground friction.")] = 0.6):
    """Fig. 8B: shapes and travel directions with the mass at the front or at the back."""
    from orchestrator.experiments import locomotion as lo

    res = _experiment(out, lambda progress: lo.shapes_experiment(cycles, seeds, out, friction=friction,
                                                                 progress=progress),
                      lo.plot_shapes, "shapes.png")
    for r in res["cases"]:
        say.print(f"{r['shape']:>6} travelling {r['direction']:<5} (mass {r['mass']:<5}): {r['mean']:6.2f} ± {r['std']:.2f}")
    say.print(f"wrote {out / 'results.json'} and {out / 'shapes.png'}")


@experiment_app.command("aggregation")
def aggregation_cmd(out: OutOpt, frictions: Annotated[str, typer.Option(help="Ground frictions, comma-separated.")] = "0.3,0.6,1.0",
                    cycles: CyclesOpt = 10, seeds: SeedsOpt = 3):
    """Fig. 7B / 9: 1-4 modules along and across the travel direction, at several frictions."""
    from orchestrator.experiments import locomotion as lo

    mus = _floats(frictions, "--frictions")
    res = _experiment(out, lambda progress: lo.aggregation(mus, cycles, seeds, out, progress=progress),
                      lo.plot_aggregation, "aggregation.png")
    for mu, rows in res["by_friction"].items():
        say.print(f"μ = {mu}: " + ", ".join(f"{k} {r['mean']:.1f} ({r['ratio_to_one']:.2f}×)" for k, r in rows.items()))
    say.print(f"wrote {out / 'results.json'} and {out / 'aggregation.png'}")


@experiment_app.command("reliability")
def reliability_cmd(out: OutOpt, quick: Annotated[bool, typer.Option(help="square-3 and six scenarios (the test suite runs it).")] = False,
                    shape: Annotated[Optional[str], typer.Option("--shape", "-s", help="A square shape (default square-6; square-3 with --quick).")] = None,
                    seed: SeedOpt = 0):
    """Faults on real module processes: stuck/NaN sensors, SIGKILL, SIGSTOP, restart, loss, delay."""
    from orchestrator.experiments import reliability as rel

    if shape is not None:
        s = _shape(shape)
        if not s.name.startswith("square-"):
            raise bad_input(f"--shape {shape}: the scenarios pick modules of a square (square-N)")
    res = _experiment(out, lambda progress: rel.run(shape, quick, out, seed, progress=progress),
                      rel.plot, "reliability.png")
    for name, r in res["scenarios"].items():
        det = f", detected in ≤ {r['detect_max_s'] * 1000:.0f} ms" if r["detect_max_s"] is not None else ""
        say.print(f"{name:>22}: {'pass' if r['pass'] else 'FAIL'} — {r['status']}, components "
                  f"{r['component_directions']}, ε ratio {r['phase_error_ratio']}{det}")
    say.print(f"wrote {out / 'results.json'} and {out / 'reliability.png'}")
    if not res["all_pass"]:
        raise typer.Exit(1)


@experiment_app.command("all")
def all_cmd(out: OutOpt, quick: Annotated[bool, typer.Option(help="A small seeded version of every experiment (the test suite runs it).")] = False):
    """Every experiment, each into its own folder under OUT."""
    _out_dir(out)
    if quick:
        direction_scaling(out=out / "direction-scaling", trials=200, seed=0, outlier_margin=DEFAULT_OUTLIER_MARGIN,
                          engine=Engine.batch, max_modules=None, period=0.05)
        phase_scaling(out=out / "phase-scaling", inits=10, seed=0, mode=Mode.sync, max_modules=40)
        phase_schemes_cmd(out=out / "phase-schemes", shapes="pair-along,L", cycles=1, seeds=1, friction=0.6)
        shapes_cmd(out=out / "shapes", cycles=1, seeds=1, friction=0.6)
        aggregation_cmd(out=out / "aggregation", frictions="0.6", cycles=1, seeds=1)
        reliability_cmd(out=out / "reliability", quick=True, shape=None, seed=0)
    else:
        direction_scaling(out=out / "direction-scaling", trials=5000, seed=0, outlier_margin=DEFAULT_OUTLIER_MARGIN,
                          engine=Engine.batch, max_modules=None, period=0.05)
        phase_scaling(out=out / "phase-scaling", inits=100, seed=0, mode=Mode.sync, max_modules=100)
        phase_schemes_cmd(out=out / "phase-schemes", shapes="pair-along,L,ladder,fig4,T,comb", cycles=10, seeds=5,
                          friction=0.6)
        shapes_cmd(out=out / "shapes", cycles=10, seeds=3, friction=0.6)
        aggregation_cmd(out=out / "aggregation", frictions="0.3,0.6,1.0", cycles=10, seeds=3)
        reliability_cmd(out=out / "reliability", quick=False, shape=None, seed=0)


bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: results JSON into OUT (figures in docs/benchmarks.md).")
app.add_typer(bench_app, name="bench")
QuickOpt = Annotated[bool, typer.Option(help="A small, fast version (the test suite runs it).")]


def _bench(out: Path, name: str, result: dict) -> None:
    _out_dir(out)
    write_json_out(out / "results.json", {name: result})
    say.print(json.dumps({name: {k: v for k, v in result.items() if k not in ("detail", "runs")}}, indent=1))
    say.print(f"wrote {out / 'results.json'}")


@bench_app.command("latency")
def bench_latency(out: OutOpt, quick: QuickOpt = False):
    """Round trip of a state message between two processes, back-to-back and at 20 Hz,
    through the router (what amorph uses) and on a peer link, beside a raw socket."""
    from orchestrator.benchmarks.latency import measure

    r = measure(200, 40) if quick else measure()
    _bench(out, "latency", {"at_20hz": r["client"]["at_20hz"], "back_to_back": r["client"]["back_to_back"],
                            "raw_socket": {**r["raw_socket"]["back_to_back"], "at_20hz": r["raw_socket"]["at_20hz"]},
                            "peer": r["peer"]})


@bench_app.command("fleet")
def bench_fleet(out: OutOpt, quick: QuickOpt = False):
    """The largest square of module processes (async, 20 Hz) with ≥ 99 % delivered at ≤ 80 % CPU."""
    from orchestrator.benchmarks.fleet import largest_fleet

    _bench(out, "fleet", largest_fleet(range(2, 4), 3.0) if quick else largest_fleet())


@bench_app.command("sim")
def bench_sim(out: OutOpt, quick: QuickOpt = False):
    """The bridge's real-time factor in lockstep with live module processes."""
    from orchestrator.benchmarks.sim import measure

    _bench(out, "sim", measure((1,), 1, 1) if quick else measure())


@bench_app.command("consensus")
def bench_consensus(out: OutOpt, quick: QuickOpt = False):
    """Synchronous direction iterations against the winner's eccentricity; phase fits."""
    from orchestrator.benchmarks.consensus import measure

    _bench(out, "consensus", measure(300, 0, 3) if quick else measure())


@bench_app.command("batch")
def bench_batch(out: OutOpt, quick: QuickOpt = False):
    """Trials per second of the batch engine against one module at a time."""
    from orchestrator.benchmarks.batch import measure

    _bench(out, "batch", measure(200, 1, 3) if quick else measure())


def write_json_out(path: Path, data) -> None:
    from orchestrator.experiments.common import write_json

    write_json(path, data)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
