"""Phototaxis while walking: robots find a light, with and without a faulty sensor, and
follow one that moves — the paper's purpose (§IV-B: travel toward the most intense
stimulus any module senses), on the adaptive direction rule.

Each trial is an in-process physics run (the same module protocol and physics as
``amorph run --mode sync``), resumable like every trial experiment. A trial is:

* a shape (single, L, fig4, comb, square-4);
* a light placed relative to the robot's bounding box: ``near`` (3 modules beyond its east
  edge), ``far`` (8 beyond), ``off-axis`` (4 east and 4 north of its north-east corner),
  ``behind`` (3 beyond its west edge), or ``moving`` (from near, north along the east side
  at about half a module's speed: tracking); or at a bearing from the robot's centre:
  ``bB-dD`` (bearing B degrees counter-clockwise from east, D modules from the nearest
  module centre), or ``spread``, whose bearing (0–90°) and distance (3–10 modules) each
  trial draws from its seed and shape;
* a fault: none; a sensor stuck at 1.0 toward the direction away from the light on the
  module nearest the light (``stuck-front``), the one nearest the robot's centre
  (``stuck-middle``) or the one farthest from it (``stuck-back``); or a NaN sensor on the
  front module (``nan``). A lone module has no neighbour to judge its sensor by, so the
  single module runs without faults.

A trial walks with ``gait`` (``paper``: four directions; ``heading``: toward the light's
bearing, docs/phototaxis.md) and ``phase_rule``.

Measured per trial: whether and when every module rested at the light (``arrived_s``), the
ideal time (the straight line that brings the face nearest the light, of a module with an
honest sensor, to where the robot rests — its reading rounds to ``--arrive-at``, a face
within 0.4 module —, at one module's own straight speed on the paper's gait, measured in
the same experiment), the fraction of
control steps the robot walked the stuck sensor's way, the distance to the light over time,
and for the moving light the tracking error (median distance after the first arrival).
"""
from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from module_node.core.compass import EAST, NORTH, SOUTH, WEST, direction_name
from module_node.sensing import LIGHT_SCALE, STEP, grid_faces
from module_node.shapes import resolve_shape
from orchestrator.config import DEFAULT_ARRIVE_AT
from orchestrator.experiments import trials as trials_common

SHAPES = ("single", "L", "fig4", "comb", "square-4")
PLACEMENTS = ("near", "far", "off-axis", "behind", "spread")
SPREAD_BEARINGS = (0.0, 90.0)  # degrees: where ``spread`` draws a light's bearing from
SPREAD_DISTANCES = (3.0, 10.0)  # modules from the nearest module centre
OFF_AXIS_DEGREES = 10.0  # a light's bearing at least this far from every axis is off the axes
_AIMED = re.compile(r"b(-?\d+(?:\.\d+)?)-d(\d+(?:\.\d+)?)")
FAULTS = ("none", "stuck-front", "stuck-middle", "stuck-back", "nan")
REACHED = 1.0  # modules: a light is reached when the nearest module centre is this close
MOVING_SPEED = 0.5  # of one module's own speed


@dataclass(frozen=True)
class Trial:
    """One in-process physics run toward a light."""

    shape: str
    placement: str
    fault: str
    seed: int
    cycles: int
    gait: str = "paper"
    phase_rule: str = "paper"

    @property
    def key(self) -> str:
        walk = trials_common.walk_suffix(self.gait, self.phase_rule)
        return (f"{self.shape}-{self.placement}-{self.fault}-s{self.seed}-c{self.cycles}{walk}"
                f"-{trials_common.body_fingerprint()}")


def _box(shape):
    p = shape.positions
    return p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max(), p.mean(axis=0)


def check_placement(text: str) -> str:
    """``text`` if it names a placement, else ValueError saying what is allowed."""
    if text in PLACEMENTS + ("moving",):
        return text
    m = _AIMED.fullmatch(text)
    if m and float(m.group(2)) >= 1.0:
        return text
    raise ValueError(f"placement {text!r}: expected one of {', '.join(PLACEMENTS + ('moving',))}, "
                     f"or bB-dD (bearing B degrees from east, D ≥ 1 modules away, e.g. b30-d6)")


def aim(shape, placement: str, seed: int = 0) -> tuple[float, float] | None:
    """(bearing in degrees, distance in modules) of a placement at a bearing (``bB-dD``, or
    ``spread`` drawn from ``seed`` and the shape's name), None for the others."""
    m = _AIMED.fullmatch(placement)
    if m:
        return float(m.group(1)), float(m.group(2))
    if placement != "spread":
        return None
    rng = np.random.default_rng([seed, zlib.crc32(shape.name.encode())])
    return round(float(rng.uniform(*SPREAD_BEARINGS)), 1), round(float(rng.uniform(*SPREAD_DISTANCES)), 2)


