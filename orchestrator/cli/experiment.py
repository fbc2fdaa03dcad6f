"""`amorph experiment NAME`: the paper's figures (and the reliability scenarios) as seeded
experiments. Every option's default is the full-size run of
:data:`~orchestrator.experiments.presets.PRESETS`; ``all`` runs each preset."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from orchestrator.cli.common import (
    DIRECTION_HELP, GAIT_HELP, PHASE_RULE_HELP, Direction, Engine, Gait, PhaseRule, MarginOpt, Mode, OutOpt, QuickOpt, SeedOpt, bad_input, check_out, config_errors, finite, on_command_line, out_dir, refuse_given,
    err, progress_bar, say, tracked,
)
from orchestrator.config import shape_of
from orchestrator.experiments.trials import CLUSTER_ENV, ClusterError
from orchestrator.experiments.presets import (
    PRESETS, Aggregation, DirectionScaling, Gathering, PhaseScaling, PhaseSchemes, Phototaxis, Reliability, Shapes,
    run_experiment,
)

experiment_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                             help="The paper's figures as seeded experiments.")


def command(name: str):
    """Register an experiment command; its line in `amorph experiment --help` is its
    docstring's first sentence (click would cut "Fig. 10: …" at "Fig.")."""
    def register(fn):
        first = " ".join(fn.__doc__.strip().split("\n\n")[0].split())
        return experiment_app.command(name, short_help=first)(fn)
    return register


def _run(config, out: Path, cluster: str | None = None) -> dict:
    """Run ``config`` into OUT under a progress bar (its trials on the Dask scheduler at
    ``cluster``, if given); print what it found. Bad input (also found once the experiment
    has drawn its robots, or a worker of other code) exits 2; a scheduler lost midway, 1."""
    check_out(out)
    try:
        with config_errors(), progress_bar() as progress:
            results = run_experiment(config, out, tracked(progress), cluster)
    except ClusterError as exc:
        err.print(f"[bold red]error:[/] {escape(str(exc))}")
        raise typer.Exit(1) from None
    for line in config.report(results):
        say.print(line)
    say.print(f"wrote {out / 'results.json'} and {out / config.picture}")
    return results


def _shape_list(text: str) -> tuple[str, ...]:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if not names:
        raise bad_input("--shapes: give at least one shape")
    with config_errors():
        for n in names:
            shape_of(n, option="--shapes")  # refused with line and column before anything runs
    return names


