"""Every experiment once: a frozen config per experiment (its fields are the experiment's
options, its defaults the full-size run), and one table, :data:`PRESETS`, of the full and
the ``--quick`` version of each. The CLI's ``amorph experiment NAME``, ``experiment all``
and the Python API (:func:`orchestrator.api.experiment`) all read it.

A config knows how to run itself (``run(out, progress)`` → the results dict written to
``results.json``), to draw its figure (``plot``) and to say what it found (``report``).
"""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Callable, ClassVar

from module_node.core import PHASE_RULES, DirectionParams
from module_node.core.direction import DEFAULT_OUTLIER_MARGIN
from module_node.core.rules import DIRECTION_RULES
from module_node.protocol import MODES, ProtocolConfig
from module_node.rounds import GAITS
from orchestrator.config import ConfigError
from orchestrator.experiments.common import line_label, r2_text
from orchestrator.experiments.direction_scaling import OUTLIER_SHARE
from orchestrator.experiments.trials import sent_to
from orchestrator.output import remove_if_empty, write_json

Progress = Callable[[str, int, int], None]


class Experiment:
    """What every experiment config has: a ``name``, the file its figure goes to, and the
    module under orchestrator/experiments/ that does the work (imported when it runs, so
    the table costs nothing to read) with its plotting function."""

    name: ClassVar[str]
    picture: ClassVar[str]
    module: ClassVar[str]
    plotter: ClassVar[str] = "plot"
    #: Whether it runs physics trials (:mod:`orchestrator.experiments.trials`): those alone
    #: can go to a cluster.
    runs_trials: ClassVar[bool] = False

    def impl(self):
        return importlib.import_module(f"orchestrator.experiments.{self.module}")

    def plot(self, results: dict, path: Path) -> None:
        getattr(self.impl(), self.plotter)(results, path)


@dataclass(frozen=True)
class DirectionScaling(Experiment):
    """Fig. 10: iterations to agree on a direction against graph diameter, sync and async."""

    name: ClassVar[str] = "direction-scaling"
    picture: ClassVar[str] = "direction_scaling.png"
    module: ClassVar[str] = "direction_scaling"
    trials: int = 5000
    seed: int = 0
    outlier_margin: float = DEFAULT_OUTLIER_MARGIN
    engine: str = "batch"  # or "processes": every trial also as module processes (async)
    max_modules: int | None = None  # default 150; 40 with processes
    period: float = ProtocolConfig.period
    direction: str = "paper"
    outlier_share: float = OUTLIER_SHARE  # of the trials with a stuck-high sensor
    turn_modules: int | None = None  # every trial's modules turned at random from this seed

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        ds = self.impl()
        top = self.max_modules or (40 if self.engine == "processes" else ds.SIZES[1])
        return ds.run(self.trials, self.seed, DirectionParams(outlier_margin=self.outlier_margin),
                      progress=progress, engine=self.engine, sizes=(2, top), out=out, period=self.period,
                      direction=self.direction, outlier_share=self.outlier_share, turn_modules=self.turn_modules)

    def report(self, results: dict) -> list[str]:
        lines = []
        if results.get("turn_modules") is not None:
            lines.append(f"every module turned at random (--turn-modules {results['turn_modules']}): each reads "
                         "in its own frame")
        if results["engine"] == "processes":
            bf = results["batch_fits"]["async"]
            lines.append(f"batch async on the same trials: n = {line_label(bf['slope'], bf['intercept'], 'd')}")
        for mode in results["modes"]:
            f, p = results["fits"][mode], results["paper_fits"][mode]
            lines.append(f"{mode:>5}: n = {line_label(f['slope'], f['intercept'], 'd')} "
                         f"(paper {line_label(p['slope'], p['intercept'], 'd')})")
        lines.append(f"correct: {results['correct_fraction']:.4f} of {self.trials} trials per mode "
                     f"({results['direction_rule']} rule)")
        for mode, e in results.get("extra_over_paper", {}).items():
            lines.append(f"{mode:>5}: {e['mean']:+.2f} rounds over the paper's rule on average "
                         f"(median {e['median']:+g}, 95th percentile {e['p95']:+g}, max {e['max']:+d})")
        return lines


