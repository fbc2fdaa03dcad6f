"""Fig. 11: iterations t_min for phase coordination to reach ε(t)/ε(0) < 5 %, against the
number of modules N, for Alg. 1 (``paper``) or the accelerated rule.

Square connectivity: N modules added row by row into rows of ⌈√N⌉ (a near-square that
grows one module at a time). Random connectivity: a fresh random connected shape per
initialisation. Each initialisation draws phases uniformly in [0, 2π) and a travel
direction uniformly from 1-4; α = 1/(max degree + 1) per shape; synchronous updates
(the matrix form X(t+1) = A·X(t) + b of the Appendix) unless ``mode`` says otherwise, and
with ``loss`` each message is lost with that probability (a module keeps what it held).
Under the accelerated rule Alg. 1 runs too, on the same initialisations, as the baseline:
the results then hold both, and the ratio of their mean t_min at every size.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from module_node.core import PHASE_RULES, default_alpha
from module_node.shapes import random_shape, rows_filled
from orchestrator.config import phase_iteration_cap
from orchestrator.engines.batch import Fleet, run_phase
from orchestrator.experiments.common import linear_fit

SIZES = tuple(range(4, 101, 4))
CONNECTIVITIES = ("square", "random")
COLOURS = {"paper": "tab:blue", "accelerated": "tab:orange"}


def sizes_up_to(max_modules: int) -> tuple[int, ...]:
    """4, 8, … up to 100, then the squares 11², 12², … up to ``max_modules``."""
    small = range(4, min(max_modules, 100) + 1, 4)
    return tuple(small) + tuple(k * k for k in range(11, math.isqrt(max_modules) + 1))


def _fits(rows: list[dict], sizes) -> dict:
    ok = [r for r in rows if r["t_min"] is not None]
    means = {n: float(np.mean([r["t_min"] for r in ok if r["modules"] == n])) for n in sizes
             if any(r["modules"] == n for r in ok)}
    n = list(means)
    return {
        "mean_t_min": {str(k): v for k, v in means.items()},
        "fit_means": linear_fit(n, list(means.values())),
        "fit_sqrt_means": linear_fit(np.sqrt(n), list(means.values())),
        "fit_all": linear_fit([r["modules"] for r in ok], [r["t_min"] for r in ok]),
        "unconverged": sum(r["t_min"] is None for r in rows),
    }


def run(inits: int, seed: int, sizes=SIZES, mode: str = "sync",
        progress: Callable[[str, int, int], None] | None = None, rule: str = "paper",
        loss: float = 0.0) -> dict:
    if rule not in PHASE_RULES:
        raise ValueError(f"phase rule must be one of {PHASE_RULES}, got {rule!r}")
    rules = ("paper",) if rule == "paper" else (rule, "paper")
    seeds = np.random.SeedSequence(seed).spawn(len(CONNECTIVITIES))
    rows, by_rule = [], {r: {} for r in rules}
    for c_index, (conn, ss) in enumerate(zip(CONNECTIVITIES, seeds)):
        rng = np.random.default_rng(ss)
        shapes, meta = [], []
        for n in sizes:
            for k in range(inits):
                shapes.append(rows_filled(n) if conn == "square" else random_shape(n, rng))
                meta.append((n, k))
        fleet = Fleet.of(shapes)
        phase0 = rng.uniform(0.0, 2.0 * math.pi, fleet.modules)
        direction = np.repeat(rng.integers(1, 5, fleet.robots), fleet.sizes)
        alpha = np.repeat([default_alpha(s.max_degree) for s in shapes], fleet.sizes)
        max_iter = phase_iteration_cap(max(sizes))
        for r in rules:
            # Alg. 1 keeps the stream it always had; another rule gets its own schedules.
            sched = rng if r == "paper" else np.random.default_rng([seed, c_index, 1])
            label = conn if len(rules) == 1 else f"{conn} {r}"
            cb = (lambda it, c=label: progress(c, it, max_iter)) if progress else None
            res = run_phase(fleet, phase0, direction, alpha, mode, sched, max_iter, cb, rule=r, loss=loss)
            mine = [{"rule": r, "connectivity": conn, "modules": n, "init": k, "diameter": shape.diameter,
                     "t_min": int(t) if t >= 0 else None}
                    for (n, k), shape, t in zip(meta, shapes, res.t_min)]
            rows += mine
            by_rule[r][conn] = _fits(mine, sizes)
            if progress:
                progress(label, max_iter, max_iter)
    summary = by_rule[rule]
    sq, rd = summary["square"]["mean_t_min"], summary["random"]["mean_t_min"]
    common = [n for n in sq if n in rd]
    out = {
        "experiment": "phase-scaling", "rule": rule, "seed": seed, "inits": inits, "mode": mode,
        "loss": loss, "sizes": list(sizes), "connectivities": summary,
        "square_below_random_fraction": float(np.mean([sq[n] <= rd[n] for n in common])) if common else None,
        "square_mean_over_random_mean": (float(np.mean([sq[n] for n in common]) /
                                         np.mean([rd[n] for n in common])) if common else None),
        "rows": rows,
    }
    if rule != "paper":
        base = by_rule["paper"]
        out["baseline"] = {"rule": "paper", "connectivities": base}
        out["ratio"] = {conn: {n: summary[conn]["mean_t_min"][n] / t
                               for n, t in base[conn]["mean_t_min"].items()
                               if n in summary[conn]["mean_t_min"] and t > 0}
                        for conn in CONNECTIVITIES}
    return out


def plot(results: dict, path) -> None:
    """One panel per connectivity; each rule's points, mean t_min and fits against N and √N
    on the same axis."""
    from orchestrator.experiments.common import line_label, plot_fit, r2_text
    from orchestrator.output import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(7, 7.5), sharex=True)
    rules = [(results.get("rule", "paper"), results["connectivities"])]
    if "baseline" in results:
        rules.append(("paper", results["baseline"]["connectivities"]))
    loss = f", {results['loss']:.0%} loss" if results.get("loss") else ""
    for ax, conn in zip(axes, CONNECTIVITIES):
        for rule, by_conn in rules:
            c, colour = by_conn[conn], COLOURS.get(rule, "tab:green")
            n = np.array([int(k) for k in c["mean_t_min"]], float)
            t = np.array(list(c["mean_t_min"].values()))
            pts = [r for r in results["rows"] if r["connectivity"] == conn and r["t_min"] is not None
                   and r.get("rule", "paper") == rule]
            ax.scatter([r["modules"] for r in pts], [r["t_min"] for r in pts], s=3, alpha=0.15,
                       color=colour)
            ax.plot(n, t, "o", ms=4, color=colour, label=f"{rule}: mean t_min")
            grid = np.linspace(n.min(), n.max(), 200) if n.size else n
            f, g = c["fit_means"], c["fit_sqrt_means"]
            plot_fit(ax, f, grid, ls="-", color=colour, lw=1,
                     label=f"{line_label(f['slope'], f['intercept'], 'N')} (R² = {r2_text(f['r2'])})")
            plot_fit(ax, g, grid, np.sqrt, ls="--", color=colour, lw=1,
                     label=f"{line_label(g['slope'], g['intercept'], '√N')} (R² = {r2_text(g['r2'])})")
        ax.set_title(f"{conn} connectivity ({results['inits']} initialisations per N, "
                     f"{results['mode']}{loss})")
        ax.set_ylabel("t_min (iterations to ε < 5 %)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("number of modules N")
    save_figure(fig, path)
    plt.close(fig)
