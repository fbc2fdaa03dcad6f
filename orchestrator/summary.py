"""The summary of a run: one typed schema that every engine writes and every reader
(the conformance checker, experiments, the CLI, a notebook) reads.

``summary.json`` is :meth:`Summary.to_dict`: one flat JSON object. What every engine
reports comes first (the run, each module's initial and final state, the verdicts);
module processes add a :class:`ProcessReport` (run id, pids, status, faults and who
noticed them) and physics runs a :class:`CrawlReport` (speed, drift, timing), each
flattened into the same object. :meth:`Summary.from_dict` reads it back.

The engines that observe state messages (module processes, the in-process engine) build
theirs with :func:`observed_summary` from what the orchestrator saw; the batch engine
builds its module records from its arrays.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from module_node.core.compass import FACE_VECTORS
from module_node.core.frames import turn_face
from module_node.rounds import field_count, world_field_offsets
from module_node.shapes import Shape, face_map
from orchestrator.measure import mean_angle
from orchestrator.output import write_json


@dataclass(frozen=True)
class Snapshot:
    """A module's direction (None: none; at the start its own reading's, at the end the
    one it walks), confidence, unwrapped phase and, for observed runs, the updates it had
    made; under the heading gait ``phase`` is φx and ``phase_y`` φy (None: the paper's gait,
    left out of the summary)."""

    direction: int | None
    confidence: float | None
    phase: float | None
    updates: int | None = None
    phase_y: float | None = None


@dataclass(frozen=True)
class ModuleRecord:
    """One module: where it sits, whom it touches (face 1-4 → id or None), whether its
    sensor was made faulty and whether it was alive at the end, and its state at the start
    (its own sensed reading) and at the end."""

    id: int
    row: int
    col: int
    faces: dict[int, int | None]
    faulty: bool
    alive: bool
    initial: Snapshot
    final: Snapshot
    turn: int = 0  # quarter turns clockwise of the module's own north from the world's

    def to_dict(self) -> dict:
        d = asdict(self)
        d["faces"] = {str(k): v for k, v in self.faces.items()}
        for when in ("initial", "final"):
            if d[when]["phase_y"] is None:
                del d[when]["phase_y"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModuleRecord":
        return cls(d["id"], d["row"], d["col"], {int(k): v for k, v in d["faces"].items()},
                   d["faulty"], d.get("alive", True), Snapshot(**d["initial"]), Snapshot(**d["final"]),
                   d.get("turn", 0))


@dataclass(frozen=True)
class FaultRecord:
    """A fault given: its spec, when it was due (seconds; 0 for sensor faults given at the
    start) and when it was carried out (None if it never fell due)."""

    spec: str
    at: float = 0.0
    done_at: float | None = 0.0


@dataclass(frozen=True)
class Detection:
    """Module ``module`` saw neighbour ``neighbour``'s liveliness go ("lost") or come
    back, ``after_fault_s`` after the process fault ``fault`` on it (None if none)."""

    module: int
    neighbour: int
    event: str
    after_fault_s: float | None
    fault: str | None


@dataclass(frozen=True)
class ProcessReport:
    """What a run of module processes adds: how to reach it, what ran, how it ended."""

    robot: str
    endpoint: str
    pids: list[int | None]
    ready_seconds: float
    wall_seconds: float | None = None
    status: str = "converged"  # converged | timeout (consensus), done (physics)
    dropped_messages: int = 0
    detections: list[Detection] = field(default_factory=list)
    # per process fault: updates from it until agreement (ε < 5 %) again; 0 if it broke nothing
    reagreement_iterations: list[float] = field(default_factory=list)
    rephase_iterations: list[float] = field(default_factory=list)
    alive: list[int] = field(default_factory=list)
    cpus: dict[str, list[int]] | None = None  # amorph run --physics-cpu: where the physics and the modules ran


@dataclass(frozen=True)
class CrawlReport:
    """What a physics run adds: the crawl over ``cycles`` cycles after ``warmup_cycles``,
    along ``travel_direction`` (the agreed one, or the one most modules held)."""

    cycles: int
    warmup_cycles: int
    phases: str
    friction: float
    travel_direction: int | None
    displacement_m: float
    lateral_drift_m: float
    speed_pct_body_per_cycle: float
    efficiency: float
    speed_per_cycle_pct: list[float]
    speed_std_pct: float
    sim_seconds: float
    real_time_factor: float | None
    late_ticks: int
    body: dict
    arrived_s: float | None = None  # sim time every module first rested at the light
    light_distance_m: float | None = None  # nearest module centre to the light, at the end
    direction_history: list[dict] = field(default_factory=list)  # per control step, below
    topology_events: list[dict] = field(default_factory=list)  # connectors opened or latched: t, kind, modules
    parts: list[dict] = field(default_factory=list)  # the robots at the end, see parts_report
    merges: list[dict] = field(default_factory=list)  # per latching, see orchestrator.measure.merge_report
    travel_heading_deg: float | None = None  # the heading gait: the mean heading walked, which the speed is along
    fields: dict | None = None  # the heading gait's two phase fields, see fields_report
    turns: list[dict] = field(default_factory=list)  # the heading gait's turns and their cost, see turns_report
    stopped: str | None = None  # why the robot stood still at the end without resting (None: it did not)


_PARTS = {"processes": ProcessReport, "crawl": CrawlReport}


@dataclass(frozen=True)
class Summary:
    """The result of one run, whatever the engine. ``faults`` are those given (sensor
    faults at the start, process faults when carried out); ``direction_iterations`` the
    updates from the start until every module (of every live component) first held one
    direction; ``phase_t_min`` until ε(t)/ε(0) first fell below 5 % (§V-E), None if never.
    Both are counted from the start whatever faults came: a process fault moves neither
    once reached (what it cost is in :class:`ProcessReport`'s ``reagreement_iterations``
    and ``rephase_iterations``, 0 for a fault that broke nothing); ``phase_error_ratio``
    ε/ε(0) of the final phases; ``phase_rule`` and ``direction_rule`` the rules the modules
    ran."""

    engine: str
    mode: str
    shape: str
    seed: int
    alpha: float
    light: str
    outlier_margin: float
    faults: list[FaultRecord]
    modules: list[ModuleRecord]
    agreed: bool
    agreed_direction: int | None
    direction_iterations: int | None
    phase_t_min: int | None
    phase_error_ratio: float | None
    phase_rule: str = "paper"
    direction_rule: str = "paper"
    processes: ProcessReport | None = None
    crawl: CrawlReport | None = None

    def to_dict(self) -> dict:
        """The flat JSON object of ``summary.json``."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _PARTS}
        d["faults"] = [asdict(f) for f in self.faults]
        d["modules"] = [m.to_dict() for m in self.modules]
        for name in _PARTS:
            part = getattr(self, name)
            if part is not None:
                d.update(asdict(part))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Summary":
        own = {f.name for f in fields(cls)} - set(_PARTS)
        kw = {k: d[k] for k in own if k in d or k not in ("phase_rule", "direction_rule")}  # older files have no rules
        kw["faults"] = [FaultRecord(**f) for f in d["faults"]]
        kw["modules"] = [ModuleRecord.from_dict(m) for m in d["modules"]]
        for name, part in _PARTS.items():
            names = [f.name for f in fields(part)]
            if names[0] in d:  # a part is there when its first field is
                values = {k: d[k] for k in names if k in d}
                if part is ProcessReport:
                    values["detections"] = [Detection(**x) for x in values.get("detections", [])]
                kw[name] = part(**values)
        return cls(**kw)

    @classmethod
    def coerce(cls, summary: "Summary | dict") -> "Summary":
        return summary if isinstance(summary, Summary) else cls.from_dict(summary)

    @classmethod
    def load(cls, path: Path) -> "Summary":
        return cls.from_dict(json.loads(Path(path).read_text()))

    def write(self, path: Path) -> None:
        write_json(path, self.to_dict())

    @property
    def directions(self) -> list[int | None]:
        return [m.final.direction for m in self.modules]