@dataclass(frozen=True)
class PhaseScaling(Experiment):
    """Fig. 11: phase-coordination iterations t_min against the number of modules."""

    name: ClassVar[str] = "phase-scaling"
    picture: ClassVar[str] = "phase_scaling.png"
    module: ClassVar[str] = "phase_scaling"
    inits: int = 100
    seed: int = 0
    mode: str = "sync"
    max_modules: int = 100
    phase_rule: str = "paper"  # "accelerated": also Alg. 1 on the same initialisations
    loss: float = 0.0

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        ps = self.impl()
        return ps.run(self.inits, self.seed, ps.sizes_up_to(self.max_modules), self.mode,
                      progress=progress, rule=self.phase_rule, loss=self.loss)

    def report(self, results: dict) -> list[str]:
        lines = []
        rule = results.get("rule", "paper")
        for conn, c in results["connectivities"].items():
            f, g = c["fit_means"], c["fit_sqrt_means"]
            lines.append(f"{conn:>7} ({rule}): t_min = {line_label(f['slope'], f['intercept'], 'N')}, "
                         f"R² = {r2_text(f['r2'])}; = {line_label(g['slope'], g['intercept'], '√N')}, "
                         f"R² = {r2_text(g['r2'])}")
        for conn, ratios in results.get("ratio", {}).items():
            shown = ", ".join(f"{n}: {r:.2f}" for n, r in ratios.items()
                              if int(n) in (16, 36, 100, 400, 900) or int(n) == results["sizes"][-1])
            lines.append(f"{conn:>7}: t_min {rule} ÷ paper at N = {shown}")
        lines.append(f"square below random at {results['square_below_random_fraction']:.0%} of sizes")
        return lines


@dataclass(frozen=True)
class PhaseSchemes(Experiment):
    """Fig. 7A / 8A: speed with coordinated (Alg. 1), synchronized and random phases."""

    name: ClassVar[str] = "phase-schemes"
    runs_trials: ClassVar[bool] = True
    picture: ClassVar[str] = "phase_schemes.png"
    module: ClassVar[str] = "locomotion"
    plotter: ClassVar[str] = "plot_phase_schemes"
    shapes: tuple[str, ...] = ("pair-along", "L", "ladder", "fig4", "T", "comb")
    cycles: int = 10
    seeds: int = 5
    friction: float = 0.6

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        return self.impl().phase_schemes(list(self.shapes), self.cycles, self.seeds, out,
                                         friction=self.friction, progress=progress)

    def report(self, results: dict) -> list[str]:
        return [f"{name:>12}: coordinated {row['coordinated']['mean']:6.2f} ± {row['coordinated']['std']:.2f}, "
                f"synchronized {row['synchronized']['mean']:6.2f}, random {row['random']['mean']:6.2f} % body/cycle"
                for name, row in results["shapes"].items()]


@dataclass(frozen=True)
class Shapes(Experiment):
    """Fig. 8B: shapes and travel directions with the mass at the front or at the back."""

    name: ClassVar[str] = "shapes"
    runs_trials: ClassVar[bool] = True
    picture: ClassVar[str] = "shapes.png"
    module: ClassVar[str] = "locomotion"
    plotter: ClassVar[str] = "plot_shapes"
    cycles: int = 10
    seeds: int = 3
    friction: float = 0.6

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        return self.impl().shapes_experiment(self.cycles, self.seeds, out, friction=self.friction,
                                             progress=progress)

    def report(self, results: dict) -> list[str]:
        return [f"{r['shape']:>6} travelling {r['direction']:<5} (mass {r['mass']:<5}): "
                f"{r['mean']:6.2f} ± {r['std']:.2f}" for r in results["cases"]]


