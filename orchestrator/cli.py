"""The ``amorph`` command line. Parsing lives here; each command builds a frozen config and
calls a function that knows nothing of typer. Bad input exits 2 with what was wrong and
where, before anything starts."""
from __future__ import annotations

import json
import sys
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
FaultOpt = Annotated[Optional[list[str]], typer.Option("--fault", help="Sensor fault, repeatable: sensor:ID:stuck:VALUE[:DIR], sensor:ID:nan, sensor:ID:noise:SIGMA, sensor:ID:clear.")]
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


@app.command()
def consensus(
    shape: ShapeOpt,
    out: OutOpt,
    engine: Annotated[Engine, typer.Option(help="batch: all modules in this process, through the same core functions.")] = Engine.batch,
    mode: Annotated[Mode, typer.Option(help="sync: local barrier per round; async: each module on its own schedule.")] = Mode.sync,
    light: LightOpt = "east",
    fault: FaultOpt = None,
    alpha: Annotated[Optional[float], typer.Option(help="Phase gain α, 0 < α < 1/max degree (default 1/(max degree + 1)).")] = None,
    seed: SeedOpt = 0,
    outlier_margin: MarginOpt = DEFAULT_OUTLIER_MARGIN,
):
    """Agree on a direction, then coordinate phases, without physics; writes OUT/summary.json."""
    from orchestrator.consensus import run_batch
    from orchestrator.experiments.common import write_json

    config = build_consensus_config(shape, mode, light, fault, alpha, seed, outlier_margin, out)
    _out_dir(out)
    summary = run_batch(config)
    write_json(out / "summary.json", summary)
    verdict = (f"agreed on {summary['agreed_direction']} after {summary['direction_iterations']} iterations"
               if summary["agreed"] else "no agreement")
    out_t = summary["phase_t_min"]
    say.print(
        f"{config.shape.name}: {config.shape.n} modules, {verdict}; phase t_min = "
        f"{out_t if out_t is not None else 'not reached'}; wrote {out / 'summary.json'}")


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
):
    """Fig. 10: iterations to agree on a direction against graph diameter, sync and async."""
    from orchestrator.experiments import direction_scaling as ds
    from orchestrator.experiments.common import line_label, write_json

    try:
        params = DirectionParams(outlier_margin=outlier_margin)
    except ValueError as exc:
        raise bad_input(f"--outlier-margin: {exc}") from None
    _out_dir(out)
    with _progress() as progress:
        results = ds.run(trials, seed, params, progress=_tracked(progress))
    write_json(out / "results.json", results)
    ds.plot(results, out / "direction_scaling.png")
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
    from orchestrator.experiments.common import line_label, write_json

    _out_dir(out)
    with _progress() as progress:
        results = ps.run(inits, seed, tuple(range(4, max_modules + 1, 4)), mode.value,
                         progress=_tracked(progress))
    write_json(out / "results.json", results)
    ps.plot(results, out / "phase_scaling.png")
    for conn, c in results["connectivities"].items():
        f = c["fit_means"]
        say.print(f"{conn:>7}: t_min = {line_label(f['slope'], f['intercept'], 'N')}, "
                  f"R² = {f['r2']:.3f}")
    say.print(f"square below random at {results['square_below_random_fraction']:.0%} of sizes; "
                           f"wrote {out / 'results.json'} and {out / 'phase_scaling.png'}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
