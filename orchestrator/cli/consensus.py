"""`amorph consensus`: direction agreement and phase coordination without physics."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from orchestrator.cli.common import (
    DEFAULT_MARGIN, DIRECTION_HELP, PHASE_RULE_HELP, AlphaOpt, ConnectOpt, Direction, Engine, EndpointsOpt, FaultOpt, LightOpt, MarginOpt, Mode,
    GAIT_HELP, Gait, OutOpt, PhaseRule, SecureOpt, SeedOpt, ShapeOpt, ZConfOpt, bad_input, check_robot_id, check_secure, config_errors,
    endpoints, err, out_dir, parse_ids, refuse_given, run_errors, say, zenoh_config_file,
)
from orchestrator.cli.run import EXTERNAL_HELP, EXTERNAL_WAIT_HELP, EXTERNAL_WAIT_S, external_ids
from orchestrator.output import modules


TIMEOUT_S = 120.0  # processes: the default --timeout
PERIOD_S = 0.05  # processes: the default --period


def consensus(
    shape: ShapeOpt,
    out: OutOpt,
    engine: Annotated[Engine, typer.Option(help="batch: all modules in this process, through the same core functions; processes: one OS process per module over zenoh.")] = Engine.batch,
    mode: Annotated[Mode, typer.Option(help="sync: local barrier per round; async: each module on its own timer.")] = Mode.sync,
    light: LightOpt = "east",
    fault: FaultOpt = None,
    alpha: AlphaOpt = None,
    seed: SeedOpt = 0,
    outlier_margin: MarginOpt = DEFAULT_MARGIN,
    direction: Annotated[Direction, typer.Option(help=DIRECTION_HELP)] = Direction.paper,
    phase_rule: Annotated[PhaseRule, typer.Option(help=PHASE_RULE_HELP)] = PhaseRule.paper,
    gait: Annotated[Gait, typer.Option(help=GAIT_HELP)] = Gait.paper,
    timeout: Annotated[float, typer.Option(min=0.1, help="processes: give up after this many seconds (agreed: false).")] = TIMEOUT_S,
    hold: Annotated[float, typer.Option(min=0.0, help="processes: keep the robot running this long after convergence.")] = 0.0,
    period: Annotated[float, typer.Option(min=0.001, max=10.0, help="processes: seconds between a module's updates (async: mean; sync: at least).")] = PERIOD_S,
    robot: Annotated[Optional[str], typer.Option(help="processes: run id (default a fresh random one).")] = None,
    listen: EndpointsOpt = None,
    connect: ConnectOpt = None,
    zenoh_config: ZConfOpt = None,
    spawn: Annotated[Optional[str], typer.Option(help="processes: module ids to start here, e.g. 0-7 (others are started by `amorph launch` elsewhere).")] = None,
    external: Annotated[Optional[str], typer.Option(help=EXTERNAL_HELP)] = None,
    external_wait: Annotated[float, typer.Option(min=0.1, help=EXTERNAL_WAIT_HELP)] = EXTERNAL_WAIT_S,
    live: Annotated[Optional[bool], typer.Option("--live/--no-live", help="processes: live terminal view (default when stderr is a terminal); the batch engine shows none and accepts either.")] = None,
    loss: Annotated[float, typer.Option(min=0.0, max=0.99, help="processes: each module loses this share of the neighbour states it receives.")] = 0.0,
    delay: Annotated[float, typer.Option(min=0.0, max=10_000.0, help="processes: each module receives its neighbours' states this many ms late.")] = 0.0,
    reorder: Annotated[float, typer.Option(min=0.0, max=0.99, help="processes: share of received states overtaken by the next.")] = 0.0,
    secure: SecureOpt = False,
):
    """Agree on a direction, then coordinate phases, without physics; writes OUT/summary.json."""
    from module_node.link import LinkFaults
    from orchestrator import api

    with config_errors():
        config = api.consensus_config(shape, mode.value, light, fault or (), alpha, seed, outlier_margin,
                                      direction.value, phase_rule.value, gait=gait.value)
    if engine is Engine.batch and config.process_faults:
        raise bad_input(f"--fault {config.process_faults[0].spec()}: process faults need --engine processes")
    if engine is Engine.batch and secure:
        raise bad_input("--secure needs --engine processes (the batch engine has no network)")
    if engine is Engine.batch:
        refuse_given((("--robot", robot), ("--listen", listen), ("--connect", connect),
                      ("--zenoh-config", zenoh_config), ("--spawn", spawn), ("--external", external),
                      ("--external-wait", external_wait != EXTERNAL_WAIT_S), ("--hold", hold),
                      ("--timeout", timeout != TIMEOUT_S), ("--period", period != PERIOD_S),
                      ("--loss", loss), ("--delay", delay), ("--reorder", reorder)),
                     "needs --engine processes (the batch engine runs every module in this process, in rounds)")
    check_secure(secure, **{"--spawn": spawn, "--connect": connect, "--zenoh-config": zenoh_config,
                            "--external": external})
    if spawn is not None and external is not None:
        raise bad_input("--spawn and --external: give one of them (--spawn names the modules started here, "
                        "--external the ones started by something else)")
    ext = external_ids(external, config.shape.n, config.process_faults, external_wait)
    if engine is Engine.batch:
        summary = api.consensus(config, "batch", out_dir(out))
    else:
        opts = api.ProcessOptions(robot=check_robot_id(robot), listen=endpoints(listen, "--listen"),
                                  connect=endpoints(connect, "--connect"),
                                  zenoh_config=zenoh_config_file(zenoh_config), timeout=timeout,
                                  hold=hold, period=period, spawn=parse_ids(spawn, config.shape.n),
                                  link=LinkFaults(loss, delay / 1000.0, reorder), secure=secure,
                                  external=ext, external_wait=external_wait)
        with config_errors():
            api.check_processes_fit(opts.local_modules(config.shape.n))
        made = None if out.exists() else out
        out_dir(out)
        with run_errors(made):
            summary = _with_live_view(config, opts, out, err.is_terminal if live is None else live)
    verdict = (f"agreed on {summary.agreed_direction} after {summary.direction_iterations} iterations"
               if summary.agreed else "no agreement")
    t = summary.phase_t_min
    say.print(f"{config.shape.name}: {modules(config.shape.n)}, {verdict}; phase t_min = "
              f"{t if t is not None else 'not reached'}; wrote {out / 'summary.json'}")


def _with_live_view(config, opts, out: Path, show: bool):
    from orchestrator import api

    if not show:
        return api.consensus(config, "processes", out, opts)
    from rich.live import Live

    from orchestrator.cli.live import render

    t0 = time.monotonic()
    with Live(console=err, refresh_per_second=4, transient=False) as view:
        def tick(obs, judge, status):
            view.update(render(config.shape, obs.latest, status, time.monotonic() - t0, judge.ratio))

        return api.consensus(config, "processes", out, opts, on_tick=tick)