@dataclass(frozen=True)
class Aggregation(Experiment):
    """Fig. 7B / 9: 1-4 modules along and across the travel direction, at several frictions."""

    name: ClassVar[str] = "aggregation"
    runs_trials: ClassVar[bool] = True
    picture: ClassVar[str] = "aggregation.png"
    module: ClassVar[str] = "locomotion"
    plotter: ClassVar[str] = "plot_aggregation"
    frictions: tuple[float, ...] = (0.3, 0.6, 1.0)
    cycles: int = 10
    seeds: int = 3

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        return self.impl().aggregation(list(self.frictions), self.cycles, self.seeds, out, progress=progress)

    def report(self, results: dict) -> list[str]:
        return [f"μ = {mu}: " + ", ".join(f"{k} {r['mean']:.1f} ({r['ratio_to_one']:.2f}×)" for k, r in rows.items())
                for mu, rows in results["by_friction"].items()]


@dataclass(frozen=True)
class Reliability(Experiment):
    """Faults on real module processes: stuck/NaN sensors, SIGKILL, SIGSTOP, restart, loss, delay."""

    name: ClassVar[str] = "reliability"
    picture: ClassVar[str] = "reliability.png"
    module: ClassVar[str] = "reliability"
    quick: bool = False  # square-3 and seven scenarios
    shape: str | None = None  # a square; default square-6 (square-3 quick)
    seed: int = 0

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        return self.impl().run(self.shape, self.quick, out, self.seed, progress=progress)

    def report(self, results: dict) -> list[str]:
        lines = []
        for name, r in results["scenarios"].items():
            det = f", detected in ≤ {r['detect_max_s'] * 1000:.0f} ms" if r["detect_max_s"] is not None else ""
            ratio = "—" if r["phase_error_ratio"] is None else f"{r['phase_error_ratio']:.3g}"
            lines.append(f"{name:>22}: {'pass' if r['pass'] else 'FAIL'} — {r['status']}, components "
                         f"{r['component_directions']}, ε ratio {ratio}{det}")
        return lines


@dataclass(frozen=True)
class Phototaxis(Experiment):
    """Walking to a light on the adaptive rule: shapes × light placements × faults × seeds,
    in-process physics (see :mod:`orchestrator.experiments.phototaxis`)."""

    name: ClassVar[str] = "phototaxis"
    runs_trials: ClassVar[bool] = True
    picture: ClassVar[str] = "phototaxis.png"
    module: ClassVar[str] = "phototaxis"
    shapes: tuple[str, ...] = ("single", "L", "fig4", "comb", "square-4")
    placements: tuple[str, ...] = ("near", "far", "off-axis", "behind", "spread", "moving")
    faults: tuple[str, ...] = ("none", "stuck-front", "stuck-middle", "stuck-back", "nan")
    seeds: int = 3
    gait: str = "paper"
    phase_rule: str = "paper"

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        return self.impl().run(self.shapes, self.placements, self.faults, self.seeds, out, progress=progress,
                        gait=self.gait, phase_rule=self.phase_rule)

    def report(self, results: dict) -> list[str]:
        s = results["summary"]

        def pct(x):
            return "–" if x is None else f"{x:.0%}"

        lines = [f"arrived: {pct(s['arrived_fraction'])} of {s['runs']} runs with a still light "
                 f"(with a stuck sensor: {pct(s['stuck_arrived_fraction'])} of {s['stuck_runs']})",
                 "median time to arrive: " + ("–" if s["median_time_over_ideal"] is None
                                              else f"{s['median_time_over_ideal']:.2f} × the straight-line ideal"
                                              f" (at most {s['max_time_over_ideal']:.2f})")]
        if s.get("off_axis_runs"):
            med = s["off_axis_median_time_over_ideal"]
            lines.append(f"off the axes: {pct(s['off_axis_arrived_fraction'])} of {s['off_axis_runs']} arrived, "
                         f"median {'–' if med is None else f'{med:.2f}'} × the ideal")
        if s["following_faulty_max"] is not None:
            lines.append(f"control steps walking the stuck sensor's way: mean {s['following_faulty_mean']:.1%}, "
                         f"max {s['following_faulty_max']:.1%}")
        if s["tracking_error_median_modules"] is not None:
            lines.append(f"moving light: median distance after arriving {s['tracking_error_median_modules']:.2f} "
                         f"modules over {s['moving_runs']} runs")
        return lines


