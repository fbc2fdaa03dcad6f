"""A module written from docs/protocol.md alone (tests/foreign_module.py) joins real
amorph robots and must agree with them on a direction and hold its phase offsets, and
walk with them in physics.

The consensus e2e tests start `amorph consensus --engine processes --spawn <every id but
one>`, wait for OUT/run.json, start tests/foreign_module.py for the missing id with the
run's endpoint, and judge OUT/summary.json.  The batch engine, run with the same shape,
light and seed, gives the expected direction.  The `--external` tests start `amorph run`
(or `amorph consensus`) with `--external ID` and the foreign module with the arguments
OUT/run.json gives it; in physics it runs clocked, on the adaptive rule, with the paper's
gait or the heading gait (and the accelerated phase rule), also in the place of a turned
module of a robot whose modules are turned (§1, "Turned modules").

The unit tests at the top hold the foreign module's maths to the worked examples of
docs/protocol.md §4.3 and §7.4, and its adaptive rule (§7.5, with the prompt and the
bearing that goes with the held value) to the code's; then the heading gait's pieces to
the code's: the bearing (§7.1 step 5), the two phase fields with the quarter lock and the
accelerated rule's estimate (§7.3, against module_node.rounds.round_update, on turned
robots too, with the robot's frame) and the heading setpoints (§8); and what turned modules
read and turn (§1, §4.3) against module_node/core/frames.py and module_node/shapes.py.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# FOREIGN_MODULE=path runs the tests against another copy (e.g. a mutant)
FOREIGN = Path(os.environ.get("FOREIGN_MODULE", ROOT / "tests" / "foreign_module.py"))
TOL = 0.3  # rad, foreign module's offsets to its neighbours
OPPOSITE = {1: 2, 2: 1, 3: 4, 4: 3}


def _load_foreign():
    spec = importlib.util.spec_from_file_location("foreign_module", FOREIGN)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


fm = _load_foreign()


# ----------------------------------------------------------------------------- unit: §4.3, §7.4


class FakeRng:
    """ν and the u_c keys chosen by the test."""

    def __init__(self, nu=0.0, u=(0.5, 0.4, 0.3, 0.2, 0.1, 0.05)):
        self.nu, self.u, self.i = nu, list(u), 0

    def gauss(self, mu, sigma):
        return self.nu

    def random(self):
        v = self.u[self.i % len(self.u)]
        self.i += 1
        return v


def slot(nid, d, c, tie, sensed, seq, phase=0.0):
    return {"id": nid, "direction": d, "confidence": c, "tie": tie, "sensed": sensed,
            "seq": seq, "phase": phase}


def test_state_encoding_matches_the_documented_bytes():
    doc = bytes.fromhex(
        "89 a1 76 03 a1 74 a5 73 74 61 74 65 a6 6d 6f 64 75 6c 65 05 a3 73 65 71 0d"
        "a9 64 69 72 65 63 74 69 6f 6e 01 aa 63 6f 6e 66 69 64 65 6e 63 65 cb 3f e9"
        "99 99 99 99 99 9a a3 74 69 65 cb 00 00 00 00 00 00 00 00 a6 73 65 6e 73 65"
        "64 cb 3f e3 33 33 33 33 33 33 a5 70 68 61 73 65 cb 3f f1 99 99 99 99 99 9a")
    assert fm.state_bytes(5, 13, 1, 0.8, 0.0, 0.6, 1.1) == doc
    assert fm.parse_state(doc)["phase"] == 1.1
    faces = bytes.fromhex("84 a1 76 03 a1 74 a5 66 61 63 65 73 a6 6d 6f 64 75 6c 65 05"
                          " a5 66 61 63 65 73 94 06 04 ff 09")
    assert fm.parse_faces(faces) == (5, [6, 4, -1, 9], None)  # no touching: nothing is turned


def test_turned_robots_fields_on_the_wire_are_the_code():
    """§4.3's fields of turned robots, as amorph encodes them: `touching` in FacesMsg and
    SenseMsg, `frame_lead`/`frame` in StateMsg (absent: lead −1, turn 0) and `frame` in
    ActMsg, which the foreign module leaves out under the paper's gait."""
    from module_node.wire.messages import ActMsg, FacesMsg, SenseMsg, StateMsg

    assert fm.parse_faces(FacesMsg(3, (4, -1, 1, -1), (3, -1, 2, -1)).to_wire()) == (3, [4, -1, 1, -1], [3, -1, 2, -1])
    sense = SenseMsg(3, (0.1, 0.2, 0.3, 0.4), 8, (4, -1, 1, -1), (3, -1, 2, -1)).to_wire()
    assert fm.parse_sense(sense, full=True) == (3, [0.1, 0.2, 0.3, 0.4], 8, [4, -1, 1, -1], [3, -1, 2, -1])
    state = fm.parse_state(StateMsg(3, 1, 1, 0.5, 0.0, 0.5, 1.0, frame_lead=2, frame=3).to_wire())
    assert (state["frame_lead"], state["frame"]) == (2, 3)
    state = fm.parse_state(StateMsg(3, 1, 1, 0.5, 0.0, 0.5, 1.0).to_wire())
    assert (state["frame_lead"], state["frame"]) == (-1, 0)
    for bad in ([3, -1, 0, -1], [3, -1, 5, -1], [3, -1, 2]):
        with pytest.raises(fm.Invalid):
            fm.parse_faces(fm.encode("faces", [("module", 3), ("faces", [4, -1, 1, -1]), ("touching", bad)]))
    act = fm.act_bytes(3, 8, [0.0] * 8, 1, 1.0, False, heading=0.5, phase_y=2.0, frame=3)
    assert ActMsg.from_wire(act).frame == 3 and ActMsg.from_wire(act).phase_y == 2.0
    assert b"frame" not in fm.act_bytes(3, 8, [0.0] * 8, 1, 1.0, False)


def test_validation_drops_what_section_4_2_drops():
    import msgpack

    good = fm.state_bytes(1, 0, 0, 0.0, 0.0, None, 0.0)
    fm.parse_state(good)
    bad = [
        good + b"\x00",                                        # trailing bytes
        b"\xc1",                                               # not msgpack
        msgpack.packb([1, 2]),                                 # not a map
        msgpack.packb({"v": fm.SCHEMA + 1, "t": "state"}),     # version
        msgpack.packb({"v": True, "t": "state", "module": 1, "seq": 0, "direction": 0,
                       "confidence": 0.0, "tie": 0.0, "sensed": None, "phase": 0.0}),
        fm.state_bytes(1, 0, 5, 0.0, 0.0, None, 0.0),          # direction out of range
        fm.state_bytes(1, 0, 0, float("nan"), 0.0, None, 0.0),  # not finite
        msgpack.packb({"v": fm.SCHEMA, "t": "state", "module": 1, "seq": 0, "direction": 0,
                       "confidence": 0.0, "tie": 0.0, "sensed": None, "phase": 0.0,
                       "x": b"bin"}, use_bin_type=True),       # bin anywhere
        b"\x80" * 5000,                                        # too long
    ]
    for payload in bad:
        with pytest.raises(fm.Invalid):
            fm.parse_state(payload)


def test_perception_on_the_grid():
    assert fm.perceive([0.8712, 0.3, 0.5, 0.6]) == (1, 0.85, True)
    assert fm.perceive([0.3, 0.88, 0.5, 0.6])[:2] == (2, 0.9)    # to the nearest grid value
    assert fm.perceive([0.3, 0.2, 0.976, 0.6])[:2] == (3, 1.0)
    assert fm.perceive([0.5, 0.5, 0.2, 0.2])[:2] == (1, 0.5)     # tie: lowest slot
    assert fm.perceive([0.1, 0.2, 0.3, 0.4], ("stuck", 1.5, None))[2] is False
    assert fm.perceive([0.1, 0.2, 0.3, 0.4], ("stuck", 0.9, 3)) == (3, 0.9, True)


