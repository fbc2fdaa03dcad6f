"""The module process: a thin adapter that feeds zenoh messages to the pure cores.

A module knows only its id, which neighbour touches which of its faces, its own sensor,
and its neighbours' messages. It subscribes to exactly those keys (never a wildcard over
other modules), publishes its own state, and holds a liveliness token.

Every round it runs one direction update (§IV-B) and then one phase update (Alg. 1) with
the travel direction it now holds. No module can know when the robot as a whole has
agreed, so both run all the time; once directions agree, the phases converge from
wherever they are (Theorem 1 holds from any start).

* sync — a local barrier: round r+1 is computed once every live neighbour's round-r
  message is in (and no sooner than ``period`` after round r). No global clock.
* async — an update every ``period``·(1 ± ``jitter``) seconds from the latest values held,
  after a random start offset.

Zenoh callbacks only hand raw payloads to a queue; all state lives in the control loop.
"""
from __future__ import annotations

import dataclasses
import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from module_node.core import (
    DirectionParams, NeighbourOffers, Reading, default_alpha, desired_offsets,
    direction_update, initial_direction_state, phase_update, step_setpoints,
)
from module_node.faults import FaultSpecError, SensorFault, apply_sensor_fault, parse_fault
from module_node.link import FaultyLink, LinkFaults
from module_node.sensing import STEP, perceive
from module_node.service import drain
from module_node.transport import ZenohOptions, open_session
from module_node.wire.keys import Keys
from module_node.wire.messages import (
    ActMsg, ClockMsg, FacesMsg, FaultMsg, InfoMsg, SenseMsg, StateMsg, WireError,
)

PHASE_SCHEMES = ("coordinated", "synchronized", "random")


@dataclass(frozen=True)
class NodeConfig:
    """Everything a module process may know. ``faces`` None: wait for them over zenoh.
    ``alpha`` defaults to 1/(4+1), safe for any square grid (a module cannot know the
    robot's largest degree; the orchestrator passes the shape's own default)."""

    robot: str
    module: int
    zenoh: ZenohOptions
    faces: tuple[int, int, int, int] | None = None
    mode: str = "sync"
    period: float = 0.05
    jitter: float = 0.2
    seed: int = 0
    alpha: float = field(default_factory=lambda: default_alpha(4))
    params: DirectionParams = field(default_factory=DirectionParams)
    phases: str = "coordinated"
    initial_phase: float | None = None
    faults: tuple[SensorFault, ...] = ()
    sensor_step: float = STEP
    neighbour_grace: float = 10.0  # a face-neighbour never seen alive this long is absent
    republish: float = 0.25  # a module that has not sent its state this long sends it again
    link: LinkFaults = field(default_factory=LinkFaults)  # injected on neighbour messages received
    clocked: bool = False  # rounds follow the sim clock, setpoints go out per control step
    round_steps: int = 1  # clocked: control steps between rounds (async: the mean)
    gait_L: float = 0.06  # maximal actuator extension L (m)
    cycle_seconds: float = 4 * 0.06 / 0.023  # gait period 2π/ω: peak speed λω at vmax

    def __post_init__(self):
        if self.mode not in ("sync", "async"):
            raise ValueError(f"mode must be sync or async, got {self.mode!r}")
        if self.phases not in PHASE_SCHEMES:
            raise ValueError(f"phases must be one of {PHASE_SCHEMES}, got {self.phases!r}")
        if not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError(f"period must be > 0 seconds, got {self.period!r}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {self.jitter!r}")
        if not 0 < self.alpha <= 1:  # 1 only for a lone module, where α multiplies nothing
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha!r}")
        if self.round_steps < 1:
            raise ValueError(f"round_steps must be ≥ 1, got {self.round_steps!r}")
        if not (self.gait_L > 0 and self.cycle_seconds > 0):
            raise ValueError("gait_L and cycle_seconds must be > 0")