def _floats(text: str, option: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise bad_input(f"{option} {text!r}: expected numbers like 0.3,0.6,1.0") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise bad_input(f"{option} {text!r}: expected positive finite numbers")
    return vals


CyclesOpt = Annotated[int, typer.Option(min=1, max=1000, help="Gait cycles measured per run.")]
SeedsOpt = Annotated[int, typer.Option(min=1, max=1000, help="Runs per case (different seeds: initial phases).")]
FrictionOpt = Annotated[float, typer.Option(min=0.01, callback=finite, help="Ground friction.")]
ClusterOpt = Annotated[Optional[str], typer.Option(
    metavar="ADDRESS", show_default=False,
    help=f"Run the physics trials not yet kept on the workers of the Dask scheduler at ADDRESS "
         f"(like tcp://host:8786; docs/cluster.md); each result is kept in OUT/trials as it arrives. "
         f"Default: ${CLUSTER_ENV} if set, else this machine's cores.")]
D = DirectionScaling()


@command("direction-scaling")
def direction_scaling(
    out: OutOpt,
    trials: Annotated[int, typer.Option(min=1, max=1_000_000, help="Random robots per mode.")] = D.trials,
    seed: SeedOpt = D.seed,
    outlier_margin: MarginOpt = D.outlier_margin,
    engine: Annotated[Engine, typer.Option(help="batch (both modes), or processes: every trial also as real module processes, asynchronous, beside the batch engine on the same trials.")] = Engine.batch,
    max_modules: Annotated[Optional[int], typer.Option(min=2, max=2000, help="Largest random robot (default 150; 40 with --engine processes).")] = D.max_modules,
    period: Annotated[float, typer.Option(min=0.001, max=10.0, help="processes: seconds between a module's updates.")] = D.period,
    direction: Annotated[Direction, typer.Option(help=DIRECTION_HELP)] = Direction.paper,
    outlier_share: Annotated[float, typer.Option(min=0.0, max=1.0, help="Share of the trials given one sensor stuck at 1.0 where it is an outlier (0: none, 1: every trial that has such a module).")] = D.outlier_share,
    turn_modules: Annotated[Optional[int], typer.Option(min=0, max=2**63 - 1, metavar="SEED", help="Turn every module of every trial a random number of quarter turns (drawn from SEED): each reads the light and its neighbours in its own frame, from the faces that touch.")] = D.turn_modules,
):
    """Fig. 10: iterations to agree on a direction against graph diameter, sync and async.

    With --engine processes, finished trials in OUT/trials are reused when repeated."""
    if not outlier_margin > 0:
        raise bad_input(f"--outlier-margin: must be a positive number, got {outlier_margin}")
    if engine is Engine.batch:
        refuse_given([("--period", period != D.period)],
                     "needs --engine processes (the batch engine updates in rounds)")
    _run(DirectionScaling(trials, seed, outlier_margin, engine.value, max_modules, period, direction.value,
                          outlier_share, turn_modules), out)


@command("phase-scaling")
def phase_scaling(
    out: OutOpt,
    inits: Annotated[int, typer.Option(min=1, max=100_000, help="Initialisations per size and connectivity.")] = PhaseScaling.inits,
    seed: SeedOpt = PhaseScaling.seed,
    mode: Annotated[Mode, typer.Option(help="Update mode.")] = Mode.sync,
    max_modules: Annotated[int, typer.Option(min=4, max=2500, help="Largest N: sizes 4, 8, … up to 100, then the squares 121, 144, … up to it.")] = PhaseScaling.max_modules,
    phase_rule: Annotated[PhaseRule, typer.Option(help=PHASE_RULE_HELP + " accelerated also runs Alg. 1 on the same initialisations and reports the ratio.")] = PhaseRule.paper,
    loss: Annotated[float, typer.Option(min=0.0, max=0.9, help="Each message is lost with this probability (a module keeps what it held).")] = PhaseScaling.loss,
):
    """Fig. 11: phase-coordination iterations t_min against the number of modules."""
    _run(PhaseScaling(inits, seed, mode.value, max_modules, phase_rule.value, loss), out)


@command("phase-schemes")
def phase_schemes(
    ctx: typer.Context,
    out: OutOpt,
    shapes: Annotated[str, typer.Option(help="Comma-separated built-in names or shape files.")] = ",".join(PhaseSchemes.shapes),
    cycles: CyclesOpt = PhaseSchemes.cycles,
    seeds: SeedsOpt = PhaseSchemes.seeds,
    friction: FrictionOpt = PhaseSchemes.friction,
    quick: Annotated[bool, typer.Option(help="pair-along and L, one cycle, one seed (the test suite runs it).")] = False,
    cluster: ClusterOpt = None,
):
    """Fig. 7A / 8A: speed with coordinated (Alg. 1), synchronized and random phases."""
    if quick:
        refuse_given(on_command_line(ctx, "shapes", "cycles", "seeds", "friction"),
                     "cannot be given with --quick (it runs its own small preset)")
        _run(PRESETS["phase-schemes"].quick, out, cluster)
        return
    _run(PhaseSchemes(_shape_list(shapes), cycles, seeds, friction), out, cluster)


@command("shapes")
def shapes(out: OutOpt, cycles: CyclesOpt = Shapes.cycles, seeds: SeedsOpt = Shapes.seeds,
           friction: FrictionOpt = Shapes.friction, cluster: ClusterOpt = None):
    """Fig. 8B: shapes and travel directions with the mass at the front or at the back."""
    _run(Shapes(cycles, seeds, friction), out, cluster)


@command("aggregation")
def aggregation(out: OutOpt,
                frictions: Annotated[str, typer.Option(help="Ground frictions, comma-separated.")] = ",".join(f"{m:g}" for m in Aggregation.frictions),
                cycles: CyclesOpt = Aggregation.cycles, seeds: SeedsOpt = Aggregation.seeds,
                cluster: ClusterOpt = None):
    """Fig. 7B / 9: 1-4 modules along and across the travel direction, at several frictions."""
    _run(Aggregation(_floats(frictions, "--frictions"), cycles, seeds), out, cluster)


@command("gathering")
def gathering(ctx: typer.Context, out: OutOpt,
              layouts: Annotated[str, typer.Option(help=f"Comma-separated, of: {', '.join(Gathering.layouts)}.")] = ",".join(Gathering.layouts),
              seeds: SeedsOpt = Gathering.seeds,
              split: Annotated[bool, typer.Option("--split/--no-split", help="Also cut a 2×4 robot in two under a far light.")] = Gathering.split,
              gait: Annotated[Gait, typer.Option(help=GAIT_HELP)] = Gait(Gathering.gait),
              phase_rule: Annotated[PhaseRule, typer.Option(help=PHASE_RULE_HELP)] = PhaseRule(Gathering.phase_rule),
              quick: QuickOpt = False, cluster: ClusterOpt = None):
    """Robots walk to a light, latch where they meet and walk on as one when it moves; a robot cut in two walks on as two.

    By default on the paper's gait and Alg. 1 (--gait heading walks amorph run's default
    gait: a robot coming up behind one over the light may meet it out of line)."""
    if quick:
        refuse_given(on_command_line(ctx, "layouts", "seeds", "split", "gait", "phase_rule"),
                     "cannot be given with --quick (it runs its own small preset)")
        _run(PRESETS["gathering"].quick, out, cluster)
        return
    from orchestrator.experiments.gathering import LAYOUTS

    names = tuple(x.strip() for x in layouts.split(",") if x.strip())
    unknown = [x for x in names if x not in LAYOUTS]
    if not names or unknown:
        raise bad_input(f"--layouts {layouts!r}: expected some of {', '.join(LAYOUTS)}")
    _run(Gathering(names, seeds, split, gait.value, phase_rule.value), out, cluster)


@command("reliability")
def reliability(out: OutOpt, quick: Annotated[bool, typer.Option(help="square-3 and seven scenarios (the test suite runs it).")] = False,
                shape: Annotated[Optional[str], typer.Option("--shape", "-s", help="A square shape (default square-6; square-3 with --quick).")] = None,
                seed: SeedOpt = Reliability.seed):
    """Faults on real module processes: stuck/NaN sensors, SIGKILL, SIGSTOP, restart, loss, delay."""
    if shape is not None:
        with config_errors():
            shape_of(shape)  # a shape file's errors with line and column; the rest in the experiment
    res = _run(Reliability(quick, shape, seed), out)
    if not res["all_pass"]:
        raise typer.Exit(1)


def _choices(text: str, option: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    wrong = [n for n in names if n not in allowed]
    if not names or wrong:
        raise bad_input(f"{option} {text!r}: expected some of {', '.join(allowed)}")
    return names


P = Phototaxis()


@command("phototaxis")
def phototaxis(
    ctx: typer.Context,
    out: OutOpt,
    quick: Annotated[bool, typer.Option(help="L toward a near light, with and without a stuck front sensor, one seed (the test suite runs it).")] = False,
    shapes: Annotated[str, typer.Option(help="Comma-separated built-in names or shape files.")] = ",".join(P.shapes),
    placements: Annotated[str, typer.Option(help="Where the light is: near (3 modules east of the robot), far (8), off-axis (4 east and 4 north of its north-east corner), behind (3 west), moving (from near, north at half a module's speed); bB-dD (at bearing B degrees from east, seen from the robot's centre, D modules from its nearest module, e.g. b30-d6); spread (a bearing in 0–90° and a distance of 3–10 modules drawn from each trial's seed).")] = ",".join(P.placements),
    faults: Annotated[str, typer.Option(help="none; stuck-front, stuck-middle, stuck-back (a sensor stuck at 1.0 toward the wrong way on the module nearest the light, nearest the centre, farthest); nan (a NaN sensor on the front module).")] = ",".join(P.faults),
    seeds: SeedsOpt = P.seeds,
    gait: Annotated[Gait, typer.Option(help=GAIT_HELP)] = Gait(P.gait),
    phase_rule: Annotated[PhaseRule, typer.Option(help=PHASE_RULE_HELP)] = PhaseRule(P.phase_rule),
    cluster: ClusterOpt = None,
):
    """Walking to a light on the adaptive direction rule: arrival, time over the ideal,
    steps spent following a faulty sensor, tracking a moving light.

    Finished trials in OUT/trials are reused when repeated."""
    if quick:
        refuse_given(on_command_line(ctx, "shapes", "placements", "faults", "seeds", "gait", "phase_rule"),
                     "cannot be given with --quick (it runs its own small preset)")
        config = PRESETS["phototaxis"].quick
    else:
        from orchestrator.experiments.phototaxis import FAULTS, check_placement

        names = [p.strip() for p in placements.split(",") if p.strip()]
        if not names:
            raise bad_input("--placements: expected at least one placement")
        for p in names:
            try:
                check_placement(p)
            except ValueError as exc:
                raise bad_input(f"--placements: {exc}") from None
        config = Phototaxis(_shape_list(shapes), tuple(dict.fromkeys(names)), _choices(faults, "--faults", FAULTS),
                            seeds, gait.value, phase_rule.value)
    _run(config, out, cluster)


@command("all")
def all_(out: OutOpt, quick: QuickOpt = False, cluster: ClusterOpt = None):
    """Every experiment, each into its own folder under OUT.

    With --cluster, the experiments that run physics trials send them there."""
    for name in PRESETS:  # every folder checked before the first experiment runs
        check_out(out / name)
    out_dir(out)
    failed = []
    for name, preset in PRESETS.items():
        say.print(f"— {name}")
        res = _run(preset.quick if quick else preset.full, out / name,
                   cluster if preset.full.runs_trials else None)
        if res.get("all_pass") is False:
            failed.append(name)
    if failed:
        say.print(f"failed: {', '.join(failed)}")
        raise typer.Exit(1)
