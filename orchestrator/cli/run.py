"""`amorph run`: the main job — the physics and the modules agree, coordinate and crawl."""
from __future__ import annotations

import os
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from orchestrator.output import modules
from module_node.protocol import ARRIVALS, PHASE_SCHEMES
from orchestrator.config import DEFAULT_ARRIVE_AT, MAIN_JOB, RUN_TIMEOUT_S
from orchestrator.cli.common import (
    DEFAULT_MARGIN, DIRECTION_HELP, GAIT_HELP, LIGHT_HELP, PHASE_RULE_HELP, Gait, AlphaOpt, Direction, EndpointsOpt, FaultOpt, MarginOpt, Mode, OutOpt, PhaseRule, RobotOpt,
    SecureOpt, SeedOpt, ShapeOpt, bad_input, check_robot_id, check_secure, choice_enum, config_errors, endpoints,
    out_dir, parse_ids, progress_bar, run_errors, say,
)


Phases = choice_enum("Phases", PHASE_SCHEMES)
Arrival = choice_enum("Arrival", ARRIVALS)


EXTERNAL_HELP = ("processes: module ids this command does not start, e.g. 4 or 0-2,7, but waits for: a "
                 "module in another language, or on hardware, takes each one's place (docs/protocol.md §13); "
                 "the arguments each would be started with are in OUT/run.json (external).")
EXTERNAL_WAIT_HELP = "processes: how long to wait for the --external modules' liveliness tokens once the others are up (seconds)."
EXTERNAL_WAIT_S = 60.0


def external_ids(text: str | None, n: int, process_faults, wait: float) -> frozenset[int]:
    """``--external``'s ids (exit 2 for ids that are not the shape's, and for a process
    fault on one: this command cannot signal a process it did not start)."""
    if text is None:
        if wait != EXTERNAL_WAIT_S:
            raise bad_input("--external-wait needs --external")
        return frozenset()
    ids = parse_ids(text, n, "--external")
    for f in process_faults:
        if f.module in ids:
            raise bad_input(f"--fault {f.spec()}: module {f.module} is --external (started elsewhere, "
                            "so this command cannot signal it)")
    return ids


class RunEngine(str, Enum):
    processes = "processes"
    inprocess = "inprocess"