def test_example_a_one_sync_round():
    slots = [slot(6, 1, 0.80, 0.0, 0.80, 12, 4.0), slot(4, 1, 0.60, 0.0, 0.50, 12, -2.0),
             None, slot(9, 3, 0.55, 0.0, 0.55, 12, 1.5)]
    held, pend = fm.direction_update((1, 0.60, 0.0, True), fm.NO_PENDING, (1, 0.60, True),
                                     slots, 0.4, FakeRng())
    assert held == (1, 0.80, 0.0, False) and pend == fm.NO_PENDING
    phi = fm.phase_update(1.0, held[0], [s and s["phase"] for s in slots], 0.2)
    assert phi == pytest.approx(1.1, abs=1e-12)


def test_example_b_line_of_three():
    mods = [{"held": (3, 0.30, 0.0, True), "r": (3, 0.30, True), "phi": 0.5, "faces": [1, -1, -1, -1]},
            {"held": (3, 0.50, 0.0, True), "r": (3, 0.50, True), "phi": 2.0, "faces": [2, 0, -1, -1]},
            {"held": (1, 0.85, 0.0, True), "r": (1, 0.85, True), "phi": 4.0, "faces": [-1, 1, -1, -1]}]
    expect = [[1.0, 2.1667, 4.3805], [0.3417, 2.5157, 4.6898], [0.0192, 2.5157, 5.0123]]
    for r in range(3):
        msgs = [slot(i, m["held"][0], m["held"][1], m["held"][2], m["r"][1], r, m["phi"])
                for i, m in enumerate(mods)]
        for m in mods:
            sl = [msgs[f] if f >= 0 else None for f in m["faces"]]
            m["held"], _ = fm.direction_update(m["held"], fm.NO_PENDING, m["r"], sl, 0.4, FakeRng())
            m["phi"] = fm.phase_update(m["phi"], m["held"][0], [s and s["phase"] for s in sl], 1 / 3)
        assert [round(m["phi"], 4) for m in mods] == expect[r]
    assert all(m["held"][:2] == (1, 0.85) for m in mods)


def test_example_c_tie_break():
    nb = [slot(2, 1, 0.70, 0.0, 0.70, 3), None, None, None]
    held, _ = fm.direction_update((3, 0.70, 0.0, True), fm.NO_PENDING, (3, 0.70, True), nb, 0.4,
                                  FakeRng(nu=-0.00065))
    assert held[:3] == (1, 0.70, 0.0)
    held, _ = fm.direction_update((3, 0.70, 0.0, True), fm.NO_PENDING, (3, 0.70, True), nb, 0.4,
                                  FakeRng(nu=+0.00105))
    assert held[:3] == (3, 0.70, 0.00105)


def test_example_d_rule_2():
    reading = (2, 0.30, True)
    held0 = (2, 0.30, 0.0, True)
    r1 = [slot(7, 1, 0.95, 0.0, 0.95, 5), slot(8, 2, 0.35, 0.0, 0.35, 5), None, None]
    held1, pend1 = fm.direction_update(held0, fm.NO_PENDING, reading, r1, 0.4, FakeRng())
    assert pend1 == (7, 5, 1, 0.95, 0.0) and held1[:2] == (2, 0.35)
    # persisted
    r2 = [slot(7, 1, 0.95, 0.0, 0.95, 6), slot(8, 2, 0.35, 0.0, 0.35, 6), None, None]
    held2, pend2 = fm.direction_update(held1, pend1, reading, r2, 0.4, FakeRng())
    assert held2[:2] == (1, 0.95) and pend2 == pend1
    # 7 was faulty and changed its offer
    r2b = [slot(7, 2, 0.35, 0.0, 0.95, 6), slot(8, 2, 0.35, 0.0, 0.35, 6), None, None]
    held2b, pend2b = fm.direction_update(held1, pend1, reading, r2b, 0.4, FakeRng())
    assert pend2b == (7, 6, 2, 0.35, 0.0) and held2b[:2] == (2, 0.35)
    # the same seq-5 message again: not persisted
    held2c, pend2c = fm.direction_update(held1, pend1, reading, r1, 0.4, FakeRng())
    assert pend2c == pend1 and held2c[:2] == (2, 0.35)


def test_bearing_goes_with_the_value_of_section_7_2():
    """§7.2 step 4's bearing column on example A: the value adopted from neighbour 6 brings
    6's bearing; a module that keeps its own reading keeps its reading's; rule 1 drops
    the held value and its bearing."""
    slots = [slot(6, 1, 0.80, 0.0, 0.80, 12, 4.0), slot(4, 1, 0.60, 0.0, 0.50, 12, -2.0),
             None, slot(9, 3, 0.55, 0.0, 0.55, 12, 1.5)]
    for m, b in zip(slots, (0.5, -1.0, None, 2.0)):
        if m is not None:
            m["bearing"] = b
    held, _, pick = fm.direction_round((1, 0.60, 0.0, True), fm.NO_PENDING, (1, 0.60, True), slots, 0.4, FakeRng())
    assert held[:2] == (1, 0.80) and fm.picked_bearing(pick, 0.1, 0.2, slots) == 0.5
    alone = [None] * 4
    held, _, pick = fm.direction_round((0, 0.0, 0.0, False), fm.NO_PENDING, (3, 0.60, True), alone, 0.4, FakeRng())
    assert pick == 1 and fm.picked_bearing(pick, None, 0.2, alone) == 0.2
    low = [slot(1, 0, 0.0, 0.0, 0.40, 0), None, None, None]  # rule 1, and nothing offered
    held, _, pick = fm.direction_round((4, 0.95, 0.0, True), fm.NO_PENDING, (4, 0.95, True), low, 0.4, FakeRng())
    assert held[0] == 0 and pick is None and fm.picked_bearing(pick, 0.1, 0.2, low) is None


def test_example_e_rule_1():
    nb = [slot(1, 1, 0.40, 0.0, 0.40, 0), slot(2, 2, 0.50, 0.0, 0.50, 0), None, None]
    held, _ = fm.direction_update((4, 0.95, 0.0, True), fm.NO_PENDING, (4, 0.95, True), nb, 0.4,
                                  FakeRng())
    assert held == (2, 0.50, 0.0, False)


def test_faces_from_shape_text():
    fig4 = "..##..\n.####.\n##..##\n.#...#\n.##...\n"
    assert fm.faces_from_shape(fig4, 7) == ([-1, 6, 2, 10], None)
    assert fm.faces_from_shape("###\n###\n###\n", 4) == ([5, 3, 1, 7], None)
    # a turned module (§1): module 1, turned a quarter (its north faces east, so its south
    # west), has 0 on its own south, touching by 0's east; 0 has 1 on its east, by 1's south
    assert fm.faces_from_shape("#>\n", 1) == ([-1, -1, -1, 0], [-1, -1, -1, 1])
    assert fm.faces_from_shape("#>\n", 0) == ([1, -1, -1, -1], [4, -1, -1, -1])


def test_turned_modules_of_section_1_are_the_code():
    """§1 "Turned modules" as the foreign module reads it, against module_node/core/frames.py
    and module_node/shapes.py: a quarter turn of a direction, the relative turn of every
    pair of touching faces, a bearing carried across a face, and the faces and touching
    faces every module of a turned shape's text is told (the bridge's and the
    orchestrator's FacesMsg, and `--faces`/`--touching`)."""
    import random as rnd

    from module_node.core import frames
    from module_node.shapes import resolve_shape

    for d in range(5):
        for q in range(-1, 5):
            assert fm.turned(d, q) == frames.turn_face(d, q % 4), (d, q)
    for a in range(1, 5):
        for b in range(1, 5):
            assert fm.relative_turn(a, b) == frames.relative_turn(a, b), (a, b)
    assert [fm.relative_turn(1, b) for b in (2, 4, 1, 3)] == [0, 1, 2, 3]  # §1's examples
    rng = rnd.Random(5)
    for i in range(4000):
        b = rng.choice([0.0, math.pi / 2, -math.pi / 2, -math.pi, math.pi, 1e-17]) if i % 4 == 0 else \
            rng.uniform(-math.pi, math.pi)
        for q in range(4):
            assert fm.bearing_from(b, q) == frames.bearing_from(b, q), (b, q)  # bit for bit
    assert fm.bearing_from(None, 1) is None and fm.bearing_from(0.3, 0) == 0.3
    m = {"id": 4, "direction": 3, "bearing": 1.0, "confidence": 0.5}
    assert fm.message_in_my_frame(m, 1) == {**m, "direction": 1, "bearing": 1.0 - math.pi / 2}
    assert m["direction"] == 3 and fm.message_in_my_frame(m, 0) is m  # the stored message stays
    for name in ("L+turns:5", "fig4+turns:5", "square-4+turns:3", "comb+turns:5", "fig4"):
        shape = resolve_shape(name)
        text = shape.to_text()
        for i in range(shape.n):
            faces, touching = fm.faces_from_shape(text, i)
            want_faces, want_touching = shape.told(i)
            assert tuple(faces) == want_faces, (name, i)
            assert (touching is None) == (want_touching is None), (name, i)
            if touching is not None:
                assert tuple(touching) == want_touching, (name, i)
                assert fm.face_turns(faces, touching) == [max(int(q), 0) for q in frames.relative_turn(
                    range(1, 5), [t if t > 0 else 0 for t in touching])], (name, i)
    text = resolve_shape("L+turns:5").to_text()
    assert any(c in text for c in "<>v") and fm.faces_from_shape(text.replace("#", "^"), 2) == \
        fm.faces_from_shape(text, 2)