@dataclass(frozen=True)
class Gathering(Experiment):
    """Robots that walk to a light, latch where they meet and walk on as one; robots cut in two."""

    name: ClassVar[str] = "gathering"
    runs_trials: ClassVar[bool] = True
    picture: ClassVar[str] = "gathering.png"
    module: ClassVar[str] = "gathering"
    layouts: tuple[str, ...] = ("behind", "behind-gap3", "behind-L", "behind-turned1", "behind-turned2",
                                "behind-turned3", "head-on", "side-by-side", "side-offset")
    seeds: int = 2
    split: bool = True
    # The paper's gait: under the heading gait a robot coming up behind one that rests over
    # the light heads for the light's point and may meet it out of line (docs/results.md)
    gait: str = "paper"
    phase_rule: str = "paper"

    def run(self, out: Path, progress: Progress | None = None) -> dict:
        return self.impl().run(list(self.layouts), self.seeds, self.split, out, progress=progress,
                               gait=self.gait, phase_rule=self.phase_rule)

    def report(self, results: dict) -> list[str]:
        lines = []
        for r in results["rows"]:
            if r["layout"] == "split":
                lines.append(f"{'split':>12} s{r['seed']}: {'ok' if r['ok'] else 'FAIL'} — parts at "
                             f"{', '.join(f'{v:.1f}' for v in r['part_speed_pct'] if v is not None)} % body/cycle, "
                             f"ε ratio {', '.join(f'{v:.1e}' for v in r['part_phase_error_ratio'] if v is not None)}")
                continue
            speed = r.get("speed_vs_one_module")
            rested = ", ".join("—" if t is None else f"{t:g}" for t in r["rested_s"])
            lines.append(f"{r['layout']:>12} s{r['seed']}: {'ok' if r['ok'] else 'FAIL'} — rested at {rested} s, "
                         f"{r['latches']} latches, merged at {', '.join(f'{t:g}' for t in r['merge_t']) or '—'} s, "
                         f"{r['parts_at_end']} robot(s) at the end, "
                         "rounds to ε < 5 % "
                         f"{r['rounds_to_coordinate']}, offset error ≤ {r['offset_error_rad_max']}, speed "
                         + ("—" if speed is None else f"{speed:.2f}× one module's"))
        s = results["summary"]
        lines.append(f"{s['ok']} of {s['of']} trials ok; {s['failed_to_latch']} of {s['trials']} failed to latch")
        return lines


@dataclass(frozen=True)
class Preset:
    full: object
    quick: object


#: Every experiment, full-size and ``--quick`` (small and seeded: the test suite runs them).
PRESETS: dict[str, Preset] = {p.full.name: p for p in (
    Preset(DirectionScaling(), DirectionScaling(trials=200)),
    Preset(PhaseScaling(), PhaseScaling(inits=10, max_modules=40)),
    Preset(PhaseSchemes(), PhaseSchemes(shapes=("pair-along", "L"), cycles=1, seeds=1)),
    Preset(Shapes(), Shapes(cycles=1, seeds=1)),
    Preset(Aggregation(), Aggregation(frictions=(0.6,), cycles=1, seeds=1)),
    Preset(Reliability(), Reliability(quick=True)),
    Preset(Phototaxis(), Phototaxis(shapes=("L",), placements=("near",), faults=("none", "stuck-front"),
                                    seeds=1)),
    Preset(Gathering(), Gathering(layouts=("behind-turned1",), seeds=1, split=False)),
)}


#: The options that take one of a few words.
CHOICES = {"engine": ("batch", "processes"), "mode": MODES, "direction": DIRECTION_RULES,
           "phase_rule": PHASE_RULES, "gait": GAITS}
