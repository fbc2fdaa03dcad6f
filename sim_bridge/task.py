"""The physics side of a run, one control step after another: what every module senses,
the clock that starts the step, the setpoints the modules answer with driven through the
step's ticks, and the record of it all.

:meth:`PhysicsTask.run` is the one control-step loop. Whoever carries the messages hands
it a :class:`Carrier` — the bridge process over zenoh (:mod:`sim_bridge.bridge`), the
in-process engine over an in-memory bus — so both step the physics the same way, tick for
tick, under one :class:`LoopSettings`. It knows nothing of zenoh: it makes and takes wire
messages.

Per control step (``params.control_ticks`` ticks): :meth:`PhysicsTask.sense` (each
module's readings from its actual pose) and the clock go to the modules, the loop waits
(lockstep) until every live module has answered the step or ``deadline`` has passed, then
:meth:`PhysicsTask.step` runs it with the latest setpoint message of each live module. A
module whose message for this step is missing keeps its last setpoints (a late step); a
dead module drives nothing, and its body stays in the world as passive weight.

What it keeps is the raw record (:meth:`PhysicsTask.account`, :meth:`PhysicsTask.frames`,
:attr:`PhysicsTask.rows`); :mod:`sim_bridge.record` writes and reads it, and the
orchestrator measures it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from module_node.core.compass import direction_name
from module_node.core.frames import bearing_from, faces_told, own_rows, turn_face, world_actuators
from module_node.sensing import Light, LightPath, face_readings
from module_node.wire.messages import ActMsg, ClockMsg, FacesMsg, SenseMsg, SimStatusMsg
from sim_bridge.params import BodyParams

if TYPE_CHECKING:  # the task is handed its world; importing this module starts no physics
    from sim_bridge.world import World


@dataclass(frozen=True)
class LoopSettings:
    """How the control-step loop runs, whichever carrier it runs over."""

    settle: float = 0.5  # seconds of physics before tick 0 (the robot comes to rest)
    deadline: float = 2.0  # wall seconds a step waits for every live module's setpoints
    record_every: int = 10  # ticks between recorded frames and trajectory rows

    def __post_init__(self):
        if not self.settle >= 0:
            raise ValueError(f"settle must be ≥ 0 seconds, got {self.settle!r}")
        if not self.deadline > 0:
            raise ValueError(f"deadline must be > 0 seconds, got {self.deadline!r}")
        if isinstance(self.record_every, bool) or not isinstance(self.record_every, int) or self.record_every < 1:
            raise ValueError(f"record_every must be a whole number of ticks ≥ 1, got {self.record_every!r}")


class Carrier(Protocol):
    """What carries the loop's messages to the modules and their setpoints back."""

    acts: dict[int, ActMsg]  # the latest setpoint message of each module

    def live(self) -> set[int]:
        """The modules that drive their actuators now (whose answers a step waits for)."""

    def tell(self, senses: list[bytes], clock: bytes, first: bool) -> None:
        """Hand every module its readings, then ``clock``, the step they are for
        (``first``: the run's first step)."""

    def wait(self, timeout: float) -> bool:
        """Take in what has come, waiting up to ``timeout`` seconds for more; False when
        nothing more can come (all was delivered as it was told)."""

    def stepped(self) -> None:
        """A control step has been simulated."""