def test_a_tie_between_neighbours_goes_by_their_ids_not_their_faces():
    """§1 (§7.2 step 6): which of several equally good neighbours' values the paper's rule
    takes goes by the neighbours' ids, whichever faces they touch: the same draws, the
    neighbours on their faces in every order."""
    import itertools

    offers = [slot(7, 1, 0.70, 0.0, 0.70, 3), slot(3, 3, 0.70, 0.0, 0.70, 3), slot(9, 4, 0.70, 0.0, 0.70, 3), None]
    picked = set()
    for u in ((0.5, 0.4, 0.3, 0.2, 0.1, 0.05), (0.1, 0.2, 0.05, 0.3, 0.9, 0.4), (0.0, 0.0, 0.1, 0.9, 0.2, 0.3)):
        seen = set()
        for order in itertools.permutations(range(4)):
            slots = [offers[j] for j in order]
            held, _, pick = fm.direction_round((0, 0.0, 0.0, False), fm.NO_PENDING, (0, float("nan"), False), slots,
                                               0.4, FakeRng(u=u))
            seen.add(slots[pick - 2]["id"])
        assert len(seen) == 1, (u, seen)
        picked |= seen
    assert picked == {3, 7, 9}  # each draw picked another

def test_fault_specs():
    assert fm.parse_fault_spec("sensor:3:stuck:0.98:north") == (3, ("stuck", 0.98, 3))
    assert fm.parse_fault_spec("sensor:3:clear") == (3, None)
    for bad in ("kill:3@1", "sensor:3:stuck", "sensor:x:nan", "sensor:3:noise:-1"):
        with pytest.raises(ValueError):
            fm.parse_fault_spec(bad)


# ----------------------------------------------------------------------------- unit: §7.5 against the code


def test_face_hysteresis_of_section_7_1_is_the_code():
    """§7.1's perception with the adaptive rule's face hysteresis, chained over readings
    that often tie on the grid, against module_node/sensing.py."""
    import random as rnd

    import numpy as np

    from module_node.sensing import perceive

    rng = rnd.Random(3)
    ours = theirs = kept = 0
    for _ in range(2000):
        raw = [rng.choice([0.41, 0.42, 0.44, 0.5, 0.52, 0.97, 0.98, 1.0]) for _ in range(4)]
        d, c = fm.brightest(raw, 0.05, ours)
        td, tc = perceive(np.array(raw), 0.05, theirs)
        assert (d, c) == (int(td), float(tc)), raw
        kept += d != fm.brightest(raw)[0]
        ours, theirs = d, int(td)
    assert kept > 100  # the hysteresis decided often

def test_setpoints_of_section_8():
    """§8's worked example, then the code's step_setpoints over random steps."""
    import random as rnd

    from module_node.core.gait import step_setpoints

    sp = fm.setpoints(0.0, 0.05, 4, 1.1, 1, 4 * 0.06 / 0.023, 0.06)
    assert [round(x, 6) for x in sp[:8]] == [0, 0, 0, 0, 0.042017, 0, 0.042017, 0]
    assert [round(sp[8 * i + 4], 6) for i in range(1, 4)] == [0.043167, 0.044317, 0.045467]
    rng = rnd.Random(1)
    for _ in range(200):
        args = (rng.uniform(0, 100), 0.05, rng.randint(1, 5), rng.uniform(-20, 20), rng.randint(0, 4))
        want = step_setpoints(*args, 4 * 0.06 / 0.023, 0.06).ravel()
        assert fm.setpoints(*args, 4 * 0.06 / 0.023, 0.06) == pytest.approx(list(want), abs=1e-12), args

class Feed:
    """The same uniform values to both implementations, in the order each draws them."""

    def __init__(self, values):
        self.values = list(values)

    def random(self, shape=None):
        import numpy as np

        if shape is None:
            return self.values.pop(0)
        n = int(np.prod(shape))
        out, self.values = self.values[:n], self.values[n:]
        return np.array(out).reshape(shape)


def _amorph_round(core, st, reading, msgs, params, u, bearing=None):
    import numpy as np

    from module_node.core.direction import Reading

    offers = core.AdaptiveOffers.empty(1)
    for k, m in enumerate(msgs):
        if m is None:
            continue
        offers.present[0, k], offers.id[0, k] = True, m["id"]
        for f in ("direction", "confidence", "tie", "src", "stamp", "stale", "age", "gone_src",
                  "gone_stamp", "seq"):
            getattr(offers, f)[0, k] = m[f]
        offers.sensed[0, k] = np.nan if m["sensed"] is None else m["sensed"]
        offers.bearing[0, k] = np.nan if m.get("bearing") is None else m["bearing"]
    r = Reading.of(reading[0], reading[1] if reading[2] else np.nan, np.nan if bearing is None else bearing)
    return core.adaptive_update(st, r, offers, params, Feed(u))


def _bearing_of(x):
    """amorph's NaN for no bearing as the foreign module's None."""
    return None if math.isnan(float(x)) else float(x)


