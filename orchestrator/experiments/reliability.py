"""The reliability scenarios of docs/reliability.md as one experiment: real module
processes over zenoh, with faults injected (sensor faults, SIGKILL, SIGSTOP, restarts,
lossy and late links), each judged from its summary.

    amorph experiment reliability --out DIR [--quick]

Each scenario is one `amorph consensus --engine processes` run (square-6 by default,
square-3 with ``--quick``), its summary kept under ``DIR/runs/<name>/`` and its verdict in
``DIR/trials/<name>.json``, so a repeated command runs only what is missing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from orchestrator.conformance import expected_directions, unique_winner_light
from module_node.core.phase import TARGET_RATIO
from module_node.faults import parse_fault
from module_node.link import LinkFaults
from module_node.shapes import Shape, resolve_shape
from module_node.transport import DEFAULT_LEASE_MS
from orchestrator.experiments.trials import kept_or_made
from orchestrator.output import replacing
from module_node.shapes import components

PERIOD = 0.05  # a module's update period: one "tick" of link delay
# How fast a neighbour must notice a dead or a hung module. By construction: zenoh drops a
# session one lease after the last thing it heard from it (a hung process falls silent:
# noticed after 0.75-1 lease), and a killed one's socket closes at once (noticed in
# milliseconds, or at worst after the lease). Twice the lease leaves the router's notice
# room to reach the neighbour on a busy machine; a detection later than that is a fault.
LEASE_S = DEFAULT_LEASE_MS / 1000.0
DETECT_BOUND_S = 2 * LEASE_S
# What an idle machine does (docs/reliability.md), reported beside each run, not a verdict.
DETECT_KILL_TARGET_S = 0.1
DETECT_HANG_TARGET_S = 1.5


@dataclass(frozen=True)
class Scenario:
    name: str
    group: str  # F1, F2, R1 … R5
    mode: str
    faults: tuple[str, ...] = ()
    loss: float = 0.0
    delay_ticks: int = 0
    reorder: float = 0.0
    what: str = ""


def scenarios(shape: Shape, quick: bool) -> list[Scenario]:
    """The scenarios for ``shape`` (a square): ids picked by position, so any size works."""
    w = int(round(math.sqrt(shape.n)))
    mid = (w // 2 - (w > 3)) * w + w // 2 - (w > 3)  # an inner module
    corner_cut = (1, w, mid + w + 1)  # 1 and w cut module 0 off; a third elsewhere
    far = w - 1  # the north-east corner: far from a south-west light
    one = [
        Scenario("R0-no-fault", "R0", "sync", what="no fault: the baseline"),
        Scenario("F1-stuck-high", "F1", "sync", (f"sensor:{far}:stuck:1.0:north",), what="one sensor stuck high"),
        Scenario("R1-kill-1-after", "R1", "sync", (f"kill:{mid}@3",), what="kill 1 after agreement"),
        Scenario("R2-stop", "R2", "sync", (f"stop:{mid}@1.5",), what="SIGSTOP 1"),
        Scenario("R3-restart", "R3", "async", (f"kill:{mid}@1", f"restart:{mid}@3"), what="kill, then restart"),
        Scenario("R4-loss-30", "R4", "sync", loss=0.3, what="30 % message loss"),
        Scenario("R5-delay-3", "R5", "sync", delay_ticks=3, reorder=0.3, what="3 ticks late, 30 % reordered"),
    ]
    if quick:
        return one
    return one[:2] + [
        Scenario("F1-stuck-high-async", "F1", "async", (f"sensor:{far}:stuck:1.0:north",), what="one sensor stuck high"),
        Scenario("F2-nan-inf-range", "F2", "sync", (f"sensor:{far}:nan", f"sensor:{mid}:stuck:inf",
                                                    f"sensor:{mid + 1}:stuck:5"), what="NaN, inf, out of range"),
        Scenario("R1-kill-1-during", "R1", "sync", (f"kill:{mid}@0",), what="kill 1 during direction consensus"),
        one[2],
        Scenario("R1-kill-3-during", "R1", "async", tuple(f"kill:{m}@0" for m in corner_cut),
                 what="kill 3 during direction consensus"),
        Scenario("R1-kill-3-after", "R1", "async", tuple(f"kill:{m}@3" for m in corner_cut),
                 what="kill 3 after agreement"),
        one[3], one[4],
        *[Scenario(f"R4-loss-{int(p * 100)}", "R4", "sync", loss=p, what=f"{int(p * 100)} % message loss")
          for p in (0.1, 0.3, 0.6)],
        *[Scenario(f"R5-delay-{k}", "R5", "sync", delay_ticks=k, reorder=0.3,
                   what=f"{k} tick{'s' * (k > 1)} late, 30 % reordered") for k in (1, 3, 5)],
    ]


def judge(sc: Scenario, summary: dict, shape: Shape, leftover: list[int]) -> dict:
    """What the issue asks of this scenario, read off the run's summary."""
    mods = summary["modules"]
    alive = set(summary["alive"])
    d0 = np.array([m["initial"]["direction"] or 0 for m in mods])
    c0 = np.array([np.nan if m["initial"]["confidence"] is None else m["initial"]["confidence"] for m in mods])
    best = expected_directions(d0, c0, shape.neighbours, summary["outlier_margin"])
    # a direction some live or dead non-outlier module sensed: the highest of any subset
    nonoutlier = {int(d) for d, c in zip(d0, c0) if np.isfinite(c)} - {0}
    comps = components(shape.neighbours, alive)
    comp_dirs = [sorted({mods[i]["final"]["direction"] for i in comp}, key=str) for comp in comps]
    agreed = all(len(ds) == 1 and ds[0] is not None for ds in comp_dirs)
    largest = max(comps, key=len) if comps else []
    lost = [d["after_fault_s"] for d in summary.get("detections", []) if d["event"] == "lost"]
    back = [d for d in summary.get("detections", []) if d["event"] == "back"]
    finite = all(m["final"]["phase"] is None or math.isfinite(m["final"]["phase"]) for m in mods)
    ratio = summary["phase_error_ratio"]
    res = {
        "scenario": sc.__dict__, "status": summary["status"], "alive": sorted(alive),
        "components": [len(c) for c in comps], "component_directions": comp_dirs,
        "agreed": agreed,
        "direction_ok": agreed and all(ds[0] in nonoutlier for ds in comp_dirs),
        "largest_on_highest": bool(largest) and mods[largest[0]]["final"]["direction"] in best,
        "phase_error_ratio": ratio, "phase_ok": ratio is not None and ratio < TARGET_RATIO,
        "detect_s": lost, "detect_max_s": max(lost) if lost else None, "rejoined": len(back),
        "direction_iterations": summary["direction_iterations"], "phase_t_min": summary["phase_t_min"],
        "reagreement_iterations": summary.get("reagreement_iterations", []),
        "rephase_iterations": summary.get("rephase_iterations", []),
        "dropped_messages": summary["dropped_messages"], "wall_seconds": summary["wall_seconds"],
        "finite": finite, "leftover_processes": len(leftover),
    }
    checks = [res["status"] == "converged", res["direction_ok"], res["finite"], not leftover]
    if sc.group == "F1":
        faulty = parse_fault(sc.faults[0]).module
        checks.append(res["largest_on_highest"] and mods[faulty]["final"]["direction"] in best)
    if sc.group in ("R1", "R2", "R3", "R4", "R5"):
        checks.append(res["phase_ok"])
    if sc.group in ("R1", "R2"):
        checks.append(res["detect_max_s"] is not None and res["detect_max_s"] < DETECT_BOUND_S)
        target = DETECT_KILL_TARGET_S if sc.group == "R1" else DETECT_HANG_TARGET_S
        res["detect_within_target"] = res["detect_max_s"] is not None and res["detect_max_s"] < target
    if sc.group == "R3":
        checks.append(res["rejoined"] > 0 and parse_fault(sc.faults[0]).module in alive)
    res["pass"] = all(checks)
    return res