def light_at(shape, placement: str, seed: int = 0) -> tuple[float, float]:
    """Where ``placement`` puts the light (module units) for ``shape`` (at the start): a
    bearing's light lies on the ray from the robot's centre, where its nearest module
    centre is the distance away."""
    x0, x1, y0, y1, (cx, cy) = _box(shape)
    aimed = aim(shape, placement, seed)
    if aimed is None:
        return {"near": (x1 + 3, cy), "far": (x1 + 8, cy), "off-axis": (x1 + 4, y1 + 4),
                "behind": (x0 - 3, cy), "moving": (x1 + 3, cy)}[placement]
    b, d = math.radians(aimed[0]), aimed[1]
    u = np.array([math.cos(b), math.sin(b)])
    p = shape.positions - np.array([cx, cy])
    lo, hi = 0.0, float(np.abs(p).sum(axis=1).max()) + d + 1  # nearest distance grows with r out here
    for _ in range(60):
        r = (lo + hi) / 2
        lo, hi = (r, hi) if np.linalg.norm(p - r * u, axis=1).min() < d else (lo, r)
    return round(cx + hi * u[0], 4), round(cy + hi * u[1], 4)


def light_spec(shape, placement: str, v_module: float, seconds: float, seed: int = 0) -> str:
    """The light as ``amorph run`` takes it: ``X,Y`` or, moving, a path ``X,Y@T;X,Y@T``
    northward at MOVING_SPEED of one module's speed ``v_module`` (modules per second)."""
    x, y = light_at(shape, placement, seed)
    if placement != "moving":
        return f"{x:g},{y:g}"
    return f"{x:g},{y:g}@0;{x:g},{y + MOVING_SPEED * v_module * seconds:g}@{seconds:g}"


def away_from(shape, light) -> int:
    """The compass direction pointing away from the light from the robot's centre (the
    larger component): a stuck sensor toward it pulls the robot the wrong way."""
    *_, (cx, cy) = _box(shape)
    dx, dy = light[0] - cx, light[1] - cy
    if abs(dx) >= abs(dy):
        return WEST if dx > 0 else EAST
    return SOUTH if dy > 0 else NORTH


def faulty_module(shape, light, kind: str) -> int | None:
    """The module whose sensor a trial's fault ``kind`` breaks (None for none)."""
    if kind == "none":
        return None
    p = shape.positions
    dist = np.linalg.norm(p - np.array(light), axis=1)
    return {"stuck-front": int(np.argmin(dist)), "nan": int(np.argmin(dist)),
            "stuck-back": int(np.argmax(dist)),
            "stuck-middle": int(np.argmin(np.linalg.norm(p - p.mean(axis=0), axis=1)))}[kind]


def fault_spec(shape, light, kind: str) -> str | None:
    """The fault a trial injects, as ``--fault`` takes it (None for none)."""
    module = faulty_module(shape, light, kind)
    if module is None:
        return None
    if kind == "nan":
        return f"sensor:{module}:nan"
    return f"sensor:{module}:stuck:1.0:{direction_name(away_from(shape, light))}"


def trials(shapes=SHAPES, placements=PLACEMENTS + ("moving",), faults=FAULTS, seeds: int = 3,
           cycles_for=None, gait: str = "paper", phase_rule: str = "paper") -> list[Trial]:
    """Every combination, the single module without faults; ``cycles_for(shape,
    placement, seed)`` the gait cycles each walks."""
    out = []
    for s in shapes:
        for pl in placements:
            for f in faults:
                if resolve_shape(s).n == 1 and f != "none":
                    continue
                if pl == "moving" and f != "none":
                    continue  # tracking is judged on honest sensors
                for seed in range(seeds):
                    out.append(Trial(s, pl, f, seed, cycles_for(s, pl, seed), gait, phase_rule))
    return out


def rest_radius(arrive_at: float = DEFAULT_ARRIVE_AT) -> float:
    """How close (modules) a face must come to the light for its reading to round to
    ``arrive_at``: the robot rests there."""
    raw = arrive_at - STEP / 2
    return LIGHT_SCALE * math.sqrt(1.0 / raw - 1.0)


