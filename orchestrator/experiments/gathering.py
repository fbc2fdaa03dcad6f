"""Robots that gather at a light, latch, and walk on as one; and a robot cut in two.

Each trial is an in-process physics run (the module protocol and physics of ``amorph run
--parts``, sync) of a shape that holds two small robots apart (2×2, or an L of three). The robots rest where the
light is under one of their modules (``--arrival under``): one that comes up to a robot
already over the light never has it under itself, so it walks on until it touches and
latches, and then rests with the other (the merged robot holds the light under one of its
modules). At ``move_s`` the light jumps about four modules away and the merged robot
follows it.

Measured per trial: when each robot first rested whole (in a "behind" layout the front one
must have, before the one behind reached it), every latch (when, which faces), per merge the consensus rounds until
ε over its new joints fell below 5 % of its value as they latched, the offset error across
each joint at the end (wrapped, radians), whether the robots ended as one, and the merged
robot's speed over the last cycles toward the moved light against one module's own speed.
A *split* trial cuts a 2×4 robot in two (``detach`` events) under a far light instead: both
halves must walk on, each with its phases coordinated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchestrator.experiments import trials as trials_common
from orchestrator.experiments.phototaxis import cycle_seconds, single_module_speed

#: name: (shape text, light until move_s (x, y), light after it, cycles before it, after it).
#: The light moves about four modules: further, the 0.05 sensor grid reads every face of a
#: 2×4 robot alike and the robot cannot tell which way it went. "side-offset" is
#: "side-by-side" with the light off the line between the two robots: they turn toward it
#: at different times and may meet out of line, where no connector latches.
LAYOUTS: dict[str, tuple[str, tuple[float, float], tuple[float, float], int, int]] = {
    "behind": ("##.##\n##.##", (5.3, 0.0), (9.5, 0.0), 8, 5),
    "behind-gap3": ("##...##\n##...##", (7.3, 0.0), (11.5, 0.0), 12, 5),
    "behind-L": ("#..##\n##.##", (5.3, 0.0), (9.5, 0.0), 8, 5),
    # "behind" with the front robot's modules turned one, two and three quarter turns: its
    # faces meet the other's by any pair of their own faces (docs/protocol.md, Turned modules)
    "behind-turned1": ("##.>>\n##.>>", (5.3, 0.0), (9.5, 0.0), 8, 5),
    "behind-turned2": ("##.vv\n##.vv", (5.3, 0.0), (9.5, 0.0), 8, 5),
    "behind-turned3": ("##.<<\n##.<<", (5.3, 0.0), (9.5, 0.0), 8, 5),
    "head-on": ("##..##\n##..##", (2.3, 0.0), (2.3, 4.5), 8, 5),
    "side-by-side": ("##\n##\n..\n##\n##", (3.3, -2.0), (7.5, -2.0), 12, 5),
    "side-offset": ("##\n##\n..\n##\n##", (3.3, -2.3), (7.5, -2.3), 12, 5),
}
SPLIT = ("####\n####", ("detach:1-2@15", "detach:5-6@15"), 6)  # shape, events, cycles
OFFSET_BOUND = 0.3  # rad: a joint is coordinated when its wrapped offset error is below this
FOLLOWS = 0.5  # of one module's speed: the merged robot follows the moved light at least this fast


@dataclass(frozen=True)
class Trial:
    layout: str  # a LAYOUTS name, or "split"
    seed: int
    gait: str = "paper"
    phase_rule: str = "paper"

    @property
    def key(self) -> str:
        walk = trials_common.walk_suffix(self.gait, self.phase_rule)
        return f"{self.layout}-s{self.seed}{walk}-{trials_common.body_fingerprint()}"


def _run_trial(trial: Trial) -> dict:
    import tempfile
    from pathlib import Path

    from module_node.shapes import parse_shape
    from orchestrator.config import consensus_config, run_config
    from orchestrator.engines.inprocess import run_in_process
    from orchestrator.measure import measured
    from sim_bridge.record import read_record

    if trial.layout == "split":
        text, events, cycles = SPLIT
        cc = consensus_config(parse_shape(text, "split"), light="east", seed=trial.seed, direction="adaptive",
                              gait=trial.gait, phase_rule=trial.phase_rule)
        rc = run_config(cc, cycles=cycles, warmup=0, events=events)
        move_s, away = None, None
    else:
        text, (x0, y0), away, before, after = LAYOUTS[trial.layout]
        move_s = before * cycle_seconds()
        path = f"{x0!r},{y0!r}@0;{x0!r},{y0!r}@{move_s!r};{away[0]!r},{away[1]!r}@{move_s + 0.2!r}"
        cc = consensus_config(parse_shape(text, trial.layout, parts=True), light="east", seed=trial.seed,
                              direction="adaptive", gait=trial.gait, phase_rule=trial.phase_rule)
        rc = run_config(cc, cycles=before + after, warmup=0, light_path=path, arrival="under")
    with tempfile.TemporaryDirectory() as tmp:
        s = run_in_process(rc, Path(tmp))
        sim = measured(*read_record(Path(tmp)))  # the record's steps and each robot's track
    c = s.crawl
    shape = rc.consensus.shape
    part = shape.part_of
    rested = []  # per robot of the start: when all its modules first rested (None: never)
    for k in range(shape.parts):
        mine = [str(m) for m in range(len(part)) if part[m] == k]
        rested.append(next((t for t, acts, _ in sim["steps"] if all(acts.get(m, [0, False])[1] for m in mine)),
                           None))
    return {"key": trial.key, "rested_s": rested, "trial": trial.__dict__, "move_s": move_s, "away": away,
            "topology_events": c.topology_events, "merges": [{k: v for k, v in m.items() if k != "joint_error"}
                                                             for m in c.merges],
            "joint_error": [m["joint_error"] for m in c.merges],
            "parts": c.parts, "side": c.body["side"], "sim_seconds": c.sim_seconds,
            "real_time_factor": c.real_time_factor, "tracks": [p["centroids"] for p in sim["parts"]]}


def judge(r: dict, v_cycle: float) -> dict:
    """What a trial showed: latched into one, rounds to re-coordinate, offset errors at the
    end, and the merged robot's speed toward the moved light in modules per cycle (and as a
    share of one module's)."""
    parts = r["parts"]
    offsets = [e for m in r["merges"] for e in m["offset_error_rad"]]
    out = {"layout": r["trial"]["layout"], "seed": r["trial"]["seed"], "parts_at_end": len(parts),
           "latches": sum(1 for e in r["topology_events"] if e["kind"] == "attach"),
           "merge_t": [m["t"] for m in r["merges"]],
           "rested_s": r["rested_s"],  # per robot of the start: when it first rested whole
           # one robot arrived and stopped before the other reached it
           "rested_before_latch": bool(r["merges"]) and any(t is not None and t < r["merges"][0]["t"]
                                                            for t in r["rested_s"]),
           "rounds_to_coordinate": [m["rounds_to_coordinate"] for m in r["merges"]],
           "offset_error_rad_max": max(offsets) if offsets else None,
           "part_phase_error_ratio": [p["phase_error_ratio"] for p in parts],
           "part_speed_pct": [p["speed_pct_body_per_cycle"] for p in parts]}
    if r["move_s"] is None:  # a split: both halves walk on, each coordinated
        out["ok"] = len(parts) == 2 and all(p["direction"] == 1 for p in parts) and all(
            p["phase_error_ratio"] is not None and p["phase_error_ratio"] < 0.05 for p in parts)
        return out
    speed = None
    if len(parts) == 1 and len(r["tracks"][0]) > 1:
        track = np.array(r["tracks"][0])
        cyc = cycle_seconds()
        start = r["move_s"] + cyc  # one cycle to turn toward the moved light
        seg = track[track[:, 0] >= start]
        if len(seg) > 1:
            d = np.array(r["away"]) * r["side"] - seg[0, 1:]
            u = d / np.linalg.norm(d)
            speed = float((seg[-1, 1:] - seg[0, 1:]) @ u / r["side"] / ((seg[-1, 0] - seg[0, 0]) / cyc))
    out["merged_modules_per_cycle"] = speed
    out["speed_vs_one_module"] = None if speed is None else speed / v_cycle
    out["ok"] = (len(parts) == 1 and out["offset_error_rad_max"] is not None
                 and out["offset_error_rad_max"] < OFFSET_BOUND and speed is not None
                 and speed >= FOLLOWS * v_cycle)
    if out["layout"].startswith("behind"):  # the front one arrived and stopped first
        out["ok"] = out["ok"] and out["rested_before_latch"]
    return out


