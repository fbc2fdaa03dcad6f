"""The physics side of a run, one control step after another: what every module senses,
the clock that starts the step, the setpoints the modules answer with driven through the
step's ticks, and the record of it all.

Whoever carries the messages drives it — the bridge process over zenoh
(:mod:`sim_bridge.bridge`), the in-process engine over an in-memory bus — so both step
the physics the same way, tick for tick. It knows nothing of zenoh: it makes and takes
wire messages.

Per control step (``params.control_ticks`` ticks): :meth:`PhysicsTask.sense` (each
module's readings from its actual pose), :meth:`PhysicsTask.clock`, then
:meth:`PhysicsTask.step` with the latest setpoint message of each live module. A module
whose message for this step is missing keeps its last setpoints (a late step); a dead
module drives nothing, and its body stays in the world as passive weight.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from module_node.core import desired_offsets, phase_error
from module_node.core.compass import direction_name
from module_node.core.phase import TARGET_RATIO
from module_node.sensing import Light, LightPath, face_readings
from module_node.shapes import components, topology
from module_node.wire.messages import ActMsg, ClockMsg, FacesMsg, SenseMsg, SimStatusMsg
from sim_bridge.params import BodyParams
from sim_bridge.world import World


class PhysicsTask:
    """Steps ``world`` (already settled) in control steps from tick 0, lit by ``light`` (a
    fixed one, or a :class:`~module_node.sensing.LightPath` on the sim clock); records a
    frame and the trajectory's rows every ``record_every`` ticks."""

    def __init__(self, world: World, light: Light | LightPath, params: BodyParams, record_every: int = 10,
                 events=()):
        self.world, self.light, self.P, self.record_every = world, light, params, record_every
        self.pending = sorted(events, key=lambda e: e.at)  # topology events still to come
        self.topology_events: list[dict] = []  # those carried out: t, kind, modules
        self._changed: set[int] = set()  # modules whose faces changed since last asked
        self.merges: list[dict] = []  # per latching: its joints and their phase error per step
        self.n = world.shape.n
        self.t0 = world.t  # sim time of tick 0
        self.tick = 0  # the next tick to simulate
        self.late = 0  # steps at which some live module's setpoints had not come in
        self.last_sp = np.zeros((self.n, 8))
        self.phase = np.zeros(self.n)
        self.direction = np.zeros(self.n, dtype=np.int64)
        self._xy: np.ndarray | None = None
        self.centroids = [(0.0, *world.centroid(self.node_xy()))]  # after every tick
        self._frames: dict[str, list] = {"t": [], "outlines": [], "faces": [], "phase": [], "direction": [],
                                         "light_xy": []}
        self._rows: list[tuple] = []
        self.steps: list[tuple] = []  # per control step: (t, each module's (direction, resting), light distance)

    @property
    def time(self) -> float:
        """Sim seconds since tick 0."""
        return self.world.t - self.t0

    def node_xy(self) -> np.ndarray:
        """Node positions, read once per tick (sensing, recording and the centroid use them)."""
        if self._xy is None:
            self._xy = self.world.node_xy()
        return self._xy

    # ---- what the modules are told ----------------------------------------------------
    def faces(self, module: int) -> bytes:
        """What module ``module`` touches now (a detached neighbour no longer)."""
        return FacesMsg(module, tuple(int(f) for f in self.world.neighbours()[module])).to_wire()

    def _topology(self) -> None:
        """Carry out the events that have fallen due (before the tick at :attr:`time`)."""
        while self.pending and self.pending[0].at <= self.time + 1e-9:
            e = self.pending.pop(0)
            self.world.detach(*e.modules)
            self.topology_events.append({"t": round(self.time, 6), "kind": e.kind, "modules": list(e.modules)})
            self._changed.update(e.modules)

    def _latch(self) -> None:
        """Close the connectors of parts that meet face to face now (the physical event; what
        to make of a new neighbour is the modules' business)."""
        found = self.world.latchable(self.node_xy())
        if not found:
            return
        t = round(self.time, 6)
        for a, sa, b, sb in found:
            self.world.attach(a, sa, b, sb)
            (a, sa), (b, sb) = sorted([(a, sa), (b, sb)])
            self.topology_events.append({"t": t, "kind": "attach", "modules": [a, b],
                                         "faces": [direction_name(sa + 1), direction_name(sb + 1)]})
            self._changed.update((a, b))
        merge = {"t": t, "joints": [list(j) for j in found], "errors": []}
        self.merges.append(merge)
        self._joint_error(merge)  # as they latch: the phases of the step before anyone knew

    def _joint_error(self, merge: dict) -> None:
        """A merge's ε over its new joints now (the core's, each module's offsets from its
        own direction), from the phases the modules last sent."""
        joints = topology(np.full((self.n, 4), -1), (), merge["joints"])
        e = phase_error(self.phase, joints, desired_offsets(self.direction))
        merge["errors"].append(round(float(e), 6))

    def merge_report(self) -> list[dict]:
        """Per latching: when, its joints, the control steps (one consensus round each) until
        ε over the new joints fell below 5 % of its value when they latched, and the offset
        error across each joint at the end (wrapped to ±π, radians)."""
        out = []
        for m in self.merges:
            e = m["errors"]
            hit = next((k for k, x in enumerate(e) if e[0] <= 0 or x / e[0] < TARGET_RATIO), None)
            wrapped = []
            for a, sa, b, sb in m["joints"]:
                d = self.phase[b] - self.phase[a] - desired_offsets(int(self.direction[a]))[0, sa]
                wrapped.append(round(float(abs((d + np.pi) % (2 * np.pi) - np.pi)), 6))
            out.append({"t": m["t"], "modules": sorted({x for a, _, b, _ in m["joints"] for x in (a, b)}),
                        "joints": [[a, b] for a, _, b, _ in m["joints"]], "rounds_to_coordinate": hit,
                        "offset_error_rad": wrapped, "joint_error": e})
        return out

    def sense(self, clock: bytes | None = None) -> list[bytes]:
        """Every module's per-face readings from its actual faces, marked for the control step
        of ``clock`` (the clock message they go out with; None: no step), with the faces of a
        module whose faces changed since it was last told."""
        centres, normals = self.world.faces(self.node_xy())
        readings = np.clip(face_readings(self.light.at(self.time), centres, normals), 0.0, 1.0)
        tick = -1 if clock is None else ClockMsg.from_wire(clock).tick
        changed, self._changed = self._changed, set()
        nb = self.world.neighbours()
        return [SenseMsg(i, tuple(float(x) for x in readings[i]), tick,
                         tuple(int(f) for f in nb[i]) if i in changed else None).to_wire()
                for i in range(self.n)]

    def status(self, ticks: int, done: bool) -> SimStatusMsg:
        """Where the physics is, for observers (with every connector latched so far)."""
        x, y = self.world.centroid(self.node_xy())
        return SimStatusMsg(self.tick, ticks, self.time, float(x), float(y), self.late, done,
                            tuple(v for latch in self.world.latches for v in latch))

    def step_ticks(self, total: int) -> int:
        """Ticks in the control step that starts now, of a run of ``total`` ticks."""
        return min(self.P.control_ticks, total - self.tick)

    def clock(self, total: int) -> bytes:
        """The clock message that starts the control step at :attr:`tick`."""
        return ClockMsg(self.tick, round(self.time, 9), self.step_ticks(total), self.P.tick).to_wire()

    def ahead(self, total: int) -> bytes | None:
        """Pipelined: the clock message of the control step after the one at :attr:`tick`
        (None if that one ends the run). Sent before this step is simulated, with the
        sensors read now."""
        k = self.tick + self.step_ticks(total)
        if k >= total:
            return None
        n = min(self.P.control_ticks, total - k)
        return ClockMsg(k, round(self.time + self.step_ticks(total) * self.P.tick, 9), n,
                        self.P.tick).to_wire()

    def asks(self, total: int) -> tuple[bytes | None, bytes | None]:
        """The clock messages around the control step at :attr:`tick`, each sent with the
        sensors read now: (one whose answers this step waits for, one sent once they are in
        and before the step is simulated). Lockstep: (this step's, None). Pipelined: at tick
        0 (this step's, the next one's); after that (None, the next one's), since the
        modules answered this step during the last one."""
        if not self.P.pipelined:
            return self.clock(total), None
        return (self.clock(total) if self.tick == 0 else None), self.ahead(total)

    # ---- the step ---------------------------------------------------------------------
    def step(self, acts: dict[int, ActMsg], live: set[int], total: int) -> None:
        """Simulate the control step at :attr:`tick` with the latest setpoint message of each
        module in ``acts``; only ``live`` modules drive their actuators. Counts the step late
        when a live module's message is not for this step."""
        k, n_k = self.tick, self.step_ticks(total)
        fresh = {m: a for m, a in acts.items() if m in live and a.tick == k}
        if any(m not in fresh for m in live):
            self.late += 1
        active = np.zeros(self.n, bool)
        for m, a in acts.items():
            if m in live:
                self.phase[m], self.direction[m], active[m] = a.phase, a.direction, True
        self.steps.append((round(self.time, 6), {m: (a.direction, a.resting) for m, a in fresh.items()},
                           self.light_distance()))
        for merge in self.merges:  # one more round since each latched
            self._joint_error(merge)
        for i in range(n_k):
            if self.tick % self.record_every == 0:
                self.record()
            self._topology()
            if i == 0:
                self._latch()
            for m, a in fresh.items():  # a late module's last setpoints stay in last_sp
                if i < a.ticks:
                    self.last_sp[m] = a.at(i)
            self.world.set_setpoints(self.last_sp, active)
            self.world.step(self.P.steps_per_tick)
            self._xy = None
            self.centroids.append((self.time, *self.world.centroid(self.node_xy())))
            self.tick += 1

    def record(self) -> None:
        """A frame (for pictures) and the trajectory's rows, now."""
        xy, t = self.node_xy(), self.time
        light = self.light.at(t)
        light_xy = (np.nan, np.nan) if light.direction else (light.x, light.y)  # a far light has no place
        for key, value in (("t", t), ("outlines", self.world.module_outlines(xy)),
                           ("faces", self.world.neighbours()), ("phase", self.phase.copy()),
                           ("direction", self.direction.copy()), ("light_xy", light_xy)):
            self._frames[key].append(value)
        for m, (x, y, yaw) in enumerate(self.world.module_poses(xy)):
            self._rows.append((round(t, 6), m, x, y, yaw))

    # ---- the record -------------------------------------------------------------------
    def light_distance(self) -> float | None:
        """Metres from the light (where it is now) to the nearest module centre; None for a
        far light."""
        light = self.light.at(self.time)
        if light.direction:
            return None
        centres = self.world.module_poses(self.node_xy())[:, :2]
        return float(np.min(np.linalg.norm(centres - np.array([light.x, light.y]) * self.P.side, axis=1)))

    def results(self, **extra) -> dict:
        """What ``sim.json`` holds: counts, timing (``extra``), the centroid after every tick,
        and per control step when it began, for each module that answered it the direction
        it walked (or rested on) and whether it rested, and how far the light was."""
        P = self.P
        return {"ticks": self.tick, "tick": P.tick, "sim_seconds": self.time, **extra,
                "late_ticks": self.late, "cycle_seconds": P.cycle_seconds,
                "max_extension": P.max_extension, "side": P.side, "params": P.to_dict(),
                "light_distance_m": self.light_distance(),
                "topology_events": self.topology_events,
                "faces": self.world.neighbours().tolist(),
                "parts": self.part_tracks(),
                "merges": self.merge_report(),
                "centroids": [[round(float(v), 7) for v in c] for c in self.centroids],
                "steps": [[t, {str(m): [int(d), bool(r)] for m, (d, r) in acts.items()},
                           None if far is None else round(far, 6)] for t, acts, far in self.steps]}

    def part_tracks(self) -> list[dict]:
        """The robots at the end (modules joined by closed connectors), each with its
        centroid (t, x, y) at every recorded frame."""
        parts = components(self.world.neighbours(), set(range(self.n)))
        rows: dict[float, list] = {}
        for t, m, x, y, _ in self._rows:
            rows.setdefault(t, []).append((m, x, y))
        out = []
        for comp in parts:
            mine = set(comp)
            track = [[t, float(np.mean([x for m, x, _ in r if m in mine])),
                      float(np.mean([y for m, _, y in r if m in mine]))] for t, r in sorted(rows.items())]
            out.append({"modules": comp, "centroids": [[round(v, 7) for v in c] for c in track]})
        return out

    def write(self, out: Path, **extra) -> dict:
        """Record a last frame and write ``trajectory.csv``, ``frames.npz`` and ``sim.json``
        into ``out`` (each whole or not at all); returns the ``sim.json`` contents."""
        self.record()
        out.mkdir(parents=True, exist_ok=True)
        tmp = out / ".trajectory.csv.tmp"
        with open(tmp, "w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(["t", "module", "x", "y", "yaw"])
            wr.writerows((f"{t:.6f}", m, f"{x:.7f}", f"{y:.7f}", f"{yaw:.7f}") for t, m, x, y, yaw in self._rows)
        tmp.replace(out / "trajectory.csv")
        f = self._frames
        tmp = out / ".frames.tmp.npz"
        np.savez_compressed(tmp, t=np.array(f["t"]), outlines=np.array(f["outlines"]), faces=np.array(f["faces"]),
                            phase=np.array(f["phase"]), direction=np.array(f["direction"]),
                            light_xy=np.array(f["light_xy"], float),
                            side=self.P.side)
        tmp.replace(out / "frames.npz")
        sim = self.results(**extra)
        tmp = out / ".sim.json.tmp"
        tmp.write_text(json.dumps(sim, indent=1))
        tmp.replace(out / "sim.json")
        return sim