@pytest.mark.parametrize("seed, prompt", [(0, None), (1, None), (2, None), (0, 0.85), (1, 0.85)])
def test_adaptive_rule_of_section_7_5_is_the_code(seed, prompt):
    """§7.5 as the foreign module runs it, against module_node/core/adaptive.py: a 3×3
    robot whose readings wander, with lost and repeated messages, a module cut off for a
    while and a sensor stuck high, the same draws fed to both; every field a neighbour
    reads, every round, and the bearing that goes with the held value (§7.1 step 5, the
    heading gait's). With a ``prompt`` (step 3), a reading that rises to it is offered at
    once."""
    import random as rnd

    import numpy as np

    from module_node.core import adaptive as core
    from module_node.core.direction import Reading

    rng = rnd.Random(seed)
    n, side = 9, 3
    faces = [[(i + 1) if i % side < side - 1 else -1, (i - 1) if i % side else -1,
              (i - side) if i >= side else -1, (i + side) if i < n - side else -1] for i in range(n)]
    params = core.AdaptiveParams(stale_limit=5, dwell=3, hold=2, prompt=prompt)
    p = fm.adaptive_params(params.outlier_margin, params.stale_limit, params.max_age, params.hold,
                           params.band, params.dwell, params.tie_noise, prompt)
    stuck, deaf = rng.sample(range(n), 2)
    brng = rnd.Random(100 + seed)  # the readings' bearings (none now and then)

    def bearing_of_reading():
        return None if brng.random() < 0.1 else brng.uniform(-math.pi, math.pi)

    def reading(i, r):
        if i == stuck and r % 7 < 4:
            return (1, rng.choice([0.95, 1.0]), True)
        if rng.random() < 0.05:
            return (0, float("nan"), False)
        d = 1 + (i + r // 5) % 4
        return (d, round(rng.choice([2, 3, 4, 12, 13, 17, 18]) * 0.05, 10), True)

    ours, theirs = [], []
    for i in range(n):
        rd = reading(i, 0)
        b0 = bearing_of_reading()
        key = float(rng.choice([-1e-3, 0.0, 1e-3]) + rng.random() * 1e-4)
        ours.append(fm.adaptive_start(i, rd, 0, key, b0))

        class Key:
            def normal(self, loc, scale, size):
                return np.array([key])

        st = core.initial_adaptive_state(Reading.of(rd[0], rd[1] if rd[2] else np.nan,
                                                    np.nan if b0 is None else b0), [i], params, Key())
        theirs.append(st)
        assert ours[i]["bearing"] == _bearing_of(st.bearing[0])

    def message(i, st, sensed):
        d, c, t, src, stamp, q, age = st["held"]
        return {"id": i, "seq": st["count"], "direction": d, "confidence": c, "tie": t, "src": src,
                "stamp": stamp, "stale": q, "age": age, "gone_src": st["tomb"][0],
                "gone_stamp": st["tomb"][1], "sensed": sensed, "bearing": st["bearing"]}

    sensed = [None] * n
    changed = tombs = suspects = carried = 0
    msgs = [message(i, ours[i], sensed[i]) for i in range(n)]
    for r in range(1, 45):
        # this round's messages, or now and then the last round's again (async: nothing new)
        msgs = [message(i, ours[i], sensed[i]) if rng.random() > 0.15 else msgs[i] for i in range(n)]
        readings = [reading(i, r) for i in range(n)]
        bearings = [bearing_of_reading() for _ in range(n)]
        for i in range(n):
            heard = not (i == deaf and 15 <= r < 25)  # a module cut off for a while
            slots = [msgs[f] if f >= 0 and heard and rng.random() > 0.2 else None for f in faces[i]]
            u = [rng.random() for _ in range(6)]
            before = ours[i]["held"]
            ours[i] = fm.adaptive_update(ours[i], readings[i], slots, p, Feed(u), bearings[i])
            theirs[i] = _amorph_round(core, theirs[i], readings[i], slots, params, u, bearings[i])
            t = theirs[i]
            want = (int(t.direction[0]), float(t.confidence[0]), float(t.tie[0]), int(t.src[0]),
                    int(t.stamp[0]), int(t.stale[0]), int(t.age[0]))
            assert ours[i]["held"] == want, (r, i)
            assert ours[i]["tomb"] == (int(t.gone_src[0]), int(t.gone_stamp[0])), (r, i)
            assert ours[i]["heading"] == int(t.heading[0]) and ours[i]["count"] == int(t.seq[0]), (r, i)
            assert ours[i]["bearing"] == _bearing_of(t.bearing[0]), (r, i)
            carried += ours[i]["bearing"] is not None and ours[i]["bearing"] != bearings[i]
            changed += ours[i]["held"] != before
            tombs += ours[i]["tomb"][0] >= 0
            suspects += ours[i]["suspect"]
        sensed = [rd[1] if rd[2] else None for rd in readings]
    # the values moved, sources were given up and a sensor distrusted: the comparison saw
    # the rule at work
    assert changed > 50 and tombs > 20 and suspects > 0, (changed, tombs, suspects)
    assert carried > 50, carried  # bearings that came with a neighbour's value or the held one


# ----------------------------------------------------------------------------- unit: the heading gait against the code


def test_bearing_of_section_7_1_is_the_code():
    """§7.1 step 5, the bearing at the sensor's full resolution, against
    module_node.sensing.bearing: random readings, and readings a few steps of 1/4096 apart
    (the threshold of 8 steps, and exact halves, which round to even); then the sensor
    faults on it against module_node.faults.fault_bearing."""
    import random as rnd

    import numpy as np

    from module_node.faults import fault_bearing, parse_fault
    from module_node.sensing import bearing

    rng = rnd.Random(4)
    told = untold = 0
    for i in range(6000):
        if i % 2:
            raw = [rng.random() for _ in range(4)]
        else:  # near the threshold, on and between the steps of the resolution
            base = rng.randint(20, 4000)
            raw = [(base + rng.randint(-9, 9) + rng.choice([0.0, 0.5, 0.49, 0.51])) / 4096 for _ in range(4)]
        ours, theirs = fm.bearing(raw), float(bearing(np.array(raw)))
        if math.isnan(theirs):
            assert ours is None, raw
            untold += 1
        else:
            assert ours == pytest.approx(theirs, abs=1e-15), raw  # math.atan2 and np.arctan2: ≤ 1 ulp
            told += 1
    assert told > 3000 and untold > 1000, (told, untold)
    for spec in ("sensor:1:stuck:0.9:north", "sensor:1:stuck:0.9:w", "sensor:1:stuck:0.9", "sensor:1:stuck:inf",
                 "sensor:1:nan", "sensor:1:noise:0.2"):
        fault = fm.parse_fault_spec(spec)[1]
        for b in (0.3, -2.9, None):
            want = fault_bearing(np.nan if b is None else b, parse_fault(spec))
            assert fm.fault_bearing(b, fault) == _bearing_of(want), (spec, b)


def test_heading_setpoints_of_section_8_are_the_code():
    """§8's heading gait against module_node.core.gait.step_heading_setpoints: random steps
    toward random bearings, the axes and the diagonals; no bearing stands still, and a
    bearing on an axis is the paper's gait (with φx east–west, φy north–south)."""
    import random as rnd

    from module_node.core.gait import step_heading_setpoints

    T, L = 4 * 0.06 / 0.023, 0.06
    rng = rnd.Random(6)
    special = [0.0, math.pi / 2, math.pi, -math.pi / 2, -math.pi, math.pi / 4, 3 * math.pi / 4, -math.pi / 4,
               math.atan2(1, 2), 1e-10, math.pi / 2 + 1e-10]
    for i in range(600):
        h = rng.choice(special) if i % 3 == 0 else rng.uniform(-math.pi, math.pi)
        args = (rng.uniform(0, 100), 0.05, rng.randint(1, 5), rng.uniform(-20, 20), rng.uniform(-20, 20))
        want = step_heading_setpoints(*args, h, T, L).ravel()
        assert fm.heading_setpoints(*args, h, T, L) == pytest.approx(list(want), abs=1e-12), (args, h)
    assert fm.heading_setpoints(3.0, 0.05, 4, 1.0, 2.0, None, T, L) == [0.0] * 32
    for h, d, phi in ((0.0, 1, 1.1), (math.pi, 2, 1.1), (math.pi / 2, 3, 2.2), (-math.pi / 2, 4, 2.2)):
        assert fm.heading_setpoints(1.5, 0.05, 4, 1.1, 2.2, h, T, L) == pytest.approx(
            fm.setpoints(1.5, 0.05, 4, phi, d, T, L), abs=1e-15), h


def _estimate_row(est, i):
    """Row i of amorph's DiameterEstimate in the foreign module's terms."""
    f = {name: int(getattr(est, name)[i]) for name in ("lead", "hop", "beat", "quiet", "far", "dhat")}
    for rec in ("dead", "gone"):
        f[rec] = tuple(int(getattr(est, rec + suffix)[i]) for suffix in ("", "_beat", "_seen", "_rises"))
    return f


@pytest.mark.parametrize("rule, gait, turned", [("paper", "heading", False), ("accelerated", "heading", False),
                                               ("accelerated", "paper", False), ("accelerated", "heading", True),
                                               ("paper", "heading", True)])
def test_phase_fields_of_section_7_3_are_the_code(rule, gait, turned):
    """§7.3's phase update as the foreign module runs it, against
    module_node.rounds.round_update (the round every amorph module makes): a 3×3 robot,
    the heading gait's two fields with fixed offsets and the quarter lock after both, or
    the paper's one field toward the direction walked; under the accelerated rule the
    diameter estimate once a round first, and each field's momentum from its own step.
    Messages are lost now and then, their lags vary (the clip of ±2 included), and the
    leader, module 0, is cut off for a while (its neighbours time it out, a new leader
    floods, then 0 comes back). Every phase field, step and estimate field, every round.
    ``turned``: every module turned at random, the foreign side's faces, touching faces and
    relative turns read from the shape's text (§1), the robot's frame flooded, relabelled
    and compared every round too (§7.3, "The robot's frame")."""
    import random as rnd
    import types

    import numpy as np

    from module_node.core import DiameterEstimate
    from module_node.core.frames import faces_told, fresh_frame, relative_turn
    from module_node.rounds import round_update

    rng = rnd.Random(7)
    n, side, alpha = 9, 3, 0.2
    faces = [[(i + 1) if i % side < side - 1 else -1, (i - 1) if i % side else -1,
              (i - side) if i >= side else -1, (i + side) if i < n - side else -1] for i in range(n)]
    two, accel = gait == "heading", rule == "accelerated"
    q = [[0] * 4 for _ in range(n)]
    their_q = their_frame = None
    if turned:
        turns = [rng.randint(0, 3) for _ in range(n)]
        text = "\n".join("".join("#>v<"[turns[side * r + c]] for c in range(side)) for r in range(side)) + "\n"
        told = [fm.faces_from_shape(text, i) for i in range(n)]
        faces, q = [f for f, _ in told], [fm.face_turns(f, t) for f, t in told]
        nb, touching = faces_told(np.array([[(i + 1) if i % side < side - 1 else -1, (i - 1) if i % side else -1,
                                             (i - side) if i >= side else -1, (i + side) if i < n - side else -1]
                                            for i in range(n)]), np.array(turns))
        assert nb.tolist() == faces and sum(map(any, q)) >= 5  # most modules have a turned neighbour
        their_q = np.where(nb >= 0, relative_turn(np.arange(1, 5)[None, :], touching), -1)
        assert np.maximum(their_q, 0).tolist() == q
    if two:
        their_frame = fresh_frame(np.arange(n))
    walking = [rng.randint(1, 4) for _ in range(n)]  # the paper's gait: each module's direction walked
    start = [(rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi) if two else 0.0) for _ in range(n)]
    ours = [{"phi": start[i], "prev": start[i], "est": fm.estimate_start(i) if accel else None, "frame": (i, 0)}
            for i in range(n)]
    their_phi = np.array(start) if two else np.array([s[0] for s in start])
    their_prev, their_est = their_phi.copy(), DiameterEstimate.fresh(np.arange(n)) if accel else None
    locked = drops = phantoms = relabelled = 0
    for r in range(1, 90):
        msgs = []
        for i, o in enumerate(ours):  # each module's state after r − 1 rounds (§4.3)
            m = {"id": i, "seq": r - 1, "phase": o["phi"][0], "phase_y": o["phi"][1],
                 "step": o["phi"][0] - o["prev"][0], "step_y": o["phi"][1] - o["prev"][1]}
            if accel:
                m.update(fm.estimate_fields(o["est"]))
            if two:
                m["frame_lead"], m["frame"] = o["frame"]
            msgs.append(m)
        cut = 0 if 20 <= r < 50 else None  # module 0 hears nobody, and nobody hears it
        present = np.zeros((n, 4), bool)
        lag = np.zeros((n, 4))
        held = {f: np.zeros((n, 4), np.int64 if f in ("lead", "hop", "beat", "far", "dhat", "frame_lead", "frame")
                            else float)
                for f in ("phase", "phase_y", "step", "step_y", "lead", "hop", "beat", "far", "dhat",
                          "frame_lead", "frame")}
        for i in range(n):
            slots = []
            for k, nid in enumerate(faces[i]):
                if nid < 0 or cut in (i, nid) or rng.random() < 0.1:
                    slots.append(None)
                    continue
                m = {**msgs[nid], "lag": rng.choice([0.0, 0.0, 0.0, -1.0, 0.6, 3.5])}
                slots.append(m)
                present[i, k], lag[i, k] = True, m["lag"]
                for f, values in held.items():
                    values[i, k] = m.get(f, 0)
            o, dhat = ours[i], 0
            if accel:
                offers = [(m["lead"], m["hop"], m["beat"], m["far"], m["dhat"]) for m in slots if m is not None]
                o["est"] = fm.estimate_update(o["est"], i, offers)
                dhat = fm.estimate_dhat(o["est"])
            if two:
                k = o["frame"][1]
                o["frame"], new, o["prev"] = fm.heading_round(rule, o["frame"], o["phi"], o["prev"], slots, q[i],
                                                              alpha, dhat)
                relabelled += (o["frame"][1] - k) % 2
                locked += abs(math.sin(2 * (new[1] - new[0]))) > 0.1
            else:
                new = (fm.field_update(rule, o["phi"][0], o["prev"][0], walking[i], slots, alpha, dhat), 0.0)
                o["prev"] = o["phi"]
            o["phi"] = new
        _, their_phi, their_prev, their_est, their_frame = round_update(
            None, None, rule, alpha, True, None, None, types.SimpleNamespace(present=present), held, their_phi,
            their_prev, their_est, np.arange(n), np.full(n, r), 0, lag=lag if accel else None, still=True,
            walking=np.array(walking), turns=their_q, frame=their_frame)
        for i, o in enumerate(ours):
            want = their_phi[i] if two else [their_phi[i], 0.0]
            was = their_prev[i] if two else [their_prev[i], 0.0]
            assert list(o["phi"]) == pytest.approx(list(want), abs=1e-9), (r, i)
            assert list(o["prev"]) == pytest.approx(list(was), abs=1e-9), (r, i)
            if accel:
                assert o["est"] == _estimate_row(their_est, i), (r, i)
                drops += o["est"]["dead"][0] >= 0
                phantoms += o["est"]["gone"][0] >= 0
            if two:
                assert o["frame"] == tuple(int(x) for x in their_frame[i]), (r, i)
    if accel:  # 0 led again at the end, D̂ = ecc(0) = 4 everywhere; leaders were timed out and given up
        assert [o["est"]["lead"] for o in ours] == [0] * n
        assert [fm.estimate_dhat(o["est"]) for o in ours] == [4] * n
        assert drops > 20 and phantoms > 20, (drops, phantoms)
    if two:
        assert locked > 100, locked  # δ was away from π/2 (mod π): the lock pulled
        assert [o["frame"][0] for o in ours] == [0] * n  # everyone holds module 0's frame
    if turned:  # each turned from module 0's as it is turned from module 0
        assert [o["frame"][1] for o in ours] == [(t - turns[0]) % 4 for t in turns]
        assert relabelled > 0, relabelled