def run(
    shape: ShapeOpt,
    out: OutOpt,
    light: Annotated[Optional[str], typer.Option(help=LIGHT_HELP + " Default east; not with --light-path.")] = None,
    light_path: Annotated[Optional[str], typer.Option(help="A light that moves: X,Y@T;X,Y@T;… (module units, sim seconds; piecewise linear between the points, held after the last). Instead of --light.")] = None,
    cycles: Annotated[int, typer.Option(min=1, max=10_000, help="Gait cycles to measure speed over.")] = 10,
    warmup: Annotated[int, typer.Option(min=0, max=1000, help="Gait cycles walked before measuring (agreement and coordination happen while walking).")] = 1,
    mode: Annotated[Mode, typer.Option(help="sync: a local barrier per round (reproducible from the seed); async: each module on its own schedule of ticks.")] = Mode.sync,
    friction: Annotated[Optional[float], typer.Option(help="Ground friction coefficient (default from the body parameters: 0.6).")] = None,
    phases: Annotated[Phases, typer.Option(help="coordinated: Alg. 1; synchronized: all φ = 0; random: fixed random φ (no coordination).")] = Phases.coordinated,
    arrive_at: Annotated[float, typer.Option(min=0.0, max=1.0, help="A point light is reached when the robot's best reading is this: the modules rest (actuators retracted) and walk again once it falls two grid steps (0.1) below. 0: never rest. A far light is never reached.")] = DEFAULT_ARRIVE_AT,
    arrival: Annotated[Arrival, typer.Option(help="Where a point light is reached (with --arrive-at > 0). near: the best reading is --arrive-at. under: the light is under one of the robot's modules (all four of its faces read ≥ 0.90; --arrive-at's value is not used): a robot that comes up to one already over the light walks on until it touches, so robots gather (with --parts).")] = Arrival.near,
    fault: FaultOpt = None,
    event: Annotated[Optional[list[str]], typer.Option("--event", help="Topology event, repeatable: detach:A-B@T opens the connector between adjacent modules A and B at T sim seconds; the robot goes on as its parts (they do not latch again).")] = None,
    alpha: AlphaOpt = None,
    seed: SeedOpt = 0,
    outlier_margin: MarginOpt = DEFAULT_MARGIN,
    direction: Annotated[Direction, typer.Option(help=DIRECTION_HELP)] = Direction(MAIN_JOB["direction"]),
    phase_rule: Annotated[PhaseRule, typer.Option(help=PHASE_RULE_HELP)] = PhaseRule(MAIN_JOB["phase_rule"]),
    gait: Annotated[Gait, typer.Option(help=GAIT_HELP + " The heading gait walks toward the light's bearing "
                                       "that came with the value the robot agrees on, and stands still "
                                       "where no bearing was told.")] = Gait(MAIN_JOB["gait"]),
    params: Annotated[Optional[Path], typer.Option(help="JSON file overriding body parameters (see sim_bridge/params.py).")] = None,
    engine: Annotated[RunEngine, typer.Option(help="processes: the physics process and one process per module over zenoh; inprocess: the same module protocols and physics in this process (sync, no process faults; the same path with the same seed).")] = RunEngine.processes,
    gui: Annotated[bool, typer.Option(help="Open PyBullet's window (needs a display).")] = False,
    timeout: Annotated[float, typer.Option(min=1.0, help="Give up after this many seconds.")] = RUN_TIMEOUT_S,
    robot: RobotOpt = None,
    listen: EndpointsOpt = None,
    pictures: Annotated[bool, typer.Option("--pictures/--no-pictures", help="Write run.gif and final.png.")] = True,
    secure: SecureOpt = False,
    physics_cpu: Annotated[Optional[int], typer.Option(min=0, help="Give the physics process this CPU to itself (Linux); the module processes and this command use the others. Pays with pipelined control steps (\"pipelined\": true in --params): the modules then answer the next step on their CPUs while the physics runs on its own.")] = None,
    external: Annotated[Optional[str], typer.Option(help=EXTERNAL_HELP)] = None,
    external_wait: Annotated[float, typer.Option(min=0.1, help=EXTERNAL_WAIT_HELP)] = EXTERNAL_WAIT_S,
    parts: Annotated[bool, typer.Option("--parts", help="The shape may hold several robots apart (no two touching, not even at a corner): each is its own robot from the start, and robots that meet face to face latch and go on as one.")] = False,
):
    """The main job: the physics and N module processes agree, coordinate and crawl.

    Writes OUT/summary.json, OUT/trajectory.csv, OUT/run.gif and OUT/final.png."""
    from orchestrator import api

    if light is not None and light_path is not None:
        raise bad_input("--light and --light-path: give one of them, a light that stays or a light that moves")
    with config_errors():
        cc = api.consensus_config(shape, mode.value, "east" if light is None else light, fault or (), alpha, seed, outlier_margin,
                                  direction.value, phase_rule.value, parts, gait.value)
        rc = api.run_config(cc, cycles, warmup, phases.value, friction, params, gui, light_path,
                            None if arrive_at == 0 else arrive_at, event or (), arrival.value)
    if gui and not os.environ.get("DISPLAY"):
        raise bad_input("--gui needs a display (DISPLAY is not set)")
    if engine is RunEngine.inprocess:
        for option, given in (("--mode async", mode is Mode.async_), ("--secure", secure),
                              ("--robot", robot), ("--listen", listen), ("--physics-cpu", physics_cpu is not None),
                              ("a process fault", cc.process_faults), ("--external", external)):
            if given:
                raise bad_input(f"--engine inprocess: {option} needs module processes")
    ext = external_ids(external, cc.shape.n, cc.process_faults, external_wait)
    check_secure(secure, **{"--external": external})
    opts = api.ProcessOptions(robot=check_robot_id(robot), listen=endpoints(listen, "--listen"),
                              timeout=timeout, secure=secure, physics_cpu=physics_cpu,
                              external=ext, external_wait=external_wait)
    if engine is RunEngine.processes:
        with config_errors():
            api.check_processes_fit(opts.local_modules(cc.shape.n))
            api.check_physics_cpu(physics_cpu)
    made = None if out.exists() else out
    out_dir(out)
    with run_errors(made), progress_bar() as progress:
        task = progress.add_task("crawling", total=rc.ticks)

        def on_progress(st, obs, judge):
            dirs = {m.heading for m in obs.latest.values()}
            agreed = len(dirs) == 1 and 0 not in dirs and len(obs.latest) == cc.shape.n
            ratio = judge.current_ratio(obs)
            progress.update(task, completed=st.tick, description=(
                f"t={st.time:6.1f}s dir={'·' if not agreed else next(iter(dirs))} "
                f"ε/ε0={'—' if ratio is None else f'{ratio:.3f}'} x={st.x:+.3f} y={st.y:+.3f}"))

        summary = api.run(rc, out, engine.value, opts, on_progress, pictures=pictures)
    c = summary.crawl
    way = (f"direction {c.travel_direction}" if c.travel_heading_deg is None
           else f"heading {c.travel_heading_deg:.1f}°")
    say.print(f"{cc.shape.name}: {modules(cc.shape.n)}, {way}, "
              f"{c.speed_pct_body_per_cycle:.1f} % body length per cycle "
              f"(efficiency {c.efficiency:.2f}, drift {c.lateral_drift_m * 100:.1f} cm), "
              f"real-time factor {c.real_time_factor:.2f}; wrote {out}/summary.json"
              + (", run.gif, final.png" if pictures else ""))
    if len(c.parts) > 1 or c.topology_events:
        for p in c.parts:
            speed = p["speed_pct_body_per_cycle"]
            say.print(f"  robot of modules {p['modules']}: direction {p['direction']}, "
                      + ("—" if speed is None else f"{speed:.1f} %") + " body length per cycle")
        for m in c.merges:
            say.print(f"  latched at {m['t']:g} s ({m['joints']}): ε over the new joints < 5 % after "
                      f"{m['rounds_to_coordinate']} rounds, offset error at the end ≤ {max(m['offset_error_rad']):.3f} rad")
