"""Benchmark: synchronous direction iterations against their lower bound, the eccentricity of
the winning (highest non-outlier) module, and phase rounds to 5 % against N."""
from __future__ import annotations

import numpy as np

from module_node.core import DirectionParams, own_outlier
from orchestrator.experiments import direction_scaling as ds
from orchestrator.experiments import phase_scaling as ps


def winner_eccentricity(trial: ds.Trial, margin: float) -> int:
    """Smallest eccentricity among the modules holding the highest non-outlier reading."""
    c, nb = trial.confidence, trial.shape.neighbours
    nb_sensed = np.where(nb >= 0, c[np.where(nb >= 0, nb, 0)], np.nan)
    ok = np.isfinite(c) & ~own_outlier(c, nb_sensed, margin)
    best = c[ok].max()
    return int(trial.shape.eccentricities[ok & (c == best)].min())


def measure(trials: int = 5000, seed: int = 0, phase_inits: int = 20) -> dict:
    params = DirectionParams()
    res = ds.run(trials, seed, params, modes=("sync",))
    made = ds.make_trials(trials, seed, params)
    ecc = np.array([winner_eccentricity(t, params.outlier_margin) for t in made])
    it = np.array([r["iterations"] for r in res["rows"] if r["mode"] == "sync"], dtype=float)
    excess = it - ecc
    phase = ps.run(phase_inits, seed)
    return {"benchmark": "consensus", "trials": trials,
            "sync_excess_over_eccentricity": float(np.mean(excess)),
            "sync_excess_max": float(np.max(excess)),
            "sync_fit": res["fits"]["sync"], "paper_fits": res["paper_fits"],
            "phase_fits": {c: v["fit_means"] for c, v in phase["connectivities"].items()}}
