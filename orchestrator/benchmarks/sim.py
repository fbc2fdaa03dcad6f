"""Benchmark: the bridge's real-time factor (sim seconds per wall second, lockstep) with live
module processes, for square robots of 1, 4, 16 and 64 modules; beside it, in the same run,
the physics alone (the same World driven in-process by the same gait, no messaging).

    .venv/bin/python -m bench.sim_rtf [--sizes 1,4,16,64] [--cycles 1] [--repeats 3] [--pipelined]
    amorph bench sim [--quick] [--pipelined] --out DIR

``--pipelined``: the runs with processes also once more each with pipelined control steps
(the modules answer one step ahead) and the physics on a CPU of its own (`amorph run
--physics-cpu`, the last CPU this command may use, where there are two or more),
alternating with the lockstep runs.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from module_node.core import setpoints
from module_node.shapes import resolve_shape
from sim_bridge.params import BodyParams
from sim_bridge.world import World, connect, disconnect

SHAPES = {1: "single", 4: "square-2", 16: "square-4", 64: "square-8"}


def physics_only(name: str, seconds: float, P: BodyParams) -> float:
    shape = resolve_shape(name)
    phases = np.array([math.pi * (c % 2) for _, c in shape.cells])
    client = connect()
    try:
        w = World(client, shape, P)
        t0 = time.perf_counter()
        for k in range(int(round(seconds / P.tick))):
            w.set_setpoints(setpoints(P.omega * k * P.tick, phases, 1, P.max_extension))
            w.step(P.steps_per_tick)
        return seconds / (time.perf_counter() - t0)
    finally:
        disconnect(client)


def with_processes(name: str, cycles: int, pipelined: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        extra = []
        if pipelined:
            params = Path(tmp) / "pipelined.json"
            params.write_text('{"pipelined": true}')
            extra = ["--params", str(params)]
            cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
            if len(cpus) >= 2:
                extra += ["--physics-cpu", str(cpus[-1])]
        r = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", "--shape", name, "--light", "east",
                            "--cycles", str(cycles), "--warmup", "0", "--no-pictures", "--out", str(Path(tmp) / "run"),
                            *extra], capture_output=True, text=True, timeout=3600)
        if r.returncode != 0:
            raise RuntimeError(r.stderr)
        s = json.loads((Path(tmp) / "run" / "summary.json").read_text())
        return {"rtf": s["real_time_factor"], "late_ticks": s["late_ticks"], "efficiency": s["efficiency"]}


def measure(sizes=(1, 4, 16, 64), cycles: int = 1, repeats: int = 3, pipelined: bool = False) -> dict:
    P = BodyParams()
    out = {}
    for n in sizes:
        name = SHAPES[n]
        runs, piped = [], []
        for _ in range(repeats):  # alternating, so that a change of load hits both alike
            runs.append(with_processes(name, cycles))
            if pipelined:
                piped.append(with_processes(name, cycles, pipelined=True))
        alone = [physics_only(name, cycles * P.cycle_seconds, P) for _ in range(repeats)]
        out[str(n)] = {"shape": name, "rtf": statistics.median(r["rtf"] for r in runs),
                       "rtf_runs": [round(r["rtf"], 3) for r in runs],
                       "late_ticks": [r["late_ticks"] for r in runs],
                       "physics_only_rtf": statistics.median(alone),
                       "physics_only_runs": [round(a, 3) for a in alone]}
        if pipelined:
            out[str(n)].update(pipelined_rtf=statistics.median(r["rtf"] for r in piped),
                               pipelined_runs=[round(r["rtf"], 3) for r in piped],
                               pipelined_late_ticks=[r["late_ticks"] for r in piped])
    res = {"benchmark": "sim", "cycles": cycles, "repeats": repeats,
           "rtf": {k: round(v["rtf"], 3) for k, v in out.items()}, "detail": out}
    if pipelined:
        res["pipelined_rtf"] = {k: round(v["pipelined_rtf"], 3) for k, v in out.items()}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,4,16,64")
    ap.add_argument("--cycles", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pipelined", action="store_true", help="also with pipelined control steps")
    args = ap.parse_args()
    print(json.dumps(measure(tuple(int(x) for x in args.sizes.split(",")), args.cycles, args.repeats,
                             args.pipelined), indent=1))


if __name__ == "__main__":
    main()
