"""Every message amorph sends: frozen dataclasses packed as msgpack maps with a schema
version. :func:`decode` validates after unpacking (msgpack happily decodes a list where a
map belongs, and NaN): anything malformed, oversized, of another schema or non-finite
raises :class:`WireError`, which receivers count and drop — never a crash.
"""
from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from functools import cache
from typing import ClassVar

import msgpack

SCHEMA = 3
MAX_BYTES = 4096
SETPOINTS_PER_TICK = 8
MAX_CONTROL_TICKS = 20  # ticks per control step (20 × 8 setpoints fit in MAX_BYTES)
MAX_ITEMS = 64  # longest list other than setpoints (subscriptions, detections, faults)
MAX_FIELDS = 32  # largest map: a message's own fields, or InfoMsg.received

# msgpack refuses a longer container before building it. Derived from the limits above,
# so a message the validators accept always unpacks.
_UNPACK_LIMITS = dict(max_array_len=max(SETPOINTS_PER_TICK * MAX_CONTROL_TICKS, MAX_ITEMS),
                      max_map_len=MAX_FIELDS, max_str_len=2048, max_bin_len=0, max_ext_len=0)


class WireError(ValueError):
    """A payload that is not a valid message of the expected type."""


def _num(v, name, *, lo=-math.inf, hi=math.inf, integer=False, optional=False):
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise WireError(f"{name}: expected a number, got {type(v).__name__}")
    if integer:
        if not isinstance(v, int):
            raise WireError(f"{name}: expected a whole number, got {v!r}")
    elif not math.isfinite(v):
        raise WireError(f"{name}: not finite")
    if not lo <= v <= hi:
        raise WireError(f"{name}: {v!r} outside [{lo}, {hi}]")
    return v if integer else float(v)


def _bool(v, name):
    if not isinstance(v, bool):
        raise WireError(f"{name}: expected a boolean")
    return v


def _vec(v, name, n, **kw):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise WireError(f"{name}: expected a list of {n}")
    return tuple(_num(x, f"{name}[{k}]", **kw) for k, x in enumerate(v))


def _steps(v, name):
    """SETPOINTS_PER_TICK setpoints per tick, one to MAX_CONTROL_TICKS ticks."""
    n = SETPOINTS_PER_TICK
    if not isinstance(v, (list, tuple)) or not v or len(v) % n or len(v) > n * MAX_CONTROL_TICKS:
        raise WireError(f"{name}: expected {n} setpoints per tick for 1…{MAX_CONTROL_TICKS} ticks")
    return _vec(v, name, len(v), lo=0.0, hi=1.0)


def _items(v, name, strings=False):
    """A list of at most MAX_ITEMS (of strings only, if ``strings``)."""
    if not isinstance(v, list) or len(v) > MAX_ITEMS:
        raise WireError(f"{name}: expected a list of at most {MAX_ITEMS}")
    if strings and not all(isinstance(x, str) for x in v):
        raise WireError(f"{name}: expected a list of strings")
    return v


_ID = dict(lo=0, hi=1_000_000, integer=True)
_SEQ = dict(lo=0, hi=2**62, integer=True)
_PHASE = dict(lo=-1e9, hi=1e9)
_HOPS = dict(lo=0, hi=(1 << 16) - 1, integer=True)  # below core.phase.HOP_LIMIT


def _fields_by_spec(d: dict, spec) -> dict:
    """``d``'s fields checked by ``spec`` ((name, bounds of :func:`_num`) pairs, all bounds
    finite). Every value is first tried in one pass with exact types (what msgpack makes);
    only if one fails does :func:`_num` go through them for the error that says why."""
    out = {}
    for name, kw in spec:
        v = d[name]
        t = type(v)
        if v is None and kw.get("optional"):
            out[name] = None
        elif kw.get("integer"):
            if t is not int or not kw["lo"] <= v <= kw["hi"]:
                break
            out[name] = v
        elif (t is float or t is int) and kw["lo"] <= v <= kw["hi"]:  # NaN and ±inf fail here
            out[name] = float(v)
        else:
            break
    else:
        return out
    return {name: _num(d[name], name, **kw) for name, kw in spec}


