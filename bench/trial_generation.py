"""Benchmark: Fig. 10's trial generation and the diameters of its robots, against the code
before it (kept below only to be measured and compared, in the same run).

    .venv/bin/python -m bench.trial_generation [--trials 5000] [--repeats 3] [--seed 0]

Prints JSON: the median of ``--repeats`` runs, old and new taken in turn, of the seconds
(wall clock and this process's CPU) to make the trials and read every shape's diameter,
their ratio, and whether both made the same trials (a digest of every shape's cells,
neighbours and eccentricities, light, readings and outlier).
"""
from __future__ import annotations

import argparse
import gc
import hashlib
import json
import os
import platform
import statistics
import time
from functools import cached_property

import numpy as np

from module_node.core import DirectionParams
from module_node.shapes import FACE_STEPS, Shape
from orchestrator.experiments import direction_scaling as ds
from tests.test_trial_generation import plain_trial


class OldShape(Shape):
    """Shape with the neighbours and eccentricities as they were."""

    @cached_property
    def neighbours(self) -> np.ndarray:
        index = {rc: i for i, rc in enumerate(self.cells)}
        out = np.full((self.n, 4), -1, dtype=np.int64)
        for i, (r, c) in enumerate(self.cells):
            for s, (dr, dc) in enumerate(FACE_STEPS):
                out[i, s] = index.get((r + dr, c + dc), -1)
        out.setflags(write=False)
        return out

    @cached_property
    def eccentricities(self) -> np.ndarray:
        n, nb = self.n, self.neighbours
        reached = np.eye(n, dtype=bool)
        frontier = reached.copy()
        ecc = np.zeros(n, dtype=np.int64)
        safe = np.where(nb >= 0, nb, 0)
        step = 0
        while frontier.any():
            step += 1
            nxt = (frontier[:, safe] & (nb >= 0)[None]).any(axis=2) & ~reached
            ecc[nxt.any(axis=1)] = step
            reached |= nxt
            frontier = nxt
        return ecc


def old_make_trial(rng: np.random.Generator, params: DirectionParams, sizes=ds.SIZES,
                   outlier_share: float = ds.OUTLIER_SHARE) -> ds.Trial:
    # the trial as first written: the plain code tests/test_trial_generation.py holds the
    # library to
    cells, light, d, c, outlier, _ = plain_trial(rng, params, sizes, outlier_share)
    return ds.Trial(OldShape(f"random-{len(cells)}", cells), light, d, c, outlier)


def old_make_trials(trials: int, seed: int, params: DirectionParams) -> list[ds.Trial]:
    seeds = np.random.SeedSequence(seed).spawn(trials)
    return [old_make_trial(np.random.default_rng(s), params) for s in seeds]


def timed(make, trials: int, seed: int, params: DirectionParams):
    """(wall s, CPU s, digest) of making the trials and reading every diameter; the digest
    of everything the trials hold, so that only it outlives the run (a run's objects kept
    alive through the next run would slow that one's garbage collection)."""
    gc.collect()
    wall, cpu = time.perf_counter(), time.process_time()
    made = make(trials, seed, params)
    diameters = [t.shape.diameter for t in made]
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return wall, cpu, digest(made, diameters)


def digest(made: list[ds.Trial], diameters: list[int]) -> str:
    h = hashlib.sha256(repr(diameters).encode())
    for t in made:
        h.update(repr((t.shape.name, t.shape.cells, float(t.light.x), float(t.light.y), t.outlier)).encode())
        for a in (t.direction, t.confidence, t.shape.neighbours, t.shape.eccentricities):
            h.update(repr((a.dtype.str, a.shape)).encode() + a.tobytes())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    params = DirectionParams()
    runs = {"old": [], "new": []}
    digests = set()
    for _ in range(args.repeats):
        for key, make in (("old", old_make_trials), ("new", ds.make_trials)):
            wall, cpu, dig = timed(make, args.trials, args.seed, params)
            runs[key].append({"wall_s": round(wall, 4), "cpu_s": round(cpu, 4)})
            digests.add(dig)
    med = {key: {m: statistics.median(r[m] for r in rs) for m in ("wall_s", "cpu_s")} for key, rs in runs.items()}
    print(json.dumps({"benchmark": "trial_generation", "machine": platform.machine(), "cpus": os.cpu_count(),
                      "trials": args.trials, "seed": args.seed, "repeats": args.repeats,
                      "old_median": med["old"], "new_median": med["new"],
                      "ratio_wall": round(med["old"]["wall_s"] / med["new"]["wall_s"], 2),
                      "ratio_cpu": round(med["old"]["cpu_s"] / med["new"]["cpu_s"], 2),
                      "same_trials": len(digests) == 1, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
