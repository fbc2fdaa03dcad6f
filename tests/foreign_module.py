#!/usr/bin/env python3
"""A "foreign" amorph module written from docs/protocol.md alone.

It imports nothing from amorph: only zenoh (eclipse-zenoh), msgpack and the
standard library.  It takes a module's place in an `amorph consensus --engine
processes` robot (unclocked) or, clocked (§8), in a robot that walks in `amorph run
--external`; keeps the wire contract of docs/protocol.md and runs the paper's
direction consensus (§7.2) or the adaptive rule (§7.5), then Alg. 1 or the accelerated
phase rule (§7.3, docs/phase_accelerated.md), in sync (§6.1) or async (§6.2) rounds;
clocked, it sends setpoints (§8) and rests by the arrival rule (§8.1, `near`). It walks
the paper's gait (one phase field) or the heading gait (`--gait heading`: two phase
fields with fixed offsets and a quarter lock, §7.3, toward the bearing held, §7.1 step 5
and §8). It may be turned, and its neighbours too (§1, "Turned modules"): it reads which
of a neighbour's faces touches each of its own (`touching`), turns what a neighbour sends
into its own frame, and under the heading gait agrees with the robot on its frame (§7.3,
"The robot's frame").

    python tests/foreign_module.py --robot R --id I --connect tcp/127.0.0.1:PORT \
        [--mode sync|async] [--period S] [--seed N] [--alpha A] [--outlier-margin M]
    python tests/foreign_module.py ARGS…   # ARGS: OUT/run.json → external → "<id>"

It takes the options of §5.1. Parameters not given on the command line are taken from
the run's `RunMsg` (a get on `amorph/<robot>/run`, §3/§13; not when clocked), else from
the defaults of §5.1. It refuses (exit 2) what it does not implement: `--arrival under`,
`--secure`, link faults.

Exit codes (§5.1): 0 after SIGTERM/SIGINT (or when the orchestrator / parent is gone),
2 on bad arguments, 3 when the zenoh session cannot be opened.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import queue
import random
import re
import signal
import sys
import threading
import time

import msgpack

# --------------------------------------------------------------------------- constants

SCHEMA = 3
MAX_PAYLOAD = 4096
MAX_STR = 2048
MAX_MAP = 32
MAX_ARRAY = 64
MAX_ID = 1_000_000
MAX_SEQ = 2**62
PHASE_LIMIT = 1e9
SIGMA_TIE = 0.001
REPUBLISH_S = 0.25
GRACE_S = 10.0
ROBOT_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")

# direction d -> opposite d'
OPPOSITE = {0: 0, 1: 2, 2: 1, 3: 4, 4: 3}
DIR_NAMES = {"east": 1, "west": 2, "north": 3, "south": 4, "e": 1, "w": 2, "n": 3, "s": 4}


class Invalid(Exception):
    """A payload that must be dropped and counted (§4.2)."""


# --------------------------------------------------------------------------- encoding


def encode(t: str, fields: list[tuple[str, object]]) -> bytes:
    """One msgpack map: v, t first, then the fields in table order; floats float64."""
    d: dict = {"v": SCHEMA, "t": t}
    for k, v in fields:
        d[k] = v
    return msgpack.packb(d, use_bin_type=True, use_single_float=False)


#: The adaptive rule's fields of a StateMsg (§4.3, §7.5), in table order.
ADAPTIVE_FIELDS = ("src", "stamp", "stale", "age", "gone_src", "gone_stamp")


def _wire(v):
    """An optional field's value as sent: nil, a float64, or an int."""
    return v if v is None or isinstance(v, float) else int(v)


def state_bytes(module, seq, direction, confidence, tie, sensed, phase, extra=()) -> bytes:
    """A StateMsg; ``extra``: optional fields (name, value) after the seven of the paper
    (an int stays an int, a float is a float64, None is nil)."""
    return encode(
        "state",
        [
            ("module", int(module)),
            ("seq", int(seq)),
            ("direction", int(direction)),
            ("confidence", float(confidence)),
            ("tie", float(tie)),
            ("sensed", None if sensed is None else float(sensed)),
            ("phase", float(phase)),
            *[(k, _wire(v)) for k, v in extra],
        ],
    )


def act_bytes(module, tick, setpoints, direction, phase, resting, heading=(), phase_y=(), frame=None) -> bytes:
    """An ActMsg (§4.3); ``heading`` and ``phase_y`` (the heading gait's, a float or None)
    are left out when not given (the paper's gait), and so is ``frame`` (the heading gait's
    turn from the robot's frame, §7.3) when None."""
    fields = [("module", int(module)), ("tick", int(tick)), ("setpoints", [float(x) for x in setpoints]),
              ("direction", int(direction)), ("phase", float(phase)), ("resting", bool(resting))]
    if heading != ():
        fields.append(("heading", None if heading is None else float(heading)))
    if phase_y != ():
        fields.append(("phase_y", None if phase_y is None else float(phase_y)))
    if frame is not None:
        fields.append(("frame", int(frame)))
    return encode("act", fields)


# --------------------------------------------------------------------------- validation (§4.2)


def _walk(obj, depth=0):
    if depth > 32:
        raise Invalid("too deep")
    if isinstance(obj, (bytes, bytearray, memoryview, msgpack.ExtType, msgpack.Timestamp)):
        raise Invalid("bin/ext")
    if isinstance(obj, str):
        if len(obj.encode("utf-8")) > MAX_STR:
            raise Invalid("str too long")
    elif isinstance(obj, dict):
        if len(obj) > MAX_MAP:
            raise Invalid("map too large")
        for k, v in obj.items():
            _walk(k, depth + 1)
            _walk(v, depth + 1)
    elif isinstance(obj, (list, tuple)):
        if len(obj) > MAX_ARRAY:
            raise Invalid("array too long")
        for v in obj:
            _walk(v, depth + 1)


def decode(payload: bytes, expected_t: str) -> dict:
    if len(payload) > MAX_PAYLOAD:
        raise Invalid("too long")
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=False,
            use_list=True,
            max_str_len=MAX_STR,
            max_array_len=MAX_ARRAY,
            max_map_len=MAX_MAP,
            max_bin_len=0,
            max_ext_len=0,
        )
    except Exception as e:  # not msgpack, extra data, limits, bad utf-8
        raise Invalid(f"undecodable: {e}") from None
    _walk(obj)
    if not isinstance(obj, dict):
        raise Invalid("not a map")
    for k in obj:
        if not isinstance(k, str):
            raise Invalid("non-str key")
    v = obj.get("v")
    if type(v) is not int or v != SCHEMA:  # accept only the integer 3
        raise Invalid("version")
    if obj.get("t") != expected_t or type(obj.get("t")) is not str:
        raise Invalid("type")
    return obj


def f_int(m, name, lo, hi):
    if name not in m:
        raise Invalid(f"missing {name}")
    x = m[name]
    if type(x) is not int or not (lo <= x <= hi):
        raise Invalid(f"bad {name}")
    return x


def _num(x, name):
    if type(x) is bool or not isinstance(x, (int, float)):
        raise Invalid(f"bad {name}")
    x = float(x)
    if not math.isfinite(x):
        raise Invalid(f"non-finite {name}")
    return x


def f_float(m, name, lo, hi, nil=False):
    if name not in m:
        raise Invalid(f"missing {name}")
    x = m[name]
    if x is None:
        if nil:
            return None
        raise Invalid(f"nil {name}")
    x = _num(x, name)
    if not (lo <= x <= hi):
        raise Invalid(f"range {name}")
    return x


def f_str(m, name):
    if name not in m or type(m[name]) is not str:
        raise Invalid(f"bad {name}")
    return m[name]


def opt_int(m, name, lo, hi, default):
    return f_int(m, name, lo, hi) if name in m else default


def opt_float(m, name, lo, hi, default, nil=False):
    return f_float(m, name, lo, hi, nil) if name in m else default


def parse_state(payload):
    m = decode(payload, "state")
    out = {
        "module": f_int(m, "module", 0, MAX_ID),
        "seq": f_int(m, "seq", 0, MAX_SEQ),
        "direction": f_int(m, "direction", 0, 4),
        "confidence": f_float(m, "confidence", 0.0, 1.0),
        "tie": f_float(m, "tie", -1.0, 1.0),
        "sensed": f_float(m, "sensed", 0.0, 1.0, nil=True),
        "phase": f_float(m, "phase", -PHASE_LIMIT, PHASE_LIMIT),
    }
    # the optional fields of §4.3, at their defaults when absent
    out["heading"] = opt_int(m, "heading", 0, 4, out["direction"])
    out["src"] = opt_int(m, "src", -1, MAX_ID, -1)
    out["stamp"] = opt_int(m, "stamp", 0, MAX_SEQ, 0)
    out["stale"] = opt_int(m, "stale", 0, MAX_SEQ, 0)
    out["age"] = opt_int(m, "age", 0, MAX_SEQ, 0)
    out["gone_src"] = opt_int(m, "gone_src", -1, MAX_ID, -1)
    out["gone_stamp"] = opt_int(m, "gone_stamp", -1, MAX_SEQ, -1)
    out["under"] = opt_int(m, "under", -1, 65535, -1)
    # the accelerated phase rule's (§7.3)
    out["step"] = opt_float(m, "step", -PHASE_LIMIT, PHASE_LIMIT, 0.0)
    out["lead"] = opt_int(m, "lead", -1, MAX_ID, -1)
    for name in ("hop", "far", "dhat"):
        out[name] = opt_int(m, name, 0, 65535, 0)
    out["beat"] = opt_int(m, "beat", 0, MAX_SEQ, 0)
    # the heading gait's (§4.3, §7.1 step 5, §7.3)
    out["bearing"] = opt_float(m, "bearing", -math.pi, math.pi, None, nil=True)
    out["phase_y"] = opt_float(m, "phase_y", -PHASE_LIMIT, PHASE_LIMIT, 0.0)
    out["step_y"] = opt_float(m, "step_y", -PHASE_LIMIT, PHASE_LIMIT, 0.0)
    # the robot's frame (§7.3); left out (the paper's gait): lead −1, turn 0
    out["frame_lead"] = opt_int(m, "frame_lead", 0, MAX_ID, -1)
    out["frame"] = opt_int(m, "frame", 0, 3, 0)
    return out


def _faces_list(f):
    if not isinstance(f, list) or len(f) != 4:
        raise Invalid("faces")
    out = []
    for x in f:
        if type(x) is not int or not (-1 <= x <= MAX_ID):
            raise Invalid("face")
        out.append(x)
    return out


def _touching_list(t):
    """``touching`` (§4.3 faces): per face the neighbour's own face 1–4, −1 free; None when
    absent (every neighbour by the opposite face)."""
    if t is None:
        return None
    if not isinstance(t, list) or len(t) != 4:
        raise Invalid("touching")
    for x in t:
        if type(x) is not int or x not in (-1, 1, 2, 3, 4):
            raise Invalid("touching face")
    return list(t)