def straight_line(shape, light, faulty: int | None = None) -> float:
    """The ideal walk (modules): the straight line that brings the face nearest the light
    to within :func:`rest_radius` of it, leaving out the faces of module ``faulty`` (a
    broken sensor never counts toward arriving)."""
    faces, _ = grid_faces(shape.positions)
    if faulty is not None and shape.n > 1:
        faces = np.delete(faces, faulty, axis=0)
    d = float(np.min(np.linalg.norm(faces.reshape(-1, 2) - np.array(light), axis=1)))
    return max(d - rest_radius(), 0.0)


def cycles_needed(shape_name: str, placement: str, per_cycle: float, seed: int = 0) -> int:
    """Gait cycles a trial walks: twice what the straight line needs at ``per_cycle``
    modules per cycle, and four to agree and fall into step (the moving light: as long as
    the far one)."""
    shape = resolve_shape(shape_name)
    light = light_at(shape, "far" if placement == "moving" else placement, seed)
    return int(math.ceil(2 * straight_line(shape, light) / per_cycle + 4))


# ---- one trial ------------------------------------------------------------------------

@dataclass(frozen=True)
class Job:
    """A trial and one module's speed (a moving light's pace is set by it)."""

    trial: Trial
    v_module: float

    @property
    def key(self) -> str:
        return self.trial.key


def _run_trial(job: Job) -> dict:
    trial, v_module = job.trial, job.v_module
    from orchestrator.config import consensus_config, run_config
    from orchestrator.engines.inprocess import run_in_process

    shape = resolve_shape(trial.shape)
    light = light_at(shape, trial.placement, trial.seed)
    aimed = aim(shape, trial.placement, trial.seed)
    fault = fault_spec(shape, light, trial.fault)
    spec = light_spec(shape, trial.placement, v_module, trial.cycles * cycle_seconds(), trial.seed)
    moving = "@" in spec
    cc = consensus_config(shape, light="east" if moving else spec, faults=[fault] if fault else [],
                          seed=trial.seed, direction="adaptive", gait=trial.gait, phase_rule=trial.phase_rule)
    s = run_in_process(run_config(cc, cycles=trial.cycles, warmup=0, light_path=spec if moving else None))
    c = s.crawl
    return {"key": trial.key, "trial": trial.__dict__, "light": spec, "fault_spec": fault,
            "stuck_direction": away_from(shape, light) if trial.fault.startswith("stuck") else None,
            "arrived_s": c.arrived_s, "light_distance_m": c.light_distance_m,
            "history": [[h["t"], h["direction"], h["fraction"], h["resting"], h["light_distance_m"]]
                        for h in c.direction_history],
            "start_distance_modules": float(np.min(np.linalg.norm(shape.positions - np.array(light), axis=1))),
            "bearing_deg": None if aimed is None else aimed[0],
            "straight_line_modules": straight_line(shape, light, faulty_module(shape, light, trial.fault)),
            "side": c.body["side"], "sim_seconds": c.sim_seconds, "real_time_factor": c.real_time_factor}


def cycle_seconds() -> float:
    from sim_bridge.params import BodyParams

    return BodyParams().cycle_seconds


def single_module_speed() -> float:
    """One module's own speed toward a far light (modules per second), run in this
    experiment so that the ideal time is on the same model: two cycles after one of warm-up."""
    from orchestrator.config import consensus_config, run_config
    from orchestrator.engines.inprocess import run_in_process

    s = run_in_process(run_config(consensus_config("single", light="east"), cycles=2, warmup=1))
    return s.crawl.displacement_m / s.crawl.body["side"] / (2 * cycle_seconds())


# ---- the experiment -----------------------------------------------------------------

def run(shapes, placements, faults, seeds: int, out: Path, progress=None, gait: str = "paper",
        phase_rule: str = "paper") -> dict:
    v = single_module_speed()
    per_cycle = v * cycle_seconds()
    todo = trials(shapes, placements, faults, seeds, lambda s, pl, seed: cycles_needed(s, pl, per_cycle, seed),
                  gait, phase_rule)
    res = trials_common.run_trials([Job(t, v) for t in todo], out, _run_trial, progress, "phototaxis")
    rows = [judge(res[t.key], v) for t in todo]
    return {"experiment": "phototaxis", "direction_rule": "adaptive", "gait": gait, "phase_rule": phase_rule,
            "single_module_speed_modules_per_s": v,
            "single_module_modules_per_cycle": per_cycle, "seeds": seeds, "rows": rows,
            "summary": summarise(rows)}