def run(shape_name: str | None, quick: bool, out: Path, seed: int = 0,
        progress: Callable[[str, int, int], None] | None = None) -> dict:
    from orchestrator.config import ConfigError, ConsensusConfig, check_processes_fit
    from orchestrator.supervision.launch import module_processes
    from orchestrator.config import ProcessOptions
    from orchestrator.engines.processes import run_processes

    shape = resolve_shape(shape_name or ("square-3" if quick else "square-6"))
    if not shape.name.startswith("square-"):
        raise ConfigError(f"--shape {shape_name}: the scenarios pick modules of a square (square-N)")
    if shape.n < 9:
        raise ConfigError(f"--shape {shape_name}: the scenarios need square-3 or larger (an inner module, "
                          "and three to cut a corner off)")
    check_processes_fit(shape.n, option="--shape", advice="give a smaller square")
    light = unique_winner_light(shape)
    todo = scenarios(shape, quick)
    results = {}
    (out / "trials").mkdir(parents=True, exist_ok=True)
    for k, sc in enumerate(todo):
        if progress:
            progress("reliability", k, len(todo))
        f = out / "trials" / f"{sc.name}.json"
        cfg = ConsensusConfig(shape=shape, mode=sc.mode, light=light, seed=seed,
                              faults=tuple(parse_fault(x, shape.n) for x in sc.faults))
        opts = ProcessOptions(period=PERIOD, timeout=180.0,
                              link=LinkFaults(sc.loss, sc.delay_ticks * PERIOD, sc.reorder))

        def run_scenario() -> dict:
            with replacing(out / "runs" / sc.name) as run_dir:
                summary = run_processes(cfg, opts, run_dir).to_dict()
            return judge(sc, summary, shape, module_processes(summary["robot"]))

        # kept: the same scenario on the same robot, by the same code
        results[sc.name] = kept_or_made(f, [sc, cfg, opts], run_scenario)
    if progress:
        progress("reliability", len(todo), len(todo))
    return {"experiment": "reliability", "shape": shape.name, "light": light.describe(),
            "period_s": PERIOD, "seed": seed, "scenarios": results,
            "all_pass": all(r["pass"] for r in results.values())}