def parse_sense(payload, full=False):
    """(module, readings), or with ``full`` (module, readings, tick, faces or None,
    touching or None)."""
    m = decode(payload, "sense")
    mod = f_int(m, "module", 0, MAX_ID)
    r = m.get("readings")
    if not isinstance(r, list) or len(r) != 4:
        raise Invalid("readings")
    vals = []
    for x in r:
        x = _num(x, "reading")
        if not (0.0 <= x <= 1.0):
            raise Invalid("reading range")
        vals.append(x)
    tick = opt_int(m, "tick", -1, MAX_SEQ, -1)
    faces = m.get("faces")
    faces = None if faces is None else _faces_list(faces)
    touching = _touching_list(m.get("touching"))
    return (mod, vals, tick, faces, touching) if full else (mod, vals)


def parse_clock(payload):
    m = decode(payload, "clock")
    return {"tick": f_int(m, "tick", 0, MAX_SEQ), "time": f_float(m, "time", 0.0, math.inf),
            "ticks": f_int(m, "ticks", 1, 20), "dt": f_float(m, "dt", 1e-6, 10.0)}


def parse_faces(payload):
    """(module, faces, touching or None)."""
    m = decode(payload, "faces")
    return f_int(m, "module", 0, MAX_ID), _faces_list(m.get("faces")), _touching_list(m.get("touching"))


def parse_fault_msg(payload):
    m = decode(payload, "fault")
    return f_int(m, "module", 0, MAX_ID), f_str(m, "spec")


def parse_run(payload):
    m = decode(payload, "run")
    out = {}
    out["shape"] = f_str(m, "shape")
    out["mode"] = f_str(m, "mode")
    out["period"] = f_float(m, "period", 1e-4, 60.0)
    out["seed"] = f_int(m, "seed", -(2**63), 2**64)
    out["alpha"] = f_float(m, "alpha", 0.0, 1.0)
    out["outlier_margin"] = f_float(m, "outlier_margin", 0.0, 1.0)
    out["phases"] = f_str(m, "phases")
    faults = m.get("faults")
    if not isinstance(faults, list) or any(type(s) is not str for s in faults):
        raise Invalid("faults")
    out["faults"] = faults
    out["lease_ms"] = f_int(m, "lease_ms", 1, 10**7)
    for name in ("direction", "phase_rule"):  # optional (§4.3 run)
        if name in m:
            out[name] = f_str(m, name)
    rest = m.get("settings", {})
    if not isinstance(rest, dict):
        raise Invalid("settings")
    for name, value in rest.items():  # every other setting of §5.1, by name
        if name not in SETTINGS or name in out:
            continue  # one this module does not know: its default
        kind, _ = SETTINGS[name]
        if value is None or (type(value) is kind) or (kind is float and type(value) is int):
            out[name] = None if value is None else kind(value)
        else:
            raise Invalid(f"settings: {name}")
    return out


#: The settings of §5.1 this module takes (option --NAME with dashes), with their types and
#: defaults; a RunMsg gives them by the same names (§4.3).
SETTINGS = {
    "mode": (str, "sync"), "period": (float, 0.05), "jitter": (float, 0.2), "seed": (int, 0),
    "alpha": (float, 0.2), "outlier_margin": (float, 0.4), "direction": (str, "paper"),
    "phase_rule": (str, "paper"), "tie_noise": (float, 0.001), "stale_limit": (int, 12),
    "max_age": (int, 255), "hold": (int, 2), "band": (float, 0.1), "dwell": (int, 16), "prompt": (float, None),
    "phases": (str, "coordinated"), "gait": (str, "paper"), "initial_phase": (float, None),
    "sensor_step": (float, 0.05),
    "neighbour_grace": (float, GRACE_S), "republish": (float, REPUBLISH_S), "clocked": (bool, False),
    "round_steps": (int, 1), "gait_L": (float, 0.06), "cycle_seconds": (float, 4 * 0.06 / 0.023),
    "arrive_at": (float, None), "arrival": (str, "near"), "under_hop_cap": (int, 64),
}


def float_or_none(s: str):
    """A float, or ``none`` for no value (§5.1)."""
    return None if s == "none" else float(s)


def int_or_none(s: str):
    return None if s == "none" else int(s)


OPTION_TYPES = {float: float_or_none, int: int_or_none, str: str}


def settings_refused(p) -> str | None:
    """Why these settings cannot be run (None: they can)."""
    checks = [
        (p["mode"] in ("sync", "async"), f"mode {p['mode']!r}: sync or async"),
        (p["direction"] in ("paper", "adaptive"), f"direction {p['direction']!r}: paper or adaptive"),
        (p["phase_rule"] in ("paper", "accelerated"), f"phase rule {p['phase_rule']!r}: paper or accelerated"),
        (p["arrival"] == "near", f"arrival {p['arrival']!r}: only near is implemented"),
        (p["gait"] in ("paper", "heading"), f"gait {p['gait']!r}: paper or heading"),
        (p["prompt"] is None or 0 < p["prompt"] <= 1, "prompt must be in (0, 1] or none"),
        (p["phases"] in ("coordinated", "synchronized", "random"), f"phases {p['phases']!r}"),
        (p["alpha"] is not None and 0 < p["alpha"] <= 1, "alpha must be in (0, 1]"),
        (p["period"] is not None and p["period"] > 0, "period must be > 0"),
        (p["jitter"] is not None and 0 <= p["jitter"] < 1, "jitter must be in [0, 1)"),
        (p["arrive_at"] is None or 0 < p["arrive_at"] <= 1, "arrive-at must be in (0, 1]"),
        (all(p[k] is not None and p[k] >= 1 for k in ("stale_limit", "max_age", "hold", "dwell", "round_steps")),
         "stale-limit, max-age, hold, dwell and round-steps must be ≥ 1"),
        (all(p[k] is not None and p[k] > 0 for k in ("outlier_margin", "tie_noise", "sensor_step", "gait_L",
                                                     "cycle_seconds", "republish")),
         "outlier-margin, tie-noise, sensor-step, gait-l, cycle-seconds and republish must be > 0"),
        (p["band"] is not None and p["band"] >= 0 and p["neighbour_grace"] is not None
         and p["neighbour_grace"] >= 0, "band and neighbour-grace must be ≥ 0"),
    ]
    for ok, why in checks:
        if not ok:
            return why
    return None


# --------------------------------------------------------------------------- sensor faults (§4.3)


def parse_fault_spec(spec: str):
    """-> (id, fault) with fault None for `clear`; raises ValueError for anything else
    (process faults included: they never travel on the fault key)."""
    parts = spec.strip().split(":")
    if len(parts) < 3 or parts[0] != "sensor" or not re.fullmatch(r"[0-9]+", parts[1]):
        raise ValueError(f"not a sensor fault: {spec!r}")
    mid = int(parts[1])
    kind = parts[2]
    if kind == "stuck" and len(parts) in (4, 5):
        value = float(parts[3])  # any float, inf and nan included
        d = None
        if len(parts) == 5:
            s = parts[4].lower()
            if s in ("1", "2", "3", "4"):
                d = int(s)
            elif s in DIR_NAMES:
                d = DIR_NAMES[s]
            else:
                raise ValueError(f"bad direction in {spec!r}")
        return mid, ("stuck", value, d)
    if kind == "nan" and len(parts) == 3:
        return mid, ("nan",)
    if kind == "noise" and len(parts) == 4:
        sigma = float(parts[3])
        if not math.isfinite(sigma) or sigma < 0:
            raise ValueError(f"bad sigma in {spec!r}")
        return mid, ("noise", sigma)
    if kind == "clear" and len(parts) == 3:
        return mid, None
    raise ValueError(f"bad sensor fault: {spec!r}")


# --------------------------------------------------------------------------- turned modules (§1)

#: A quarter turn clockwise takes north → east → south → west → north; 0 (no direction)
#: stays 0.
CLOCKWISE = {0: 0, 3: 1, 1: 4, 4: 2, 2: 3}


def turned(d: int, q: int) -> int:
    """Direction (or face) ``d`` turned ``q`` quarter turns clockwise (q taken mod 4, so −1
    is a quarter turn counter-clockwise)."""
    for _ in range(q % 4):
        d = CLOCKWISE[d]
    return d


def relative_turn(a: int, b: int) -> int:
    """§1: the relative turn q = r_neighbour − r_own (mod 4) of a neighbour whose own face
    ``b`` touches my face ``a``: the q for which b turned q quarter turns clockwise is the
    face opposite a (east to west 0, east to south 1, east to east 2, east to north 3).
    0 where either is no face (a free face, or nothing told)."""
    if a not in (1, 2, 3, 4) or b not in (1, 2, 3, 4):
        return 0
    return next(q for q in range(4) if turned(b, q) == OPPOSITE[a])


def face_turns(faces, touching):
    """Each face slot's relative turn q (0 where free, and everywhere when ``touching`` is
    None: every neighbour then touches by the opposite face)."""
    if touching is None:
        return [0, 0, 0, 0]
    return [relative_turn(k + 1, touching[k]) if faces[k] >= 0 else 0 for k in range(4)]


def bearing_from(b, q: int):
    """§1: a bearing a neighbour of relative turn q sends, in my own frame: β − q·π/2
    wrapped to [−π, π); with q = 0 (and for no bearing, None) exactly as sent."""
    if b is None or q % 4 == 0:
        return b
    return (b - (q % 4) * (math.pi / 2) + math.pi) % (2 * math.pi) - math.pi


def message_in_my_frame(m: dict, q: int) -> dict:
    """A neighbour's message with its direction and bearing turned into my own frame (§1;
    nothing else it holds has a face). The message itself is not changed."""
    if q % 4 == 0:
        return m
    return {**m, "direction": turned(m["direction"], q), "bearing": bearing_from(m["bearing"], q)}


# --------------------------------------------------------------------------- pure maths (§7)


def on_grid(x, step=0.05):
    """§7.1 step 2: the nearest grid value, half up, clipped to [0, 1]."""
    k = math.floor(x / step + 0.5 + 1e-9)
    k = max(0, min(math.floor(1.0 / step + 1e-9), k))
    return k / 20 if step == 0.05 else round(k * step, 10)


def brightest(readings, step=0.05, keep=0):
    """§7.1 step 1, with the adaptive rule's face hysteresis (``keep``: the face of the
    previous perception, 0 for none) -> (d_R before any fault, c_R on the grid)."""
    b = 0
    for i in range(1, 4):
        if readings[i] > readings[b]:
            b = i
    c = on_grid(readings[b], step)
    if keep in (1, 2, 3, 4) and on_grid(readings[keep - 1], step) == c:
        return keep, c
    return b + 1, c


