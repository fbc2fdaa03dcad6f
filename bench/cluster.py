"""Benchmark: an experiment's physics trials on one local worker, on the local pool (one
process per core), and on a Dask cluster of real ``dask scheduler`` / ``dask worker``
processes on this machine (one thread each), side by side in one run; then the scheduler's
overhead per trial, from trials that do nothing sent through the same path.

    .venv/bin/python -m bench.cluster [--shapes pair-along,L] [--seeds 2] [--workers 2]
                                      [--repeats 1] [--noop 200] [--out out/bench-cluster]

Prints a JSON report (also written to OUT/results.json). Every process it starts is
stopped when it ends, also on Ctrl-C or SIGTERM.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from module_node.protocol import PHASE_SCHEMES
from orchestrator.experiments import trials as trials_common
from orchestrator.experiments.locomotion import Trial, _run_trial
from orchestrator.output import write_json


@dataclass(frozen=True)
class Noop:
    """A trial that does nothing: what the cluster costs around a trial."""

    n: int

    @property
    def key(self) -> str:
        return f"noop-{self.n}"


def noop(trial: Noop) -> dict:
    return {"key": trial.key}


def _speeds(results: dict) -> dict:
    """What a trial's result says about the robot (its real-time factor is the machine's)."""
    return {k: r["speed_per_cycle_pct"] for k, r in sorted(results.items())}


def local(trials: list, out: Path, workers: int) -> dict:
    t0 = time.perf_counter()
    res = trials_common.run_trials(trials, out, _run_trial, workers=workers)
    wall = time.perf_counter() - t0
    return {"workers": workers, "wall_s": wall, "trials_per_min": 60 * len(trials) / wall,
            "speeds": _speeds(res)}


def on_cluster(address: str, trials: list, run_one, workers: int) -> dict:
    from orchestrator.experiments.cluster import run_on_cluster

    stamps = {t.key: trials_common.stamp(t) for t in trials}
    seconds: list[float] = []
    t0 = time.perf_counter()
    res = {r["key"]: r for r in run_on_cluster(address, trials, run_one, stamps, lambda note: None, seconds)}
    wall = time.perf_counter() - t0
    return {"workers": workers, "wall_s": wall, "trials_per_min": 60 * len(trials) / wall,
            "trial_s_mean": statistics.mean(seconds), "trial_s_max": max(seconds),
            "trial_s_sum": sum(seconds), "results": res}


def _interrupted(signum, frame):
    raise KeyboardInterrupt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default="pair-along,L", help="phase-schemes shapes")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2, help="cluster workers (one thread each)")
    ap.add_argument("--repeats", type=int, default=1, help="rounds of the three, in alternating order")
    ap.add_argument("--noop", type=int, default=200, help="no-op trials for the overhead")
    ap.add_argument("--out", type=Path, default=Path("out/bench-cluster"))
    args = ap.parse_args()
    # SIGTERM stops it as Ctrl-C does (also where the shell started it with SIGINT ignored):
    # every process it started is stopped on the way out.
    signal.signal(signal.SIGTERM, _interrupted)
    signal.signal(signal.SIGINT, _interrupted)

    from orchestrator.experiments.cluster import LoopbackCluster

    trials = [Trial(s, 1, scheme, seed, 0.6, args.cycles, 1)
              for s in args.shapes.split(",") for scheme in PHASE_SCHEMES for seed in range(args.seeds)]
    out, cpus = args.out, os.cpu_count() or 1
    report = {"benchmark": "cluster", "machine": platform.machine(), "cpus": cpus,
              "python": platform.python_version(), "experiment": "phase-schemes",
              "shapes": args.shapes, "seeds": args.seeds, "cycles": args.cycles, "trials": len(trials),
              "load_average_at_start": os.getloadavg()}
    runs = {"local_1": [], "local_pool": [], "cluster": []}
    t0 = time.perf_counter()
    with LoopbackCluster(out / "cluster", workers=args.workers,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}) as c:
        report["cluster_start_s"] = time.perf_counter() - t0

        def run(which: str) -> dict:
            if which == "cluster":
                r = on_cluster(c.address, trials, _run_trial, args.workers)
                r["speeds"] = _speeds(r.pop("results"))
                r["beyond_trials_per_trial_s"] = (r["wall_s"] - r["trial_s_sum"] / args.workers) / len(trials)
                return r
            workers = 1 if which == "local_1" else cpus
            for f in (out / which / "trials").glob("*.json"):
                f.unlink()  # a fresh run each time: kept trials would not run
            return local(trials, out / which, workers)

        for k in range(args.repeats):  # alternating order: a machine that slows down favours neither
            for which in (list(runs) if k % 2 == 0 else list(runs)[::-1]):
                runs[which].append(run(which))
        nothing = on_cluster(c.address, [Noop(k) for k in range(args.noop)], noop, args.workers)
    report["same_results"] = all(r["speeds"] == runs["local_1"][0]["speeds"] for rs in runs.values() for r in rs)
    for rs in runs.values():
        for r in rs:
            r.pop("speeds")
    for which, rs in runs.items():
        report[which] = {"wall_s_median": statistics.median(r["wall_s"] for r in rs),
                         "trials_per_min_median": statistics.median(r["trials_per_min"] for r in rs), "runs": rs}
    report["noop"] = {"trials": args.noop, "wall_s": nothing["wall_s"],
                      "overhead_per_trial_ms": 1000 * nothing["wall_s"] / args.noop,
                      "on_worker_ms_mean": 1000 * nothing["trial_s_mean"]}
    report["load_average_at_end"] = os.getloadavg()
    write_json(out / "results.json", report)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        raise SystemExit("interrupted: every process it started was stopped") from None
