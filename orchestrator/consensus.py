"""`amorph consensus --engine batch`: one robot, direction then phase consensus, a summary."""
from __future__ import annotations

import math

import numpy as np

from module_node.faults import apply_sensor_fault
from module_node.sensing import sense_grid
from module_node.core import Reading
from orchestrator.batch import Fleet, run_direction, run_phase
from orchestrator.config import ConsensusConfig


def sensor_readings(config: ConsensusConfig, rng: np.random.Generator):
    """(true direction, true confidence, sensed Reading) of every module, faults applied."""
    true_dir, true_conf = sense_grid(config.light, config.shape.positions)
    faults = {f.module: f for f in config.sensor_faults}  # the last fault given for a module wins
    d, c = true_dir.copy(), true_conf.astype(float).copy()
    for m, f in sorted(faults.items()):
        d[m], c[m] = apply_sensor_fault(int(true_dir[m]), float(true_conf[m]), f, rng)
    return true_dir, true_conf, Reading.of(d, c)


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def run_batch(config: ConsensusConfig) -> dict:
    """Run the batch engine on one robot; returns the summary (see docs/cli.md)."""
    shape = config.shape
    rng_fault, rng_dir, rng_phase = np.random.default_rng(config.seed).spawn(3)
    _, _, reading = sensor_readings(config, rng_fault)
    fleet = Fleet.of([shape])
    dres = run_direction(fleet, reading, config.mode, config.params, rng_dir,
                         config.max_direction_iterations)
    phase0 = rng_phase.uniform(0.0, 2.0 * math.pi, shape.n)
    alpha = np.full(shape.n, config.effective_alpha)
    pres = run_phase(fleet, phase0, dres.state.direction, alpha, config.mode, rng_phase,
                     config.max_phase_iterations)
    agreed = bool(dres.agreed[0])
    faulty = {f.module for f in config.sensor_faults if f.kind != "clear"}
    valid = reading.valid()
    modules = []
    for i, (r, c) in enumerate(shape.cells):
        modules.append({
            "id": i, "row": r, "col": c,
            "faces": {str(k): v for k, v in shape.faces(i).items()},
            "faulty": i in faulty,
            "initial": {
                "direction": int(reading.direction[i]) if valid[i] else None,
                "confidence": _finite_or_none(reading.confidence[i]) if valid[i] else None,
                "phase": float(phase0[i]),
            },
            "final": {
                "direction": int(dres.state.direction[i]) or None,
                "confidence": float(dres.state.confidence[i]),
                "phase": float(pres.phase[i]),
            },
        })
    return {
        "engine": "batch",
        "mode": config.mode,
        "shape": shape.name,
        "seed": config.seed,
        "alpha": config.effective_alpha,
        "light": config.light.describe(),
        "outlier_margin": config.params.outlier_margin,
        "faults": [{"spec": f.spec(), "at": 0.0} for f in config.faults],
        "modules": modules,
        "agreed": agreed,
        "agreed_direction": int(dres.state.direction[0]) if agreed else None,
        "direction_iterations": int(dres.iterations[0]) if agreed else
        config.max_direction_iterations,
        "phase_t_min": int(pres.t_min[0]) if pres.t_min[0] >= 0 else None,
        "phase_error_ratio": float(pres.eps[0] / pres.eps0[0]) if pres.eps0[0] > 0 else 0.0,
    }