def perceive(readings, fault=None, rng=None, step=0.05, keep=0):
    """§7.1 -> (d_R, c_R, valid)."""
    d, c = brightest(readings, step, keep)
    if fault is not None:
        if fault[0] == "stuck":
            c = fault[1]
            if fault[2] is not None:
                d = fault[2]
        elif fault[0] == "nan":
            c = float("nan")
        elif fault[0] == "noise":
            c = min(1.0, max(0.0, c + (rng or random).gauss(0.0, fault[1])))
    valid = math.isfinite(c) and 0.0 <= c <= 1.0 and d in (1, 2, 3, 4)
    return d, c, valid


#: §7.1 step 5: a face's angle, radians counter-clockwise from east.
FACE_ANGLE = {1: 0.0, 2: math.pi, 3: math.pi / 2, 4: -math.pi / 2}
BEARING_SCALE = 4096  # the sensor's full resolution
BEARING_MIN = 8  # max(|Δx|, |Δy|) below this: no bearing


def bearing(readings):
    """§7.1 step 5: the light's bearing from the four raw readings (slot order E, W, N, S),
    or None where the faces cannot tell. q_f = round(r_f · 4096), half to even."""
    q = [round(float(x) * BEARING_SCALE) for x in readings]  # Python's round is half to even
    dx, dy = q[0] - q[1], q[2] - q[3]
    if max(abs(dx), abs(dy)) < BEARING_MIN:
        return None
    return math.atan2(dy, dx)


def fault_bearing(b, fault):
    """§7.1 step 5, the sensor fault on the bearing: `stuck` toward a face gives that
    face's angle, `stuck` with no face and `noise` leave it, `nan` makes it none."""
    if fault is None:
        return b
    if fault[0] == "stuck":
        return b if fault[2] is None else FACE_ANGLE[fault[2]]
    if fault[0] == "nan":
        return None
    return b


NO_PENDING = (-1, 0, 0, 0.0, 0.0)  # (id, seq, dir, conf, tie)


def direction_update(held, pending, reading, slots, margin, rng):
    """§7.2.

    held    = (d, c, tie, from_sensor)
    pending = (id, seq, dir, conf, tie)
    reading = (d_R, c_R, valid)
    slots   = list of 4: None (not present / free) or dict with id, direction,
              confidence, tie, sensed, seq
    -> (new_held, new_pending)
    """
    held, pending, _ = direction_round(held, pending, reading, slots, margin, rng)
    return held, pending


def picked_bearing(pick, held_bearing, reading_bearing, slots):
    """§7.2 step 4 / §7.5 step 9: the bearing that goes with the candidate picked (0 the
    held value, 1 the own reading, 2 + k slot k's message; None: nothing picked)."""
    if pick is None:
        return None
    if pick == 0:
        return held_bearing
    if pick == 1:
        return reading_bearing
    return slots[pick - 2].get("bearing")


def direction_round(held, pending, reading, slots, margin, rng):
    """§7.2 -> (new_held, new_pending, the candidate picked or None)."""
    dH, cH, tH, fsH = held
    dR, cR, valid = reading
    # 1. draws (every round)
    nu = rng.gauss(0.0, SIGMA_TIE)
    u = [rng.random() for _ in range(6)]
    present = [k for k in range(4) if slots[k] is not None]
    # 2. rule 1
    S = [slots[k]["sensed"] for k in present if slots[k]["sensed"] is not None]
    outlier = bool(valid and S and cR > max(S) + margin)
    # 3. rule 2
    offered = [slots[k] is not None and slots[k]["direction"] != 0 for k in range(4)]
    suspects = []
    for k in present:
        if not offered[k]:
            continue
        sk = slots[k]["sensed"]
        if sk is None:
            continue
        if valid:
            ref = cR
        else:
            others = [slots[j]["sensed"] for j in present if j != k and slots[j]["sensed"] is not None]
            ref = max(others) if others else -math.inf
        if math.isfinite(ref) and sk > ref + margin:
            suspects.append(k)
    gated = len(suspects) == 1
    blocked = False
    s = None
    new_pending = NO_PENDING
    if gated:
        s = suspects[0]
        m = slots[s]
        same = (pending[0], pending[2], pending[3], pending[4]) == (
            m["id"], m["direction"], m["confidence"], m["tie"])
        persisted = same and m["seq"] > pending[1]
        blocked = not persisted
        if same:
            new_pending = pending
        else:
            new_pending = (m["id"], m["seq"], m["direction"], m["confidence"], m["tie"])
    # 4. candidates: index -> [direction, confidence, tie]
    cand: dict[int, list] = {}
    c0 = dH != 0 and not (outlier and fsH)
    if c0:
        cand[0] = [dH, cH, tH]
    if valid and not outlier and not (c0 and cH >= cR):
        cand[1] = [dR, cR, 0.0]
    for k in range(4):
        if offered[k] and not (gated and blocked and k == s):
            m = slots[k]
            cand[2 + k] = [m["direction"], m["confidence"], m["tie"]]
    if not cand:
        return (0, 0.0, tH, False), new_pending, None

    def best_set():
        top = max((v[1], v[2]) for v in cand.values())
        return [i for i, v in cand.items() if (v[1], v[2]) == top]

    # 5. best set and tie-break on my own candidate only
    T = best_set()
    if len({cand[i][0] for i in T}) > 1:
        mine = [i for i in T if i in (0, 1)]
        if mine:
            cand[mine[0]][2] = cand[mine[0]][2] + nu
            T = best_set()
    # 6. pick: the neighbours' candidates take the keys in the order of their ids, not of
    # their faces (§1, "Turned modules"), so that a pick does not depend on how a module is
    # turned; absent faces last, by face
    order = sorted(range(4), key=lambda k: math.inf if slots[k] is None else slots[k]["id"])
    key = u[:2] + [0.0] * 4
    for rank, k in enumerate(order):
        key[2 + k] = u[2 + rank]
    pick = max(T, key=lambda i: key[i])
    d, c, t = cand[pick]
    fs = pick == 1 or (pick == 0 and fsH)
    return (d, c, t, fs), new_pending, pick


def desired_offset(d: int, face: int) -> float:
    """φ*_k for the neighbour on face `face` (1..4) when holding direction d (§7.3)."""
    if d == 0:
        return 0.0
    if face == d:
        return math.pi
    if face == OPPOSITE[d]:
        return -math.pi
    return 0.0


def phase_update(phi, d, slot_phases, alpha):
    """Alg. 1: slot_phases = list of 4, None for an absent slot."""
    terms = [slot_phases[k] - phi - desired_offset(d, k + 1) for k in range(4) if slot_phases[k] is not None]
    return phi + alpha * ordered_sum(terms)


def ordered_sum(terms):
    """§7.3: a sum over the faces is taken in ascending order of its terms."""
    acc = 0.0
    for t in sorted(terms):
        acc += t
    return acc


# --------------------------------------------------------------------------- the accelerated rule (§7.3)

LAG_CAP = 2.0  # a neighbour's value is moved by at most 2 of its steps
SMOOTH = 1 / 8  # the weight of the neighbours' steps in the smoothed step
DHAT_MAX = 255


def _clip(x, lo, hi):
    return max(lo, min(x, hi))


def accelerated_update(phi, phi_prev, d, nbrs, alpha, dhat):
    """docs/phase_accelerated.md "The rule", for one phase field with the offsets of
    direction d. ``nbrs``: 4 × None (absent) or (φ_j, v_j, lag_j), lag in update periods.

        a_j = φ_j + clip(lag_j, −2, 2)·v_j − φ*_j;  g = α Σ (a_j − φ)
        u   = v + (1/8) Σ (v_j − v);  β = (D̂/(D̂+1))²;  φ ← clip(φ + g + β·u, lo, hi)

    lo, hi: the least and greatest of φ and the held targets φ_j − φ*_j (no lag shift)."""
    v = phi - phi_prev
    gs, smooths = [], []
    lo = hi = phi
    for k, n in enumerate(nbrs):
        if n is None:
            continue
        pj, vj, lag = n
        if not (math.isfinite(pj) and math.isfinite(vj)):
            continue  # treated as absent
        target = pj - desired_offset(d, k + 1)
        gs.append(target + _clip(lag, -LAG_CAP, LAG_CAP) * vj - phi)
        smooths.append(vj - v)
        lo, hi = min(lo, target), max(hi, target)
    D = _clip(dhat, 0, DHAT_MAX)
    beta = (D / (D + 1)) ** 2
    return _clip(phi + alpha * ordered_sum(gs) + beta * (v + SMOOTH * ordered_sum(smooths)), lo, hi)


#: The diameter estimate (docs/phase_accelerated.md, "The learned parameter"): a follower
#: drops a leader it has heard no newer beat of for more than QUIET_BASE + hop updates; a
#: record of a leader given up is forgotten once the beat offered for it has risen
#: RECORD_RISES times. Hop counts (hop, far, dhat) at or above HOP_LIMIT are not believed.
QUIET_BASE = 12
RECORD_RISES = 3
HOP_LIMIT = 1 << 16
NO_RECORD = (-1, 0, 0, 0)  # (leader given up, the beat held of it then, the beat last offered, rises)


def estimate_start(me):
    """A fresh estimate (a start or a restart): its own leader, hop 0, beat 0, D̂ = 0."""
    return {"lead": me, "hop": 0, "beat": 0, "quiet": 0, "far": 0, "dhat": 0,
            "dead": NO_RECORD, "gone": NO_RECORD}


def estimate_dhat(est):
    """D̂ = max(dhat, far)."""
    return max(est["dhat"], est["far"])


def estimate_fields(est):
    return [("lead", est["lead"]), ("hop", est["hop"]), ("far", est["far"]), ("dhat", est["dhat"]),
            ("beat", est["beat"])]


