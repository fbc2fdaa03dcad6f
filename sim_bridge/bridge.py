"""The bridge process: PyBullet owns the physics; modules speak to it only over zenoh.

It tells each module what it touches (faces) and what its sensors read (from the module's
actual pose, light in the world), ticks the clock, and drives the actuators with the
setpoints the modules publish. It does this once per *control step* of
``params.control_ticks`` ticks: the sensors, the clock and one setpoint message per module
(with setpoints for each tick of the step) go over the wire once per step, and the actuators
take each tick's setpoints as the physics reaches it. **Lockstep**: a step is simulated once
every live module's setpoints for it are in; after ``deadline`` seconds the last setpoints
are used and the step is counted late. So results do not depend on how fast the machine
is. A module whose liveliness token is gone gives no setpoints: its body stays in the
world as passive weight, its actuators holding where they are.

Outputs (in ``out``): ``trajectory.csv`` (t, module, x, y, yaw), ``frames.npz`` (node
positions, phases and directions over time, for pictures), ``sim.json`` (centroid at each
cycle, counts, timing).
"""
from __future__ import annotations

import csv
import json
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from module_node.sensing import Light, face_readings
from module_node.service import drain
from module_node.shapes import Shape
from module_node.transport import ZenohOptions, open_session
from module_node.wire.keys import Keys, parse_key
from module_node.wire.messages import (
    ActMsg, ClockMsg, FacesMsg, SenseMsg, SimControlMsg, SimStatusMsg, WireError,
)
from sim_bridge.params import BodyParams
from sim_bridge.world import World, connect, disconnect

BRIDGE = "bridge"


@dataclass(frozen=True)
class BridgeConfig:
    robot: str
    shape: Shape
    zenoh: ZenohOptions
    light: Light
    params: BodyParams = field(default_factory=BodyParams)
    out: Path = Path(".")
    deadline: float = 2.0  # seconds to wait for a tick's setpoints before using the last
    record_every: int = 10  # ticks between recorded frames
    settle: float = 0.5  # seconds of physics before the first tick (the robot comes to rest)
    gui: bool = False


def _rel(reliable=True):
    return zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT


class Bridge:
    def __init__(self, cfg: BridgeConfig, session: zenoh.Session, world: World):
        self.cfg, self.session, self.world = cfg, session, world
        self.keys = Keys(cfg.robot)
        self.n = cfg.shape.n
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.acts: dict[int, ActMsg] = {}
        self.alive: set[int] = set()
        self.dropped = 0
        self.late = 0
        self.run_ticks: int | None = None
        self.last_sp = np.zeros((self.n, 8))
        self.phase = np.zeros(self.n)
        self.direction = np.zeros(self.n, dtype=np.int64)
        self._xy: np.ndarray | None = None  # node positions since the last step
        self.t0 = world.t  # sim time of tick 0 (after the settling)
        self._faces_due: set[int] = set()  # modules (re)started since their faces were sent

    def node_xy(self) -> np.ndarray:
        """Node positions, read from PyBullet once per step (sensing, recording and status
        all use them)."""
        if self._xy is None:
            self._xy = self.world.node_xy()
        return self._xy

    def step(self, steps: int) -> None:
        self.world.step(steps)
        self._xy = None

    def declare(self) -> None:
        k, s = self.keys, self.session
        inbox = self.inbox
        self._decls = [
            s.declare_subscriber(k.all_acts(), lambda smp: inbox.put(("act", smp.payload.to_bytes()))),
            s.declare_subscriber(k.sim_control(), lambda smp: inbox.put(("ctl", smp.payload.to_bytes()))),
            s.liveliness().declare_subscriber(k.all_alive(), self._on_alive, history=True),
        ]
        self.pub_clock = s.declare_publisher(k.clock(), reliability=_rel(),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.pub_status = s.declare_publisher(k.sim_status(), reliability=_rel())
        self.pub_sense = [s.declare_publisher(k.sense(i), reliability=_rel(),
                                              congestion_control=zenoh.CongestionControl.BLOCK)
                          for i in range(self.n)]
        self.pub_faces = [s.declare_publisher(k.faces(i), reliability=_rel()) for i in range(self.n)]
        self.token = s.liveliness().declare_token(k.alive(BRIDGE))

    def _on_alive(self, sample) -> None:
        try:
            p = parse_key(str(sample.key_expr))
        except ValueError:
            return
        if p.module is not None:
            self.inbox.put(("alive", (p.module, sample.kind == zenoh.SampleKind.PUT)))

    # ---- inputs -------------------------------------------------------------------------
    def _drain(self, timeout: float) -> None:
        for kind, payload in drain(self.inbox, timeout):
            if kind == "alive":
                m, up = payload
                (self.alive.add if up else self.alive.discard)(m)
                if up:
                    self._faces_due.add(m)  # a restarted module knows nothing yet
                continue
            try:
                if kind == "act":
                    a = ActMsg.from_wire(payload)
                    if a.module >= self.n:
                        raise WireError(f"act from unknown module {a.module}")
                    self.acts[a.module] = a
                elif kind == "ctl":
                    self.run_ticks = SimControlMsg.from_wire(payload).ticks
            except WireError:
                self.dropped += 1

    # ---- outputs ------------------------------------------------------------------------
    def publish_world(self, faces: bool) -> None:
        """Every module's sensor readings from its actual faces (and, if asked, its faces)."""
        centres, normals = self.world.faces(self.node_xy())
        readings = face_readings(self.cfg.light, centres, normals)
        due, self._faces_due = self._faces_due, set()
        for i in range(self.n):
            if faces or i in due:
                self.pub_faces[i].put(FacesMsg(i, tuple(int(f) for f in self.cfg.shape.neighbours[i])).to_wire())
            self.pub_sense[i].put(SenseMsg(i, tuple(float(np.clip(x, 0.0, 1.0)) for x in readings[i])).to_wire())

    def _status(self, tick: int, ticks: int, done: bool) -> None:
        x, y = self.world.centroid(self.node_xy())
        self.pub_status.put(SimStatusMsg(tick, ticks, self.world.t - self.t0, float(x), float(y), self.late, done).to_wire())

    # ---- the run ------------------------------------------------------------------------
    def wait_for_start(self, stop: threading.Event) -> bool:
        """Tell modules their faces and readings until the orchestrator says run."""
        last = 0.0
        while not stop.is_set() and self.run_ticks is None:
            if time.monotonic() - last > 0.5:
                self.publish_world(faces=True)
                self._status(0, 0, False)
                last = time.monotonic()
            self._drain(0.05)
        return self.run_ticks is not None

    def run(self, ticks: int, stop: threading.Event) -> dict:
        P, w = self.cfg.params, self.world
        t0 = self.t0
        record, frames_t, frames_xy, frames_phase, frames_dir = [], [], [], [], []
        centroids = [(0.0, *w.centroid(self.node_xy()))]  # after every tick: speed is measured on this
        wall0 = time.monotonic()
        wait_s = 0.0

        def keep() -> None:  # a frame, and the trajectory's rows, now
            xy = self.node_xy()
            frames_t.append(w.t - t0)
            frames_xy.append(xy)
            frames_phase.append(self.phase.copy())
            frames_dir.append(self.direction.copy())
            for m, (x, y, yaw) in enumerate(w.module_poses(xy)):
                record.append((round(w.t - t0, 6), m, x, y, yaw))

        k = 0
        while k < ticks and not stop.is_set():
            n_k = min(P.control_ticks, ticks - k)  # one control step: ticks k … k + n_k − 1
            self.publish_world(faces=k == 0)
            self.pub_clock.put(ClockMsg(k, round(w.t - t0, 9), n_k, P.tick).to_wire())
            deadline = time.monotonic() + self.cfg.deadline
            t_wait = time.monotonic()
            while True:  # lockstep: every live module's setpoints for this step
                self._drain(0.0)
                missing = [m for m in self.alive if m < self.n and
                           (m not in self.acts or self.acts[m].tick < k)]
                if not missing:
                    break
                if time.monotonic() > deadline:
                    self.late += 1
                    break
                self._drain(min(0.01, max(0.0, deadline - time.monotonic())))
            wait_s += time.monotonic() - t_wait
            fresh = {m: a for m, a in self.acts.items() if m in self.alive and a.tick == k}
            active = np.zeros(self.n, bool)
            for m, a in self.acts.items():
                if m in self.alive:
                    self.phase[m] = a.phase
                    self.direction[m] = a.direction
                    active[m] = True
            for i in range(n_k):
                if k % self.cfg.record_every == 0:
                    keep()
                for m, a in fresh.items():  # a late module's last setpoints stay in last_sp
                    if i < a.ticks:
                        self.last_sp[m] = a.at(i)
                w.set_setpoints(self.last_sp, active)
                self.step(P.steps_per_tick)
                centroids.append((w.t - t0, *w.centroid(self.node_xy())))
                k += 1
            self._status(k, ticks, False)  # once per step: process faults fall due on this clock
        if not stop.is_set():
            keep()
        wall = time.monotonic() - wall0
        out = self.cfg.out
        out.mkdir(parents=True, exist_ok=True)
        with open(out / ".trajectory.csv.tmp", "w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(["t", "module", "x", "y", "yaw"])
            wr.writerows((f"{t:.6f}", m, f"{x:.7f}", f"{y:.7f}", f"{yaw:.7f}") for t, m, x, y, yaw in record)
        (out / ".trajectory.csv.tmp").replace(out / "trajectory.csv")
        np.savez_compressed(out / "frames.npz", t=np.array(frames_t), node_xy=np.array(frames_xy),
                            phase=np.array(frames_phase), direction=np.array(frames_dir),
                            module_nodes=w.module_nodes, side=P.side)
        sim = {"ticks": ticks, "tick": P.tick, "sim_seconds": w.t - t0, "wall_seconds": wall,
               "wait_seconds": wait_s, "late_ticks": self.late, "dropped_messages": self.dropped,
               "cycle_seconds": P.cycle_seconds, "max_extension": P.max_extension, "side": P.side,
               "params": P.to_dict(), "centroids": [[round(float(v), 7) for v in c] for c in centroids]}
        tmp = out / ".sim.json.tmp"
        tmp.write_text(json.dumps(sim, indent=1))
        tmp.replace(out / "sim.json")
        self._status(ticks, ticks, True)
        return sim

    def close(self) -> None:
        for d in self._decls + [self.token]:
            try:
                d.undeclare()
            except Exception:  # the session may already be closing
                pass


def run_bridge(cfg: BridgeConfig, stop: threading.Event) -> None:
    client = connect(cfg.gui)
    try:
        world = World(client, cfg.shape, cfg.params)
        world.step(int(round(cfg.settle / cfg.params.dt)))
        with open_session(cfg.zenoh) as session:
            bridge = Bridge(cfg, session, world)
            bridge.declare()
            try:
                if bridge.wait_for_start(stop):
                    bridge.run(bridge.run_ticks, stop)
                    while not stop.is_set():  # results are out; wait to be stopped
                        bridge._drain(0.1)
            finally:
                bridge.close()
    finally:
        disconnect(client)
