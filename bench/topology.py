"""Benchmark: should modules link through the orchestrator's router (client) or directly to
their neighbours (peer)? Runs the same fleet both ways and measures delivery, CPU, TCP
links, and the round-trip latency of a state message, beside a raw socket.

    .venv/bin/python -m bench.topology [--shapes square-4,square-8] [--seconds 10] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import platform

from module_node.shapes import resolve_shape
from orchestrator.benchmarks.fleet import TOPOLOGIES, median_result, run_fleet
from orchestrator.benchmarks.latency import measure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default="square-4,square-8")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--period", type=float, default=0.05)
    args = ap.parse_args()
    fleet = {}
    for name in args.shapes.split(","):
        shape = resolve_shape(name)
        for topo in TOPOLOGIES:
            runs = [run_fleet(shape, topo, args.period, args.seconds) for _ in range(args.repeats)]
            fleet[f"{name}/{topo}"] = {"median": median_result(runs), "runs": [r.as_dict() for r in runs]}
    lat = [measure() for _ in range(args.repeats)]
    import numpy as np

    latency = {t: {s: {k: float(np.median([r[t][s][k] for r in lat])) for k in ("p50_ms", "p99_ms")}
                   for s in ("back_to_back", "at_20hz")} for t in ("client", "peer", "raw_socket")}
    print(json.dumps({"benchmark": "topology", "machine": platform.machine(), "cpus": __import__("os").cpu_count(),
                      "period": args.period, "seconds": args.seconds, "repeats": args.repeats,
                      "fleet": fleet, "latency_median": latency, "latency_runs": lat}, indent=1))


if __name__ == "__main__":
    main()