def estimate_update(est, me, offers):
    """One update of the diameter estimate. ``offers``: each present neighbour's (lead, hop,
    beat, far, dhat) as its message carries them (lead −1: it sends none, not heard).

    * Offers count unless their lead is −1, or they offer a leader of one of the two
      records (``dead``: the leader it last timed out; ``gone``: the last one whose id rose
      away) with a beat no newer than the one held when it was recorded.
    * Leader: the smallest of its own id and the leaders of the offers that count. Itself:
      hop 0, beat + 1 (from 0 when it has just become its own leader again).
    * Otherwise, when the leader is new or an offer of it brings a newer beat: beat = the
      newest offered, hop = 1 + the fewest offered for it, quiet 0; else hop and beat stay,
      quiet + 1.
    * far = max(hop, the far of the offers of its leader one hop further); dhat = far when
      it leads, else the largest dhat of the offers one hop nearer, else kept (0 on a new
      leader).
    * Records: the beat offered (by any present neighbour) for a recorded leader that rises
      counts a rise; after 3 the record is forgotten. More than 12 + hop quiet updates: the
      leader is recorded as ``dead`` and the module is its own leader with everything 0. A
      leader id that rises: the old one is recorded as ``gone``.
    """
    ok = [o for o in offers
          if o[0] >= 0 and o[2] >= 0 and all(0 <= o[i] < HOP_LIMIT for i in (1, 3, 4))
          and not any(o[0] == who and o[2] <= when for who, when, _, _ in (est["dead"], est["gone"]))]
    lead = min([me] + [o[0] for o in ok])
    mine = [o for o in ok if o[0] == lead]
    leader, same = lead == me, lead == est["lead"]
    heard = max([o[2] for o in mine], default=-1)
    news = not leader and (not same or heard > est["beat"])
    if leader:
        hop, beat = 0, (est["beat"] if same else 0) + 1
    elif news:
        hop, beat = 1 + min(o[1] for o in mine), heard
    else:
        hop, beat = est["hop"], est["beat"]
    quiet = 0 if leader or news else est["quiet"] + 1
    far = max([hop] + [o[3] for o in mine if o[1] == hop + 1])
    parents = [o[4] for o in mine if o[1] == hop - 1]
    dhat = far if leader else max(parents) if parents else (est["dhat"] if same else 0)
    drop = quiet > QUIET_BASE + hop
    lost = lead > est["lead"]

    def record(rec, event, now):
        who, when, seen, rises = rec
        offered = max([o[2] for o in offers if who >= 0 and o[0] == who], default=-1)
        rises += seen >= 0 and offered > seen
        seen = offered if offered >= 0 else seen
        if event:
            return (now[0], now[1], now[1], 0)
        if rises >= RECORD_RISES:
            return NO_RECORD
        return (who, when, seen, rises)

    dead = record(est["dead"], drop, (lead, beat))
    gone = record(est["gone"], lost, (est["lead"], est["beat"]))
    if drop:
        lead, hop, beat, quiet, far, dhat = me, 0, 0, 0, 0, 0
    return {"lead": lead, "hop": hop, "beat": beat, "quiet": quiet, "far": far, "dhat": dhat,
            "dead": dead, "gone": gone}


#: Async lags: the mean time between own updates follows each new gap by this share.
INTERVAL_SMOOTHING = 0.25


def next_interval(interval, gap):
    """The mean update period after one more ``gap`` (None: none known yet)."""
    return gap if interval is None else (1 - INTERVAL_SMOOTHING) * interval + INTERVAL_SMOOTHING * gap


# --------------------------------------------------------------------------- the heading gait (§7.3)

#: φx has the offsets of d = east, φy those of d = north, whatever the module walks.
FIELD_DIRECTIONS = (1, 3)
QUARTER_GAIN = 0.02


def quarter_lock(phi_x, phi_y, g=QUARTER_GAIN):
    """§7.3: pull δ = φy − φx toward π/2 (mod π): p = (g/4)·sin 2δ, φx − p, φy + p."""
    pull = 0.25 * g * math.sin(2 * (phi_y - phi_x))
    return phi_x - pull, phi_y + pull


def field_update(rule, phi, phi_prev, d, slots, alpha, dhat, field="phase", step="step"):
    """One phase field by Alg. 1 or the accelerated rule. ``slots``: 4 × None or a dict
    with the field's phase and step under ``field`` and ``step`` and the message's ``lag``."""
    if rule == "accelerated":
        return accelerated_update(phi, phi_prev, d, [None if m is None else (m[field], m[step], m["lag"])
                                                     for m in slots], alpha, dhat)
    return phase_update(phi, d, [None if m is None else m[field] for m in slots], alpha)


def field_travels(k: int = 0) -> tuple[int, int]:
    """§7.3 "The robot's frame" step 4: the robot's east and north as my own faces, for a
    module turned k quarter turns from the robot's frame (each turned k counter-clockwise)."""
    return turned(FIELD_DIRECTIONS[0], -k), turned(FIELD_DIRECTIONS[1], -k)


def heading_fields_update(rule, phis, prevs, slots, alpha, dhat, k=0):
    """§7.3, the heading gait: φx (`phase`, offsets of the robot's east) and φy (`phase_y`,
    offsets of its north) each updated, then the quarter lock on the new values. ``phis``,
    ``prevs``: (φx, φy) now and before the last update -> the new (φx, φy); ``k``: my turn
    from the robot's frame (0 on an unturned robot: east and north)."""
    east, north = field_travels(k)
    x = field_update(rule, phis[0], prevs[0], east, slots, alpha, dhat, "phase", "step")
    y = field_update(rule, phis[1], prevs[1], north, slots, alpha, dhat, "phase_y", "step_y")
    return quarter_lock(x, y)


def frame_round(frame, slots, q):
    """§7.3 "The robot's frame", steps 1 and 3. ``frame`` (lead, k); ``slots`` 4 × None
    (not used this round) or a parsed StateMsg; ``q`` each face's relative turn -> (the new
    frame, and for each face whether its neighbour holds my frame: whether it counts in the
    phase update)."""
    lead, k = frame
    best = None
    for j in range(4):  # the smallest lead heard, the first such face on a tie
        m = slots[j]
        if m is not None and m["frame_lead"] >= 0 and (best is None or m["frame_lead"] < slots[best]["frame_lead"]):
            best = j
    if best is not None and slots[best]["frame_lead"] < lead:
        lead, k = slots[best]["frame_lead"], (slots[best]["frame"] - q[best]) % 4
    agree = [m is not None and (m["frame"] - q[j]) % 4 == k for j, m in enumerate(slots)]
    return (lead, k), agree


def heading_round(rule, frame, phis, prevs, slots, q, alpha, dhat):
    """§7.3, the heading gait's phase update on modules that may be turned ("The robot's
    frame"): the frame flood, the relabel (φx and φy, and their φ_prev, exchanged when my
    turn from the robot's frame changed by an odd number of quarter turns), both fields
    over the faces whose neighbour holds my frame with the offsets of the robot's east and
    north as my own faces, then the quarter lock. ``phis``, ``prevs``: (φx, φy) now and
    before the last update; ``q``: each face's relative turn -> (the new frame, the new
    (φx, φy), the new φ_prev: (φx, φy) before this update, after the relabel)."""
    k_before = frame[1]
    frame, agree = frame_round(frame, slots, q)
    if (frame[1] - k_before) % 2:  # the robot's x is now my other axis
        phis, prevs = (phis[1], phis[0]), (prevs[1], prevs[0])
    counted = [m if ok else None for m, ok in zip(slots, agree)]
    return frame, heading_fields_update(rule, phis, prevs, counted, alpha, dhat, frame[1]), tuple(phis)


# --------------------------------------------------------------------------- the adaptive rule (§7.5)

RECORDS = 4
NO_PENDING_A = (-1, 0, -1, 0, 0.0, 0.0)  # (id, seq, src, dir, conf, tie)