#: Number options with bounds other than "positive": (lowest, highest), None for none.
BOUNDS = {"seed": (0, None), "loss": (0.0, 0.9), "outlier_share": (0.0, 1.0), "max_modules": (2, None),
          "turn_modules": (0, 2**63 - 1)}


def checked(config):
    """``config`` with every option checked against the type and range of its default (a
    list given for a tuple becomes a tuple); ConfigError naming the option otherwise, so a
    config built in Python is refused as the CLI's options are."""
    changes = {}
    for f in fields(config):
        value, default = getattr(config, f.name), f.default
        what = f"experiment {config.name}: {f.name}={value!r}"
        if default is None and value is None:
            continue
        if isinstance(default, tuple):
            if not isinstance(value, (tuple, list)) or not value:
                raise ConfigError(f"{what}: expected a non-empty list")
            kind = type(default[0])
            if not all(isinstance(v, kind) or (kind is float and isinstance(v, int) and not isinstance(v, bool))
                       for v in value):
                raise ConfigError(f"{what}: expected a list of {kind.__name__}")
            if kind is float and not all(math.isfinite(v) and v > 0 for v in value):
                raise ConfigError(f"{what}: expected positive finite numbers")
            changes[f.name] = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{what}: expected True or False")
        elif f.name in CHOICES:
            if value not in CHOICES[f.name]:
                raise ConfigError(f"{what}: expected one of {', '.join(CHOICES[f.name])}")
        elif isinstance(default, (int, float)) or f.name in BOUNDS:
            integer = isinstance(default, int) or f.name in ("max_modules", "turn_modules")
            lo, hi = BOUNDS.get(f.name, (1 if integer else 0.0, None))
            strict = f.name not in BOUNDS and not integer  # a plain number must be > 0
            ok = (not isinstance(value, bool) and isinstance(value, int if integer else (int, float))
                  and math.isfinite(value) and (value > lo if strict else value >= lo) and (hi is None or value <= hi))
            if not ok:
                limits = f"> {lo:g}" if strict else (f"≥ {lo}" if hi is None else f"in [{lo}, {hi}]")
                raise ConfigError(f"{what}: expected {'a whole number' if integer else 'a number'} {limits}")
        elif isinstance(default, str) or default is None:
            if not isinstance(value, str):
                raise ConfigError(f"{what}: expected a name")
    if isinstance(config, PhaseScaling) and config.loss and config.mode == "sync":
        raise ConfigError(f"experiment {config.name}: loss={config.loss!r} with mode='sync': a sync module "
                          "waits at its barrier for every neighbour's round, so loss applies to async rounds")
    if isinstance(config, Phototaxis):
        for p in config.placements:
            try:
                config.impl().check_placement(p)
            except ValueError as exc:
                raise ConfigError(f"experiment {config.name}: placements: {exc}") from None
    return replace(config, **changes)


def run_experiment(config, out: Path, progress: Progress | None = None, cluster: str | None = None) -> dict:
    """Run an experiment config into ``out``: results.json and its figure; returns the results.
    Bad input (ConfigError, naming the option) found before the experiment starts, or once
    it has drawn its robots (one too large for this machine), leaves no ``out`` it made.
    ``cluster``: a Dask scheduler's address for the physics trials (see
    :mod:`orchestrator.experiments.cluster`); refused for an experiment that runs none."""
    config = checked(config)
    if cluster is not None and not (isinstance(cluster, str) and cluster.strip()):
        raise ConfigError(f"--cluster {cluster!r}: expected a Dask scheduler's address, like tcp://host:8786")
    if cluster is not None and not config.runs_trials:
        raise ConfigError(f"--cluster: experiment {config.name} runs no physics trials to send (only "
                          f"{', '.join(n for n, p in PRESETS.items() if p.full.runs_trials)} do)")
    made = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror})") from None
    try:
        with sent_to(cluster):
            results = config.run(out, progress)
    except ConfigError:
        if made:
            remove_if_empty(out)
        raise
    write_json(out / "results.json", results)
    config.plot(results, out / config.picture)
    return results
