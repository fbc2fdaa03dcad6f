"""The bridge process: PyBullet owns the physics; modules speak to it only over zenoh.

It tells each module what it touches (faces) and what its sensors read (from the module's
actual pose, light in the world), ticks the clock, and drives the actuators with the
setpoints the modules publish, as the carrier of the control-step loop
(:meth:`~sim_bridge.task.PhysicsTask.run`): once per *control step* of
``params.control_ticks`` ticks the sensors, the clock and one setpoint message per module
(with setpoints for each tick of the step) go over the wire, and the actuators take each
tick's setpoints as the physics reaches it. **Lockstep**: a step is simulated once every
live module's setpoints for it are in; after the loop's ``deadline`` the last setpoints are
used and the step is counted late. So results do not depend on how fast the machine is. A
module whose liveliness token is gone gives no setpoints: its body stays in the world as
passive weight, its actuators holding where they are.

Outputs (in ``out``, :mod:`sim_bridge.record`): ``trajectory.csv`` (t, module, x, y,
yaw), ``frames.npz`` (node positions, phases and directions over time, for pictures),
``sim.json`` (the physics' account: centroid after every tick, counts, timing).
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from module_node.sensing import Light, LightPath
from module_node.service import drain
from module_node.shapes import Shape
from module_node.transport import ZenohOptions, open_session
from module_node.wire.keys import BRIDGE, Keys, WireKeyError, parse_key
from module_node.wire.messages import ActMsg, SimControlMsg, WireError
from sim_bridge.params import BodyParams
from sim_bridge.record import write_record
from sim_bridge.task import LoopSettings, PhysicsTask
from sim_bridge.world import World, connect, disconnect


@dataclass(frozen=True)
class BridgeConfig:
    robot: str
    shape: Shape
    zenoh: ZenohOptions
    light: Light | LightPath
    params: BodyParams = field(default_factory=BodyParams)
    out: Path = Path(".")
    loop: LoopSettings = field(default_factory=LoopSettings)  # settle, deadline, recording interval
    gui: bool = False
    events: tuple = ()  # TopologyEvents (sim_bridge.events)


def _rel(reliable=True):
    return zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT


class Bridge:
    """Carries a :class:`~sim_bridge.task.PhysicsTask`'s messages over zenoh (the loop's
    :class:`~sim_bridge.task.Carrier`)."""

    def __init__(self, cfg: BridgeConfig, session: zenoh.Session, task: PhysicsTask):
        self.cfg, self.session, self.task = cfg, session, task
        self.keys = Keys(cfg.robot)
        self.n = cfg.shape.n
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.acts: dict[int, ActMsg] = {}
        self.alive: set[int] = set()
        self.dropped = 0
        self.run_ticks: int | None = None  # as the orchestrator asked
        self._total = 0  # ticks of the run under way
        self._faces_due: set[int] = set()  # modules (re)started since their faces were sent
        self._decls: list = []

    def declare(self) -> None:
        k, s = self.keys, self.session
        inbox = self.inbox
        self._decls = [
            s.declare_subscriber(k.all_acts(), lambda smp: inbox.put(("act", (str(smp.key_expr), smp.payload.to_bytes())))),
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
        self._decls += [self.pub_clock, self.pub_status, *self.pub_sense, *self.pub_faces,
                        s.liveliness().declare_token(k.alive(BRIDGE))]

    def _on_alive(self, sample) -> None:
        try:
            p = parse_key(str(sample.key_expr))
        except WireKeyError:
            return  # another process's name (the orchestrator's): not a module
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
                    key, payload = payload
                    a = ActMsg.from_wire(payload)
                    if a.module >= self.n or parse_key(key).module != a.module:
                        raise WireError(f"act of module {a.module} on {key}")
                    self.acts[a.module] = a
                elif kind == "ctl":
                    self.run_ticks = SimControlMsg.from_wire(payload).ticks
            except (WireError, WireKeyError):
                self.dropped += 1

    # ---- outputs ------------------------------------------------------------------------
    def publish_world(self, faces: bool, clock: bytes | None = None) -> None:
        """Every module's sensor readings (and its faces, if asked or if it just (re)started),
        then ``clock``, the control step they are for (None: readings only, before the start)."""
        self._publish(self.task.sense(clock), faces, clock)

    def _publish(self, senses: list[bytes], faces: bool, clock: bytes | None) -> None:
        due, self._faces_due = self._faces_due, set()
        for i, wire in enumerate(senses):
            if faces or i in due:
                self.pub_faces[i].put(self.task.faces(i))
            self.pub_sense[i].put(wire)
        if clock is not None:
            self.pub_clock.put(clock)

    def _status(self, ticks: int, done: bool) -> None:
        self.pub_status.put(self.task.status(ticks, done).to_wire())

    # ---- the loop's carrier -------------------------------------------------------------
    def live(self) -> set[int]:
        return {m for m in self.alive if m < self.n}

    def tell(self, senses: list[bytes], clock: bytes, first: bool) -> None:
        self._publish(senses, first, clock)

    def wait(self, timeout: float) -> bool:
        self._drain(timeout)
        return True  # over the wire, more can always come

    def stepped(self) -> None:
        self._status(self._total, False)  # once per step: process faults fall due on this clock

    # ---- the run ------------------------------------------------------------------------
    def wait_for_start(self, stop: threading.Event) -> bool:
        """Tell modules their faces and readings until the orchestrator says run."""
        last = 0.0
        while not stop.is_set() and self.run_ticks is None:
            if time.monotonic() - last > 0.5:
                self.publish_world(faces=True)
                self._status(0, False)
                last = time.monotonic()
            self._drain(0.05)
        return self.run_ticks is not None

    def run(self, ticks: int, stop: threading.Event) -> dict:
        """The control-step loop over zenoh to tick ``ticks`` (or until ``stop``), then its
        record written to ``out``; returns ``sim.json``'s contents."""
        self._total = ticks
        timing = self.task.run(self, ticks, stop)
        sim = self.task.account(**timing, dropped_messages=self.dropped)
        write_record(self.cfg.out, sim, self.task.frames(), self.task.rows)
        self._status(ticks, True)
        return sim

    def close(self) -> None:
        for d in self._decls:
            d.undeclare()
        self._decls = []


def run_bridge(cfg: BridgeConfig, stop: threading.Event) -> None:
    client = connect(cfg.gui)
    try:
        task = PhysicsTask(World(client, cfg.shape, cfg.params), cfg.light, cfg.params, cfg.loop, cfg.events)
        with open_session(cfg.zenoh) as session:
            bridge = Bridge(cfg, session, task)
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
