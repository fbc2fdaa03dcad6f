"""`amorph bench`: the benchmarks behind docs/benchmarks.md, each into OUT/results.json."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from orchestrator.cli.common import OutOpt, QuickOpt, out_dir, say
from orchestrator.output import write_json

bench_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                        help="Benchmarks: results JSON into OUT (figures in docs/benchmarks.md).")


def _bench(out: Path, name: str, result: dict) -> None:
    out_dir(out)
    write_json(out / "results.json", {name: result})
    say.print(json.dumps({name: {k: v for k, v in result.items() if k not in ("detail", "runs")}}, indent=1))
    say.print(f"wrote {out / 'results.json'}")


@bench_app.command("latency")
def bench_latency(out: OutOpt, quick: QuickOpt = False):
    """Round trip of a state message between two processes, back-to-back and at 20 Hz,
    through the router (what amorph uses) and on a peer link, beside a raw socket."""
    from orchestrator.benchmarks.latency import measure

    r = measure(200, 40) if quick else measure()
    _bench(out, "latency", {"at_20hz": r["client"]["at_20hz"], "back_to_back": r["client"]["back_to_back"],
                            "raw_socket": {**r["raw_socket"]["back_to_back"], "at_20hz": r["raw_socket"]["at_20hz"]},
                            "peer": r["peer"]})


@bench_app.command("fleet")
def bench_fleet(out: OutOpt, quick: QuickOpt = False):
    """The largest square of module processes (async, 20 Hz) with ≥ 99 % delivered at ≤ 80 % CPU."""
    from orchestrator.benchmarks.fleet import largest_fleet

    _bench(out, "fleet", largest_fleet(range(2, 4), 3.0) if quick else largest_fleet())


@bench_app.command("sim")
def bench_sim(out: OutOpt, quick: QuickOpt = False,
              pipelined: Annotated[bool, typer.Option(help="Also run each robot with pipelined control steps (the modules answer one step ahead) and the physics on a CPU of its own (amorph run --physics-cpu, where there are two CPUs or more), alternating with lockstep.")] = False):
    """The bridge's real-time factor in lockstep with live module processes."""
    from orchestrator.benchmarks.sim import measure

    _bench(out, "sim", measure((1,), 1, 1, pipelined) if quick else measure(pipelined=pipelined))


@bench_app.command("consensus")
def bench_consensus(out: OutOpt, quick: QuickOpt = False):
    """Synchronous direction iterations against the winner's eccentricity; phase fits."""
    from orchestrator.benchmarks.consensus import measure

    _bench(out, "consensus", measure(300, 0, 3) if quick else measure())


@bench_app.command("batch")
def bench_batch(out: OutOpt, quick: QuickOpt = False):
    """Trials per second of the batch engine against one module at a time; module-updates
    per second on one robot of 10,000 modules (square-100) against a plain numpy floor."""
    from orchestrator.benchmarks.batch import large_robot, measure

    result = measure(200, 1, 3) if quick else measure()
    result["large_robot"] = large_robot("square-10", 20, 1) if quick else large_robot()
    _bench(out, "batch", result)