def run(layouts, seeds: int, split: bool, out, progress=None, gait: str = "paper",
        phase_rule: str = "paper") -> dict:
    v = single_module_speed() * cycle_seconds()  # one module's modules per cycle
    todo = [Trial(name, s, gait, phase_rule) for name in layouts for s in range(seeds)]
    if split:
        todo += [Trial("split", s, gait, phase_rule) for s in range(seeds)]
    res = trials_common.run_trials(todo, out, _run_trial, progress, "gathering")
    rows = [judge(res[t.key], v) for t in todo]
    merging = [r for r in rows if r["layout"] != "split"]
    rounds = [k for r in merging for k in r["rounds_to_coordinate"] if k is not None]
    ratios = [r["speed_vs_one_module"] for r in merging if r.get("speed_vs_one_module") is not None]
    return {"experiment": "gathering", "arrival": "under", "direction_rule": "adaptive", "gait": gait,
            "phase_rule": phase_rule,
            "single_module_modules_per_cycle": v, "seeds": seeds, "offset_bound_rad": OFFSET_BOUND,
            "layouts": {name: {"shape": LAYOUTS[name][0], "light": LAYOUTS[name][1], "away": LAYOUTS[name][2]}
                        for name in layouts},
            "rows": rows, "joint_errors": {t.key: res[t.key]["joint_error"] for t in todo},
            "summary": {"trials": len(merging), "failed_to_latch": sum(r["parts_at_end"] > 1 for r in merging),
                        "ok": sum(r["ok"] for r in rows), "of": len(rows),
                        "rounds_to_coordinate_median": float(np.median(rounds)) if rounds else None,
                        "rounds_to_coordinate_max": max(rounds) if rounds else None,
                        "speed_vs_one_module_median": float(np.median(ratios)) if ratios else None}}


def plot(results: dict, path) -> None:
    """Left: ε over the new joints after each latch, per trial (log scale). Right: the
    merged robot's speed toward the moved light against one module's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for key, errs in results["joint_errors"].items():
        for e in errs:
            e = np.array(e, float)
            if len(e) and e[0] > 0:
                a.semilogy(np.arange(len(e)), np.maximum(e / e[0], 1e-6), lw=1, label=key.rsplit("-", 1)[0])
    a.axhline(0.05, color="k", ls=":", lw=1)
    a.set_xlabel("consensus rounds since the latch")
    a.set_ylabel("ε over the new joints / ε at the latch")
    a.set_xlim(0, 60)
    a.legend(fontsize=7)
    rows = [r for r in results["rows"] if r.get("speed_vs_one_module") is not None]
    b.bar([f"{r['layout']}\ns{r['seed']}" for r in rows], [r["speed_vs_one_module"] for r in rows])
    b.axhline(1.0, color="k", ls=":", lw=1)
    b.set_ylabel("merged robot's speed / one module's")
    b.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