def finite_or_none(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def module_records(shape: Shape, faulty: set[int], initial, final, alive=None) -> list[ModuleRecord]:
    """Records of every module of ``shape`` from its ``initial`` and ``final`` snapshots."""
    return [ModuleRecord(i, r, c, shape.faces(i), i in faulty, alive is None or i in alive,
                         initial[i], final[i], int(shape.turn[i])) for i, (r, c) in enumerate(shape.cells)]


def observed_summary(config, obs, judge, engine: str, processes: ProcessReport | None = None,
                     process_faults: list[FaultRecord] = ()) -> Summary:
    """The summary of a run whose state messages were observed (``obs``, an
    :class:`~orchestrator.supervision.judge.Observation`) and judged (``judge``);
    ``process_faults``: those carried out, in order."""
    shape = config.shape
    two = field_count(config.gait) > 1
    initial, final = [], []
    for i in range(shape.n):
        first, last = obs.first.get(i), obs.latest.get(i)
        if shape.turns:  # each module names directions in its own frame; the summary, the world's
            r = int(shape.turn[i])
            first = None if first is None else replace(first, direction=turn_face(first.direction, r))
            last = None if last is None else replace(last, heading=turn_face(last.heading, r))
        sensed = first is not None and first.sensed is not None
        initial.append(Snapshot((first.direction or None) if sensed else None,
                                finite_or_none(first.sensed) if first else None,
                                first.phase if first else None,
                                phase_y=first.phase_y if first and two else None))
        final.append(Snapshot((last.heading or None) if last else None,
                              last.confidence if last else None, last.phase if last else None,
                              last.seq if last else 0, phase_y=last.phase_y if last and two else None))
    alive = processes.alive if processes is not None else None
    modules = module_records(shape, config.faulty_modules, initial, final, alive)
    dirs = {m.final.direction for m in modules}
    agreed = len(dirs) == 1 and None not in dirs and judge.agree_iter is not None
    faults = [FaultRecord(f.spec()) for f in config.sensor_faults] + list(process_faults)
    return Summary(
        engine=engine, mode=config.mode, shape=shape.name, seed=config.seed,
        alpha=config.effective_alpha, light=config.light.describe(),
        outlier_margin=config.params.outlier_margin, faults=faults, modules=modules,
        agreed=agreed, agreed_direction=next(iter(dirs)) if agreed else None,
        direction_iterations=int(round(judge.direction_iterations)) if agreed else None,
        phase_t_min=int(round(judge.phase_t_min)) if judge.phase_t_min is not None else None,
        phase_error_ratio=judge.current_ratio(obs), phase_rule=config.phase_rule, direction_rule=config.direction,
        processes=processes)


def crawl_metrics(centroids, direction: int | None, cycles: int, warmup: int, body,
                  heading: float | None = None) -> dict:
    """Speed along ``direction`` (or along ``heading``, radians from east, the heading
    gait's) over the ``cycles`` cycles after ``warmup`` ones, from the centroid track
    (t, x, y) per tick (interpolated at cycle boundaries)."""
    c = np.asarray(centroids, float)
    T = body.cycle_seconds
    bounds = [(warmup + k) * T for k in range(cycles + 1)]
    pts = np.column_stack([np.interp(bounds, c[:, 0], c[:, 1]), np.interp(bounds, c[:, 0], c[:, 2])])
    if heading is not None:
        u = np.array([np.cos(heading), np.sin(heading)])
    elif direction in (1, 2, 3, 4):
        u = FACE_VECTORS[direction]
    else:  # no agreement: judge progress along the net motion
        net = pts[-1] - pts[0]
        u = net / max(np.linalg.norm(net), 1e-12)
    v = np.array([-u[1], u[0]])
    disp = pts[-1] - pts[0]
    along, lateral = float(disp @ u), float(abs(disp @ v))
    per_cycle = np.diff(pts, axis=0) @ u
    return {
        "displacement_m": along,
        "lateral_drift_m": lateral,
        "speed_pct_body_per_cycle": along / cycles / body.side * 100.0,
        "efficiency": along / cycles / body.max_extension,
        "speed_per_cycle_pct": [float(x / body.side * 100.0) for x in per_cycle],
        "speed_std_pct": float(np.std(per_cycle / body.side * 100.0)),
    }


def direction_history(steps) -> list[dict]:
    """Per control step (``steps`` as sim.json holds them): its sim time ``t``, the
    direction most modules walked (the lowest on a tie; 0 for none), the ``fraction`` that
    walked it, the fraction ``resting`` at the light, the light's distance from the
    nearest module centre as the step began (``light_distance_m``; None for a far light),
    and under the heading gait the mean bearing the modules walked toward (``heading_deg``,
    degrees from east; None where none had one) and the fraction that had none
    (``no_heading``)."""
    out = []
    for t, acts, far in steps:
        vals = list(acts.values())
        if not vals:
            continue
        dirs = [v[0] for v in vals]
        counts = np.bincount(dirs, minlength=5)
        d = int(np.argmax(counts))
        row = {"t": t, "direction": d, "fraction": round(counts[d] / len(dirs), 4),
               "resting": round(sum(v[1] for v in vals) / len(dirs), 4), "light_distance_m": far}
        if any(len(v) > 2 for v in vals):
            headings = [v[2] for v in vals if len(v) > 2 and v[2] is not None]
            mean = mean_angle(headings)
            row["heading_deg"] = None if mean is None else round(math.degrees(mean), 3)
            row["no_heading"] = round(1 - len(headings) / len(vals), 4)
        out.append(row)
    return out


#: A turn: the robot's heading moves by more than this (degrees) within one gait cycle.
TURN_DEGREES = 30.0
#: A turn's cost ends when a gait cycle walks this share of the steady speed along the new heading.
TURN_RECOVERED = 0.9


def turns_report(history: list[dict], centroids, cycle_seconds: float) -> list[dict]:
    """The heading gait's turns: where the mean heading (``history``) moves by more than
    :data:`TURN_DEGREES` within a gait cycle, from and to, and its cost: the seconds from the
    turn until a whole cycle, starting then, walks along the new heading at
    :data:`TURN_RECOVERED` of the steady speed (the speed along the old heading over the
    cycle before the turn; None if no cycle does by the end, or none came before)."""
    rows = [(h["t"], h["heading_deg"]) for h in history if h.get("heading_deg") is not None and h["resting"] < 1]
    c = np.asarray(centroids, float)
    if len(rows) < 2 or len(c) < 2:
        return []
    ts = np.array([r[0] for r in rows])
    hs = np.unwrap(np.radians([r[1] for r in rows]))
    T = cycle_seconds

    def at(t):
        return np.array([np.interp(t, c[:, 0], c[:, 1]), np.interp(t, c[:, 0], c[:, 2])])

    def speed(t0, h):  # along heading h over the cycle from t0
        return float((at(t0 + T) - at(t0)) @ np.array([np.cos(h), np.sin(h)])) / T

    out, k = [], 0
    while k < len(ts):
        later = np.flatnonzero((ts > ts[k]) & (ts <= ts[k] + T) & (np.abs(hs - hs[k]) > np.radians(TURN_DEGREES)))
        if not len(later):
            k += 1
            continue
        j = int(later[0])
        end = int(np.searchsorted(ts, ts[j] + T))  # where the new heading has held for a cycle
        new = float(np.median(hs[j:max(end, j + 1)]))
        t_turn = float(ts[j])
        steady = speed(t_turn - T, hs[k]) if t_turn - T >= c[0, 0] else None
        cost = None
        if steady is not None and steady > 0:
            for t0 in np.arange(t_turn, c[-1, 0] - T + 1e-9, T / 20):
                if speed(t0, new) >= TURN_RECOVERED * steady:
                    cost = round(float(t0 - t_turn), 3)
                    break
        out.append({"t": round(t_turn, 3), "from_deg": round(float(np.degrees(hs[k])) % 360, 2),
                    "to_deg": round(float(np.degrees(new)) % 360, 2),
                    "steady_m_per_s": None if steady is None else round(steady, 6), "cost_s": cost})
        k = max(end, j + 1)
    return out


def fields_report(fields: dict | None, every: int = 10) -> dict | None:
    """The heading gait's phase fields (``measure.field_errors``): ε/ε(0) of each at the
    end, the first time both were below 5 %, the largest either reached after that (through
    any turn), and the track of both ratios (every ``every``-th frame)."""
    from module_node.core.phase import TARGET_RATIO

    if fields is None:
        return None
    t, ratio = np.array(fields["t"]), np.array(fields["ratio"])
    both = np.flatnonzero((ratio < TARGET_RATIO).all(axis=1))
    first = int(both[0]) if len(both) else None
    return {"ratio_end": [round(float(x), 6) for x in ratio[-1]],
            "in_step_s": None if first is None else round(float(t[first]), 3),
            "max_ratio_after_in_step": None if first is None else [round(float(x), 6) for x in ratio[first:].max(axis=0)],
            "track": [[round(float(a), 3), *(round(float(x), 6) for x in r)] for a, r in zip(t[::every], ratio[::every])]}


def stopped_reason(history: list[dict]) -> str | None:
    """Why the robot stood still at the end without resting: under the heading gait, no
    module could tell the light's bearing (it reads alike on every face: too far, below the
    sensors' floor, or right over a module). None if it walked or rested."""
    if not history:
        return None
    last = history[-1]
    if last.get("no_heading") == 1.0 and last["resting"] < 1:
        return ("no bearing: every face reads the light alike, so it is too far to follow, or right "
                "over a module (docs/phototaxis.md says how far a light can be)")
    return None


def arrived_at(history: list[dict]) -> float | None:
    """When every module first rested at the light (None if never)."""
    return next((h["t"] for h in history if h["resting"] == 1.0), None)


def with_crawl(summary: Summary, cfg, sim: dict) -> Summary:
    """``summary`` of a physics run (``cfg`` a RunConfig) with the crawl measured on the
    physics' centroid track (``sim``, as ``sim.json`` holds it)."""
    direction = summary.agreed_direction
    if direction is None:
        held = [d for d in summary.directions if d]
        direction = max(set(held), key=held.count) if held else None
    body = cfg.body
    history = direction_history(sim["steps"])
    T = body.cycle_seconds
    walked = [h["heading_deg"] for h in history if h.get("heading_deg") is not None
              and cfg.warmup * T <= h["t"] < (cfg.warmup + cfg.cycles) * T]
    heading = mean_angle(np.radians(walked))
    final_faces = sim.get("faces")
    modules = summary.modules
    if final_faces is not None:  # whom each module touches at the end
        modules = [replace(m, faces=face_map(final_faces[m.id])) for m in modules]
    crawl = CrawlReport(
        cycles=cfg.cycles, warmup_cycles=cfg.warmup, phases=cfg.phases,
        friction=body.ground_friction, travel_direction=direction,
        travel_heading_deg=None if heading is None else round(float(np.degrees(heading)), 3),
        **crawl_metrics(sim["centroids"], direction, cfg.cycles, cfg.warmup, body, heading),
        sim_seconds=sim["sim_seconds"],
        real_time_factor=sim["sim_seconds"] / sim["wall_seconds"] if sim["wall_seconds"] > 0 else None,
        late_ticks=sim["late_ticks"], body=body.to_dict(), arrived_s=arrived_at(history),
        light_distance_m=sim["light_distance_m"], direction_history=history,
        topology_events=sim.get("topology_events", []),
        parts=parts_report(sim.get("parts", []), modules, cfg, body, sim["steps"], sim.get("robot_turns")),
        merges=sim.get("merges", []),
        fields=fields_report(sim.get("fields")), turns=turns_report(history, sim["centroids"], body.cycle_seconds),
        stopped=stopped_reason(history))
    return Summary(**{f.name: getattr(summary, f.name) for f in fields(summary)} | {"crawl": crawl, "modules": modules})


def parts_report(parts: list[dict], modules: list[ModuleRecord], cfg, body, steps=(), robot_turns=None) -> list[dict]:
    """Each robot at the end: its modules, the direction they all walk (None unless they
    agree), its speed over the measured cycles along it (% of a body length per cycle, from
    its centroid; under the heading gait along its modules' mean heading over those cycles,
    from ``steps`` as the record holds them) and its phase error ε/ε(0) over its own joints:
    the paper's gait, each module's offsets from the direction it walks at the end; the
    heading gait, the larger of its two fields' (each its own offsets; both in
    ``phase_error_ratio_fields``; ``robot_turns``: how far each module's robot frame is
    turned from the world's, as the record says, None: not at all)."""
    from module_node.core import phase_error

    nb = np.array([[-1 if j is None else j for _, j in sorted(m.faces.items())] for m in modules])
    gait = getattr(cfg, "gait", "paper")
    walking = [m.final.direction or 0 for m in modules]
    offsets = [world_field_offsets(gait, f, walking, 0 if robot_turns is None else robot_turns)
               for f in range(field_count(gait))]
    keys = ("phase", "phase_y")
    T = body.cycle_seconds

    def error(which: str, part: list[int], f: int) -> float:
        """ε of field ``f`` over the part's joints whose two ends both have a ``which`` phase."""
        phi = np.array([getattr(getattr(m, which), keys[f]) for m in modules], dtype=float)  # None: NaN
        known = ~np.isnan(phi)
        inside = np.isin(np.arange(len(modules)), part)
        on = (nb >= 0) & (known & inside)[:, None] & known[np.where(nb >= 0, nb, 0)]
        return float(phase_error(np.nan_to_num(phi), np.where(on, nb, -1), offsets[f]))

    def ratio(part: list[int], f: int, d) -> float | None:
        e0, e = error("initial", part, f), error("final", part, f)
        return (e / e0) if e0 > 0 else (0.0 if d is not None else None)

    out = []
    for p in parts:
        mine = p["modules"]
        dirs = {modules[i].final.direction for i in mine}
        d = next(iter(dirs)) if len(dirs) == 1 and None not in dirs else None
        heading = None
        if gait == "heading":
            walked = [v[2] for t, acts, _ in steps if cfg.warmup * T <= t < (cfg.warmup + cfg.cycles) * T
                      for m, v in acts.items() if int(m) in mine and len(v) > 2]  # JSON keys are text
            heading = mean_angle(walked)
        speed = None
        if (d is not None or heading is not None) and len(p["centroids"]) > 1:
            speed = crawl_metrics(p["centroids"], d, cfg.cycles, cfg.warmup, body, heading)["speed_pct_body_per_cycle"]
        ratios = [ratio(mine, f, d) for f in range(len(offsets))]
        report = {"modules": mine, "direction": d, "speed_pct_body_per_cycle": speed,
                  "phase_error_ratio": None if None in ratios else max(ratios)}
        if len(ratios) > 1:
            report["heading_deg"] = None if heading is None else round(float(np.degrees(heading)) % 360, 3)
            report["phase_error_ratio_fields"] = ratios
        out.append(report)
    return out
