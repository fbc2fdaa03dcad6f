"""One module's behaviour, as a state machine without I/O (sans-I/O, as h11 and rustls
are for their protocols).

A :class:`ModuleProtocol` is fed what arrives — a payload on one of its keys, a
neighbour's liveliness, and the time — and answers with what to send
(:class:`Publish`), which neighbours to listen to (:class:`Watch`, :class:`Unwatch`), whom
to ask for the round it waits for (:class:`Ask`), and when it wants to be woken
(:meth:`ModuleProtocol.wakeup`). It reads no clock, opens no
session and never sleeps: the zenoh process (:mod:`module_node.node`), the in-process
physics engine and the tests are its drivers, so a module decides in exactly one place.

What it owns: the neighbour table, the rounds (a local barrier in sync mode, catch-up
after a restart, first-update gating in async mode), the control-step schedule of clocked
runs, the initial phase scheme, sensor faults (with their own random stream), and the
calls into the pure cores — one direction update (§IV-B), then one phase update
(Alg. 1) with the direction it now holds, every round; then, in clocked runs, the
setpoints of Eqs. 4-5 for each tick of the control step.

* sync — round r+1 is computed once every present neighbour's round-r state is in (and,
  unclocked, no sooner than ``period`` after round r). No global clock.
* async — a round every ``period``·(1 ± ``jitter``) from the latest values held (clocked:
  every ``round_steps`` control steps on average), after a random start; not before
  every present neighbour has been heard once.

A neighbour is *present* when its liveliness token is up, or, before anything is known
of it, for ``neighbour_grace`` seconds after the start. Time is whatever the driver says
it is (wall seconds for processes, sim seconds in the in-process engine); only
differences of it are used.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from module_node.core import (
    ESTIMATE_FIELDS, PHASE_RULES, DiameterEstimate, DirectionParams, Reading, default_alpha,
    step_setpoints,
)
from module_node.core.rules import DIRECTION_RULES, RULES
from module_node.core.gait import CYCLE_SECONDS, HEADING_SCHEME, MAX_EXTENSION, step_heading_setpoints
from module_node.faults import FaultSpecError, SensorFault, parse_fault
from module_node.core.frames import FRAME_FIELDS, face_turns, fresh_frame, swapped
from module_node.rounds import (
    GAITS, PHASE_SCHEMES, SEED_LIMIT, arrival_lags, faulty_reading, field_count, initial_phase, initial_state,
    next_interval, phase_fields, round_update,
)
from module_node.core.direction import GRID_EPS
from module_node.core.phase import HOP_LIMIT
from module_node.sensing import STEP, UNDER_READING, bearing, covers, perceive
from module_node.wire.messages import (
    ActMsg, ClockMsg, FacesMsg, FaultMsg, SenseMsg, StateMsg, WireError,
)

MODES = ("sync", "async")

#: The module's sequential random streams, each its own: link faults (the process's
#: transport) and the schedule (async start and jitter). What a round draws is keyed
#: (module_node.core.draws) and drawn by module_node.rounds.
STREAM_LINK, STREAM_SCHEDULE = 1, 6
#: What the adaptive rule's state messages carry beyond the paper's: where a value came from.
SOURCE_FIELDS = ("src", "stamp", "stale", "age", "gone_src", "gone_stamp")
MAX_DETECTIONS = 32  # the latest neighbour losses and returns kept for the info reply
#: A module that rests at the light walks again once the robot's best reading has fallen
#: this far below ``arrive_at``: two steps of the sensor grid. One step is no band at all
#: (the reading next below ``arrive_at`` is reached by the smallest move): a robot that
#: retracts its actuators slides back a little, and it started and stopped in turn. Two
#: steps put about 0.3 module between resting and walking again at ``arrive_at`` = 1.0
#: (a face within 0.4 module of the light rests; one 0.71 module away walks).
ARRIVE_BAND_STEPS = 2  # the band is this many steps of the module's own ``sensor_step``
#: Where a clocked robot rests (``arrive_at`` set): "near" — its best reading reaches
#: ``arrive_at`` (a face within 0.4 module of the light at 1.0); "under" — the light is under
#: one of its modules (:func:`~module_node.sensing.covers`). "under" lets robots gather: a
#: robot that comes up beside, behind or head-on to one already over the light never has
#: it under itself, so it walks on until it touches, latches, and rests with the other.
ARRIVALS = ("near", "under")
#: "under": hops to the nearest module with the light under it, flooded (−1: none). A hop
#: count past this is none, which is how a count that climbs once the light is gone (the
#: modules echo each other's hops) ends; robots wider than this many hops rest only as far
#: out as it reaches.
UNDER_HOP_CAP = 64  # the default of ProtocolConfig.under_hop_cap
#: Async: how soon a module that has not heard every neighbour yet looks again (seconds;
#: at most its period).
FIRST_HEAR_RETRY = 0.01


def under_hops(own: bool, heard, cap: int = UNDER_HOP_CAP) -> int:
    """This round's hops to a module with the light under it: 0 if this one has it, else
    one more than the fewest a neighbour reports (``heard``, −1 for none), −1 past ``cap``."""
    if own:
        return 0
    known = [h for h in heard if h >= 0]
    hops = min(known) + 1 if known else -1
    return hops if 0 <= hops <= cap else -1


def rests(resting: bool, held: float, arrive_at: float, step: float = STEP) -> bool:
    """Whether a module rests this control step: it starts once the held confidence reaches
    ``arrive_at`` and goes on until it falls :data:`ARRIVE_BAND_STEPS` steps of its sensor
    grid (``step``) below it."""
    if held >= arrive_at:
        return True
    return resting and held > arrive_at - ARRIVE_BAND_STEPS * step + GRID_EPS


def params_class(direction: str) -> type:
    """The class of the params that direction rule ``direction`` runs with."""
    return type(RULES[direction].params(DirectionParams()))


def _one_of(default: str, choices: tuple[str, ...]):
    """A setting that takes one of ``choices`` (the one list of them: the module's command
    line, the orchestrator's checks and its CLI read it from the field)."""
    return field(default=default, metadata={"choices": choices})


@dataclass(frozen=True)
class ProtocolConfig:
    """Everything a module may know besides what it hears. ``alpha`` defaults to 1/(4+1),
    safe for any square grid (a module cannot know the robot's largest degree; the
    orchestrator passes the shape's own default). A field crosses process boundaries
    through one codec (:mod:`module_node.wire.config`) and needs no change there."""

    module: int
    mode: str = _one_of("sync", MODES)
    period: float = 0.05
    jitter: float = 0.2
    seed: int = 0
    alpha: float = field(default_factory=lambda: default_alpha(4))
    direction: str = _one_of("paper", DIRECTION_RULES)
    phase_rule: str = _one_of("paper", PHASE_RULES)  # Alg. 1, or the accelerated rule (module_node.core.phase)
    params: DirectionParams = field(default_factory=DirectionParams)  # AdaptiveParams for "adaptive"
    phases: str = _one_of("coordinated", PHASE_SCHEMES)
    gait: str = _one_of("paper", GAITS)  # one phase (Eqs. 4–5), or two fields toward any heading
    initial_phase: float | None = None
    faults: tuple[SensorFault, ...] = ()
    sensor_step: float = STEP
    neighbour_grace: float = 10.0  # a face-neighbour never seen alive this long is absent
    republish: float = 0.25  # a module that has not sent its state this long sends it again (clocked: while it waits)
    clocked: bool = False  # rounds follow the sim clock, setpoints go out per control step
    round_steps: int = 1  # clocked: control steps between rounds (async: the mean)
    gait_L: float = MAX_EXTENSION  # maximal actuator extension L (m)
    cycle_seconds: float = CYCLE_SECONDS  # gait period 2π/ω
    arrive_at: float | None = None  # clocked: rest once the held confidence reaches this
    arrival: str = _one_of("near", ARRIVALS)  # where it rests: near the light, or where one of its modules covers it
    under_hop_cap: int = UNDER_HOP_CAP  # arrival "under": hop counts past this are none (the robot's reach)

    def __post_init__(self):
        if isinstance(self.module, bool) or not isinstance(self.module, int) or self.module < 0:
            raise ValueError(f"module id must be a whole number ≥ 0, got {self.module!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < SEED_LIMIT:
            raise ValueError(f"seed must be a whole number 0 ≤ seed < 2^63, got {self.seed!r}")
        for f in dataclasses.fields(self):
            choices = f.metadata.get("choices")
            if choices is not None and getattr(self, f.name) not in choices:
                raise ValueError(f"{f.name} must be one of {choices}, got {getattr(self, f.name)!r}")
        params = RULES[self.direction].params(self.params)
        if type(params) is not params_class(self.direction):
            raise ValueError(f"params: {type(params).__name__} are not the params of direction rule "
                             f"{self.direction!r} ({params_class(self.direction).__name__})")
        object.__setattr__(self, "params", params)
        for name in ("sensor_step", "republish"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        if not (math.isfinite(self.neighbour_grace) and self.neighbour_grace >= 0):
            raise ValueError(f"neighbour_grace must be a number of seconds ≥ 0, got {self.neighbour_grace!r}")
        if self.sensor_step > 1:
            raise ValueError(f"sensor_step must be at most 1 (readings lie in [0, 1]), got {self.sensor_step!r}")
        if isinstance(self.under_hop_cap, bool) or not isinstance(self.under_hop_cap, int) \
                or not 1 <= self.under_hop_cap < HOP_LIMIT:
            raise ValueError(f"under_hop_cap must be a whole number in 1 … {HOP_LIMIT - 1}, "
                             f"got {self.under_hop_cap!r}")
        if self.initial_phase is not None and not math.isfinite(self.initial_phase):
            raise ValueError(f"initial_phase must be finite, got {self.initial_phase!r}")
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
        if self.arrive_at is not None and not 0 < self.arrive_at <= 1:
            raise ValueError(f"arrive_at must be in (0, 1], got {self.arrive_at!r}")
        for f in self.faults:
            if f.module != self.module:
                raise FaultSpecError(f"fault {f.spec()} is not for module {self.module}")

    def for_module(self, module: int, faults=()) -> "ProtocolConfig":
        """This config for module ``module``, with those of ``faults`` that are its own."""
        return dataclasses.replace(self, module=module,
                                   faults=tuple(f for f in faults if f.module == module))


# ---- what the protocol asks its driver to do ---------------------------------------------

@dataclass(frozen=True)
class Publish:
    """Put ``payload`` on this module's ``topic`` key ("state" or "act")."""

    topic: str
    payload: bytes


@dataclass(frozen=True)
class Watch:
    """Start hearing neighbour ``module``: its state key and its liveliness token."""

    module: int


@dataclass(frozen=True)
class Unwatch:
    """Stop hearing neighbour ``module`` (it no longer touches any face)."""

    module: int


@dataclass(frozen=True)
class Ask:
    """Ask neighbour ``module`` for the state messages of its last two rounds (the answer
    arrives as that neighbour's state messages): a clocked module that has waited at its
    barrier for the neighbour's round this long pulls it, instead of every module pushing
    its state again on a timer."""

    module: int


@dataclass(frozen=True)
class Wakeup:
    """Call :meth:`ModuleProtocol.advance` at ``at`` (None: only when something arrives).
    ``on_message``: something that arrives before then may change what happens (so
    hand it over at once); False: take messages in one go at ``at``."""

    at: float | None
    on_message: bool


#: The inputs a module has, by the topic of the key they arrive on.
INPUTS = ("state", "sense", "faces", "fault", "clock")


class _Neighbour:
    """What a module holds of one neighbour."""

    __slots__ = ("id", "alive", "latest", "latest_at", "by_round", "since", "strict")

    def __init__(self, nid: int, since: float, strict: bool = False):
        self.id = nid
        self.since = since  # when it came to touch a face (the driver's time)
        self.strict = strict  # new while running: its first round is waited for exactly
        self.alive: bool | None = None  # None: not seen yet
        self.latest: StateMsg | None = None
        self.latest_at = 0.0  # when ``latest`` first arrived (the driver's time)
        self.by_round: dict[int, StateMsg] = {}


class ModuleProtocol:
    """One module's behaviour. Feed it with :meth:`receive`, :meth:`liveliness` and
    :meth:`advance`; take what it asks for with :meth:`take`."""

    def __init__(self, config: ProtocolConfig, now: float):
        self.cfg = config
        self.rule = RULES[config.direction]
        self.me = config.module
        # The heading gait walks the module's centre toward the light, so the reading it
        # rests on comes only as it passes: the adaptive rule offers it at once (``prompt``).
        self.params = config.params
        if (config.gait == "heading" and config.arrive_at is not None
                and getattr(config.params, "prompt", 0) is None):
            self.params = dataclasses.replace(config.params, prompt=config.arrive_at)
        # Timers only (async start and jitter): every value a round uses is keyed by module
        # and round (module_node.rounds), so the schedule never shifts a result's draws.
        self._schedule = np.random.default_rng([config.seed, config.module, STREAM_SCHEDULE])
        self._out: list = []
        self.dropped = 0  # invalid payloads
        self.missed = 0  # neighbours' state messages that never arrived (seq gaps)
        self.detections: list[tuple[int, float, bool]] = []  # (neighbour, stamp, came back)
        self._seen_alive: dict[int, bool] = {}
        self.faces: tuple[int, int, int, int] | None = None
        #: the relative turn of each face's neighbour (module_node.core.frames), None: all 0
        self.turns: np.ndarray | None = None
        self.neighbours: dict[int, _Neighbour] = {}
        self.fault: SensorFault | None = None
        for f in config.faults:
            self._set_fault(f)
        self.raw: tuple[float, ...] | None = None
        self._raw_tick = -1  # the control step the readings are for (−1: any)
        self.reading: Reading | None = None  # what the last round (or the start) perceived
        self._face = 0  # the brightest face it saw (before any fault): face hysteresis keeps it
        self.state = None  # DirectionState, batch of one; None until started
        self.phase = 0.0
        self.phase_prev = 0.0  # the phase before the last update (momentum of the accelerated rule)
        self.phase_y = self.phase_y_prev = 0.0  # the heading gait's second field, φy (φx is ``phase``)
        # the heading gait's robot frame (lead, own turn from it): its fields are the robot's x and y
        self.frame = fresh_frame([config.module]) if config.gait == "heading" else None
        self.estimate: DiameterEstimate | None = None  # the accelerated rule's diameter estimate
        self._updated_at: float | None = None  # when the phase was last set
        self._interval: float | None = None  # mean time between own updates (async lags)
        self.seq = 0
        self.started_at = now
        self.latest_state: bytes | None = None  # the state message last published
        self._recent: list[tuple[int, bytes]] = []  # (seq, state message) of the last two rounds
        self._last_step = -math.inf
        self._last_publish = -math.inf
        self._next_async: float | None = None
        self._blocked = False  # sync: waiting at the barrier; any message may release it
        self._tick: ClockMsg | None = None  # clocked: the step waiting for our setpoints
        self._waiting: tuple[int, ...] = ()  # clocked sync: the neighbours whose round the barrier waits for
        self._asked_at: float | None = None  # clocked sync: when it began waiting, or last asked them
        self.resting = False  # clocked: arrived at the light, actuators retracted
        self.covers = False  # arrival "under": the light is under this module
        self.under = -1  # arrival "under": hops to a module the light is under (−1: none known)
        self._next_round_tick = 1  # clocked: no round at tick 0, where the sensors are first read

    # ---- inputs -----------------------------------------------------------------------
    def receive(self, topic: str, payload: bytes, now: float, sender: int | None = None) -> None:
        """A payload on one of this module's keys (``sender``: the neighbour whose state key
        it came on). Anything invalid is dropped and counted, never raised."""
        try:
            if topic == "state":
                self._on_state(StateMsg.from_wire(payload), sender, now)
            elif topic == "sense":
                msg = SenseMsg.from_wire(payload)
                self._mine(msg.module, "sense")
                if msg.faces is not None:  # a connector opened or latched: the faces come with the readings
                    self.set_faces(msg.faces, now, msg.touching)
                self.raw, self._raw_tick = msg.readings, msg.tick
            elif topic == "faces":
                msg = FacesMsg.from_wire(payload)
                self._mine(msg.module, "faces")
                self.set_faces(msg.faces, now, msg.touching)
            elif topic == "clock":
                self._tick = ClockMsg.from_wire(payload)
            elif topic == "fault":
                msg = FaultMsg.from_wire(payload)
                self._mine(msg.module, "fault")
                try:
                    fault = parse_fault(msg.spec)
                    if not isinstance(fault, SensorFault):
                        raise FaultSpecError(f"{msg.spec!r} is not a sensor fault")
                    self._set_fault(fault)
                except FaultSpecError as exc:
                    raise WireError(str(exc)) from None
            else:
                raise WireError(f"no input {topic!r}")
        except WireError:
            self.dropped += 1

    def _mine(self, module: int, what: str) -> None:
        if module != self.me:
            raise WireError(f"{what} for module {module} on module {self.me}'s key")

    def _on_state(self, msg: StateMsg, sender: int | None, now: float) -> None:
        nb = self.neighbours.get(sender)
        if nb is None or msg.module != sender:
            raise WireError(f"state from {msg.module} on {sender}'s key")
        if nb.latest is None or msg.seq >= nb.latest.seq:
            if nb.latest is not None and msg.seq > nb.latest.seq + 1:
                self.missed += msg.seq - nb.latest.seq - 1
            if nb.latest is None or msg.seq > nb.latest.seq:  # a repeat keeps the first arrival
                nb.latest_at = now
            nb.latest = msg
        nb.by_round[msg.seq] = msg
        if nb.alive is None:
            nb.alive = True  # it spoke, so it is alive

    def liveliness(self, module: int, up: bool, stamp: float) -> None:
        """Neighbour ``module``'s liveliness token appeared (``up``) or went; ``stamp`` is
        when the driver saw it (kept with the detection, so a report can time it)."""
        seen = self._seen_alive.get(module)
        if seen is not None and seen != up:
            self.detections.append((module, stamp, up))
            del self.detections[:-MAX_DETECTIONS]
        self._seen_alive[module] = up
        nb = self.neighbours.get(module)
        if nb is not None:
            nb.alive = up
            if not up:  # gone: its values are stale from now on
                nb.latest, nb.by_round = None, {}

    def set_faces(self, faces, now: float | None = None, touching=None) -> None:
        """Which neighbour touches each face (E, W, N, S; −1 free), since ``now`` (None: since
        the start), and by which of its own faces (``touching``; None: each by the opposite
        face, no neighbour turned against this module), from which values it sends are turned
        into this module's frame. A neighbour new on a face is waited for, as at the start,
        until it is seen dead or ``neighbour_grace`` has passed unseen."""
        faces = tuple(int(f) for f in faces)
        turns = None
        if touching is not None:
            q = np.where(np.array(faces) >= 0, face_turns(touching), -1)
            turns = q[None, :] if (q > 0).any() else None
        self.turns = turns
        if faces == self.faces:
            return
        old = set(self.neighbours)
        new = {f for f in faces if f >= 0 and f != self.me}
        for nid in sorted(old - new):  # no longer touching: forget it
            del self.neighbours[nid]
            self._out.append(Unwatch(nid))
        for nid in sorted(new - old):  # (the driver asks a new one for its last two rounds)
            running = now is not None and self.state is not None
            self.neighbours[nid] = _Neighbour(nid, self.started_at if now is None else now, running)
            self._out.append(Watch(nid))
        self.faces = faces

    def _set_fault(self, fault: SensorFault) -> None:
        if fault.module != self.me:
            raise FaultSpecError(f"fault {fault.spec()} is not for module {self.me}")
        self.fault = None if fault.kind == "clear" else fault

    # ---- time -------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Time is ``now``: do whatever has fallen due (a round, a control step, a repeat
        of the state message)."""
        cfg = self.cfg
        if cfg.clocked:
            self._clocked_step(now)
        elif self.state is None:
            if self._can_start():
                self._start(now)
                self._last_step = now
                self._next_async = now + self._schedule.uniform(0.0, cfg.period)
        elif cfg.mode == "sync":
            if now >= self._last_step + cfg.period:
                self._blocked = not self._try_sync_step(now)
                if not self._blocked:
                    self._last_step = now
        elif now >= self._next_async:
            if self._async_step(now):
                self._next_async = now + cfg.period * (1.0 + cfg.jitter * self._schedule.uniform(-1, 1))
            else:  # not every neighbour heard yet: look again shortly
                self._next_async = now + min(cfg.period, FIRST_HEAR_RETRY)
        if self.state is not None and now - self._last_publish >= cfg.republish and self._may_repeat():
            # A neighbour that lost it, or restarted, hears it again. Clocked modules while
            # they wait for a step: a restarted one that heard nobody would start at round 0
            # and wait for its neighbours' round 0 while they, at the barrier, wait for its
            # current round.
            self._publish(now)
        if self._waiting:
            if self._asked_at is None:
                self._asked_at = now
            elif now - self._asked_at >= cfg.republish:
                self._out += [Ask(nid) for nid in self._waiting]
                self._asked_at = now

    def _may_repeat(self) -> bool:
        """Whether a state not put for ``republish`` seconds is put again. A clocked module
        puts one every round, one round per control step; between steps it has nothing new
        to say, and a run slower than real time would otherwise put each round several
        times over (at 64 modules, three times). So it repeats only while its own step
        waits; a neighbour that waits for it at the barrier asks (:class:`Ask`)."""
        return not self.cfg.clocked or self._tick is not None

    def wakeup(self) -> Wakeup:
        """When :meth:`advance` is next needed."""
        repeat = None if self.state is None or not self._may_repeat() else self._last_publish + self.cfg.republish
        if self.state is None or self.cfg.clocked:
            if self._asked_at is not None:
                ask = self._asked_at + self.cfg.republish
                repeat = ask if repeat is None else min(repeat, ask)
            return Wakeup(repeat, True)  # what arrives (faces, a reading, a tick) drives it
        if self.cfg.mode == "sync":
            if self._blocked:
                return Wakeup(repeat, True)
            return Wakeup(self._last_step + self.cfg.period, False)
        return Wakeup(self._next_async, False)

    @property
    def recent_states(self) -> list[bytes]:
        """The state messages of its last two rounds, older first (what a neighbour that has
        just come to touch a face asks for)."""
        return [wire for _, wire in self._recent]

    def take(self) -> list:
        """What the protocol asks the driver to do, in order (and forgets it)."""
        out, self._out = self._out, []
        return out

    # ---- rounds -----------------------------------------------------------------------
    def _can_start(self) -> bool:
        return self.raw is not None and self.faces is not None

    def _perceive(self, round_: int) -> Reading:
        """Round ``round_``'s reading (0: the start): the latest raw readings on the sensor
        grid, through the fault. Drawn once per round, so noise does not depend on how often
        sense arrives."""
        keep = self._face if self.rule.face_hysteresis else None
        d, c = perceive(np.array(self.raw), self.cfg.sensor_step, keep)
        self._face = int(d)
        d, c, b = faulty_reading(int(d), float(c), self.fault, self.cfg.seed, self.me, round_,
                                 float(bearing(np.array(self.raw))))
        self.reading = Reading.of(d, c, b)
        return self.reading

    def _present(self, now: float) -> list[_Neighbour]:
        """Neighbours to wait for and use: alive, or not seen yet within the grace period."""
        grace = self.cfg.neighbour_grace
        return [nb for nb in self.neighbours.values() if nb.alive or (nb.alive is None and now - nb.since < grace)]

    def _start(self, now: float) -> None:
        cfg = self.cfg
        self.state = initial_state(self.rule, self._perceive(0), [self.me], self.params, cfg.seed)
        phi = initial_phase(cfg.seed, [self.me], cfg.phases, cfg.initial_phase, field_count(cfg.gait))
        self.phase, self.phase_y = (float(phi[0]), 0.0) if phi.ndim == 1 else map(float, phi[0])
        self.phase_prev, self.phase_y_prev = self.phase, self.phase_y  # no momentum at the start
        if self.cfg.phase_rule == "accelerated":
            self.estimate = DiameterEstimate.fresh([self.me])
        self._updated_at = now
        for nb in self.neighbours.values():
            # The grace for a neighbour not seen yet runs from this module's start, not from
            # when it learnt its faces: module processes learn them when they are launched,
            # and a robot whose processes took longer than the grace to come up would run
            # its first rounds without neighbours that are there. A module that updated
            # alone could not tell that its own reading is an outlier (§IV-B rule 1), and
            # a neighbour would take its stuck value for one that persisted (rule 2).
            if nb.alive is None and nb.latest is None:
                nb.since = max(nb.since, now)
        heard = [nb.latest.seq for nb in self.neighbours.values() if nb.latest is not None]
        self.seq = max(heard, default=0)  # a module joining a running robot takes its round
        self.state = dataclasses.replace(self.state, seq=np.array([self.seq]))
        self._publish(now)

    def _offers(self, msgs: dict[int, StateMsg]):
        """Core inputs from one message per neighbour slot (absent faces stay empty): each
        field of the rule's offers is the message field of that name; and each neighbour's
        phase (with, for the accelerated rule, its step and estimate fields), (1, 4) each."""
        o = self.rule.offers.empty(1)
        carried = phase_fields(self.cfg.phase_rule, self.cfg.gait)
        nb = {f: np.full((1, 4), -1 if f in ("lead", "frame_lead") else 0,
                         dtype=np.int64 if f in ESTIMATE_FIELDS + FRAME_FIELDS else float)
              for f in carried}
        for slot, nid in enumerate(self.faces):
            m = msgs.get(nid)
            if m is None:
                continue
            o.present[0, slot], o.id[0, slot] = True, nid
            for f in self.rule.carried:
                value = getattr(m, f)
                getattr(o, f)[0, slot] = np.nan if value is None else value
            for f in carried:
                value = getattr(m, f)
                if value is not None:  # a frame field a module of the paper's gait leaves out
                    nb[f][0, slot] = value
        return o, nb

    @property
    def heading_angle(self) -> float | None:
        """The heading gait's heading: the light's bearing that came with the value this
        module holds (radians from east), None where none was told. None under the paper's
        gait, which walks a face (:attr:`walking`)."""
        if self.cfg.gait == "paper" or self.state is None:
            return None
        b = float(self.state.bearing[0])
        return None if math.isnan(b) else b

    @property
    def walking(self) -> int:
        """The direction this module walks in (the adaptive rule settles it: ``heading``)."""
        return int(getattr(self.state, self.rule.walks)[0])

    def _update(self, msgs: dict[int, StateMsg], now: float, lags: dict[int, float] | None = None) -> None:
        """One round from ``msgs`` (one per present neighbour). ``lags``: by how many of this
        module's update periods each message's value is older than its own phase (negative:
        newer); None: measured from arrival times (async)."""
        offers, nb = self._offers(msgs)
        cfg, r = self.cfg, self.seq + 1
        lag = None
        if self.estimate is not None and cfg.phases == "coordinated":
            lags = self._arrival_lags(msgs) if lags is None else lags
            lag = np.array([[lags.get(nid, 0.0) for nid in self.faces]])
        two = cfg.gait != "paper"
        phi = np.array([[self.phase, self.phase_y]] if two else [self.phase])
        was = np.array([[self.phase_prev, self.phase_y_prev]] if two else [self.phase_prev])
        self.state, phase, prev, self.estimate, self.frame = round_update(
            self.rule, self.params, cfg.phase_rule, cfg.alpha, cfg.phases == "coordinated", self.state,
            self._perceive(r), offers, nb, phi, was, self.estimate, [self.me], [r], cfg.seed, lag, turns=self.turns,
            frame=self.frame)
        if two:
            (self.phase, self.phase_y), (self.phase_prev, self.phase_y_prev) = map(float, phase[0]), map(float, prev[0])
        else:
            self.phase, self.phase_prev = float(phase[0]), float(prev[0])
        if self.cfg.arrival == "under":
            self.covers = covers(self.raw, self.cfg.sensor_step, held=self.covers and self.resting)
            self.under = under_hops(self.covers, [m.under for m in msgs.values()], self.cfg.under_hop_cap)
        if self._updated_at is not None:
            was = np.nan if self._interval is None else self._interval
            self._interval = float(next_interval(was, now - self._updated_at))
        self._updated_at = now
        self.seq += 1

    def _arrival_lags(self, msgs: dict[int, StateMsg]) -> dict[int, float]:
        """Async: how much older each neighbour's value is than this module's phase, in its
        own mean update periods, from when the value arrived (0 until a period is known)."""
        if not self._interval:
            return {}
        lags = arrival_lags(self._updated_at, np.array([self.neighbours[nid].latest_at for nid in msgs]),
                            self._interval)
        return dict(zip(msgs, lags.tolist()))

    def _try_sync_step(self, now: float) -> bool:
        present = self._present(now)
        r = self.seq
        newest = max((nb.latest.seq for nb in present if nb.latest is not None), default=r)
        if newest > r + 1:  # we fell behind (restarted, or were hung): take the round
            self.seq = newest
            self.phase_prev, self.phase_y_prev = self.phase, self.phase_y  # no momentum across the rounds it skipped
            self._publish(now)
            return True
        msgs, waiting = {}, []
        for nb in present:
            m = nb.by_round.get(r)
            if m is None:
                later = [s for s in nb.by_round if s > r]
                if not later or (nb.strict and now - nb.since < self.cfg.neighbour_grace):
                    # barrier: still waiting for this neighbour's round r (one that came to
                    # touch a face while running: its round r, which it sent before it was
                    # watched, is on its way back from asking; a later one would make this
                    # round depend on which arrived first)
                    waiting.append(nb.id)
                    continue
                m = nb.by_round[min(later)]
            msgs[nb.id] = m
        if waiting:
            if self.cfg.clocked:
                self._waiting = tuple(waiting)
            return False
        for nb in present:
            nb.strict = False
        # A later round's message is newer than this module's phase by the rounds between.
        self._update(msgs, now, {nid: float(r - m.seq) for nid, m in msgs.items()})
        for nb in self.neighbours.values():
            nb.by_round = {s: m for s, m in nb.by_round.items() if s >= self.seq - 1}
        self._publish(now)
        return True

    def _async_step(self, now: float) -> bool:
        """An update from the latest values held. Not before every present neighbour has
        been heard once: a module that judged its own reading before knowing its
        neighbours' could not tell that it is an outlier (§IV-B rule 1)."""
        present = self._present(now)
        if any(nb.latest is None for nb in present):
            return False
        self._update({nb.id: nb.latest for nb in present}, now)
        for nb in self.neighbours.values():
            nb.by_round.clear()
        self._publish(now)
        return True

    def _clocked_step(self, now: float) -> None:
        """On a control step of the sim clock: a round if one is due (sync: once the barrier
        is met), then the setpoints for each tick of the step. The physics waits for them,
        so sim time follows the slowest module."""
        tick = self._tick
        if tick is None:
            return
        if 0 <= self._raw_tick < tick.tick:
            return  # this step's readings are still on their way: they come with its clock
        if self.state is None:
            if not self._can_start():
                return
            self._start(now)
        if tick.tick > 0 and tick.tick >= self._next_round_tick:
            if self.cfg.mode == "sync":
                if not self._try_sync_step(now):
                    return  # wait for the neighbours' previous round
                self._waiting, self._asked_at = (), None
                self._next_round_tick = tick.tick + self.cfg.round_steps * tick.ticks
            elif self._async_step(now):
                spread = self.cfg.round_steps * (1.0 + self.cfg.jitter * self._schedule.uniform(-1, 1))
                self._next_round_tick = tick.tick + max(1, int(round(spread))) * tick.ticks
        d = self.walking
        self._rest_or_walk()
        heading = self.heading_angle
        if self.resting or (self.cfg.gait == "heading" and heading is None):  # arrived, or no bearing told
            sp = np.zeros((tick.ticks, 8))
        elif self.cfg.gait == "heading":  # the robot's x and y fields, on this module's own links
            own_x, own_y = swapped([[self.phase, self.phase_y]], self.frame[:, 1] % 2 == 1)[0]
            sp = step_heading_setpoints(tick.time, tick.dt, tick.ticks, own_x, own_y, heading,
                                        self.cfg.cycle_seconds, self.cfg.gait_L, HEADING_SCHEME)
        else:
            sp = step_setpoints(tick.time, tick.dt, tick.ticks, self.phase, d, self.cfg.cycle_seconds,
                                self.cfg.gait_L)
        self._out.append(Publish("act", ActMsg(self.me, tick.tick, tuple(float(x) for x in sp.ravel()),
                                               d, float(self.phase), self.resting, heading=heading,
                                               phase_y=float(self.phase_y) if self.cfg.gait == "heading" else None,
                                               frame=None if self.frame is None else int(self.frame[0, 1])
                                               ).to_wire()))
        self._tick = None

    def _rest_or_walk(self) -> None:
        """Arriving: the robot's best reading (the confidence this module holds, which the
        robot agrees on) has reached ``arrive_at`` — rest; it has fallen two grid steps below
        it (the light moved away, or was a stale value now forgotten) — walk again."""
        if self.cfg.arrive_at is None:
            return
        held = float(self.state.confidence[0])
        if self.cfg.arrival == "under":  # the light is under the robot, and still there
            self.resting = self.under >= 0 and held >= UNDER_READING - GRID_EPS
        else:
            self.resting = rests(self.resting, held, self.cfg.arrive_at, self.cfg.sensor_step)

    def _publish(self, now: float) -> None:
        s = self.state
        ok = self.reading.valid()[0]
        source = {f: int(getattr(s, f)[0]) for f in SOURCE_FIELDS if hasattr(s, f)}
        if self.estimate is not None:
            source.update({f: int(getattr(self.estimate, f)[0]) for f in ESTIMATE_FIELDS},
                          step=float(self.phase - self.phase_prev), step_y=float(self.phase_y - self.phase_y_prev))
        if self.frame is not None:
            source.update(frame_lead=int(self.frame[0, 0]), frame=int(self.frame[0, 1]))
        held_bearing = float(s.bearing[0])
        msg = StateMsg(self.me, int(self.seq), int(s.direction[0]), float(s.confidence[0]),
                       float(s.tie[0]), float(self.reading.confidence[0]) if ok else None,
                       float(self.phase), heading=self.walking, under=self.under, phase_y=float(self.phase_y),
                       bearing=None if math.isnan(held_bearing) else held_bearing, **source)
        self.latest_state = msg.to_wire()
        keep = self._recent[-2:-1] if self._recent and self._recent[-1][0] == msg.seq else self._recent[-1:]
        self._recent = keep + [(msg.seq, self.latest_state)]  # a repeat of a round replaces it
        self._last_publish = now
        self._out.append(Publish("state", self.latest_state))
