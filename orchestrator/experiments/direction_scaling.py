"""Fig. 10: iterations to agree on a direction against the module graph's diameter.

Each trial is a random connected robot (2-150 modules, :func:`random_shape`), a point light
placed uniformly over the robot's bounding box grown by 3 modules, and — in
``outlier_share`` of the trials — one sensor stuck at confidence 1.0 toward a random
direction. The stuck module is drawn among those whose neighbours all read below
1 − margin, so it is an outlier in the paper's sense; a trial where none qualifies has no
outlier. A trial is correct when every module agreed on the direction of the highest
non-outlier reading. Both modes run on the same trials. With ``turn_modules`` every
module of every trial is turned at random (:func:`turned`): each reads the light and its
neighbours' values in its own frame, and the robot must agree on the same world direction.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from orchestrator.conformance import expected_directions, expected_directions_of
from module_node.core import DirectionParams, Reading
from module_node.sensing import Light, face_readings, grid_faces, perceive
from module_node.shapes import Shape, cache_graphs, random_shapes, turned_at_random
from orchestrator.config import check_processes_fit, direction_iteration_cap
from module_node.core.rules import RULES
from module_node.protocol import MODES
from orchestrator.engines.batch import Fleet, run_direction
from orchestrator.experiments.common import linear_fit

PAPER_FITS = {"async": {"slope": 0.50, "intercept": 2.8}, "sync": {"slope": 0.86, "intercept": 2.5}}
SIZES = (2, 150)
OUTLIER_SHARE = 0.3


@dataclass(frozen=True)
class Trial:
    shape: Shape
    light: Light
    direction: np.ndarray  # sensed, faults applied
    confidence: np.ndarray
    outlier: int | None


def make_trial(rng: np.random.Generator, params: DirectionParams, sizes=SIZES,
               outlier_share: float = OUTLIER_SHARE) -> Trial:
    """A trial drawn from ``rng``: its size, its shape, its light, then its outlier."""
    return _make([rng], params, sizes, outlier_share)[0]


def make_trials(trials: int, seed: int, params: DirectionParams, sizes=SIZES, progress=None,
                outlier_share: float = OUTLIER_SHARE) -> list[Trial]:
    """Trial t is :func:`make_trial` on a generator of its own (the t-th child of
    ``seed``); the trials are made a hundred at a time, and then the graphs of all their
    shapes measured at once (the diameters the rows report)."""
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(trials)]
    made: list[Trial] = []
    for start in range(0, trials, 100):
        made += _make(rngs[start:start + 100], params, sizes, outlier_share)
        if progress:
            progress("generate", len(made), trials)
    cache_graphs(t.shape for t in made)
    return made


def _make(rngs, params: DirectionParams, sizes, outlier_share: float) -> list[Trial]:
    """:func:`make_trial` on each of ``rngs``, every step for all of them at once where
    numpy can: each generator still gives its draws in the same order."""
    if not rngs:
        return []
    shapes = random_shapes([int(rng.integers(sizes[0], sizes[1] + 1)) for rng in rngs], rngs)
    n = [shape.n for shape in shapes]
    first = np.cumsum(n) - n
    positions = np.concatenate([shape.positions for shape in shapes])
    lo = np.minimum.reduceat(positions, first).tolist()
    hi = np.maximum.reduceat(positions, first).tolist()
    # A light over the robot's box grown by 3: the numbers of rng.uniform(lo, hi) on the
    # arrays, which draws x then y by the same rule as these two calls, in a third of the time.
    lights = [Light(np.float64(rng.uniform(x0 - 3, x1 + 3)), np.float64(rng.uniform(y0 - 3, y1 + 3)))
              for rng, (x0, y0), (x1, y1) in zip(rngs, lo, hi)]
    # Sensed all at once, to the numbers sense_grid gives one robot at a time: the same
    # face centres less the light, here held as an x plane and a y plane, so that
    # face_readings' sum over (x, y) adds two planes instead of many pairs.
    centres, normals = grid_faces(positions)
    at = np.repeat(np.array([[light.x, light.y] for light in lights]), n, axis=0)
    to_light = np.empty((2,) + centres.shape[:2])
    for axis in (0, 1):
        np.subtract(centres[..., axis], at[:, axis, None], out=to_light[axis])
    d_all, c_all = perceive(face_readings(Light(0.0, 0.0), to_light.transpose(1, 2, 0), normals))
    # Who may be the outlier (every neighbour reads below 1 − margin), from the readings
    # before any outlier: it depends on nothing drawn.
    nb = np.concatenate([shape.neighbours for shape in shapes])
    has = nb >= 0
    nb_max = np.where(has, c_all[np.where(has, nb + np.repeat(first, n)[:, None], 0)], -np.inf).max(axis=1)
    may = has.any(axis=1) & (nb_max < 1.0 - params.outlier_margin)
    made = []
    for rng, shape, light, start in zip(rngs, shapes, lights, first.tolist()):
        end = start + shape.n
        d, c = d_all[start:end], c_all[start:end]
        outlier = None
        if rng.random() < outlier_share:
            eligible = np.flatnonzero(may[start:end])
            if eligible.size:
                outlier = int(rng.choice(eligible))
                d[outlier] = int(rng.integers(1, 5))
                c[outlier] = 1.0
        made.append(Trial(shape, light, d, c, outlier))
    return made


def turned(made: list[Trial], seed: int) -> list[Trial]:
    """The same trials with every module of trial t turned at random from ``seed`` (the
    t-th child): the robots, lights and readings in the world are the same."""
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(made))]
    return [replace(t, shape=turned_at_random(t.shape, rng)) for t, rng in zip(made, rngs)]


def _batch_rows(made: list[Trial], modes, params, seed: int, progress, direction: str = "paper") -> list[dict]:
    fleet = Fleet.of([t.shape for t in made])
    world = Reading.of(np.concatenate([t.direction for t in made]), np.concatenate([t.confidence for t in made]))
    reading = fleet.own_reading(world)
    # any face order will do: rule 1 reads a module's neighbours as a set
    expected = expected_directions_of(world.direction, world.confidence, fleet.neighbours, fleet.starts,
                                      params.outlier_margin)
    max_iter = direction_iteration_cap(int(fleet.sizes.max()))
    rngs = np.random.SeedSequence([seed, 1]).spawn(len(modes))
    rows = []
    for mode, ss in zip(modes, rngs):
        cb = (lambda it, m=mode: progress(m, it, max_iter)) if progress else None
        rule = RULES[direction]
        res = run_direction(fleet, reading, mode, params, np.random.default_rng(ss), max_iter, cb, rule)
        final = fleet.world_direction(getattr(res.state, rule.walks))[fleet.starts]
        for t, trial in enumerate(made):
            rows.append({**_row(t, trial, "batch", mode, int(res.iterations[t]) if res.agreed[t] else None,
                                bool(res.agreed[t]) and int(final[t]) in expected[t]), "rule": direction})
        if progress:
            progress(mode, max_iter, max_iter)
    return rows


def _expected(trial: Trial, params) -> set[int]:
    return expected_directions(trial.direction, trial.confidence, trial.shape.neighbours,
                               params.outlier_margin)


def _row(t, trial, engine, mode, iterations, correct) -> dict:
    return {"trial": t, "engine": engine, "mode": mode, "modules": trial.shape.n,
            "diameter": trial.shape.diameter, "iterations": iterations, "correct": correct,
            "outlier": trial.outlier is not None,
            "light": [round(trial.light.x, 4), round(trial.light.y, 4)]}


def _process_rows(made: list[Trial], params, seed: int, out, period: float, progress,
                  direction: str = "paper") -> list[dict]:
    """Each trial as real module processes (async), resumable: a trial whose summary is
    already in ``out/trials``, made by the same code from the same robot, light and options,
    is not run again."""
    from module_node.core.frames import turn_face
    from module_node.faults import SensorFault
    from orchestrator.experiments.trials import kept_or_made
    from orchestrator.output import replacing
    from orchestrator.config import ConsensusConfig
    from orchestrator.config import ProcessOptions
    from orchestrator.engines.processes import run_processes

    rows = []
    for t, trial in enumerate(made):
        tdir = out / "trials" / f"{t:05d}"
        faults = ()
        if trial.outlier is not None:  # stuck toward its brightest face, named in its own frame
            own = turn_face(int(trial.direction[trial.outlier]), -int(trial.shape.turn[trial.outlier]))
            faults = (SensorFault(trial.outlier, "stuck", 1.0, int(own)),)
        cfg = ConsensusConfig(shape=trial.shape, mode="async", light=trial.light, faults=faults,
                              seed=seed + t, params=params, direction=direction)
        opts = ProcessOptions(period=period, until="direction", timeout=60.0)

        def run_trial() -> dict:
            with replacing(tdir):
                return run_processes(cfg, opts, tdir).to_dict()

        # kept: the same robot and light, by the same code
        summary = kept_or_made(tdir / "kept.json", [cfg, opts], run_trial)
        ok = bool(summary["agreed"]) and summary["agreed_direction"] in _expected(trial, params)
        rows.append({**_row(t, trial, "processes", "async", summary["direction_iterations"], ok), "rule": direction})
        if progress:
            progress("processes", t + 1, len(made))
    return rows


def _fits(rows, engine, modes) -> dict:
    fits = {}
    for mode in modes:
        ok = [r for r in rows if r["engine"] == engine and r["mode"] == mode and r["iterations"] is not None]
        fits[mode] = linear_fit([r["diameter"] for r in ok], [r["iterations"] for r in ok])
    return fits


def run(trials: int, seed: int, params: DirectionParams | None = None,
        modes=MODES, progress: Callable[[str, int, int], None] | None = None,
        engine: str = "batch", sizes=SIZES, out=None, period: float = 0.05,
        direction: str = "paper", outlier_share: float = OUTLIER_SHARE,
        turn_modules: int | None = None) -> dict:
    """Run ``trials`` trials; returns the results dict written to results.json.

    ``outlier_share`` of the trials get a stuck-high sensor where one can be an outlier
    (``trials_with_outlier`` says how many did).

    With ``engine="processes"`` every trial also runs as real module processes
    (asynchronous) and ``fits`` are theirs; the batch engine's fits on the same trials
    are in ``batch_fits``. With ``direction="adaptive"`` the trials run on the adaptive
    rule, and on the paper's too, for the extra rounds it takes (``extra_over_paper``).
    With ``turn_modules`` every trial's modules are turned at random from that seed
    (:func:`turned`), for both engines.
    """
    params = params or DirectionParams()
    if not 0.0 <= outlier_share <= 1.0:
        raise ValueError(f"outlier_share must be in [0, 1], got {outlier_share!r}")
    made = make_trials(trials, seed, params, sizes, progress, outlier_share)
    if turn_modules is not None:
        made = turned(made, turn_modules)
    if engine == "processes":  # the largest robot must fit before the first process starts
        check_processes_fit(max(t.shape.n for t in made), option="--max-modules",
                            advice="give a smaller --max-modules, or --engine batch")
    rows = _batch_rows(made, modes, params, seed, progress, direction)
    result = {"experiment": "direction-scaling", "engine": engine, "seed": seed, "trials": trials,
              "direction_rule": direction, "turn_modules": turn_modules,
              "outlier_margin": params.outlier_margin, "outlier_share": outlier_share,
              "sizes": list(sizes), "trials_with_outlier": sum(t.outlier is not None for t in made),
              "paper_fits": PAPER_FITS}
    if engine == "processes":
        rows += _process_rows(made, params, seed, out, period, progress, direction)
        result["modes"] = ["async"]
        result["fits"] = _fits(rows, "processes", ["async"])
        result["batch_fits"] = _fits(rows, "batch", modes)
        primary = [r for r in rows if r["engine"] == "processes"]
    else:
        result["modes"] = list(modes)
        result["fits"] = _fits(rows, "batch", modes)
        primary = rows
    result["correct_fraction"] = float(np.mean([r["correct"] for r in primary]))
    result["correct_fraction_by_mode"] = {
        m: float(np.mean([r["correct"] for r in primary if r["mode"] == m])) for m in result["modes"]}
    for with_outlier in (True, False):
        share = [r["correct"] for r in primary if r["outlier"] is with_outlier]
        result[f"correct_fraction_{'with' if with_outlier else 'without'}_outlier"] = (
            float(np.mean(share)) if share else None)
    if direction != "paper" and engine == "batch":
        paper = {(r["mode"], r["trial"]): r for r in _batch_rows(made, modes, params, seed, None, "paper")}
        result["extra_over_paper"] = {}
        for m in modes:
            extra = [r["iterations"] - paper[(m, r["trial"])]["iterations"] for r in rows
                     if r["mode"] == m and r["iterations"] is not None
                     and paper[(m, r["trial"])]["iterations"] is not None]
            result["extra_over_paper"][m] = {"mean": float(np.mean(extra)), "median": float(np.median(extra)),
                                             "p95": float(np.percentile(extra, 95)), "max": int(np.max(extra)),
                                             "min": int(np.min(extra))}
    result["rows"] = rows
    return result


def plot(results: dict, path) -> None:
    from orchestrator.experiments.common import line_label, plot_fit
    from orchestrator.output import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = {"sync": "tab:blue", "async": "tab:orange"}
    jitter = np.random.default_rng(0)
    engine = results.get("engine", "batch")
    if engine == "processes":
        bf = results["batch_fits"]["async"]
        plot_fit(ax, bf, [0, 40], color="tab:green", lw=1.5,
                 label=f"batch async, same trials: n = {line_label(bf['slope'], bf['intercept'], 'd')}")
    for mode in results["modes"]:
        rows = [r for r in results["rows"] if r["mode"] == mode and r["iterations"] is not None
                and r.get("engine", "batch") == engine]
        d = np.array([r["diameter"] for r in rows], float)
        n = np.array([r["iterations"] for r in rows], float)
        ax.scatter(d + jitter.uniform(-0.3, 0.3, len(d)), n, s=3, alpha=0.15, color=colours[mode])
        f = results["fits"][mode]
        xs = np.array([0, d.max() if len(d) else 1])
        plot_fit(ax, f, xs, color=colours[mode], lw=2,
                 label=f"{mode}: n = {line_label(f['slope'], f['intercept'], 'd')}")
        p = results["paper_fits"][mode]
        plot_fit(ax, p, xs, color=colours[mode], lw=1, ls="--",
                 label=f"paper {mode}: n = {line_label(p['slope'], p['intercept'], 'd')}")
    ax.set_xlabel("diameter d of the module graph")
    ax.set_ylabel("iterations n to agree")
    ax.set_title(f"Direction agreement ({engine}), {results['trials']} random robots per mode "
                 f"(correct: {results['correct_fraction']:.4f})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)
    plt.close(fig)