@pytest.mark.e2e
@pytest.mark.parametrize("option, what", [
    ("--phase-rule=nesterov", "paper or accelerated"), ("--gait=crab", "paper or heading"),
    ("--prompt=1.5", "prompt"), ("--arrival=under", "only near"), ("--arrive-at=1.5", "arrive-at"),
    ("--loss=0.3", "not implemented"), ("--zenoh-mode=peer", "only client"),
])
def test_foreign_module_refuses_what_it_does_not_run(option, what):
    """Exit 2 before any session for a setting of §5.1 it does not implement (a robot it
    joined would run a module other than the one it was told to be)."""
    p = subprocess.run([sys.executable, str(FOREIGN), "--robot", "r", "--id", "1", "--connect",
                        "tcp/127.0.0.1:9", option], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and what in p.stderr, p.stderr


# ----------------------------------------------------------------------------- e2e helpers


def amorph_cmd() -> tuple[str, ...]:
    """The amorph CLI with this interpreter."""
    return (sys.executable, "-m", "orchestrator.cli")


def fault_args(faults) -> list[str]:
    return [a for f in faults for a in ("--fault", f)]


def run_batch(shape, light, seed, mode, out: Path, faults=()) -> dict:
    cmd = [*amorph_cmd(), "consensus", "--engine", "batch", "--shape", shape, f"--light={light}",
           "--seed", str(seed), "--mode", mode, "--out", str(out), *fault_args(faults)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads((out / "summary.json").read_text())


def wait_for_run_json(out: Path, proc: subprocess.Popen, log: Path, deadline_s=60.0) -> dict:
    deadline = time.monotonic() + deadline_s
    path = out / "run.json"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"amorph exited ({proc.returncode}) before run.json:\n{log.read_text()}")
        if path.exists():
            try:
                run = json.loads(path.read_text())
                if run.get("endpoint"):
                    return run
            except json.JSONDecodeError:
                pass  # being written
        time.sleep(0.05)
    pytest.fail(f"no {path} within {deadline_s} s:\n{log.read_text()}")


def pid_gone(pid: int, deadline_s=10.0) -> bool:
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except (FileNotFoundError, ProcessLookupError):
            return True
        if stat.rsplit(")", 1)[1].split()[0] in ("Z", "X"):
            return True
        time.sleep(0.1)
    return False


def kill_group(p: subprocess.Popen):
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(timeout=10)


def non_outlier_winner(batch: dict, margin: float):
    """The module with the highest valid reading that rule 1 does not reject."""
    mods = {m["id"]: m for m in batch["modules"]}
    best = None
    for m in batch["modules"]:
        c = m["initial"]["confidence"]
        if c is None:
            continue
        ns = [mods[n]["initial"]["confidence"] for n in m["faces"].values() if n is not None]
        ns = [x for x in ns if x is not None]
        if ns and c > max(ns) + margin:
            continue  # rule 1: an outlier
        if best is None or c > best[1]:
            best = (m["id"], c, m["initial"]["direction"])
    ties = [m["id"] for m in batch["modules"] if m["initial"]["confidence"] == best[1]]
    assert ties == [best[0]], f"the light must give one highest reading, got {ties}"
    return best


def desired(d: int, face: int) -> float:
    if face == d:
        return math.pi
    if face == OPPOSITE[d]:
        return -math.pi
    return 0.0


def run_with_foreign(tmp_path: Path, shape: str, light: str, foreign: int, mode: str,
                     seed: int = 0, extra_foreign=(), faults=(), hold=2.0, during=None):
    batch = run_batch(shape, light, seed, mode, tmp_path / "batch", faults)
    n = len(batch["modules"])
    robot = "foreign-" + uuid.uuid4().hex
    out = tmp_path / "proc"
    spawn = ",".join(str(i) for i in range(n) if i != foreign)
    amorph_log = tmp_path / "amorph.log"
    foreign_log = tmp_path / "foreign.log"
    cmd = [*amorph_cmd(), "consensus", "--engine", "processes", "--shape", shape,
           f"--light={light}", "--seed", str(seed), "--mode", mode, "--robot", robot,
           "--spawn", spawn, "--out", str(out), "--no-live", "--timeout", "120", "--hold", str(hold),
           *fault_args(faults)]
    amorph = foreign_proc = None
    with open(amorph_log, "w") as alog, open(foreign_log, "w") as flog:
        try:
            amorph = subprocess.Popen(cmd, cwd=ROOT, stdout=alog, stderr=subprocess.STDOUT,
                                      start_new_session=True)
            run = wait_for_run_json(out, amorph, amorph_log)
            assert run["robot"] == robot
            foreign_proc = subprocess.Popen(
                [sys.executable, str(FOREIGN), "--robot", robot, "--id", str(foreign),
                 "--connect", run["endpoint"], "--mode", mode, "--seed", str(seed),
                 *extra_foreign],
                cwd=ROOT, stdout=flog, stderr=subprocess.STDOUT, start_new_session=True)
            if during is not None:
                during(robot, run, foreign_proc)
            amorph_rc = amorph.wait(timeout=200)
            # the foreign module must stop by itself once the orchestrator is gone
            try:
                foreign_rc = foreign_proc.wait(timeout=15)
                exited_alone = True
            except subprocess.TimeoutExpired:
                foreign_rc, exited_alone = None, False
        finally:
            for p in (foreign_proc, amorph):
                if p is not None:
                    kill_group(p)
    logs = f"--- amorph\n{amorph_log.read_text()}\n--- foreign\n{foreign_log.read_text()}"
    assert amorph_rc == 0, logs
    assert exited_alone, "the foreign module outlived the robot\n" + logs
    assert foreign_rc == 0, logs
    summary = json.loads((out / "summary.json").read_text())
    leftovers = [pid for pid in summary.get("pids", []) if pid is not None and not pid_gone(pid)]
    assert not leftovers, f"module processes left behind: {leftovers}"
    return batch, summary, logs


def check_run(batch, summary, logs, foreign: int):
    margin = summary["outlier_margin"]
    winner, win_conf, win_dir = non_outlier_winner(batch, margin)
    assert summary["status"] == "converged", logs
    assert summary["agreed"] is True
    mods = {m["id"]: m for m in summary["modules"]}
    finals = {m["id"]: m["final"]["direction"] for m in summary["modules"]}
    assert set(finals.values()) == {summary["agreed_direction"]}, finals
    assert summary["agreed_direction"] == batch["agreed_direction"] == win_dir
    # everyone holds the winner's value, which travelled through the foreign module
    assert {m["final"]["confidence"] for m in summary["modules"]} == {win_conf}
    assert summary["phase_error_ratio"] < 0.05
    assert summary["dropped_messages"] == 0, "messages of the foreign module were dropped"
    assert summary["pids"][foreign] is None  # it was not started by the orchestrator
    me = mods[foreign]
    assert me["alive"] is True and me["final"]["updates"] > 0
    d = me["final"]["direction"]
    assert d == summary["agreed_direction"]
    # a module that never moves its phase is a fixed anchor the others still converge
    # around, so ε alone does not show that the foreign module runs Alg. 1
    assert me["final"]["phase"] != me["initial"]["phase"], "the foreign phase never moved"
    errors = {}
    for face, nid in me["faces"].items():
        if nid is None:
            continue
        off = mods[nid]["final"]["phase"] - me["final"]["phase"]
        errors[nid] = off - desired(d, int(face))
    assert errors, "the foreign module has no neighbour"
    assert all(abs(e) < TOL for e in errors.values()), f"offsets off by {errors}\n{logs}"
    return winner


# ----------------------------------------------------------------------------- e2e tests


@pytest.mark.e2e
def test_foreign_interior_module_sync_square3(tmp_path):
    """Module 4 of square-3 (4 neighbours) is foreign; module 2's north 0.90 wins and
    has to cross the foreign module to reach the west column."""
    batch, summary, logs = run_with_foreign(tmp_path, "square-3", "2.5,0.9", 4, "sync")
    winner = check_run(batch, summary, logs, 4)
    assert winner != 4
    assert len([n for n in summary["modules"][4]["faces"].values() if n is not None]) == 4


@pytest.mark.e2e
def test_foreign_module_async_fig4(tmp_path):
    """Module 7 of fig4 (3 neighbours) is foreign, async; the winner is module 6."""
    batch, summary, logs = run_with_foreign(tmp_path, "fig4", "-2.6,0.9", 7, "async")
    winner = check_run(batch, summary, logs, 7)
    assert winner != 7
    me = next(m for m in summary["modules"] if m["id"] == 7)
    assert me["initial"]["direction"] != summary["agreed_direction"]  # it had to change
    assert len([n for n in me["faces"].values() if n is not None]) == 3


@pytest.mark.e2e
def test_foreign_module_reading_wins_fig4(tmp_path):
    """Module 7 of fig4 is foreign and holds the highest reading: every amorph module
    must adopt the value it sends."""
    batch, summary, logs = run_with_foreign(tmp_path, "fig4", "1.5,-1.8", 7, "sync")
    winner = check_run(batch, summary, logs, 7)
    assert winner == 7
    me = next(m for m in summary["modules"] if m["id"] == 7)
    others = [m for m in summary["modules"] if m["id"] != 7]
    # at least one amorph module had to change direction, and all took the foreign value
    assert any(m["initial"]["direction"] != summary["agreed_direction"] for m in others)
    assert all(m["final"]["confidence"] == me["initial"]["confidence"] for m in others)


@pytest.mark.e2e
@pytest.mark.parametrize(
    "fault, mode, outlier",
    [
        # 6's only neighbour is the foreign module 7: only 7's rule 2 keeps 6's
        # stuck-high offer (west, 1.0) out of the robot in round 1.
        ("sensor:6:stuck:1.0:west", "sync", 6),
        # the foreign module's own sensor is stuck high (told through RunMsg.faults):
        # its rule 1 must drop it, and its neighbours' rule 2 must gate its offers.
        ("sensor:7:stuck:1.0:east", "async", 7),
    ],
    ids=["neighbour-outlier-sync", "foreign-outlier-async"],
)
def test_outlier_rules_across_the_foreign_module(tmp_path, fault, mode, outlier):
    batch, summary, logs = run_with_foreign(tmp_path, "fig4", "-2.6,0.9", 7, mode, faults=[fault])
    winner = check_run(batch, summary, logs, 7)
    assert winner not in (7, outlier)
    mods = {m["id"]: m for m in summary["modules"]}
    assert mods[outlier]["faulty"] is True
    assert mods[outlier]["initial"]["confidence"] == 1.0  # the stuck value it sensed
    assert all(m["final"]["confidence"] < 1.0 for m in summary["modules"])


def stop_foreign_once_running(signum, fid, min_seq=30):
    """Watch the foreign module's state as an observer; once it has made `min_seq`
    rounds (the robot has converged and is held), send it `signum`."""

    def during(robot, run, proc):
        import msgpack
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([run["endpoint"]]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        reached = threading.Event()

        def on_state(sample):
            try:
                if msgpack.unpackb(sample.payload.to_bytes())["seq"] >= min_seq:
                    reached.set()
            except Exception:
                pass

        session = zenoh.open(conf)
        try:
            sub = session.declare_subscriber(f"amorph/{robot}/mod/{fid}/state", on_state)
            assert reached.wait(60), f"module {fid} never reached seq {min_seq}"
            sub.undeclare()
        finally:
            session.close()
        proc.send_signal(signum)
        assert proc.wait(timeout=10) == 0, "the foreign module must exit 0 on a signal"

    return during


@pytest.mark.e2e
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_foreign_module_stops_cleanly_on_a_signal(tmp_path, signum):
    """On SIGTERM/SIGINT the foreign module undeclares its token and exits 0; every
    neighbour notices it lost (§5.5, §9) and the robot carries on."""
    batch, summary, logs = run_with_foreign(
        tmp_path, "square-3", "2.5,0.9", 4, "sync", hold=5.0,
        during=stop_foreign_once_running(signum, 4))
    assert summary["status"] == "converged", logs
    assert summary["agreed_direction"] == batch["agreed_direction"]
    me = summary["modules"][4]
    assert me["alive"] is False and 4 not in summary["alive"]
    neighbours = {n for n in me["faces"].values() if n is not None}
    lost = {d["module"] for d in summary["detections"]
            if d["neighbour"] == 4 and d["event"] == "lost"}
    assert lost == neighbours, summary["detections"]


# ----------------------------------------------------------------------------- --external


@pytest.mark.parametrize("args, what", [
    (["run", "--shape", "square-2", "--external", "4"], "ids must lie in 0..3"),
    (["run", "--shape", "square-2", "--external", "x"], "expected ids"),
    (["run", "--shape", "square-2", "--external", "1", "--fault", "kill:1@2"], "module 1 is --external"),
    (["run", "--shape", "square-2", "--external", "1", "--engine", "inprocess"], "--external needs module processes"),
    (["run", "--shape", "square-2", "--external", "1", "--secure"], "--secure is not supported with --external"),
    (["run", "--shape", "square-2", "--external-wait", "5"], "--external-wait needs --external"),
    (["consensus", "--shape", "line-3", "--external", "1"], "--external needs --engine processes"),
    (["consensus", "--shape", "line-3", "--engine", "processes", "--external", "3"], "ids must lie in 0..2"),
    (["consensus", "--shape", "line-3", "--engine", "processes", "--external", "1", "--spawn", "0"],
     "--spawn and --external"),
    (["consensus", "--shape", "line-3", "--engine", "processes", "--external", "1",
      "--fault", "restart:1@1"], "module 1 is --external"),
])
def test_external_refuses_bad_ids_before_anything_starts(tmp_path, args, what):
    from typer.testing import CliRunner

    from orchestrator.cli import app

    out = tmp_path / "out"
    r = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert r.exit_code == 2, r.output
    assert what in " ".join(r.output.split()), r.output
    assert not out.exists()


def run_external(tmp_path: Path, args, external: int, deadline_s=300.0):
    """`amorph ARGS --external ID`, with the foreign module started for ID from the
    arguments OUT/run.json gives it (and nothing else); returns (summary, run.json, logs)."""
    out = tmp_path / "ext"
    amorph_log, foreign_log = tmp_path / "amorph.log", tmp_path / "foreign.log"
    cmd = [*amorph_cmd(), *args, "--external", str(external), "--out", str(out)]
    amorph = foreign_proc = None
    with open(amorph_log, "w") as alog, open(foreign_log, "w") as flog:
        try:
            amorph = subprocess.Popen(cmd, cwd=ROOT, stdout=alog, stderr=subprocess.STDOUT,
                                      start_new_session=True)
            run = wait_for_run_json(out, amorph, amorph_log)
            foreign_proc = subprocess.Popen([sys.executable, str(FOREIGN), *run["external"][str(external)]],
                                            cwd=ROOT, stdout=flog, stderr=subprocess.STDOUT,
                                            start_new_session=True)
            amorph_rc = amorph.wait(timeout=deadline_s)
            try:  # it must stop by itself once the orchestrator is gone
                foreign_rc, exited_alone = foreign_proc.wait(timeout=15), True
            except subprocess.TimeoutExpired:
                foreign_rc, exited_alone = None, False
        finally:
            for p in (foreign_proc, amorph):
                if p is not None:
                    kill_group(p)
    logs = f"--- amorph\n{amorph_log.read_text()}\n--- foreign\n{foreign_log.read_text()}"
    assert amorph_rc == 0, logs
    assert exited_alone and foreign_rc == 0, logs
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pids"][external] is None, "the orchestrator started the external module itself"
    assert summary["dropped_messages"] == 0, logs
    return summary, run, logs


def walk_args(shape, light, cycles, warmup):
    return ["run", "--shape", shape, f"--light={light}", "--cycles", str(cycles), "--warmup", str(warmup),
            "--seed", "0", "--no-pictures", "--robot", "foreign-" + uuid.uuid4().hex]


def walk_beside_all_amorph(tmp_path: Path, args, external: int):
    """:func:`run_external` of ``amorph ARGS`` with module ``external`` foreign, then the
    same command all-amorph; returns (summary, run.json, logs, the all-amorph summary).
    The all-amorph robot walks in the in-process engine, whose path the module processes
    walk to 1e-6 (tests/test_physics.py, tests/test_turned_robots.py)."""
    summary, run, logs = run_external(tmp_path, args, external)
    base = tmp_path / "all-amorph"
    k = args.index("--robot")
    inprocess = [*args[:k], *args[k + 2:], "--engine", "inprocess"]
    p = subprocess.run([*amorph_cmd(), *inprocess, "--out", str(base)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    return summary, run, logs, json.loads((base / "summary.json").read_text())


@pytest.mark.e2e
def test_foreign_module_walks_in_physics_with_the_adaptive_rule(tmp_path):
    """Module 1 of square-2 is foreign, clocked, on the adaptive rule (`amorph run`'s
    default), under a far light: every module reads 1.0 toward east, so ties are settled
    by the sources' keys, and no module may rest (a far light is never reached, §8.1). The
    robot walks as fast as an all-amorph one with the same seed."""
    summary, run, logs, baseline = walk_beside_all_amorph(tmp_path, walk_args("square-2", "east", 2, 1), 1)
    given = run["external"]["1"]
    assert "--clocked" in given and "--direction=adaptive" in given
    assert summary["direction_rule"] == "adaptive" and summary["travel_direction"] == 1, logs
    me = summary["modules"][1]
    assert me["alive"] and me["final"]["direction"] == 1 and me["final"]["updates"] > 0
    assert all(h["resting"] == 0.0 for h in summary["direction_history"]), "a module rested under a far light"
    assert summary["phase_error_ratio"] < 0.05, logs
    errors = {}
    for face, nid in me["faces"].items():
        if nid is not None:
            off = summary["modules"][nid]["final"]["phase"] - me["final"]["phase"]
            errors[nid] = off - desired(1, int(face))
    assert all(abs(e) < TOL for e in errors.values()), errors
    speed, base_speed = summary["speed_pct_body_per_cycle"], baseline["speed_pct_body_per_cycle"]
    assert base_speed > 20 and speed >= 0.9 * base_speed, (speed, base_speed)


@pytest.mark.e2e
def test_foreign_module_walks_the_heading_gait_toward_a_light_off_the_axes(tmp_path):
    """`amorph run --gait heading --phase-rule accelerated` toward a point light at −3.5,2,
    about 148° from the robot's centre (neither an axis nor a diagonal, so the two strokes
    differ, §8). Module 0 of square-2 is foreign: the module nearest the light, whose
    reading and the bearing it computes (§7.1 step 5) the robot walks toward, and the
    leader of the diameter estimate (§7.3). It keeps both phase fields with the others (its
    east and south neighbours tell its φy offsets from φx's) and walks the heading gait:
    the robot walks the heading of an all-amorph robot of the same seed, as fast and as far."""
    heading = ["--gait", "heading", "--phase-rule", "accelerated"]
    summary, run, logs, baseline = walk_beside_all_amorph(
        tmp_path, [*walk_args("square-2", "-3.5,2", 2, 1), *heading], 0)
    given = run["external"]["0"]
    assert {"--gait=heading", "--phase-rule=accelerated", "--arrive-at=1.0", "--clocked"} <= set(given), given
    assert summary["phase_rule"] == "accelerated" and summary["late_ticks"] == 0, logs
    assert summary["stopped"] is None and summary["arrived_s"] is None, logs  # it walked all along
    me = summary["modules"][0]
    assert me["alive"] and me["final"]["updates"] > 0
    assert me["initial"]["confidence"] > max(m["initial"]["confidence"] for m in summary["modules"][1:])
    # both fields in step at the end (ε/ε(0) of each), φx's offsets to its neighbours
    assert max(summary["fields"]["ratio_end"]) < 0.05, summary["fields"]
    for face, nid in me["faces"].items():
        if nid is not None:
            off = summary["modules"][nid]["final"]["phase"] - me["final"]["phase"]
            assert abs(off - desired(1, int(face))) < TOL, (nid, off)
    # toward the light, on the all-amorph robot's heading, as fast and as far. The physics
    # runs in lockstep, so both runs are repeatable; they differ only by the foreign
    # module's own draws (its start phases and tie key): 0.06° and 0.12 % at seed 0. A
    # foreign module that walks one field's stroke unscaled costs the robot 1.7 %.
    walked, base_walked = summary["travel_heading_deg"], baseline["travel_heading_deg"]
    assert abs(walked - base_walked) < 2 and abs(walked - 148) < 10, (walked, base_walked)
    speed, base_speed = summary["speed_pct_body_per_cycle"], baseline["speed_pct_body_per_cycle"]
    assert base_speed > 20 and abs(speed - base_speed) < 0.01 * base_speed, (speed, base_speed)
    assert summary["displacement_m"] == pytest.approx(baseline["displacement_m"], rel=0.01)


@pytest.mark.e2e
def test_foreign_module_takes_a_turned_modules_place_in_a_turned_robot(tmp_path):
    """`amorph run --shape L+turns:5` under its defaults (the heading gait, the accelerated
    phase rule, the adaptive direction rule) toward a point light at 6,4, with module 3
    foreign: turned three quarter turns, between module 2 (relative turn 1) and module 4
    (relative turn 2), and turned an odd number of quarter turns from the robot's frame
    (module 0's, turned half a turn). It is told its faces in its own frame with the faces
    of its neighbours that touch them (`--touching`, §1, §5.1), turns the values and the
    bearings they send into its own frame, takes the robot's frame (relabelling its two
    fields) and walks its own links with the field that is its own x (§7.3). The robot
    walks the all-amorph robot's heading, as fast and as far, to the tolerances of the
    unturned heading-gait walk above, and both fields come in step as the bridge judges
    them on the world's faces from the frame each ActMsg gives."""
    from module_node.shapes import resolve_shape

    shape = resolve_shape("L+turns:5")
    assert shape.turn.tolist() == [2, 3, 0, 3, 1]
    summary, run, logs, baseline = walk_beside_all_amorph(tmp_path, walk_args("L+turns:5", "6,4", 2, 1), 3)
    given = run["external"]["3"]
    assert {"--gait=heading", "--phase-rule=accelerated", "--direction=adaptive", "--clocked"} <= set(given), given
    assert "--faces=-1,-1,2,4" in given and "--touching=-1,-1,1,4" in given, given  # own N: 2 by its E; own S: 4 by its S
    assert summary["late_ticks"] == 0 and summary["stopped"] is None, logs
    me = summary["modules"][3]
    assert me["alive"] and me["final"]["updates"] > 0
    assert max(summary["fields"]["ratio_end"]) < 0.05, (summary["fields"], logs)
    walked, base_walked = summary["travel_heading_deg"], baseline["travel_heading_deg"]
    assert abs(walked - base_walked) < 2, (walked, base_walked)
    speed, base_speed = summary["speed_pct_body_per_cycle"], baseline["speed_pct_body_per_cycle"]
    assert base_speed > 20 and abs(speed - base_speed) < 0.01 * base_speed, (speed, base_speed)
    assert summary["displacement_m"] == pytest.approx(baseline["displacement_m"], rel=0.01)


@pytest.mark.e2e
def test_foreign_module_rests_at_a_point_light(tmp_path):
    """square-2 starts 0.8 module west of a point light (best reading 0.9): it walks east
    and, once the robot's best reading is 1.0, every module rests, the foreign module 0
    too, although its own reading stays far below (§8.1: the held confidence counts)."""
    summary, run, logs = run_external(tmp_path, walk_args("square-2", "2.3,0", 2, 1), 0)
    assert "--arrive-at=1.0" in run["external"]["0"]
    assert summary["arrived_s"] is not None, logs
    last = summary["direction_history"][-1]
    assert last["resting"] == 1.0, summary["direction_history"][-5:]
    me = summary["modules"][0]
    assert me["initial"]["confidence"] < 0.9
    # it rests on while the held value is within the band below 1.0 (the robot slides back
    # a little once its actuators retract)
    assert 1.0 - 0.1 < me["final"]["confidence"] <= 1.0, me


@pytest.mark.e2e
def test_foreign_module_external_in_consensus_adaptive(tmp_path):
    """`amorph consensus --external 4 --direction adaptive`: the foreign module takes the
    centre of square-3 from run.json's arguments, and the value of module 2 crosses it."""
    batch = run_batch("square-3", "2.5,0.9", 0, "sync", tmp_path / "batch")
    args = ["consensus", "--engine", "processes", "--shape", "square-3", "--light=2.5,0.9", "--seed", "0",
            "--mode", "sync", "--direction", "adaptive", "--robot", "foreign-" + uuid.uuid4().hex,
            "--no-live", "--timeout", "120", "--hold", "1"]
    summary, run, logs = run_external(tmp_path, args, 4)
    assert "--direction=adaptive" in run["external"]["4"]
    assert summary["direction_rule"] == "adaptive"
    assert check_run(batch, summary, logs, 4) != 4


@pytest.mark.e2e
def test_an_external_module_that_never_comes_is_named(tmp_path):
    from orchestrator.supervision.launch import module_processes

    robot = "foreign-" + uuid.uuid4().hex
    out = tmp_path / "out"
    p = subprocess.run([*amorph_cmd(), "consensus", "--engine", "processes", "--shape", "line-3",
                        "--robot", robot, "--external", "1", "--external-wait", "0.5", "--no-live",
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    text = " ".join((p.stdout + p.stderr).split())
    assert p.returncode == 1, text
    assert "external module 1 did not come up" in text and "run.json" in text, text
    assert not (out / "summary.json").exists()
    assert module_processes(robot) == [], "the modules it started outlived the command"