def adaptive_params(margin=0.4, stale_limit=12, max_age=255, hold=2, band=0.1, dwell=16, tie_noise=0.001,
                    prompt=None):
    """§7.5's parameters; ``prompt`` the one the module runs (§5.1: `--prompt`, or under
    `--gait heading` with `--arrive-at C` and no `--prompt`, C; see effective_prompt)."""
    return {"margin": margin, "K": stale_limit, "max_age": max_age, "hold": hold, "band": band,
            "dwell": dwell, "tie_noise": tie_noise, "F": (stale_limit + 1) // 2, "prompt": prompt}


def effective_prompt(prompt, gait, arrive_at):
    """§5.1 `--prompt`: none means never, except that a module of `--gait heading` with
    `--arrive-at C` takes P = C."""
    if prompt is None and gait == "heading" and arrive_at is not None:
        return arrive_at
    return prompt


def adaptive_start(me, reading, seq, key, bearing=None):
    """§7.5's state at the start, from the reading (d_R, c_R, valid), the start's seq,
    the tie key (one draw of N(0, tie_noise²)) and the reading's bearing b_R (§7.1 step
    5), which goes with the held value when it is the reading."""
    dR, cR, valid = reading
    held = (dR, cR, key, me, 0, 0, 0) if valid else (0, 0.0, 0.0, -1, 0, 0, 0)
    rep = (dR, cR) if valid else (0, None)
    return {"me": me, "key": key, "held": held, "count": seq, "suspect": False, "suspect_c": None,
            "rep": rep, "last": rep, "dwelt": 0, "records": [(-1, -1)] * RECORDS, "next": 0,
            "tomb": (-1, -1), "heard": [(-1, -1)] * 4, "silent": 0, "pending": NO_PENDING_A,
            "heading": held[0], "run": 1, "bearing": bearing if valid else None}


def _eq(a, b):
    """Equality where a missing value (None) equals nothing."""
    return a is not None and b is not None and a == b


def adaptive_update(st, reading, slots, p, rng, bearing=None):
    """One round of §7.5 -> the new state (``st`` is not changed). ``slots``: 4 × None (not
    present) or a parsed StateMsg with ``id``; ``bearing``: this round's b_R (§7.1 step 5)."""
    me = st["me"]
    dH, cH, tH, srcH, stampH, qH, ageH = st["held"]
    dR, cR, valid = reading
    M, K = p["margin"], p["K"]
    # 1. draws
    u = [rng.random() for _ in range(6)]
    present = [k for k in range(4) if slots[k] is not None]
    sensed = {k: slots[k]["sensed"] for k in present if slots[k]["sensed"] is not None}
    # 2. rule 1 with memory
    outlier = bool(valid and sensed and cR > max(sensed.values()) + M)
    suspect = outlier or (st["suspect"] and valid and _eq(cR, st["suspect_c"]))
    suspect_c = cR if outlier else (st["suspect_c"] if suspect else None)
    # 3. reading hysteresis
    rep_d, rep_c = st["rep"]
    moved = valid and rep_c is not None and (dR != rep_d or cR != rep_c)
    steady = st["last"][0] == dR and _eq(st["last"][1], cR)
    big = rep_c is not None and abs(cR - rep_c) >= p["band"] - 1e-9
    prompt = p.get("prompt")
    top = (prompt is not None and rep_c is not None and cR >= prompt - 1e-9
           and rep_c < cR - 1e-9)  # a rise to where the robot rests
    dwelt = (st["dwelt"] + 1 if steady else 1) if moved else 0
    take = valid and (rep_c is None or not moved or big or top or dwelt >= p["dwell"] or suspect)
    if take:
        rep, dwelt = (dR, cR), 0
    else:
        rep = (rep_d, rep_c) if valid else (0, None)
    last = (dR, cR) if valid else (0, None)
    # 4. echoes
    echo = {k for k in present if slots[k]["src"] == me}
    count = max(st["count"] + 1, max((slots[k]["stamp"] for k in echo), default=-1) + 1)
    # 5. rule 2
    offered = {k for k in present if slots[k]["direction"] != 0 and slots[k]["src"] >= 0 and k not in echo}
    sus = []
    for k in offered:
        if k not in sensed:
            continue
        if valid:
            ref = cR
        else:
            ref = max((v for j, v in sensed.items() if j != k), default=-math.inf)
        if math.isfinite(ref) and sensed[k] > ref + M:
            sus.append(k)
    gated = len(sus) == 1
    s = sus[0] if gated else None
    pend = st["pending"]
    blocked = False
    if gated:
        m = slots[s]
        same = (pend[0], pend[2], pend[3], pend[4], pend[5]) == (
            m["id"], m["src"], m["direction"], m["confidence"], m["tie"])
        blocked = not (same and m["seq"] > pend[1])
        if not same:
            pend = (m["id"], m["seq"], m["src"], m["direction"], m["confidence"], m["tie"])
    elif any(slots[k]["id"] == pend[0] for k in present):
        pend = NO_PENDING_A
    listened = [k for k in present if not (gated and blocked and k == s)]
    usable = [k for k in listened if k in offered]
    # 6. what is known of each slot's source
    tombs = [(slots[j]["gone_src"], slots[j]["gone_stamp"]) for j in listened
             if slots[j]["gone_src"] >= 0 and slots[j]["gone_src"] != me]
    has = srcH >= 0 and dH != 0

    def rec_of(src):
        hits = [t for r, t in st["records"] if r >= 0 and r == src]
        return (max(hits), True) if hits else (-1, False)

    def tomb_of(src):
        hits = [t for r, t in tombs if r == src]
        return (max(hits), True) if hits else (-1, False)

    ok = {}
    for k in present:
        m = slots[k]
        as_held = has and m["src"] == srcH
        rec, recorded = rec_of(m["src"])
        tomb, tombed = tomb_of(m["src"])
        known = max(stampH if as_held else -1, rec, tomb)
        is_known = as_held or recorded or tombed
        news = m["stamp"] > known
        if is_known:
            q = 0 if news and m["stale"] < p["F"] else m["stale"] + 1
        else:
            q = 0 if m["stale"] == 0 else m["stale"] + 1
        age = m["age"] + 1
        same_copy = as_held and m["stamp"] == stampH and m["stamp"] > max(rec, tomb)
        if (k in usable and (not is_known or news or same_copy) and m["stale"] < K and q < K
                and age <= p["max_age"]):
            ok[k] = (m["src"], m["stamp"], q, age, m["direction"], m["confidence"], m["tie"])
    # 7. the held copy ages
    evidence = False
    for k in present:
        m = slots[k]
        new_msg = (m["id"], m["seq"]) != st["heard"][k]
        downstream = has and m["src"] == srcH and m["stamp"] < stampH
        evidence = evidence or (new_msg and not downstream)
    silent = 0 if present else st["silent"] + 1
    hq, hage = qH + (1 if evidence else 0), ageH + 1
    tombH = tomb_of(srcH)[0]
    expired = hq >= K or silent >= K or hage > p["max_age"]
    heard = [(slots[k]["id"], slots[k]["seq"]) if slots[k] is not None else st["heard"][k] for k in range(4)]
    # 8. candidates (src, stamp, q, age, d, c, tie), by number
    cand = {}
    if has and srcH != me and not expired and stampH > tombH:
        cand[0] = (srcH, stampH, hq, hage, dH, cH, tH)
    if valid and not suspect:
        cand[1] = (me, count, 0, 0, rep[0], rep[1], st["key"])
    for k, v in ok.items():
        cand[2 + k] = v

    def fresher(j, i):
        a, b = cand[j], cand[i]
        return (a[1] > b[1] or (a[1] == b[1] and (a[2] < b[2] or (a[2] == b[2] and (
            a[3] < b[3] or (a[3] == b[3] and j < i))))))

    cand = {i: v for i, v in cand.items()
            if not any(j != i and cand[j][0] == v[0] and fresher(j, i) for j in cand)}
    # 9. pick
    if cand:
        top = max((v[5], v[6]) for v in cand.values())
        best = [i for i, v in cand.items() if (v[5], v[6]) == top]
        pick = max(best, key=lambda i: u[i])
        src, stamp, q, age, d, c, t = cand[pick]
        held = (d, c, t, src, stamp, q, age)
        held_bearing = picked_bearing(pick, st.get("bearing"), bearing, slots)
    else:
        held = (0, 0.0, 0.0, -1, 0, 0, 0)
        held_bearing = None
    # 10. giving a source up
    records, nxt, tomb_sent = list(st["records"]), st["next"], st["tomb"]
    if has and held[3] != srcH:
        seen = [slots[k]["stamp"] for k in usable if slots[k]["src"] == srcH]
        stamp_p = max([stampH, tombH, *seen])
        if srcH != me:
            at = [i for i, (r, _) in enumerate(records) if r >= 0 and r == srcH]
            if at:
                records[at[0]] = (srcH, max(stamp_p, records[at[0]][1]))
            else:
                records[nxt] = (srcH, stamp_p)
                nxt = (nxt + 1) % RECORDS
        if srcH == me or not expired:
            tomb_sent = (srcH, stampH if srcH == me else stamp_p)
    # 11. hold
    run = st["run"] + 1 if held[0] == dH else 1
    heading = held[0] if run >= p["hold"] else st["heading"]
    return {"me": me, "key": st["key"], "held": held, "count": count, "suspect": suspect,
            "suspect_c": suspect_c, "rep": rep, "last": last, "dwelt": dwelt, "records": records,
            "next": nxt, "tomb": tomb_sent, "heard": heard, "silent": silent, "pending": pend,
            "heading": heading, "run": run, "bearing": held_bearing}


def adaptive_fields(st):
    """The adaptive fields of the StateMsg (§7.5), as (name, value)."""
    _, _, _, src, stamp, q, age = st["held"]
    return [("heading", st["heading"]), ("src", src), ("stamp", stamp), ("stale", q), ("age", age),
            ("gone_src", st["tomb"][0]), ("gone_stamp", st["tomb"][1])]


# --------------------------------------------------------------------------- setpoints (§8)

FRONT_BACK = {1: ((4, 6), (5, 7)), 2: ((5, 7), (4, 6)), 3: ((0, 2), (1, 3)), 4: ((1, 3), (0, 2))}


def gait_f(z, L):
    """f of Eqs. 4-5 with λ = 2L/π, z reduced to [0, 2π)."""
    z = z % (2 * math.pi)
    lam = 2 * L / math.pi
    if z <= math.pi / 2:
        return lam * z
    if z <= math.pi:
        return lam * (math.pi - z)
    return 0.0


def setpoints(time_s, dt, ticks, phi, d, cycle_seconds, L):
    """8 setpoints per tick, tick 0 first, in actuator order (§1, §8)."""
    out = []
    for i in range(ticks):
        sp = [0.0] * 8
        if d in FRONT_BACK:
            stroke(sp, d, 2 * math.pi * (time_s + i * dt) / cycle_seconds, phi, L)
        out += sp
    return out


def stroke(sp, d, theta, phi, L, a=1.0):
    """Set the front and back links of direction d in ``sp`` to a·f at θ + φ and θ + φ − π/2."""
    front, back = a * gait_f(theta + phi, L), a * gait_f(theta + phi - math.pi / 2, L)
    for j in FRONT_BACK[d][0]:
        sp[j] = front
    for j in FRONT_BACK[d][1]:
        sp[j] = back


def heading_setpoints(time_s, dt, ticks, phi_x, phi_y, h, cycle_seconds, L):
    """§8, the heading gait toward bearing h: the north and south links walk the east gait
    (west if cos h < 0) with φx, the east and west links the north gait (south if sin h < 0)
    with φy, each stroke scaled by |component| / max(|cos h|, |sin h|); components within
    1e-9 of 0 are 0. No bearing (None): zeros."""
    if h is None:
        return [0.0] * (8 * ticks)
    cx, sy = math.cos(h), math.sin(h)
    cx = 0.0 if abs(cx) <= 1e-9 else cx
    sy = 0.0 if abs(sy) <= 1e-9 else sy
    top = max(abs(cx), abs(sy))
    legs = [(1 if cx > 0 else 2, phi_x, abs(cx) / top), (3 if sy > 0 else 4, phi_y, abs(sy) / top)]
    out = []
    for i in range(ticks):
        sp = [0.0] * 8
        theta = 2 * math.pi * (time_s + i * dt) / cycle_seconds
        for d, phi, a in legs:
            if a != 0.0:
                stroke(sp, d, theta, phi, L, a)
        out += sp
    return out


def rests(was_resting, held, arrive_at, band):
    """§8.1, --arrival near: whether the module rests this control step."""
    if arrive_at is None:
        return False
    return held >= arrive_at or (was_resting and held > arrive_at - band + 1e-9)


#: A module's character in a shape text and its turn (§1, "Turned modules"; §4.3 run).
SHAPE_TURNS = {"#": 0, "^": 0, ">": 1, "v": 2, "<": 3}
#: (d_row, d_col) of the world's face 1–4 (east, west, north, south; north at the top).
WORLD_STEPS = {1: (0, 1), 2: (0, -1), 3: (-1, 0), 4: (1, 0)}


def faces_from_shape(shape: str, my_id: int):
    """What module my_id of a text-grid shape (ids in reading order) is told of its faces:
    (faces, touching). Both in its own frame (§1): its own face f is the world's face f
    turned r quarter turns clockwise, r its turn; ``touching`` holds, per own face, the
    neighbour's own face that touches it (the world's opposite face turned back by the
    neighbour's turn), and is None when no module of the shape is turned (every neighbour
    by the opposite face). None when my_id is not in the shape."""
    rows = [ln for ln in shape.splitlines() if ln.strip() != ""]
    pos = {}
    for r, line in enumerate(rows):
        for c, ch in enumerate(line):
            if ch in SHAPE_TURNS:
                pos[(r, c)] = (len(pos), SHAPE_TURNS[ch])
    where = {v[0]: k for k, v in pos.items()}
    if my_id not in where:
        return None
    (r, c), mine = where[my_id], pos[where[my_id]][1]
    faces, touching = [], []
    for f in (1, 2, 3, 4):
        w = turned(f, mine)  # my own face f lies on the world's face w
        dr, dc = WORLD_STEPS[w]
        there = pos.get((r + dr, c + dc))
        faces.append(-1 if there is None else there[0])
        touching.append(-1 if there is None else turned(OPPOSITE[w], -there[1]))
    return faces, (touching if any(t for _, t in pos.values()) else None)


# --------------------------------------------------------------------------- the module


class Neighbour:
    def __init__(self, nid, since):
        self.id = nid
        self.since = since  # t_open(n): the origin of its grace (§5.4)
        self.alive = "unknown"
        self.latest = None  # dict
        self.latest_arrival = None  # when `latest` first arrived (§5.4; the accelerated rule's async lag)
        self.by_round: dict[int, dict] = {}
        self.max_seq_seen = None  # for `missed`
        self.state_sub = None
        self.alive_sub = None


class Module:
    def __init__(self, args, params):
        import zenoh

        self.z = zenoh
        self.args = args
        self.robot = args.robot
        self.id = args.id
        self.mode = params["mode"]
        self.period = params["period"]
        self.jitter = params["jitter"]
        self.alpha = params["alpha"]
        self.margin = params["outlier_margin"]
        self.phases = params["phases"]
        self.initial_phase = params["initial_phase"]
        self.direction_rule = params["direction"]
        self.phase_rule = params["phase_rule"]  # §7.3: paper (Alg. 1) or accelerated
        self.gait = params["gait"]  # paper: one phase field; heading: φx and φy (§7.3)
        self.ap = params["adaptive"]  # the adaptive rule's parameters (§7.5)
        self.clocked = params["clocked"]
        self.round_steps = params["round_steps"]
        self.gait_l = params["gait_l"]
        self.cycle_seconds = params["cycle_seconds"]
        self.arrive_at = params["arrive_at"]
        self.grace = params["neighbour_grace"]
        self.republish = params["republish"]
        self.step = params["sensor_step"]
        self.rng = random.Random(params["seed"])
        self.events: queue.Queue = queue.Queue()
        self.lock = threading.Lock()
        self.stop_reason = None
        self.pfx = f"amorph/{self.robot}"
        # state
        self.faces = None  # list of 4 ints
        self.touching = None  # per face the neighbour's own face that touches it; None: the opposite one
        self.turns = [0, 0, 0, 0]  # each face's neighbour's relative turn q (§1)
        self.frame = (self.id, 0)  # the heading gait's robot frame (lead, my turn from it), §7.3
        self.neigh: dict[int, Neighbour] = {}
        self.readings = None
        self.fault = None
        self.started = False
        self.t_start = None
        self.seq = 0
        self.held = (0, 0.0, 0.0, False)
        self.pending = NO_PENDING
        self.ad = None  # the adaptive rule's state (§7.5)
        self.face = 0  # the face of the last perception, before any fault (§7.1)
        self.phi = 0.0  # φ, or under the heading gait φx
        self.phi_y = 0.0  # the heading gait's φy (§7.3)
        self.phi_prev = self.phi_y_prev = 0.0  # the accelerated rule: before the last update
        self.est = None  # the accelerated rule's diameter estimate
        self.updated_at = None  # when φ was last set (the accelerated rule's async lag)
        self.interval = None  # the mean time between own updates (async lags; None: not known yet)
        self.reading = (0, 0.0, False)
        self.bearing_R = None  # §7.1 step 5: this perception's bearing, after the fault
        self.bearing_H = None  # the bearing that came with the held value (§7.2)
        self.t_open = None
        self.raw_tick = -1  # the control step the readings are for (§4.3 sense)
        self.clock = None  # the ClockMsg waiting for our setpoints (§8)
        self.next_round_tick = 1
        self.resting = False
        self.waiting: list[int] = []  # clocked sync: neighbours the barrier waits for
        self.asked_at = None
        self.recent: list[tuple[int, bytes]] = []  # (seq, state) of the last two rounds (§10)
        self.last_state = None  # bytes last put
        self.last_put = 0.0
        self.last_round = 0.0
        self.next_async = None
        self.blocked = False
        # counters
        self.received: dict[str, int] = {}
        self.dropped = 0
        self.missed = 0
        self.detections: list = []
        self.subscriptions: list[str] = []
        self.session = None
        self.state_pub = None
        self.decls = []
        for spec in params["faults"]:
            try:
                fid, f = parse_fault_spec(spec)
            except ValueError:
                continue
            if fid == self.id:
                self.fault = f

    # ---- keys
    def k(self, *parts) -> str:
        return "/".join([self.pfx, *map(str, parts)])

    # ---- session
    def open(self, session):
        z = self.z
        self.session = session
        self.key_state = self.k("mod", self.id, "state")
        self.key_info = self.k("mod", self.id, "info")
        self.key_sense = self.k("sim", self.id, "sense")
        self.key_faces = self.k("sim", self.id, "faces")
        self.key_fault = self.k("ctl", self.id, "fault")
        self.key_clock = self.k("sim", "clock")
        self.t_open = time.monotonic()  # §5.2 step 3: the grace of the --faces neighbours
        # 1. publishers
        self.state_pub = session.declare_publisher(
            self.key_state,
            reliability=z.Reliability.RELIABLE,
            congestion_control=z.CongestionControl.BLOCK,
            express=False,
        )
        self.act_pub = None
        if self.clocked:
            self.act_pub = session.declare_publisher(
                self.k("mod", self.id, "act"), reliability=z.Reliability.RELIABLE,
                congestion_control=z.CongestionControl.BLOCK, express=False)
        # 2. own subscribers
        self.own_keys = [self.key_sense, self.key_faces, self.key_fault]
        if self.clocked:
            self.own_keys.append(self.key_clock)
        for key in self.own_keys:
            self.decls.append(session.declare_subscriber(key, self._on_sample))
            self.subscriptions.append(key)
        # 3. queryables
        self.decls.append(session.declare_queryable(self.key_state, self._on_state_query))
        self.decls.append(session.declare_queryable(self.key_info, self._on_info_query))
        # 4. neighbours, if the faces are known already
        if self.faces is not None:
            self._set_faces(self.faces, self.t_open, self.touching, force=True)
        # (not in §2's table, but §9/§13 say a foreign module may stop with it)
        self.orch_sub = session.liveliness().declare_subscriber(
            self.k("alive", "orchestrator"), self._on_orch_alive, history=True)
        # 5. token last
        self.token = session.liveliness().declare_token(self.k("alive", self.id))

    def close(self):
        try:
            for n in list(self.neigh.values()):
                self._undeclare_neighbour(n)
            for d in self.decls:
                try:
                    d.undeclare()
                except Exception:
                    pass
            try:
                self.orch_sub.undeclare()
            except Exception:
                pass
            for pub in (self.state_pub, self.act_pub):
                try:
                    if pub is not None:
                        pub.undeclare()
                except Exception:
                    pass
            try:
                self.token.undeclare()
            except Exception:
                pass
        finally:
            try:
                self.session.close()
            except Exception:
                pass

    # ---- zenoh callbacks: only enqueue (queries are answered directly)
    def _on_sample(self, sample):  # stamped on arrival, not when the loop takes it (§5.4)
        self.events.put(("sample", str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    def _on_alive(self, sample):
        self.events.put(("alive", str(sample.key_expr), sample.kind == self.z.SampleKind.PUT))

    def _on_orch_alive(self, sample):
        if sample.kind == self.z.SampleKind.DELETE:
            self.events.put(("orchestrator_gone",))

    def _on_state_query(self, query):
        with self.lock:
            if query.parameters.get("recent") is not None:  # §10: the last two rounds, older first
                answers = [wire for _, wire in self.recent]
            else:  # the last put; none before the first (§10)
                answers = [] if self.last_state is None else [self.last_state]
        for data in answers:
            try:
                query.reply(self.key_state, data)
            except Exception:
                pass

    def _ask_recent(self, nid):
        """A get on a neighbour's `state?recent` (§6.3, §10); the replies are taken as if put."""
        key = self.k("mod", nid, "state")

        def on_reply(reply):
            if reply.ok is not None:
                self.events.put(("sample", key, reply.ok.payload.to_bytes(), time.monotonic()))

        self.session.get(f"{key}?recent", on_reply, consolidation=self.z.ConsolidationMode.NONE, timeout=2.0)

    def _on_info_query(self, query):
        with self.lock:
            info = encode(
                "info",
                [
                    ("module", self.id),
                    ("seq", self.seq),
                    ("subscriptions", list(self.subscriptions)),
                    ("received", dict(list(self.received.items())[:MAX_MAP])),
                    ("dropped", self.dropped),
                    ("missed", self.missed),
                    ("pid", os.getpid()),
                    ("detections", [list(d) for d in self.detections[-32:]]),
                ],
            )
        try:
            query.reply(self.key_info, info)
        except Exception:
            pass

    # ---- neighbour table (§5.4)
    def _undeclare_neighbour(self, n: Neighbour):
        for s in (n.state_sub, n.alive_sub):
            if s is not None:
                try:
                    s.undeclare()
                except Exception:
                    pass
        n.state_sub = n.alive_sub = None

    def _set_faces(self, faces, since, touching=None, force=False):
        """The faces (§5.4) and by which of its own faces each neighbour touches them
        (``touching``; None: each by the opposite face), from which each face's relative
        turn (§1). A message that leaves ``touching`` out says that nothing is turned."""
        self.touching = None if touching is None else list(touching)
        self.turns = face_turns(faces, self.touching)
        if not force and faces == self.faces:
            return
        self.faces = list(faces)
        ids = []
        for x in self.faces:
            if x >= 0 and x != self.id and x not in ids:
                ids.append(x)
        for nid in list(self.neigh):
            if nid not in ids:
                self._undeclare_neighbour(self.neigh.pop(nid))
        for nid in ids:
            if nid in self.neigh and self.neigh[nid].state_sub is not None:
                continue
            n = self.neigh.get(nid) or Neighbour(nid, since)
            self.neigh[nid] = n
            n.state_sub = self.session.declare_subscriber(self.k("mod", nid, "state"), self._on_sample)
            n.alive_sub = self.session.liveliness().declare_subscriber(
                self.k("alive", nid), self._on_alive, history=True)
        with self.lock:
            own = list(self.own_keys)
            nk = []
            for nid in ids:
                nk += [self.k("mod", nid, "state"), self.k("alive", nid)]
            self.subscriptions = own + nk

    def present(self, n: Neighbour, now) -> bool:
        if n.alive == "up":
            return True
        if n.alive == "unknown":  # within the grace of t_open(n), or of the start if later (§5.4)
            return now - n.since < self.grace
        return False

    # ---- event handling
    def handle(self, ev, now):
        kind = ev[0]
        if kind == "orchestrator_gone":
            self.stop_reason = "orchestrator gone"
            return
        if kind == "alive":
            key, up = ev[1], ev[2]
            try:
                nid = int(key.rsplit("/", 1)[1])
            except ValueError:
                return
            n = self.neigh.get(nid)
            if n is None:
                return
            before = n.alive
            if up:
                n.alive = "up"
            else:
                n.alive = "gone"
                n.latest = n.latest_arrival = None
                n.by_round.clear()
            if before in ("up", "gone") and before != n.alive:
                with self.lock:
                    self.detections.append([nid, time.time(), up])
                    self.detections = self.detections[-32:]
            return
        # a payload
        key, payload = ev[1], ev[2]
        with self.lock:
            self.received[key] = self.received.get(key, 0) + 1
        try:
            self._handle_payload(key, payload, ev[3] if len(ev) > 3 else now)
        except Invalid:
            with self.lock:
                self.dropped += 1

    def _handle_payload(self, key, payload, now):
        if key == self.key_sense:
            mod, readings, tick, faces, touching = parse_sense(payload, full=True)
            if mod != self.id:
                raise Invalid("sense for another module")
            if faces is not None:  # a connector opened: the faces first (§4.3 sense)
                self._set_faces(faces, now, touching)
            self.readings, self.raw_tick = readings, tick
        elif self.clocked and key == self.key_clock:
            self.clock = parse_clock(payload)  # a newer one replaces an unanswered older one (§5.3)
        elif key == self.key_faces:
            mod, faces, touching = parse_faces(payload)
            if mod != self.id:
                raise Invalid("faces for another module")
            self._set_faces(faces, now, touching)
        elif key == self.key_fault:
            mod, spec = parse_fault_msg(payload)
            if mod != self.id:
                raise Invalid("fault for another module")
            try:
                fid, f = parse_fault_spec(spec)
            except ValueError:
                raise Invalid("bad spec") from None
            if fid != self.id:
                raise Invalid("fault spec for another id")
            self.fault = f  # perceived at the next round (§5.3)
        else:
            parts = key.split("/")
            # amorph/<robot>/mod/<n>/state
            if len(parts) != 5 or parts[2] != "mod" or parts[4] != "state":
                raise Invalid("unexpected key")
            nid = int(parts[3])
            msg = parse_state(payload)
            if msg["module"] != nid or nid not in self.neigh:
                raise Invalid("not my neighbour")
            n = self.neigh[nid]
            msg["id"] = nid
            q = msg["seq"]
            if n.max_seq_seen is not None and q > n.max_seq_seen + 1:
                with self.lock:
                    self.missed += q - n.max_seq_seen - 1
            if n.max_seq_seen is None or q > n.max_seq_seen:
                n.max_seq_seen = q
            if n.latest is None or q >= n.latest["seq"]:
                if n.latest is None or q > n.latest["seq"]:  # a repeat keeps the first arrival
                    n.latest_arrival = now
                n.latest = msg
            if self.mode == "sync":
                n.by_round[q] = msg
            if n.alive == "unknown":
                n.alive = "up"
        if not self.clocked and not self.started and self.readings is not None and self.faces is not None:
            self.start(now)  # (clocked: at a tick, §8)

    # ---- life cycle
    def perceive(self):
        """§7.1, at the start and at each round only; the adaptive rule keeps its face."""
        keep = self.face if self.direction_rule == "adaptive" else 0
        self.face = brightest(self.readings, self.step, keep)[0]
        self.reading = perceive(self.readings, self.fault, self.rng, self.step, keep)
        self.bearing_R = fault_bearing(bearing(self.readings), self.fault)  # §7.1 step 5
        return self.reading

    @property
    def direction(self) -> int:
        return self.ad["held"][0] if self.ad is not None else self.held[0]

    @property
    def confidence(self) -> float:
        return self.ad["held"][1] if self.ad is not None else self.held[1]

    @property
    def held_bearing(self):
        """The bearing that came with the held value (§7.2, §7.5 step 9): the heading gait's h."""
        return self.ad["bearing"] if self.ad is not None else self.bearing_H

    @property
    def walking(self) -> int:
        """The direction walked: the held one, or the adaptive rule's heading (§7.3)."""
        return self.ad["heading"] if self.ad is not None else self.held[0]

    def start(self, now):
        self.started = True
        self.t_start = now
        self.perceive()
        dR, cR, valid = self.reading
        self.held = (dR, cR, 0.0, True) if valid else (0, 0.0, 0.0, False)
        self.bearing_H = self.bearing_R if valid else None
        self.pending = NO_PENDING
        if self.initial_phase is not None:
            self.phi = self.phi_y = float(self.initial_phase)
        elif self.phases == "synchronized":
            self.phi = self.phi_y = 0.0
        else:  # the heading gait: φy is the start's second uniform (§7.3)
            self.phi = self.rng.uniform(0.0, 2 * math.pi)
            if self.gait == "heading":
                self.phi_y = self.rng.uniform(0.0, 2 * math.pi)
        self.phi_prev, self.phi_y_prev = self.phi, self.phi_y  # no momentum at the start
        for n in self.neigh.values():  # §5.4: an unknown neighbour's grace runs from here at the earliest
            if n.alive == "unknown" and n.latest is None:
                n.since = max(n.since, now)
        seqs = [n.latest["seq"] for n in self.neigh.values() if n.latest is not None]
        self.seq = max(seqs) if seqs else 0
        if self.phase_rule == "accelerated":
            self.est = estimate_start(self.id)
        self.updated_at = now
        if self.direction_rule == "adaptive":
            self.ad = adaptive_start(self.id, self.reading, self.seq, self.rng.gauss(0.0, self.ap["tie_noise"]),
                                     self.bearing_R)
        self.last_round = now
        if self.mode == "async":
            self.next_async = now + self.rng.uniform(0.0, self.period)
        self.put_state(now)

    def put_state(self, now):
        _, cR, valid = self.reading
        if self.ad is not None:
            d, c, t = self.ad["held"][:3]
            extra = adaptive_fields(self.ad)
        else:
            (d, c, t, _), extra = self.held, []
        if self.est is not None:  # the accelerated rule's step and estimate (§4.3, §7.3)
            extra = [*extra, ("step", self.phi - self.phi_prev), *estimate_fields(self.est)]
        if self.gait == "heading":  # the bearing held, φy and its step, the robot's frame (§4.3)
            extra = [*extra, ("bearing", self.held_bearing), ("phase_y", self.phi_y)]
            if self.est is not None:
                extra.append(("step_y", self.phi_y - self.phi_y_prev))
            extra += [("frame_lead", self.frame[0]), ("frame", self.frame[1])]
        data = state_bytes(self.id, self.seq, d, c, t, cR if valid else None, self.phi, extra)
        self.state_pub.put(data)
        with self.lock:
            self.last_state = data
            # the last two distinct seqs put, each as last put (§10)
            keep = self.recent[-2:-1] if self.recent and self.recent[-1][0] == self.seq else self.recent[-1:]
            self.recent = keep + [(self.seq, data)]
        self.last_put = now

    def _slots(self, chosen: dict[int, dict]):
        """The messages a round uses, by face slot, each turned into my own frame (§1)."""
        slots = [None] * 4
        for k in range(4):
            nid = self.faces[k]
            if nid in chosen:
                slots[k] = message_in_my_frame(chosen[nid], self.turns[k])
        return slots

    def do_round(self, chosen: dict[int, dict], now, lags: dict[int, float]):
        """§6: one direction update, one phase update, seq + 1, a put. ``lags``: each
        message's lag in update periods (the accelerated rule)."""
        if self.readings is not None:
            self.perceive()
        slots = self._slots(chosen)
        if self.ad is not None:
            self.ad = adaptive_update(self.ad, self.reading, slots, self.ap, self.rng, self.bearing_R)
        else:
            self.held, self.pending, pick = direction_round(
                self.held, self.pending, self.reading, slots, self.margin, self.rng)
            self.bearing_H = picked_bearing(pick, self.bearing_H, self.bearing_R, slots)
        if self.phases == "coordinated":
            self.phase_round(slots, lags)
        if self.updated_at is not None:
            self.interval = next_interval(self.interval, now - self.updated_at)
        self.updated_at = now
        self.seq += 1
        self.put_state(now)

    def phase_round(self, slots, lags):
        """§7.3: the estimate once (accelerated), then each phase field, then (heading gait)
        the quarter lock; φ before the round is kept as φ_prev."""
        dhat = 0
        if self.phase_rule == "accelerated":
            offers = [(m["lead"], m["hop"], m["beat"], m["far"], m["dhat"]) for m in slots if m is not None]
            self.est = estimate_update(self.est, self.id, offers)
            dhat = estimate_dhat(self.est)
        slots = [None if m is None else {**m, "lag": lags.get(m["id"], 0.0)} for m in slots]
        if self.gait == "heading":  # in the robot's frame (§7.3), which it first agrees on
            self.frame, (self.phi, self.phi_y), (self.phi_prev, self.phi_y_prev) = heading_round(
                self.phase_rule, self.frame, (self.phi, self.phi_y), (self.phi_prev, self.phi_y_prev), slots,
                self.turns, self.alpha, dhat)
        else:
            before = self.phi
            self.phi = field_update(self.phase_rule, self.phi, self.phi_prev, self.walking, slots, self.alpha, dhat)
            self.phi_prev = before

    def try_sync_round(self, now) -> bool:
        P = [n for n in self.neigh.values() if self.present(n, now)]
        r = self.seq
        have = [n.latest["seq"] for n in P if n.latest is not None]
        newest = max(have) if have else r
        if newest > r + 1:
            self.seq = newest
            self.phi_prev, self.phi_y_prev = self.phi, self.phi_y  # no momentum after a catch-up
            self.put_state(now)
            return True
        use, waiting = {}, []
        for n in P:
            if r in n.by_round:
                use[n.id] = n.by_round[r]
            else:
                later = [s for s in n.by_round if s > r]
                if not later:
                    waiting.append(n.id)
                    continue
                use[n.id] = n.by_round[min(later)]
        if waiting:
            self.waiting = waiting
            return False
        # sync lag: my round − the message's (0 at the barrier, negative for a later one)
        self.do_round(use, now, {nid: float(r - m["seq"]) for nid, m in use.items()})
        for n in self.neigh.values():
            n.by_round = {s: m for s, m in n.by_round.items() if s >= self.seq - 1}
        return True

    def try_async_round(self, now) -> bool:
        P = [n for n in self.neigh.values() if self.present(n, now)]
        if any(n.latest is None for n in P):
            return False
        # async lag: (when my φ was set − the value's arrival) ÷ my mean update period (0
        # until one is known)
        mean = self.interval
        lags = {n.id: (self.updated_at - n.latest_arrival) / mean if mean else 0.0 for n in P}
        self.do_round({n.id: n.latest for n in P}, now, lags)
        for n in self.neigh.values():
            n.by_round.clear()
        return True

    def clocked_step(self, now):
        """§8: on the ClockMsg held, a round if one is due, then this step's ActMsg."""
        c = self.clock
        if c is None:
            return
        if 0 <= self.raw_tick < c["tick"]:
            return  # this step's readings are still on their way
        if not self.started:
            if self.readings is None or self.faces is None:
                return
            self.start(now)
        if c["tick"] > 0 and c["tick"] >= self.next_round_tick:
            if self.mode == "sync":
                if not self.try_sync_round(now):
                    return  # no ActMsg until the barrier is met
                self.waiting, self.asked_at = [], None
                self.next_round_tick = c["tick"] + self.round_steps * c["ticks"]
            elif self.try_async_round(now):
                spread = self.round_steps * (1 + self.jitter * self.rng.uniform(-1.0, 1.0))
                self.next_round_tick = c["tick"] + max(1, round(spread)) * c["ticks"]  # half to even
        d = self.walking
        self.resting = rests(self.resting, self.confidence, self.arrive_at, 2 * self.step)  # §8.1
        if self.gait == "heading":  # toward the bearing held; none: stand still (§8)
            h = self.held_bearing
            # my own x field is the robot's x if my turn from its frame is even, else its y (§7.3)
            own_x, own_y = (self.phi_y, self.phi) if self.frame[1] % 2 else (self.phi, self.phi_y)
            sp = [0.0] * (8 * c["ticks"]) if self.resting else heading_setpoints(
                c["time"], c["dt"], c["ticks"], own_x, own_y, h, self.cycle_seconds, self.gait_l)
            act = act_bytes(self.id, c["tick"], sp, d, self.phi, self.resting, heading=h, phase_y=self.phi_y,
                            frame=self.frame[1])
        else:
            sp = [0.0] * (8 * c["ticks"]) if self.resting else setpoints(
                c["time"], c["dt"], c["ticks"], self.phi, d, self.cycle_seconds, self.gait_l)
            act = act_bytes(self.id, c["tick"], sp, d, self.phi, self.resting)
        self.act_pub.put(act)
        self.clock = None

    def clocked_tick(self, now):
        """Clocked timers (§6.3): repeat the state only while this step waits; at the
        barrier, ask the neighbours it waits for for their last two rounds every 0.25 s."""
        self.clocked_step(now)
        wake = now + 0.1
        if self.started and self.clock is not None:
            if now - self.last_put >= self.republish:
                self.put_state(now)
            wake = min(wake, self.last_put + self.republish)
        if self.waiting and self.clock is not None:
            if self.asked_at is None:
                self.asked_at = now
            elif now - self.asked_at >= self.republish:
                for nid in self.waiting:
                    self._ask_recent(nid)
                self.asked_at = now
            wake = min(wake, self.asked_at + self.republish)
        return wake

    def tick(self, now, new_event: bool):
        """Timers: rounds and the republish. Returns the next wake-up time."""
        if self.clocked:
            return self.clocked_tick(now)
        if not self.started:
            return now + 0.1
        if self.mode == "sync":
            due = self.last_round + self.period
            if now >= due and (not self.blocked or new_event or now - self._last_try >= 0.25):
                self._last_try = now
                if self.try_sync_round(now):
                    self.last_round = now
                    self.blocked = False
                else:
                    self.blocked = True
            wake = (self._last_try + 0.25) if self.blocked else self.last_round + self.period
        else:
            if now >= self.next_async:
                if self.try_async_round(now):
                    spread = self.period * (1 + self.jitter * self.rng.uniform(-1.0, 1.0))
                    self.next_async = now + max(spread, 0.0)
                else:
                    self.next_async = now + min(self.period, 0.01)
            wake = self.next_async
        if now - self.last_put >= self.republish:
            self.put_state(now)
        return min(wake, self.last_put + self.republish)

    _last_try = 0.0

    def run(self):
        ppid = os.getppid()
        wake = time.monotonic()
        while self.stop_reason is None:
            now = time.monotonic()
            timeout = max(0.0, min(wake - now, 0.1))
            got = False
            try:
                ev = self.events.get(timeout=timeout)
                got = True
                self.handle(ev, time.monotonic())
                # drain what else is waiting before computing a round
                while True:
                    try:
                        ev = self.events.get_nowait()
                    except queue.Empty:
                        break
                    self.handle(ev, time.monotonic())
            except queue.Empty:
                pass
            if os.getppid() != ppid:
                self.stop_reason = "parent gone"
                break
            if self.stop_reason is not None:
                break
            wake = self.tick(time.monotonic(), got)
        return self.stop_reason


# --------------------------------------------------------------------------- main


def ids_arg(s: str) -> int:
    if not re.fullmatch(r"0|[1-9][0-9]*", s) or int(s) > MAX_ID:
        raise argparse.ArgumentTypeError(f"bad module id {s!r}")
    return int(s)


def faces_arg(s: str):
    try:
        f = [int(x) for x in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad faces {s!r}") from None
    if len(f) != 4 or any(x < -1 or x > MAX_ID for x in f):
        raise argparse.ArgumentTypeError(f"bad faces {s!r}")
    return f


def touching_arg(s: str):
    try:
        t = [int(x) for x in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad touching {s!r}") from None
    if len(t) != 4 or any(x not in (-1, 1, 2, 3, 4) for x in t):
        raise argparse.ArgumentTypeError(f"bad touching {s!r}: four faces, each 1-4 or -1")
    return t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", required=True)
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--faces", type=faces_arg, default=None, help="E,W,N,S (-1 = free)")
    ap.add_argument("--touching", type=touching_arg, default=None,
                    help="with --faces: the neighbour's own face (1-4) on each face E,W,N,S, -1 free")
    ap.add_argument("--lease-ms", type=int, default=1000)
    ap.add_argument("--no-run-query", action="store_true",
                    help="do not ask amorph/<robot>/run for the run's parameters (clocked: never asked)")
    ap.add_argument("--zenoh-mode", default="client")
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--zenoh-config", default=None)
    ap.add_argument("--user", default=None)
    ap.add_argument("--password-file", default=None)
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--delay-ms", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--id", required=True, type=ids_arg)
    ap.add_argument("--fault", action="append", default=[])
    for name, (kind, _) in SETTINGS.items():  # §5.1; left out: from the RunMsg, else the default
        option = "--" + name.lower().replace("_", "-")
        if kind is bool:
            ap.add_argument(option, dest=name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS)
        else:
            ap.add_argument(option, dest=name, type=OPTION_TYPES[kind], default=argparse.SUPPRESS)
    try:
        args, unknown = ap.parse_known_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    if unknown:  # a launcher newer than this module: say so, and go on without them
        print(f"ignoring options this module does not know: {' '.join(unknown)}", file=sys.stderr)
    refused = [
        (args.zenoh_mode != "client", "--zenoh-mode: only client (§2)"),
        (bool(args.listen), "--listen: a module listens on nothing (§2)"),
        (args.zenoh_config is not None, "--zenoh-config is not supported"),
        (args.user is not None or args.password_file is not None, "--secure runs are not supported (§12)"),
        (args.loss or args.delay_ms or args.reorder, "--loss/--delay-ms/--reorder are not implemented"),
        (not ROBOT_RE.match(args.robot), f"bad --robot {args.robot!r}"),
        (args.touching is not None and args.faces is None, "--touching needs --faces (§5.1)"),
        (args.touching is not None and args.faces is not None
         and [t < 0 for t in args.touching] != [f < 0 for f in args.faces],
         "--touching: -1 exactly where --faces has -1 (§5.1)"),
    ]
    for bad, why in refused:
        if bad:
            print(why, file=sys.stderr)
            return 2
    for spec in args.fault:
        try:
            parse_fault_spec(spec)
        except ValueError as e:
            print(f"--fault: {e}", file=sys.stderr)
            return 2
    why = settings_refused({name: vars(args).get(name, default) for name, (_, default) in SETTINGS.items()})
    if why:  # the command line alone says so: before any session
        print(why, file=sys.stderr)
        return 2

    import zenoh

    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(int(args.lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    conf.insert_json5("connect/timeout_ms", "5000")
    conf.insert_json5("connect/exit_on_failure", "true")
    try:
        session = zenoh.open(conf)
    except Exception as e:
        print(f"cannot open the zenoh session: {e}", file=sys.stderr)
        return 3

    # the run's parameters (§4.3 RunMsg, §13)
    run = None
    if not args.no_run_query and not getattr(args, "clocked", False):  # amorph run offers none (§13)
        deadline = time.monotonic() + 10.0
        while run is None and time.monotonic() < deadline and not stop.is_set():
            try:
                for reply in session.get(f"amorph/{args.robot}/run", timeout=3.0):
                    if reply.ok is not None:
                        try:
                            run = parse_run(reply.ok.payload.to_bytes())
                            break
                        except Invalid as e:
                            print(f"RunMsg dropped: {e}", file=sys.stderr)
            except Exception as e:
                print(f"run query failed: {e}", file=sys.stderr)
            if run is None:
                time.sleep(0.2)
        if run is None:
            print("no RunMsg: using the defaults of §5.1", file=sys.stderr)

    given = vars(args)

    def pick(name):
        """The option given, else the RunMsg's setting, else the default of §5.1."""
        if name in given:
            return given[name]
        if run is not None and name in run:
            return run[name]
        return SETTINGS[name][1]

    params = {name: pick(name) for name in SETTINGS}
    params["faults"] = (list(run["faults"]) if run else []) + list(args.fault)
    params["adaptive"] = adaptive_params(params["outlier_margin"], params["stale_limit"], params["max_age"],
                                         params["hold"], params["band"], params["dwell"], params["tie_noise"],
                                         effective_prompt(params["prompt"], params["gait"], params["arrive_at"]))
    params["gait_l"] = params["gait_L"]
    # the wire does not depend on the seed; mix in the id so that modules differ
    params["seed"] = f"{params['seed']}:{args.id}"
    why = settings_refused(params)
    if why:
        print(why, file=sys.stderr)
        session.close()
        return 2

    print(f"module {args.id}: RunMsg {'received' if run else 'missing'}; mode {params['mode']}, "
          f"period {params['period']}, alpha {params['alpha']}, margin {params['outlier_margin']}, "
          f"phases {params['phases']}, faults {params['faults']}, direction {params['direction']}, "
          f"clocked {params['clocked']}, arrive at {params['arrive_at']}, phase rule {params['phase_rule']}, "
          f"gait {params['gait']}, prompt {params['adaptive']['prompt']}", file=sys.stderr, flush=True)
    mod = Module(args, params)
    faces, touching = args.faces, args.touching
    if faces is None and run is not None:  # the shape in the RunMsg: faces and touching (§1)
        faces, touching = faces_from_shape(run["shape"], args.id) or (None, None)
    mod.faces, mod.touching = faces, touching
    try:
        mod.open(session)
    except Exception as e:
        print(f"declarations failed: {e}", file=sys.stderr)
        mod.close()
        return 3

    # SIGTERM/SIGINT -> wake the loop
    def watch():
        stop.wait()
        mod.events.put(("stop",))

    threading.Thread(target=watch, daemon=True).start()
    orig_handle = mod.handle

    def handle(ev, now):
        if ev[0] == "stop":
            mod.stop_reason = "signal"
            return
        orig_handle(ev, now)

    mod.handle = handle
    reason = mod.run()
    print(f"module {args.id} stopping: {reason}; seq {mod.seq}, direction {mod.direction}, "
          f"phase {mod.phi:.4f}, dropped {mod.dropped}, missed {mod.missed}", file=sys.stderr)
    mod.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
