"""Benchmark: 5000 direction-consensus trials in both modes with the batch engine.

Baseline, measured in the same run: the same core function called one module at a time
(a batch of one, as a module process calls it), on a subset of the same trials.

    .venv/bin/python -m bench.batch_direction [--trials 5000] [--repeats 3] [--baseline-trials 40]
    amorph bench batch [--quick] --out DIR

Prints JSON: median seconds for the full experiment (generation + both modes), trials per
second, the baseline's trials per second, and their ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np

from module_node.core import DirectionParams, NeighbourOffers, Reading, direction_update, initial_direction_state
from module_node.protocol import MODES
from orchestrator.config import direction_iteration_cap
from orchestrator.engines.batch import Fleet, agreement
from orchestrator.experiments import direction_scaling as ds


def current_offers(fleet: Fleet, state, sensed: np.ndarray, idx: np.ndarray):
    """What modules ``idx`` would hold of their neighbours if every message had just
    arrived: their current state (the baseline's plain gather)."""
    nb = fleet.neighbours[idx]
    j = np.where(nb >= 0, nb, 0)
    return NeighbourOffers(nb >= 0, nb, state.direction[j], state.confidence[j], state.tie[j],
                           sensed[j], state.seq[j], state.bearing[j])


def one_at_a_time(trial: ds.Trial, mode: str, params: DirectionParams, rng) -> int:
    """Direction consensus with a core call per module per update; returns iterations."""
    fleet = Fleet.of([trial.shape])
    reading = Reading.of(trial.direction, trial.confidence)
    sensed = np.where(reading.valid(), reading.confidence, np.nan)
    state = initial_direction_state(reading)
    for it in range(1, direction_iteration_cap(trial.shape.n) + 1):
        if agreement(fleet, state.direction)[0]:
            return it - 1
        source = state if mode == "async" else state.take(np.arange(trial.shape.n))
        order = rng.permutation(trial.shape.n) if mode == "async" else range(trial.shape.n)
        new = state.take(np.arange(trial.shape.n))
        for i in order:
            idx = np.array([i])
            sub = direction_update(source.take(idx), Reading(reading.direction[idx],
                                   reading.confidence[idx]), current_offers(fleet, source, sensed, idx),
                                   params, rng)
            (state if mode == "async" else new).put(idx, sub)
        if mode == "sync":
            state = new
    return -1


def measure(trials: int = 5000, repeats: int = 3, baseline_trials: int = 40) -> dict:
    params = DirectionParams()
    full = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = ds.run(trials, seed=0, params=params)
        full.append(time.perf_counter() - t0)
        assert res["correct_fraction"] == 1.0
    rng = np.random.default_rng(0)
    seeds = np.random.SeedSequence(0).spawn(baseline_trials)
    made = [ds.make_trial(np.random.default_rng(s), params) for s in seeds]
    base = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for tr in made:
            for mode in MODES:
                one_at_a_time(tr, mode, params, rng)
        base.append(time.perf_counter() - t0)
    med, bmed = statistics.median(full), statistics.median(base)
    tps, btps = trials / med, baseline_trials / bmed  # trials (each in both modes) per second
    return {"benchmark": "batch-direction", "machine": f"{platform.machine()} {platform.processor()}".strip(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "trials": trials,
            "repeats": repeats, "seconds_median": round(med, 2), "seconds_all": [round(x, 2) for x in full],
            "trials_per_second": round(tps, 1), "baseline_trials_per_second": round(btps, 1),
            "speedup_over_baseline": round(tps / btps, 1)}


def numpy_floor_phase(neighbours: np.ndarray, phi: np.ndarray, offsets: np.ndarray, alpha: float,
                      rounds: int) -> np.ndarray:
    """The floor of a phase round: one vectorised neighbour gather-and-reduce, nothing else."""
    present = neighbours >= 0
    j = np.where(present, neighbours, 0)
    for _ in range(rounds):
        phi = phi + alpha * np.where(present, phi[j] - phi[:, None] - offsets, 0.0).sum(axis=1)
    return phi


def numpy_floor_direction(neighbours: np.ndarray, confidence: np.ndarray, rounds: int) -> np.ndarray:
    """The floor of a direction round: each module takes the largest of its own and its
    neighbours' values (max-consensus, without the paper's outlier test or tie-breaks)."""
    present = neighbours >= 0
    j = np.where(present, neighbours, 0)
    for _ in range(rounds):
        confidence = np.maximum(confidence, np.where(present, confidence[j], -np.inf).max(axis=1))
    return confidence


def numpy_floor_message(neighbours: np.ndarray, message: np.ndarray, rounds: int) -> np.ndarray:
    """:func:`numpy_floor_direction` over every field of a wider message, (F, M): what the
    same gather-and-reduce costs for a rule whose neighbours send F values, not one."""
    present = neighbours >= 0
    j = np.where(present, neighbours, 0)
    for _ in range(rounds):
        message = np.stack([np.maximum(x, np.where(present, x[j], -np.inf).max(axis=1)) for x in message])
    return message


def large_robot(shape: str = "square-100", phase_rounds: int = 300, repeats: int = 3) -> dict:
    """Module-updates per second of the batch engine on one large robot, both stages,
    against the numpy floor measured in the same run (median of ``repeats``). The light
    stands inside the robot's span (0.3 of its width east, 0.2 south), so every direction
    is someone's brightest and consensus takes about the robot's diameter. Phase stages:
    Alg. 1 (``phase``) and the accelerated rule (``phase_accelerated``), each for at most
    ``phase_rounds`` rounds (fewer if it reaches t_min first), against the same floor, which
    is one gather-and-reduce per round whatever the rule. The adaptive rule is measured
    against a second floor too, the same gather-and-reduce over each of the fields its
    message carries (``message_floor``, :func:`numpy_floor_message`)."""
    from module_node.shapes import resolve_shape
    from orchestrator.config import consensus_config
    from orchestrator.engines.batch import run_phase, run_direction, true_readings
    from module_node.core import desired_offsets
    from module_node.core.rules import RULES

    sh = resolve_shape(shape)
    span = sh.positions.max(axis=0) - sh.positions.min(axis=0)
    cc = consensus_config(shape, light=f"{0.3 * span[0]:.3f},{-0.2 * span[0]:.3f}")
    fleet = Fleet.of([sh])
    reading = true_readings(cc)
    times = {"direction": [], "direction_floor": [], "direction_adaptive": [], "direction_adaptive_floor": [],
             "direction_adaptive_message_floor": [], "phase": [], "phase_floor": [], "phase_accelerated": []}
    width = len(RULES["adaptive"].carried)  # the fields of the adaptive rule's message a neighbour reads
    iterations = {"direction": 0, "direction_adaptive": 0}
    rounds = {"phase": phase_rounds, "phase_accelerated": phase_rounds}
    for _ in range(repeats):
        for stage, rule in (("direction", "paper"), ("direction_adaptive", "adaptive")):
            t0 = time.perf_counter()
            d = run_direction(fleet, reading, "sync", cc.params, np.random.default_rng(1),
                              cc.max_direction_iterations, rule=RULES[rule])
            times[stage].append(time.perf_counter() - t0)
            iterations[stage] = int(d.iterations[0])
            t0 = time.perf_counter()
            numpy_floor_direction(sh.neighbours, reading.confidence.astype(float), iterations[stage])
            times[stage + "_floor"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        numpy_floor_message(sh.neighbours, np.tile(reading.confidence.astype(float), (width, 1)),
                            iterations["direction_adaptive"])
        times["direction_adaptive_message_floor"].append(time.perf_counter() - t0)
        phase0 = np.random.default_rng(2).uniform(0, 2 * np.pi, sh.n)
        dirs = run_direction(fleet, reading, "sync", cc.params, np.random.default_rng(1),
                             cc.max_direction_iterations, rule=RULES["paper"]).state.direction
        for stage, rule in (("phase", "paper"), ("phase_accelerated", "accelerated")):
            t0 = time.perf_counter()
            res = run_phase(fleet, phase0, dirs, np.full(sh.n, cc.effective_alpha), "sync",
                            np.random.default_rng(3), phase_rounds, rule=rule)
            times[stage].append(time.perf_counter() - t0)
            rounds[stage] = int(res.t_min[0]) if res.t_min[0] > 0 else phase_rounds
        t0 = time.perf_counter()
        numpy_floor_phase(sh.neighbours, phase0, desired_offsets(dirs), cc.effective_alpha, phase_rounds)
        times["phase_floor"].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    med["phase_accelerated_floor"] = med["phase_floor"] / phase_rounds * rounds["phase_accelerated"]
    rate = {"direction": sh.n * iterations["direction"],
            "direction_adaptive": sh.n * iterations["direction_adaptive"], "phase": sh.n * rounds["phase"],
            "phase_accelerated": sh.n * rounds["phase_accelerated"]}
    out = {"shape": shape, "modules": sh.n, "light": cc.light.describe(), "repeats": repeats,
           "direction_iterations": iterations["direction"],
           "direction_adaptive_iterations": iterations["direction_adaptive"],
           "phase_rounds": rounds["phase"], "phase_accelerated_rounds": rounds["phase_accelerated"]}
    for stage in ("direction", "direction_adaptive", "phase", "phase_accelerated"):
        ups, floor = rate[stage] / med[stage], rate[stage] / med[stage + "_floor"]
        out[stage] = {"module_updates_per_second": round(ups), "floor_module_updates_per_second": round(floor),
                      "ratio_to_floor": round(ups / floor, 3), "seconds_median": round(med[stage], 3),
                      "floor_seconds_median": round(med[stage + "_floor"], 3)}
    wide = rate["direction_adaptive"] / med["direction_adaptive_message_floor"]
    out["direction_adaptive"].update(message_fields=width, message_floor_module_updates_per_second=round(wide),
                                     ratio_to_message_floor=round(out["direction_adaptive"]["module_updates_per_second"] / wide, 3),
                                     message_floor_seconds_median=round(med["direction_adaptive_message_floor"], 3))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-trials", type=int, default=40)
    args = ap.parse_args()
    print(json.dumps(measure(args.trials, args.repeats, args.baseline_trials), indent=1))


if __name__ == "__main__":
    main()