def plot(results: dict, path: Path) -> None:
    from orchestrator.output import pyplot, save_figure

    plt = pyplot()
    rows = list(results["scenarios"].values())
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    ax = axes[0]  # who noticed a lost neighbour, how fast
    det = [r for r in rows if r["detect_s"]]
    for x, r in enumerate(det):
        ax.scatter([x] * len(r["detect_s"]), np.array(r["detect_s"]) * 1000, s=14, alpha=0.7)
    ax.axhline(DETECT_KILL_TARGET_S * 1000, ls="--", c="tab:red", lw=1, label="100 ms (kill, target)")
    ax.axhline(DETECT_HANG_TARGET_S * 1000, ls=":", c="tab:purple", lw=1, label="1.5 s (hang, target)")
    ax.axhline(DETECT_BOUND_S * 1000, ls="-", c="k", lw=0.8, label="2 leases (bound)")
    ax.set_yscale("log")
    ax.set_xticks(range(len(det)), [r["scenario"]["name"] for r in det], rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("neighbour's detection after the fault (ms)")
    ax.set_title("Detection of a dead or hung neighbour")
    ax.legend(fontsize=8)
    ax = axes[1]  # updates from the last fault to agreement and to ε < 5 % (from the start if none)
    names = [r["scenario"]["name"] for r in rows]
    faulted = [bool(r["reagreement_iterations"]) for r in rows]
    agree = [r["reagreement_iterations"][-1] if f else (r["direction_iterations"] or 0) for r, f in zip(rows, faulted)]
    phase = [(r["rephase_iterations"][-1] if r["rephase_iterations"] else 0) if f else (r["phase_t_min"] or 0)
             for r, f in zip(rows, faulted)]
    ax.bar(np.arange(len(rows)) - 0.2, agree, 0.4, label="to agree")
    ax.bar(np.arange(len(rows)) + 0.2, phase, 0.4, label="to ε < 5 %")
    for x, r in enumerate(rows):
        if not r["pass"]:
            ax.annotate("FAIL", (x, 0), color="tab:red", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(rows)), names, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("updates after the last process fault (or the start)\n(rounds; async: mean per module)")
    ax.set_title(f"{results['shape']}: every scenario")
    ax.legend(fontsize=8)
    ax = axes[2]  # what lossy and late links cost: time (rounds written beside each point)
    base = [r for r in rows if r["scenario"]["group"] == "R0"]
    for group, key, scale, label in (("R4", "loss", 100, "R4: loss (%)"), ("R5", "delay_ticks", 1, "R5: delay (ticks)")):
        pts = sorted((r["scenario"][key] * scale, r["wall_seconds"], r["phase_t_min"]) for r in rows + base
                     if r["scenario"]["group"] in (group, "R0"))
        if len(pts) > 1:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label)
            for x, y, n in pts:
                ax.annotate(f"{n}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("loss (%) / delay (ticks of 50 ms, 30 % reordered)")
    ax.set_ylabel("seconds to ε < 5 % (rounds beside each point)")
    ax.set_title("Lossy and late links (sync)")
    ax.legend(fontsize=8)
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
