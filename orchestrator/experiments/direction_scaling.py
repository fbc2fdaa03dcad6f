"""Fig. 10: iterations to agree on a direction against the module graph's diameter.

Each trial is a random connected robot (2-150 modules, :func:`random_shape`), a point light
placed uniformly over the robot's bounding box grown by 3 modules, and — in
``outlier_share`` of the trials — one sensor stuck at confidence 1.0 toward a random
direction. The stuck module is drawn among those whose neighbours all read below
1 − margin, so it is an outlier in the paper's sense; a trial where none qualifies has no
outlier. A trial is correct when every module agreed on the direction of the highest
non-outlier reading. Both modes run on the same trials.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from module_node.conformance import expected_directions
from module_node.core import DirectionParams, Reading
from module_node.sensing import Light, sense_grid
from module_node.shapes import Shape, random_shape
from orchestrator.batch import Fleet, run_direction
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
    n = int(rng.integers(sizes[0], sizes[1] + 1))
    shape = random_shape(n, rng)
    lo, hi = shape.positions.min(axis=0) - 3, shape.positions.max(axis=0) + 3
    light = Light(*rng.uniform(lo, hi))
    d, c = sense_grid(light, shape.positions)
    outlier = None
    if rng.random() < outlier_share:
        nb = shape.neighbours
        nb_max = np.where(nb >= 0, c[np.where(nb >= 0, nb, 0)], -np.inf).max(axis=1)
        eligible = np.flatnonzero((nb >= 0).any(axis=1) & (nb_max < 1.0 - params.outlier_margin))
        if eligible.size:
            outlier = int(rng.choice(eligible))
            d[outlier] = int(rng.integers(1, 5))
            c[outlier] = 1.0
    return Trial(shape, light, d, c, outlier)


def run(trials: int, seed: int, params: DirectionParams | None = None,
        modes=("sync", "async"), progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Run ``trials`` trials in each mode; returns the results dict written to results.json."""
    params = params or DirectionParams()
    seeds = np.random.SeedSequence(seed).spawn(trials + len(modes))
    made = []
    for t in range(trials):
        made.append(make_trial(np.random.default_rng(seeds[t]), params))
        if progress and (t % 100 == 0 or t == trials - 1):
            progress("generate", t + 1, trials)
    fleet = Fleet.of([t.shape for t in made])
    reading = Reading.of(np.concatenate([t.direction for t in made]),
                         np.concatenate([t.confidence for t in made]))
    expected = [expected_directions(t.direction, t.confidence, t.shape.neighbours,
                                    params.outlier_margin) for t in made]
    max_iter = 4 * int(fleet.sizes.max()) + 20
    rows, fits, correct = [], {}, {}
    for k, mode in enumerate(modes):
        cb = (lambda it, m=mode: progress(m, it, max_iter)) if progress else None
        res = run_direction(fleet, reading, mode, params, np.random.default_rng(seeds[trials + k]),
                            max_iter, cb)
        final = res.state.direction[fleet.starts]
        ok = [bool(a) and int(f) in e for a, f, e in zip(res.agreed, final, expected)]
        for t, trial in enumerate(made):
            rows.append({"trial": t, "mode": mode, "modules": trial.shape.n,
                         "diameter": trial.shape.diameter,
                         "iterations": int(res.iterations[t]) if res.agreed[t] else None,
                         "correct": ok[t], "outlier": trial.outlier is not None,
                         "light": [round(trial.light.x, 4), round(trial.light.y, 4)]})
        agreed_rows = [r for r in rows if r["mode"] == mode and r["iterations"] is not None]
        fits[mode] = linear_fit([r["diameter"] for r in agreed_rows],
                                [r["iterations"] for r in agreed_rows])
        correct[mode] = float(np.mean(ok)) if ok else math.nan
        if progress:
            progress(mode, max_iter, max_iter)
    return {
        "experiment": "direction-scaling",
        "seed": seed, "trials": trials, "modes": list(modes),
        "outlier_margin": params.outlier_margin, "outlier_share": OUTLIER_SHARE,
        "sizes": list(SIZES),
        "trials_with_outlier": sum(t.outlier is not None for t in made),
        "correct_fraction": float(np.mean([r["correct"] for r in rows])),
        "correct_fraction_by_mode": correct,
        "fits": fits, "paper_fits": PAPER_FITS,
        "rows": rows,
    }


def plot(results: dict, path) -> None:
    from orchestrator.experiments.common import line_label, pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = {"sync": "tab:blue", "async": "tab:orange"}
    jitter = np.random.default_rng(0)
    for mode in results["modes"]:
        rows = [r for r in results["rows"] if r["mode"] == mode and r["iterations"] is not None]
        d = np.array([r["diameter"] for r in rows], float)
        n = np.array([r["iterations"] for r in rows], float)
        ax.scatter(d + jitter.uniform(-0.3, 0.3, len(d)), n, s=3, alpha=0.15, color=colours[mode])
        f = results["fits"][mode]
        xs = np.array([0, d.max() if len(d) else 1])
        ax.plot(xs, f["slope"] * xs + f["intercept"], color=colours[mode], lw=2,
                label=f"{mode}: n = {line_label(f['slope'], f['intercept'], 'd')}")
        p = results["paper_fits"][mode]
        ax.plot(xs, p["slope"] * xs + p["intercept"], color=colours[mode], lw=1, ls="--",
                label=f"paper {mode}: n = {line_label(p['slope'], p['intercept'], 'd')}")
    ax.set_xlabel("diameter d of the module graph")
    ax.set_ylabel("iterations n to agree")
    ax.set_title(f"Direction agreement, {results['trials']} random robots per mode "
                 f"(correct: {results['correct_fraction']:.4f})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)
    plt.close(fig)