@dataclass(frozen=True)
class Message:
    TYPE: ClassVar[str] = ""

    def to_wire(self) -> bytes:
        body = {"v": SCHEMA, "t": self.TYPE}
        for name in _order(type(self)):
            val = getattr(self, name)
            if val is None and name in _LEFT_OUT_WHEN_NONE:
                continue  # absent on the wire: the same bytes as before the field existed
            body[name] = list(val) if isinstance(val, tuple) else val
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def _check(cls, d: dict) -> dict:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    @classmethod
    def from_wire(cls, payload: bytes):
        d = _unpack(payload)
        if d.get("t") != cls.TYPE:
            raise WireError(f"expected a {cls.TYPE!r} message, got {d.get('t')!r}")
        d = cls._fill(d)
        names = _names(cls)
        missing = names - d.keys()
        if missing:
            raise WireError(f"{cls.TYPE}: missing {sorted(missing)}")
        return cls(**cls._check(d))  # each _check reads its own fields only

    @classmethod
    def _fill(cls, d: dict) -> dict:
        """Fields with a default may be left out on the wire (docs/protocol.md marks them
        optional); every other field is required."""
        return {**_defaults(cls), **d}


@cache
def _order(cls) -> tuple[str, ...]:
    """The fields of ``cls`` in declaration order (the order they are packed in)."""
    return tuple(f.name for f in fields(cls))


@cache
def _names(cls) -> frozenset[str]:
    return frozenset(_order(cls))


@cache
def _defaults(cls) -> dict:
    """The fields of ``cls`` that may be left out on the wire, with their defaults."""
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