class _Neighbour:
    """What a module holds of one neighbour."""

    __slots__ = ("id", "alive", "latest", "by_round")

    def __init__(self, nid: int):
        self.id = nid
        self.alive: bool | None = None  # None: not seen yet
        self.latest: StateMsg | None = None
        self.by_round: dict[int, StateMsg] = {}


class ModuleNode:
    """One module. Construct with a config and an open session (the handle is given);
    :meth:`run` until ``stop`` is set."""

    def __init__(self, config: NodeConfig, session: zenoh.Session):
        self.cfg = config
        self.session = session
        self.keys = Keys(config.robot)
        self.me = config.module
        self.rng = np.random.default_rng([config.seed, config.module])
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.subscriptions: list[str] = []
        self.received: dict[str, int] = {}
        self.dropped = 0
        self.missed = 0  # neighbours' state messages that never arrived (seq gaps)
        self.detections: list[tuple[int, float, bool]] = []  # (neighbour, epoch s, came back)
        self._seen_alive: dict[int, bool] = {}  # liveliness as the callbacks last told it
        self._subs: dict[str, object] = {}
        self._nb_decls: dict[int, list] = {}
        self.faces: tuple[int, int, int, int] | None = None
        self.neighbours: dict[int, _Neighbour] = {}
        self.fault: SensorFault | None = None
        self.raw: tuple[float, ...] | None = None
        self.reading: Reading | None = None
        for f in config.faults:
            self._set_fault(f)
        self.state = None  # DirectionState, batch of one
        self.phase = 0.0
        self.seq = 0
        self.started_at = time.monotonic()
        self._last_step = -math.inf
        self._last_publish = -math.inf
        self._next_async = None
        self._latest_wire: bytes | None = None
        self._parent = os.getppid()
        self.tick: ClockMsg | None = None  # clocked: the tick waiting for our setpoints
        self._next_round_tick = 1  # clocked: no round at tick 0, where the sensors are first read

    # ---- set-up -------------------------------------------------------------------------
    def declare(self) -> None:
        """Declare the publisher, the module's own input subscriptions, queryables and token."""
        k = self.keys
        self.pub_state = self.session.declare_publisher(
            k.state(self.me), reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK)
        # Link faults draw from their own stream, so they do not shift the consensus draws.
        self.link = FaultyLink(self._receive, self.cfg.link,
                               np.random.default_rng([self.cfg.seed, self.me, 1]))
        for key, kind in ((k.sense(self.me), "sense"), (k.faces(self.me), "faces"),
                          (k.fault(self.me), "fault")):
            self._subscribe(key, kind)
        if self.cfg.clocked:
            self._subscribe(k.clock(), "clock")
            self.pub_act = self.session.declare_publisher(
                k.act(self.me), reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.BLOCK)
        self._subs["q:state"] = self.session.declare_queryable(k.state(self.me), self._on_state_query)
        self._subs["q:info"] = self.session.declare_queryable(k.info(self.me), self._on_info_query)
        if self.cfg.faces is not None:
            self._set_faces(self.cfg.faces)
        self.token = self.session.liveliness().declare_token(k.alive(self.me))

    def _subscribe(self, key: str, kind: str, nid: int | None = None):
        inbox = self.inbox

        def on_sample(sample, kind=kind, key=key, nid=nid):
            inbox.put((kind, key, nid, sample.payload.to_bytes()))

        sub = self.session.declare_subscriber(key, on_sample)
        self.subscriptions.append(key)
        return sub

    def _set_faces(self, faces) -> None:
        faces = tuple(int(f) for f in faces)
        if faces == self.faces:
            return
        old = set(self.neighbours)
        new = {f for f in faces if f >= 0 and f != self.me}
        for nid in old - new:  # no longer touching: forget it
            for decl in self._nb_decls.pop(nid, []):
                decl.undeclare()
            self.subscriptions = [s for s in self.subscriptions
                                  if s not in (self.keys.state(nid), self.keys.alive(nid))]
            del self.neighbours[nid]
        for nid in sorted(new - old):
            self.neighbours[nid] = _Neighbour(nid)
            inbox = self.inbox

            def on_alive(sample, nid=nid):
                up, when = sample.kind == zenoh.SampleKind.PUT, time.time()
                seen = self._seen_alive.get(nid)
                if seen is not None and seen != up:
                    self.detections.append((nid, when, up))  # noted here, so info has it at once
                self._seen_alive[nid] = up
                inbox.put(("alive", None, nid, (up, when)))

            state_sub = self._subscribe(self.keys.state(nid), "state", nid)
            alive_sub = self.session.liveliness().declare_subscriber(
                self.keys.alive(nid), on_alive, history=True)
            self.subscriptions.append(self.keys.alive(nid))
            self._nb_decls[nid] = [state_sub, alive_sub]
        self.faces = faces

    def _set_fault(self, fault: SensorFault) -> None:
        if fault.module != self.me:
            raise FaultSpecError(f"fault {fault.spec()} is not for module {self.me}")
        self.fault = None if fault.kind == "clear" else fault
        if self.raw is not None:
            self._perceive()

    # ---- inputs -------------------------------------------------------------------------
    def _handle(self, item) -> None:
        kind, key, nid, payload = item
        if kind == "alive":
            up, when = payload
            nb = self.neighbours.get(nid)
            if nb is not None:
                nb.alive = up
                if not up:  # gone: its values are stale from now on
                    nb.latest, nb.by_round = None, {}
            return
        if kind == "state":  # neighbours' messages come over the (possibly faulty) link
            self.link.put(item, time.monotonic())
            return
        self._receive(item)

    def _receive(self, item) -> None:
        kind, key, nid, payload = item
        self.received[key] = self.received.get(key, 0) + 1
        try:
            if kind == "state":
                msg = StateMsg.from_wire(payload)
                nb = self.neighbours.get(nid)
                if msg.module != nid or nb is None:
                    raise WireError(f"state from {msg.module} on {nid}'s key")
                if nb.latest is None or msg.seq >= nb.latest.seq:
                    if nb.latest is not None and msg.seq > nb.latest.seq + 1:
                        self.missed += msg.seq - nb.latest.seq - 1
                    nb.latest = msg
                nb.by_round[msg.seq] = msg
                if nb.alive is None:
                    nb.alive = True  # it spoke, so it is alive
            elif kind == "sense":
                msg = SenseMsg.from_wire(payload)
                if msg.module != self.me:
                    raise WireError(f"sense for {msg.module} on my key")
                self.raw = msg.readings
                self._perceive()
            elif kind == "faces":
                msg = FacesMsg.from_wire(payload)
                if msg.module != self.me:
                    raise WireError(f"faces for {msg.module} on my key")
                self._set_faces(msg.faces)
            elif kind == "clock":
                self.tick = ClockMsg.from_wire(payload)
            elif kind == "fault":
                msg = FaultMsg.from_wire(payload)
                try:
                    self._set_fault(parse_fault(msg.spec))
                except FaultSpecError as exc:
                    raise WireError(str(exc)) from None
        except WireError:
            self.dropped += 1

    def _perceive(self) -> None:
        d, c = perceive(np.array(self.raw), self.cfg.sensor_step)
        d, c = apply_sensor_fault(int(d), float(c), self.fault, self.rng)
        self.reading = Reading.of(d, c)

    # ---- the update ---------------------------------------------------------------------
    def _present(self, now: float) -> list[_Neighbour]:
        """Neighbours to wait for / use: alive, or not seen yet within the grace period."""
        grace = now - self.started_at < self.cfg.neighbour_grace
        return [nb for nb in self.neighbours.values()
                if nb.alive or (nb.alive is None and grace)]

    def _start(self) -> None:
        self.state = initial_direction_state(self.reading)
        if self.cfg.initial_phase is not None:
            self.phase = float(self.cfg.initial_phase)
        elif self.cfg.phases == "synchronized":
            self.phase = 0.0
        else:
            self.phase = float(self.rng.uniform(0.0, 2.0 * math.pi))
        heard = [nb.latest.seq for nb in self.neighbours.values() if nb.latest is not None]
        self.seq = max(heard, default=0)  # a module joining a running robot takes its round
        self.state = dataclasses.replace(self.state, seq=np.array([self.seq]))
        self._publish()

    def _offers(self, msgs: dict[int, StateMsg]):
        """Core inputs from one message per neighbour slot (absent faces stay empty)."""
        o = NeighbourOffers.empty(1)
        nb_phi = np.zeros((1, 4))
        for slot, nid in enumerate(self.faces):
            m = msgs.get(nid)
            if m is None:
                continue
            o.present[0, slot], o.id[0, slot], o.direction[0, slot] = True, nid, m.direction
            o.confidence[0, slot], o.tie[0, slot], o.seq[0, slot] = m.confidence, m.tie, m.seq
            o.sensed[0, slot] = np.nan if m.sensed is None else m.sensed
            nb_phi[0, slot] = m.phase
        return o, nb_phi

    def _update(self, msgs: dict[int, StateMsg]) -> None:
        offers, nb_phi = self._offers(msgs)
        self.state = direction_update(self.state, self.reading, offers, self.cfg.params, self.rng)
        if self.cfg.phases == "coordinated":
            offsets = desired_offsets(self.state.direction)
            self.phase = float(phase_update(np.array([self.phase]), nb_phi, offsets,
                                            offers.present, self.cfg.alpha)[0])
        self.seq += 1

    def _try_sync_step(self, now: float) -> bool:
        present = self._present(now)
        r = self.seq
        newest = max((nb.latest.seq for nb in present if nb.latest is not None), default=r)
        if newest > r + 1:  # we fell behind (restarted, or were hung): take the round
            self.seq = newest
            self._publish()
            return True
        msgs = {}
        for nb in present:
            m = nb.by_round.get(r)
            if m is None:
                later = [s for s in nb.by_round if s > r]
                if not later:
                    return False  # barrier: still waiting for this neighbour's round r
                m = nb.by_round[min(later)]
            msgs[nb.id] = m
        self._update(msgs)
        for nb in self.neighbours.values():
            nb.by_round = {s: m for s, m in nb.by_round.items() if s >= self.seq - 1}
        self._publish()
        return True

    def _async_step(self, now: float) -> bool:
        """An update from the latest values held. Not before every present neighbour has
        been heard once: a module that judged its own reading before knowing its
        neighbours' could not tell that it is an outlier (§IV-B rule 1)."""
        present = self._present(now)
        if any(nb.latest is None for nb in present):
            return False
        self._update({nb.id: nb.latest for nb in present})
        for nb in self.neighbours.values():
            nb.by_round.clear()
        self._publish()
        return True

    def _publish(self) -> None:
        ok = self.reading.valid()[0]
        msg = StateMsg(self.me, int(self.seq), int(self.state.direction[0]),
                       float(self.state.confidence[0]), float(self.state.tie[0]),
                       float(self.reading.confidence[0]) if ok else None, float(self.phase))
        self._latest_wire = msg.to_wire()
        self._last_publish = time.monotonic()
        self.pub_state.put(self._latest_wire)

    # ---- queryables ---------------------------------------------------------------------
    def _on_state_query(self, query) -> None:
        wire = self._latest_wire
        if wire is not None:
            query.reply(self.keys.state(self.me), wire)

    def _on_info_query(self, query) -> None:
        info = InfoMsg(self.me, int(self.seq), tuple(self.subscriptions), dict(self.received),
                       int(self.dropped), int(self.missed), os.getpid(),
                       tuple(self.detections[-32:]))
        query.reply(self.keys.info(self.me), info.to_wire())

    # ---- the loop -----------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        cfg = self.cfg
        blocked = False  # sync: waiting at the barrier; any message may release it
        while not stop.is_set():
            now = time.monotonic()
            if self.state is None or cfg.clocked:
                wait = 0.25  # a message (a tick, a neighbour's state) wakes us sooner
            elif cfg.mode == "sync":
                due = self._last_step + cfg.period
                wait = min(0.25, self._last_publish + cfg.republish - now) if blocked and now >= due \
                    else due - now
            else:
                wait = self._next_async - now
            held = self.link.next_due()
            if held is not None:  # a delayed message falls due
                wait = min(wait, held - now)
            wait = min(wait, 0.25)
            if self.state is not None and not cfg.clocked and not blocked and wait > 0:
                # Nothing a message says changes what happens before the next update is
                # due: sleep until then and take the messages in one go (one wake-up per
                # update instead of one per message; detections are stamped on arrival).
                stop.wait(wait)
                wait = 0.0
            for item in drain(self.inbox, wait):
                self._handle(item)
            if os.getppid() != self._parent:
                break  # whoever launched us is gone: nobody will stop us, so stop now
            now = time.monotonic()
            self.link.flush(now)
            if cfg.clocked:
                self._clocked_step(now)
            elif self.state is None:
                if self.reading is not None and self.faces is not None:
                    self._start()
                    self._last_step = now
                    self._next_async = now + self.rng.uniform(0.0, cfg.period)
            elif cfg.mode == "sync":
                if now >= self._last_step + cfg.period:
                    blocked = not self._try_sync_step(now)
                    if not blocked:
                        self._last_step = now
            elif now >= self._next_async:
                if self._async_step(now):
                    self._next_async = now + cfg.period * (1.0 + cfg.jitter * self.rng.uniform(-1, 1))
                else:  # not every neighbour heard yet: look again shortly
                    self._next_async = now + min(cfg.period, 0.01)
            if self.state is not None and time.monotonic() - self._last_publish >= cfg.republish:
                # A neighbour that lost it, or restarted, hears it again. Clocked modules too:
                # a restarted one that heard nobody would start at round 0 and wait for its
                # neighbours' round 0 while they, at the barrier, wait for its current round.
                self._publish()

    def _clocked_step(self, now: float) -> None:
        """On a control step of the sim clock: a round if one is due (sync: once the barrier
        is met), then the setpoints for each tick of the step. The bridge waits for them, so
        sim time follows the slowest module."""
        tick = self.tick
        if tick is None:
            return
        if self.state is None:
            if self.reading is None or self.faces is None:
                return
            self._start()
        if tick.tick > 0 and tick.tick >= self._next_round_tick:
            if self.cfg.mode == "sync":
                if not self._try_sync_step(now):
                    return  # wait for the neighbours' previous round
                self._next_round_tick = tick.tick + self.cfg.round_steps * tick.ticks
            elif self._async_step(now):
                spread = self.cfg.round_steps * (1.0 + self.cfg.jitter * self.rng.uniform(-1, 1))
                self._next_round_tick = tick.tick + max(1, int(round(spread))) * tick.ticks
        d = int(self.state.direction[0])
        sp = step_setpoints(tick.time, tick.dt, tick.ticks, self.phase, d, self.cfg.cycle_seconds,
                            self.cfg.gait_L)
        self.pub_act.put(ActMsg(self.me, tick.tick, tuple(float(x) for x in sp.ravel()), d,
                                float(self.phase)).to_wire())
        self.tick = None

    def close(self) -> None:
        for decl in list(self._subs.values()) + [d for ds in self._nb_decls.values() for d in ds]:
            try:
                decl.undeclare()
            except Exception:  # already gone with the session; nothing to release
                pass
        try:
            self.token.undeclare()
        except Exception:
            pass


def run_node(config: NodeConfig, stop: threading.Event) -> None:
    """Open the session, declare, run until ``stop``, and release everything."""
    with open_session(config.zenoh) as session:
        node = ModuleNode(config, session)
        node.declare()
        try:
            node.run(stop)
        finally:
            node.close()