class PhysicsTask:
    """Settles ``world`` for ``settings.settle`` seconds, then steps it in control steps
    from tick 0, lit by ``light`` (a fixed one, or a :class:`~module_node.sensing.LightPath`
    on the sim clock); records a frame and the trajectory's rows every
    ``settings.record_every`` ticks."""

    def __init__(self, world: World, light: Light | LightPath, params: BodyParams,
                 settings: LoopSettings = LoopSettings(), events=()):
        self.world, self.light, self.P, self.settings = world, light, params, settings
        world.step(int(round(settings.settle / params.dt)))
        self.pending = sorted(events, key=lambda e: e.at)  # topology events still to come
        self.topology_events: list[dict] = []  # those carried out: t, kind, modules
        self._changed: set[int] = set()  # modules whose faces changed since last asked
        self.merges: list[dict] = []  # per latching: its joints, and its modules' phases per step
        self.n = world.shape.n
        # Each module's turn: it reads, names and drives its own faces; the task turns what
        # crosses between it and the world (readings, faces, setpoints, what is recorded).
        self.turn = world.shape.turn
        self._actuators = world_actuators(self.turn)  # (N, 8): the world's actuator of each own one
        self.t0 = world.t  # sim time of tick 0
        self.tick = 0  # the next tick to simulate
        self.late = 0  # steps at which some live module's setpoints had not come in
        self.last_sp = np.zeros((self.n, 8))
        self.phase = np.zeros(self.n)
        self.phase_y = np.full(self.n, np.nan)  # the heading gait's φy (NaN: none sent)
        self.heading = np.full(self.n, np.nan)  # the bearing each walks toward (NaN: none)
        self.direction = np.zeros(self.n, dtype=np.int64)
        # the heading gait: how far each module's robot frame (its fields' x and y) is turned from the world's
        self.robot_turn = np.zeros(self.n, dtype=np.int64)
        self._xy: np.ndarray | None = None
        self.centroids = [(0.0, *world.centroid(self.node_xy()))]  # after every tick
        self._frames: dict[str, list] = {"t": [], "outlines": [], "faces": [], "phase": [], "phase_y": [],
                                         "heading": [], "direction": [], "robot_turn": [], "light_xy": []}
        self.rows: list[tuple] = []  # the trajectory: (t, module, x, y, yaw) per recorded frame
        self.steps: list[tuple] = []  # per control step: (t, each module's (direction, resting, heading), light distance)

    @property
    def time(self) -> float:
        """Sim seconds since tick 0."""
        return self.world.t - self.t0

    def node_xy(self) -> np.ndarray:
        """Node positions, read once per tick (sensing, recording and the centroid use them)."""
        if self._xy is None:
            self._xy = self.world.node_xy()
        return self._xy

    # ---- the loop -----------------------------------------------------------------------
    def run(self, carrier: Carrier, total: int, stop=None) -> dict:
        """Simulate control steps over ``carrier`` until tick ``total`` (or until ``stop``,
        an event, is set). Lockstep: a step is simulated once every live module's setpoints
        for it are in, or after ``settings.deadline`` wall seconds with the last ones.
        Records a last frame at the end. Returns the wall seconds it took and those it spent
        waiting for setpoints."""
        wall0, waited = time.monotonic(), 0.0
        while self.tick < total and not (stop is not None and stop.is_set()):
            k = self.tick
            now_clock, ahead = self.asks(total)
            if now_clock is not None:
                carrier.tell(self.sense(now_clock), now_clock, k == 0)
            t_wait = time.monotonic()
            self._gather(carrier, k, t_wait + self.settings.deadline)
            waited += time.monotonic() - t_wait
            acts = dict(carrier.acts)  # this step's; pipelined, the modules answer the next one meanwhile
            if ahead is not None:
                carrier.tell(self.sense(ahead), ahead, False)
            self.step(acts, carrier.live(), total)  # faces that change go with the next readings
            carrier.stepped()
        self.record()  # the last frame
        return {"wall_seconds": time.monotonic() - wall0, "wait_seconds": waited}

    @staticmethod
    def _gather(carrier: Carrier, k: int, deadline: float) -> None:
        """Take in setpoints until every live module has answered step ``k`` or later, the
        deadline has passed, or nothing more can come (the step then counts late)."""
        while True:
            more = carrier.wait(0.0)
            if all(m in carrier.acts and carrier.acts[m].tick >= k for m in carrier.live()):
                return
            if not more or time.monotonic() > deadline:
                return
            carrier.wait(min(0.01, max(0.0, deadline - time.monotonic())))

    # ---- what the modules are told ----------------------------------------------------
    def _told(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Every module's neighbour on each of its own faces now, and (turned robots only)
        by which of its own faces each touches."""
        nb = self.world.neighbours()
        if not self.world.shape.turns:
            return nb, None
        return faces_told(nb, self.turn)

    def faces(self, module: int) -> bytes:
        """What module ``module`` touches now (a detached neighbour no longer)."""
        nb, touching = self._told()
        return FacesMsg(module, tuple(int(f) for f in nb[module]),
                        None if touching is None else tuple(int(f) for f in touching[module])).to_wire()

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
        merge = {"t": t, "joints": [list(j) for j in found],
                 "modules": sorted({x for a, _, b, _ in found for x in (a, b)}), "phase": [], "direction": [],
                 "phase_y": [], "robot_turn": []}
        self.merges.append(merge)
        self._held(merge)  # as they latch: the phases of the step before anyone knew

    def _held(self, merge: dict) -> None:
        """A merge's modules' phases and directions now, as they last sent them (φy: None
        unless the module walks the heading gait)."""
        merge["phase"].append([float(self.phase[m]) for m in merge["modules"]])
        merge["phase_y"].append([float(self.phase_y[m]) if np.isfinite(self.phase_y[m]) else None
                                 for m in merge["modules"]])
        merge["robot_turn"].append([int(self.robot_turn[m]) for m in merge["modules"]])
        merge["direction"].append([int(self.direction[m]) for m in merge["modules"]])

    def sense(self, clock: bytes | None = None) -> list[bytes]:
        """Every module's per-face readings from its actual faces, marked for the control step
        of ``clock`` (the clock message they go out with; None: no step), with the faces of a
        module whose faces changed since it was last told."""
        centres, normals = self.world.faces(self.node_xy())
        readings = np.clip(face_readings(self.light.at(self.time), centres, normals), 0.0, 1.0)
        readings = own_rows(readings, self.turn)  # each module reads its own faces
        tick = -1 if clock is None else ClockMsg.from_wire(clock).tick
        changed, self._changed = self._changed, set()
        nb, touching = self._told() if changed else (None, None)
        return [SenseMsg(i, tuple(float(x) for x in readings[i]), tick,
                         tuple(int(f) for f in nb[i]) if i in changed else None,
                         tuple(int(f) for f in touching[i]) if i in changed and touching is not None else None
                         ).to_wire()
                for i in range(self.n)]

    def _world_way(self, m: int, act: ActMsg) -> tuple[int, float | None]:
        """The direction and heading module ``m`` walks (its own frame) in the world's."""
        r = int(self.turn[m])
        if not r:
            return act.direction, act.heading
        heading = None if act.heading is None else float(bearing_from(act.heading, r))
        return turn_face(act.direction, r), heading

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
        world = {m: self._world_way(m, a) for m, a in acts.items()}  # (direction, heading) in the world
        for m, a in acts.items():
            if m in live:
                (self.direction[m], heading), self.phase[m], active[m] = world[m], a.phase, True
                self.phase_y[m] = np.nan if a.phase_y is None else a.phase_y
                self.heading[m] = np.nan if heading is None else heading
                self.robot_turn[m] = (self.turn[m] - (a.frame or 0)) % 4
        self.steps.append((round(self.time, 6), {m: (world[m][0], a.resting, world[m][1]) for m, a in fresh.items()},
                           self.light_distance()))
        for merge in self.merges:  # one more round since each latched
            self._held(merge)
        for i in range(n_k):
            if self.tick % self.settings.record_every == 0:
                self.record()
            self._topology()
            if i == 0:
                self._latch()
            for m, a in fresh.items():  # a late module's last setpoints stay in last_sp
                if i < a.ticks:
                    self.last_sp[m, self._actuators[m]] = a.at(i)  # its own actuators, in the world's order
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
                           ("phase_y", self.phase_y.copy()), ("heading", self.heading.copy()),
                           ("direction", self.direction.copy()), ("robot_turn", self.robot_turn.copy()),
                           ("light_xy", light_xy)):
            self._frames[key].append(value)
        poses = self.world.module_poses(xy)
        poses[:, 2] = bearing_from(poses[:, 2], self.turn)  # the way its own east points (a turned module's is turned)
        for m, (x, y, yaw) in enumerate(poses):
            self.rows.append((round(t, 6), m, x, y, yaw))

    # ---- the record -------------------------------------------------------------------
    def light_distance(self) -> float | None:
        """Metres from the light (where it is now) to the nearest module centre; None for a
        far light."""
        light = self.light.at(self.time)
        if light.direction:
            return None
        centres = self.world.module_poses(self.node_xy())[:, :2]
        return float(np.min(np.linalg.norm(centres - np.array([light.x, light.y]) * self.P.side, axis=1)))

    def frames(self) -> dict[str, np.ndarray]:
        """What ``frames.npz`` holds: per recorded frame its time, each module's corners
        (``outlines``), ``faces``, ``phase``, ``phase_y`` and ``heading`` (NaN unless the
        heading gait) and ``direction``, ``robot_turn`` (the heading gait: how far each
        module's robot frame is turned from the world's), where the light was
        (``light_xy``), the module ``side`` and each module's ``turn`` (quarter turns clockwise
        of its own north from the world's). Directions and headings are the world's."""
        f = self._frames
        return {"t": np.array(f["t"]), "outlines": np.array(f["outlines"]), "faces": np.array(f["faces"]),
                "turn": np.asarray(self.turn, np.int64),
                "phase": np.array(f["phase"]), "phase_y": np.array(f["phase_y"]), "heading": np.array(f["heading"]),
                "direction": np.array(f["direction"]), "robot_turn": np.array(f["robot_turn"]),
                "light_xy": np.array(f["light_xy"], float), "side": np.float64(self.P.side)}

    def account(self, **extra) -> dict:
        """What ``sim.json`` holds: counts, timing (``extra``), the centroid after every tick,
        per control step when it began, for each module that answered it the direction it
        walked (or rested on), whether it rested and the bearing it walked toward (None: none),
        and how far the light was; the topology
        events, the faces at the end, and per latching its joints and its modules' phases
        and directions at every step from it on."""
        P = self.P
        return {"ticks": self.tick, "tick": P.tick, "sim_seconds": self.time, **extra,
                "late_ticks": self.late, "cycle_seconds": P.cycle_seconds,
                "max_extension": P.max_extension, "side": P.side, "params": P.to_dict(),
                "light_distance_m": self.light_distance(),
                "topology_events": self.topology_events,
                "faces": self.world.neighbours().tolist(),
                "merges": self.merges,
                "centroids": [[round(float(v), 7) for v in c] for c in self.centroids],
                "steps": [[t, {str(m): [int(d), bool(r), None if h is None else round(float(h), 6)]
                               for m, (d, r, h) in acts.items()},
                           None if far is None else round(far, 6)] for t, acts, far in self.steps]}