def _unpack(payload) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("payload is not bytes")
    if len(payload) > MAX_BYTES:
        raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_BYTES}")
    try:
        d = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, **_UNPACK_LIMITS)
    except Exception as exc:  # msgpack raises many types for bad bytes; all mean "drop it"
        raise WireError(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(d, dict):
        raise WireError(f"expected a map, got {type(d).__name__}")
    if type(d.get("v")) is not int or d["v"] != SCHEMA:  # 1.0 and True equal 1 in Python
        older = type(d.get("v")) is int and 0 < d["v"] < SCHEMA
        raise WireError(f"schema version {d.get('v')!r}, expected {SCHEMA}"
                        + (": a module of an older schema; schema 3 carries the heading gait's second "
                           "phase and its heading (docs/protocol.md §4.1)" if older else ""))
    return d


@dataclass(frozen=True)
class StateMsg(Message):
    """A module's state after ``seq`` updates: the value it holds (``direction``,
    ``confidence``, ``tie``), its own valid reading ``sensed`` (None if it has none, carried
    so neighbours can judge outliers, §IV-B), its phase, and the direction it walks
    (``heading``). The adaptive direction rule also carries where the value came from:
    ``src`` (the module that sensed it; −1: none, as the paper's rule keeps no source),
    ``stamp`` (that module's update count when it did), ``stale`` (updates since the stamp
    last advanced here), ``age`` (hops and updates since sensed) and a tombstone
    (``gone_src``, ``gone_stamp``: a source given up, −1 none); see
    :mod:`module_node.core.adaptive`. The accelerated phase rule also carries the module's
    last phase ``step`` (φ − φ before its last update) and its diameter estimate: ``lead``
    (−1: none, as Alg. 1 keeps none), ``hop``, ``beat``, ``far``, ``dhat``; see
    :func:`module_node.core.phase.estimate_update`. A robot that rests where the light is
    under it carries ``under``, the hops to the nearest module the light is under (−1: none
    known; see :data:`module_node.protocol.ARRIVALS`). ``bearing`` goes with the value held:
    the light's bearing, radians from east, where the value was sensed (None: none told; see
    :func:`module_node.sensing.bearing`). Under the heading gait ``phase`` is φx and
    ``phase_y`` φy, with ``step_y`` its last step (see :data:`module_node.rounds.GAITS`), the
    robot's x and y in the frame of module ``frame_lead``, from which the sender is turned
    ``frame`` quarter turns (:mod:`module_node.core.frames`; None: left out, as the paper's
    gait does)."""

    TYPE: ClassVar[str] = "state"
    module: int
    seq: int
    direction: int
    confidence: float
    tie: float
    sensed: float | None
    phase: float
    heading: int = 0
    src: int = -1
    stamp: int = 0
    stale: int = 0
    age: int = 0
    gone_src: int = -1
    gone_stamp: int = -1
    step: float = 0.0
    lead: int = -1
    hop: int = 0
    beat: int = 0
    far: int = 0
    dhat: int = 0
    under: int = -1
    bearing: float | None = None
    phase_y: float = 0.0
    step_y: float = 0.0
    frame_lead: int | None = None
    frame: int | None = None

    @classmethod
    def _fill(cls, d):
        # a module of the paper's rule may send none of the adaptive fields: it walks
        # the direction it holds
        if "heading" not in d and "direction" in d:
            d = {**d, "heading": d["direction"]}
        return super()._fill(d)

    _SPEC: ClassVar[tuple] = (
        ("module", _ID), ("seq", _SEQ), ("direction", dict(lo=0, hi=4, integer=True)),
        ("confidence", dict(lo=0.0, hi=1.0)), ("tie", dict(lo=-1.0, hi=1.0)),
        ("sensed", dict(lo=0.0, hi=1.0, optional=True)), ("phase", _PHASE),
        ("heading", dict(lo=0, hi=4, integer=True)), ("src", dict(lo=-1, hi=_ID["hi"], integer=True)),
        ("stamp", _SEQ), ("stale", _SEQ), ("age", _SEQ),
        ("gone_src", dict(lo=-1, hi=_ID["hi"], integer=True)),
        ("gone_stamp", dict(lo=-1, hi=_SEQ["hi"], integer=True)), ("step", _PHASE),
        ("lead", dict(lo=-1, hi=_ID["hi"], integer=True)), ("hop", _HOPS), ("beat", _SEQ),
        ("far", _HOPS), ("dhat", _HOPS), ("under", dict(lo=-1, hi=_HOPS["hi"], integer=True)),
        ("bearing", dict(lo=-math.pi, hi=math.pi, optional=True)), ("phase_y", _PHASE), ("step_y", _PHASE),
        ("frame_lead", dict(lo=0, hi=_ID["hi"], integer=True, optional=True)),
        ("frame", dict(lo=0, hi=3, integer=True, optional=True)))

    @classmethod
    def _check(cls, d):
        return _fields_by_spec(d, cls._SPEC)


@dataclass(frozen=True)
class SenseMsg(Message):
    """Raw per-face sensor readings (faces in slot order east, west, north, south). ``tick``:
    the clock tick whose control step they are for (the physics sends them with that
    ``ClockMsg``); −1 (the default) for readings that go with no particular step. ``faces``:
    what the module touches now, when that changed (a connector opened) — in the same message
    as the readings, so that no step is computed with one and not the other; None (the
    default) when unchanged; ``touching`` goes with it as in :class:`FacesMsg`."""

    TYPE: ClassVar[str] = "sense"
    module: int
    readings: tuple[float, float, float, float]
    tick: int = -1
    faces: tuple[int, int, int, int] | None = None
    touching: tuple[int, int, int, int] | None = None

    @classmethod
    def _check(cls, d):
        faces = d["faces"]
        return dict(module=_num(d["module"], "module", **_ID),
                    readings=_vec(d["readings"], "readings", 4, lo=0.0, hi=1.0),
                    tick=_num(d["tick"], "tick", lo=-1, hi=_SEQ["hi"], integer=True),
                    faces=None if faces is None else _vec(faces, "faces", 4, lo=-1, hi=1_000_000, integer=True),
                    touching=_touching(d["touching"], faces))


#: Optional fields left off the wire when None (their default), so an unturned robot's
#: messages are what they were before modules could be turned.
_LEFT_OUT_WHEN_NONE = frozenset({"touching", "frame_lead", "frame"})


def _touching(value, faces):
    """``touching``: per face, the neighbour's own face (1–4) that touches it, −1 exactly
    where ``faces`` has a free face; None (absent): every neighbour touches by the opposite
    face (no module is turned)."""
    if value is None:
        return None
    out = _vec(value, "touching", 4, lo=-1, hi=4, integer=True)
    if 0 in out:
        raise WireError("touching: a face is 1-4, or -1 where it is free, got 0")
    if faces is None or [f < 0 for f in out] != [int(f) < 0 for f in faces]:
        raise WireError("touching: -1 exactly where faces has a free face, and only with faces")
    return out


@dataclass(frozen=True)
class FacesMsg(Message):
    """Neighbour id on each of the module's own faces (slot order), −1 where the face is
    free; ``touching``: for each face, which of the neighbour's own faces touches it (1–4,
    −1 free), so the module can tell how the neighbour is turned
    (:func:`module_node.core.frames.relative_turn`); None: every neighbour by the opposite
    face, as when no module is turned."""

    TYPE: ClassVar[str] = "faces"
    module: int
    faces: tuple[int, int, int, int]
    touching: tuple[int, int, int, int] | None = None

    @classmethod
    def _check(cls, d):
        return dict(module=_num(d["module"], "module", **_ID),
                    faces=_vec(d["faces"], "faces", 4, lo=-1, hi=1_000_000, integer=True),
                    touching=_touching(d["touching"], d["faces"]))


@dataclass(frozen=True)
class ClockMsg(Message):
    """Bridge → modules: a control step. It covers ``ticks`` ticks of ``dt`` sim seconds
    from tick ``tick`` (sim time ``time``); every live module answers with one
    :class:`ActMsg` holding its setpoints for each of those ticks."""

    TYPE: ClassVar[str] = "clock"
    tick: int
    time: float
    ticks: int
    dt: float

    @classmethod
    def _check(cls, d):
        return dict(tick=_num(d["tick"], "tick", **_SEQ), time=_num(d["time"], "time", lo=0.0),
                    ticks=_num(d["ticks"], "ticks", lo=1, hi=MAX_CONTROL_TICKS, integer=True),
                    dt=_num(d["dt"], "dt", lo=1e-6, hi=10.0))


@dataclass(frozen=True)
class ActMsg(Message):
    """A module's actuator setpoints for the control step starting at ``tick``: eight per
    tick (order ``core.gait.ACTUATORS``), ticks one after the other (``ticks`` of them).
    ``direction`` is the one it walks (or would: ``resting`` says it has arrived at the
    light and holds its actuators retracted). Under the heading gait ``heading`` is the
    bearing it walks toward (radians from east; None: none told, and it stands still),
    ``phase_y`` its second field, φy (``phase`` is φx), and ``frame`` its turn from the
    robot's frame, in which both fields are (None under the paper's gait, left out)."""

    TYPE: ClassVar[str] = "act"
    module: int
    tick: int
    setpoints: tuple[float, ...]
    direction: int
    phase: float
    resting: bool = False
    heading: float | None = None
    phase_y: float | None = None
    frame: int | None = None

    @property
    def ticks(self) -> int:
        return len(self.setpoints) // SETPOINTS_PER_TICK

    def at(self, i: int) -> tuple[float, ...]:
        """The eight setpoints for tick ``self.tick + i``."""
        n = SETPOINTS_PER_TICK
        return self.setpoints[n * i:n * i + n]

    @classmethod
    def _check(cls, d):
        return dict(module=_num(d["module"], "module", **_ID), tick=_num(d["tick"], "tick", **_SEQ),
                    setpoints=_steps(d["setpoints"], "setpoints"),
                    direction=_num(d["direction"], "direction", lo=0, hi=4, integer=True),
                    phase=_num(d["phase"], "phase", **_PHASE), resting=_bool(d["resting"], "resting"),
                    heading=None if d.get("heading") is None else _num(d["heading"], "heading", lo=-math.pi, hi=math.pi),
                    phase_y=None if d.get("phase_y") is None else _num(d["phase_y"], "phase_y", **_PHASE),
                    frame=None if d.get("frame") is None else _num(d["frame"], "frame", lo=0, hi=3, integer=True))


@dataclass(frozen=True)
class SimControlMsg(Message):
    """Orchestrator → bridge: run the physics for ``ticks`` ticks (lockstep)."""

    TYPE: ClassVar[str] = "simctl"
    ticks: int

    @classmethod
    def _check(cls, d):
        return dict(ticks=_num(d["ticks"], "ticks", lo=0, hi=10**9, integer=True))


@dataclass(frozen=True)
class SimStatusMsg(Message):
    """Bridge → observers: where the physics is (``time``: sim seconds since tick 0; sent
    once per control step). ``late``: control steps at which some live module's setpoints
    had not come in by the deadline (its last ones were used). ``latches``: every connector
    latched so far, four numbers each (module a, a's face slot 0-3, module b, b's slot), so
    an observer that missed a status still learns them all."""

    TYPE: ClassVar[str] = "simstatus"
    tick: int
    ticks: int
    time: float
    x: float
    y: float
    late: int
    done: bool
    latches: tuple[int, ...] = ()

    @classmethod
    def _check(cls, d):
        v = d["latches"]
        if not isinstance(v, (list, tuple)) or len(v) % 4 or len(v) > 4 * MAX_ITEMS:
            raise WireError(f"latches: expected four numbers per latch, at most {MAX_ITEMS} latches")
        latches = _vec(v, "latches", len(v), lo=0, hi=_ID["hi"], integer=True)
        if any(s > 3 for s in latches[1::2]):
            raise WireError("latches: a face slot is 0-3")
        return dict(tick=_num(d["tick"], "tick", **_SEQ), ticks=_num(d["ticks"], "ticks", **_SEQ),
                    time=_num(d["time"], "time", lo=0.0), x=_num(d["x"], "x"), y=_num(d["y"], "y"),
                    late=_num(d["late"], "late", **_SEQ), done=_bool(d["done"], "done"), latches=latches)


@dataclass(frozen=True)
class FaultMsg(Message):
    """An injected sensor fault, as its spec string (parsed by ``module_node.faults``)."""

    TYPE: ClassVar[str] = "fault"
    module: int
    spec: str

    @classmethod
    def _check(cls, d):
        if not isinstance(d["spec"], str):
            raise WireError("spec: expected a string")
        return dict(module=_num(d["module"], "module", **_ID), spec=d["spec"])


@dataclass(frozen=True)
class InfoMsg(Message):
    """A module's report of itself (its ``info`` queryable): what it subscribed to, what it
    received from which key, how many messages it dropped as invalid, and how many of its
    neighbours' state messages never arrived (gaps in their ``seq``)."""

    TYPE: ClassVar[str] = "info"
    module: int
    seq: int
    subscriptions: tuple[str, ...]
    received: dict
    dropped: int
    missed: int
    pid: int
    detections: tuple = ()  # (neighbour, epoch seconds, came back?) as liveliness told

    def to_wire(self) -> bytes:
        return msgpack.packb({"v": SCHEMA, "t": self.TYPE, "module": self.module, "seq": self.seq,
                              "subscriptions": list(self.subscriptions),
                              "received": dict(self.received), "dropped": self.dropped,
                              "missed": self.missed, "pid": self.pid,
                              "detections": [list(d) for d in self.detections]}, use_bin_type=True)

    @classmethod
    def _check(cls, d):
        subs, rec = _items(d["subscriptions"], "subscriptions", strings=True), d["received"]
        if not isinstance(rec, dict) or not all(isinstance(k, str) and isinstance(v, int)
                                                and not isinstance(v, bool) for k, v in rec.items()):
            raise WireError("received: expected a map of key to count")
        return dict(module=_num(d["module"], "module", **_ID), seq=_num(d["seq"], "seq", **_SEQ),
                    subscriptions=tuple(subs), received=rec,
                    dropped=_num(d["dropped"], "dropped", **_SEQ),
                    missed=_num(d["missed"], "missed", **_SEQ),
                    detections=_detections(d["detections"]),
                    pid=_num(d["pid"], "pid", lo=0, hi=2**31, integer=True))


def _detections(v) -> tuple:
    _items(v, "detections")
    out = []
    for k, item in enumerate(v):
        if not (isinstance(item, list) and len(item) == 3 and isinstance(item[2], bool)):
            raise WireError(f"detections[{k}]: expected [neighbour, time, back]")
        out.append((_num(item[0], "neighbour", **_ID), _num(item[1], "time", lo=0.0), item[2]))
    return tuple(out)


@dataclass(frozen=True)
class RunMsg(Message):
    """The parameters of a run, as the orchestrator's ``run`` queryable gives them, so a
    launcher on another host starts its modules exactly as the local ones were started.

    ``settings``: what every module is told, by setting name, as
    :func:`module_node.wire.config.run_settings` gives them (every field of the module's
    config but its id; ``faults`` the sensor fault specs of every module);
    :meth:`config` is one module's config from them. On the wire the settings of
    :attr:`TOP` are fields of the message itself, as schema 2 had them from the start,
    and every other one is an entry of the map ``settings``, so that no map outgrows
    ``MAX_FIELDS`` and a receiver that knows only the first ones still reads them."""

    TYPE: ClassVar[str] = "run"
    #: The settings carried as fields of the message; the first seven are required.
    TOP: ClassVar[tuple[str, ...]] = ("mode", "period", "seed", "alpha", "outlier_margin", "phases",
                                      "faults", "direction", "phase_rule")
    REQUIRED: ClassVar[tuple[str, ...]] = TOP[:7]
    shape: str  # the shape as a text grid
    shape_name: str
    settings: dict
    lease_ms: int

    def to_wire(self) -> bytes:
        top = {k: self.settings[k] for k in self.TOP if k in self.settings}
        rest = {k: v for k, v in self.settings.items() if k not in self.TOP}
        return msgpack.packb({"v": SCHEMA, "t": self.TYPE, "shape": self.shape, "shape_name": self.shape_name,
                              **top, "lease_ms": self.lease_ms, "settings": rest}, use_bin_type=True)

    @classmethod
    def from_wire(cls, payload):
        d = _unpack(payload)
        if d.get("t") != cls.TYPE:
            raise WireError(f"expected a {cls.TYPE!r} message, got {d.get('t')!r}")
        missing = {"shape", "shape_name", "lease_ms", *cls.REQUIRED} - d.keys()
        if missing:
            raise WireError(f"{cls.TYPE}: missing {sorted(missing)}")
        for k in ("shape", "shape_name"):
            if not isinstance(d[k], str):
                raise WireError(f"{k}: expected a string")
        _items(d["faults"], "faults", strings=True)
        rest = d.get("settings", {})
        if not isinstance(rest, dict):
            raise WireError("settings: expected a map of setting name to value")
        twice = sorted(set(rest) & set(cls.TOP))
        if twice:
            raise WireError(f"settings: {twice} are fields of the message, not entries of settings")
        settings = {**{k: d[k] for k in cls.TOP if k in d}, **rest}
        from module_node.wire.config import SettingError, run_config  # it imports the protocol, which imports this

        try:
            run_config(settings, 0)  # every setting and every fault checked, as a module reads them
        except SettingError as exc:
            raise WireError(f"run settings: {exc}") from None
        return cls(d["shape"], d["shape_name"], settings,
                   _num(d["lease_ms"], "lease_ms", lo=1, hi=10**7, integer=True))

    def config(self, module: int):
        """Module ``module``'s :class:`~module_node.protocol.ProtocolConfig`: the run's
        settings, its id and its own sensor faults."""
        from module_node.wire.config import run_config

        return run_config(self.settings, module)


def decode(cls: type[Message], payload) -> Message:
    """``cls.from_wire(payload)``; raises :class:`WireError` on anything invalid."""
    return cls.from_wire(payload)


__all__ = ["SCHEMA", "MAX_BYTES", "WireError", "Message", "StateMsg", "SenseMsg", "FacesMsg",
           "ClockMsg", "ActMsg", "FaultMsg", "InfoMsg", "RunMsg", "SimControlMsg", "SimStatusMsg", "decode"]