def judge(r: dict, v_module: float) -> dict:
    """What a trial shows: arrival, its time against the ideal, how much of the walk the
    stuck sensor led, whether it stayed at the light, and (moving light) the tracking error."""
    side = r["side"]
    hist = r["history"]
    arrived = r["arrived_s"]
    ideal = r["straight_line_modules"] / v_module
    after = [h[4] / side for h in hist if arrived is not None and h[0] >= arrived and h[4] is not None]
    stuck = r["stuck_direction"]
    following = (float(np.mean([h[1] == stuck for h in hist])) if stuck is not None and hist else None)
    t = r["trial"]
    bearing = r.get("bearing_deg")
    off_axis = t["placement"] == "off-axis" or (bearing is not None
                                                 and abs(math.remainder(bearing, 90.0)) >= OFF_AXIS_DEGREES)
    return {**t, "light": r["light"], "fault_spec": r["fault_spec"], "bearing_deg": bearing, "off_axis": off_axis,
            "arrived": arrived is not None,
            "arrived_s": arrived, "ideal_s": ideal,
            "time_over_ideal": (arrived / ideal) if arrived is not None and ideal > 0 else None,
            "final_distance_modules": r["light_distance_m"] / side,
            "reached": r["light_distance_m"] / side <= REACHED,
            "stayed_within_1.5": bool(after) and max(after) <= 1.5,
            "following_faulty": following,
            "tracking_error_modules": float(np.median(after)) if t["placement"] == "moving" and after else None,
            "distance_track": [[h[0], round(h[4] / side, 4)] for h in hist[::10] if h[4] is not None]}


def _median(values) -> float | None:
    """The median of the values that are not None (None if there are none)."""
    vs = [v for v in values if v is not None]
    return float(np.median(vs)) if vs else None


def summarise(rows: list[dict]) -> dict:
    def frac(rs, key):
        return float(np.mean([r[key] for r in rs])) if rs else None

    still = [r for r in rows if r["placement"] != "moving"]
    stuck = [r for r in still if r["fault"].startswith("stuck")]
    moving = [r for r in rows if r["placement"] == "moving"]
    by = {}
    for key in ("shape", "placement", "fault"):
        by[key] = {}
        for v in dict.fromkeys(r[key] for r in still):
            g = [r for r in still if r[key] == v]
            by[key][v] = {"runs": len(g), "arrived": frac(g, "arrived"),
                          "median_time_over_ideal": _median(r["time_over_ideal"] for r in g)}
    following = [r["following_faulty"] for r in stuck]
    off = [r for r in still if r.get("off_axis")]
    times = [r["time_over_ideal"] for r in still if r["time_over_ideal"] is not None]
    return {"runs": len(still), "arrived_fraction": frac(still, "arrived"),
            "reached_fraction": frac(still, "reached"),
            "stuck_runs": len(stuck), "stuck_arrived_fraction": frac(stuck, "arrived"),
            "median_time_over_ideal": _median(r["time_over_ideal"] for r in still),
            "max_time_over_ideal": max(times) if times else None,
            "off_axis_runs": len(off), "off_axis_arrived_fraction": frac(off, "arrived"),
            "off_axis_median_time_over_ideal": _median(r["time_over_ideal"] for r in off),
            "following_faulty_mean": float(np.mean(following)) if following else None,
            "following_faulty_max": float(np.max(following)) if following else None,
            "moving_runs": len(moving),
            "tracking_error_median_modules": _median(r["tracking_error_modules"] for r in moving),
            "by": by}


def plot(results: dict, path: Path) -> None:
    """Distance to the light against time for every run (coloured by fault), and the time
    to arrive over the ideal per shape."""
    from orchestrator.output import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    colours = {"none": "tab:green", "stuck-front": "tab:red", "stuck-middle": "tab:orange",
               "stuck-back": "tab:purple", "nan": "tab:gray"}
    ax = axes[0]
    seen = set()
    for r in results["rows"]:
        tr = np.array(r["distance_track"])
        if not len(tr):
            continue
        label = r["fault"] if r["fault"] not in seen else None
        seen.add(r["fault"])
        ax.plot(tr[:, 0], tr[:, 1], color=colours[r["fault"]], lw=0.8, alpha=0.6, label=label,
                ls="--" if r["placement"] == "moving" else "-")
    ax.axhline(REACHED, color="k", lw=0.8, ls=":", label="1 module")
    ax.set_xlabel("sim time (s)")
    ax.set_ylabel("light to the nearest module centre (modules)")
    ax.set_title("Distance to the light (dashed: a moving light)")
    ax = axes[1]
    rows = [r for r in results["rows"] if r["placement"] != "moving"]
    shapes = list(dict.fromkeys(r["shape"] for r in rows))
    for k, s in enumerate(shapes):
        ys = [r["time_over_ideal"] for r in rows if r["shape"] == s and r["time_over_ideal"] is not None]
        xs = k + np.random.default_rng(k).uniform(-0.2, 0.2, len(ys))
        ax.scatter(xs, ys, s=12, c=[colours[r["fault"]] for r in rows
                                    if r["shape"] == s and r["time_over_ideal"] is not None])
        missed = sum(1 for r in rows if r["shape"] == s and not r["arrived"])
        if missed:
            ax.annotate(f"{missed} did not arrive", (k, 0.2), ha="center", fontsize=8, color="tab:red")
    ax.axhline(1.5, color="k", lw=0.8, ls=":", label="1.5 × ideal")
    ax.set_xticks(range(len(shapes)), shapes)
    ax.set_ylabel("time to arrive ÷ ideal (straight line at one module's speed)")
    ax.set_title(f"Arrived: {results['summary']['arrived_fraction']:.0%} of {results['summary']['runs']} runs")
    _finish(fig, axes, path)


def _finish(fig, axes, path: Path) -> None:
    """Legends and grids on ``axes``, then ``fig`` saved to ``path`` and closed."""
    from orchestrator.output import pyplot, save_figure

    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
    pyplot().close(fig)


# ---- two gaits on the same trials -------------------------------------------------------

def compare_gaits(runs: dict[str, dict]) -> list[dict]:
    """Per trial run under every gait in ``runs`` ({label: results.json}): its shape,
    placement, fault, seed, bearing and, per label, the time to arrive over the ideal (None:
    it did not arrive). Trials are matched on (shape, placement, fault, seed)."""
    def key(r):
        return r["shape"], r["placement"], r["fault"], r["seed"]

    by = {label: {key(r): r for r in res["rows"] if r["placement"] != "moving"} for label, res in runs.items()}
    common = [k for k in next(iter(by.values())) if all(k in b for b in by.values())]
    return [{"shape": k[0], "placement": k[1], "fault": k[2], "seed": k[3],
             "bearing_deg": next(iter(by.values()))[k]["bearing_deg"],
             **{label: b[k]["time_over_ideal"] for label, b in by.items()}} for k in common]


def plot_gaits(runs: dict[str, dict], path: Path) -> None:
    """Time to arrive over the ideal against the light's bearing, one series per gait
    (crosses: did not arrive, drawn at the top), on the trials every gait ran."""
    from orchestrator.output import pyplot

    rows = compare_gaits(runs)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.4))
    top = max([1.6] + [r[lb] for r in rows for lb in runs if r[lb] is not None]) * 1.05
    for (label, colour) in zip(runs, ("tab:blue", "tab:red", "tab:green")):
        xs = [r["bearing_deg"] for r in rows if r[label] is not None]
        ys = [r[label] for r in rows if r[label] is not None]
        missed = [r["bearing_deg"] for r in rows if r[label] is None]
        of = f" of the {len(ys)} that arrived" if missed else ""
        ax.scatter(xs, ys, s=18, color=colour, label=f"{label}: median {np.median(ys):.2f}{of}" if ys else label)
        if missed:
            ax.scatter(missed, [top] * len(missed), marker="x", color=colour, label=f"{label}: did not arrive")
    ax.axhline(1.15, color="k", lw=0.8, ls="--", label="1.15 × ideal")
    ax.axhline(1.5, color="k", lw=0.8, ls=":", label="1.5 × ideal")
    ax.set_xlabel("light's bearing from the robot's centre (degrees from east)")
    ax.set_ylabel("time to arrive ÷ ideal")
    ax.set_title(f"The same {len(rows)} trials on each gait")
    _finish(fig, [ax], path)


if __name__ == "__main__":  # python -m orchestrator.experiments.phototaxis OUT.png LABEL=DIR[,DIR…] …
    import json
    import sys

    usage = "usage: python -m orchestrator.experiments.phototaxis OUT.png LABEL=RESULTS_DIR[,RESULTS_DIR…] …"
    target, *pairs = sys.argv[1:] or [""]
    if not target or not pairs or any("=" not in p for p in pairs):
        print(usage, file=sys.stderr)
        sys.exit(2)
    loaded = {}
    for label, folders in (p.split("=", 1) for p in pairs):
        loaded[label] = {"rows": []}  # the trials of every folder given for the label
        for folder in folders.split(","):
            try:
                loaded[label]["rows"] += json.loads((Path(folder) / "results.json").read_text())["rows"]
            except (OSError, ValueError, KeyError) as exc:
                print(f"error: {label}={folder}: cannot read results.json ({exc!r})", file=sys.stderr)
                sys.exit(2)
    plot_gaits(loaded, Path(target))
    for r in compare_gaits(loaded):
        print(r)
