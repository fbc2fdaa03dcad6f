"""The key scheme and the message schemas; the decoder never crashes on bad bytes."""
import math
from dataclasses import replace

import msgpack
import pytest
import zenoh
from hypothesis import given, settings, strategies as st

from module_node.wire.keys import Keys, WireKeyError, check_robot, parse_key
from module_node.wire.messages import (
    MAX_BYTES, MAX_CONTROL_TICKS, MAX_ITEMS, SCHEMA, ActMsg, ClockMsg, FacesMsg, FaultMsg, InfoMsg, RunMsg,
    SenseMsg, SimStatusMsg, StateMsg, WireError,
)

K = Keys("run-1")


def test_keys_build_and_parse_round_trip():
    for key, topic in [(K.state(3), "state"), (K.act(3), "act"), (K.info(3), "info"),
                       (K.sense(3), "sense"), (K.faces(3), "faces"), (K.fault(3), "fault")]:
        p = parse_key(key)
        assert (p.robot, p.module, p.topic) == ("run-1", 3, topic)
    assert parse_key(K.clock()).topic == "clock"
    assert parse_key(K.alive(4)).module == 4
    assert parse_key(K.alive("bridge")).name == "bridge"


def test_wildcards_match_only_their_own_robot():
    assert zenoh.KeyExpr(K.all_states()).includes(zenoh.KeyExpr(K.state(12)))
    assert not zenoh.KeyExpr(K.all_states()).intersects(zenoh.KeyExpr(Keys("run-2").state(12)))
    assert not zenoh.KeyExpr(K.all_states()).intersects(zenoh.KeyExpr(K.act(12)))
    # A module's own inputs never overlap another module's.
    for a in K.module_inputs(1):
        for b in K.module_inputs(2):
            if a != K.clock() and b != K.clock():
                assert not zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


@pytest.mark.parametrize("robot", ["", "a/b", "*", "a b", "x" * 65, "-lead", "a$*"])
def test_bad_robot_ids(robot):
    with pytest.raises(WireKeyError):
        check_robot(robot)


@pytest.mark.parametrize("key", ["amorph/r/mod/x/state", "amorph/r/mod/1/other", "other/r/mod/1/state",
                                 "amorph/r/sim/1/clock", "amorph/r/mod/1"])
def test_foreign_keys_are_refused(key):
    with pytest.raises(WireKeyError):
        parse_key(key)


MESSAGES = [
    StateMsg(3, 7, 2, 0.55, -0.0004, 0.5, 12.25),
    StateMsg(3, 0, 0, 0.0, 0.0, None, 0.0),
    StateMsg(3, 9, 1, 0.5, 0.0, 0.5, -3.5, step=0.125, lead=0, hop=4, beat=81, far=9, dhat=18),
    StateMsg(3, 9, 1, 0.5, 0.0, 0.5, -3.5, under=2),
    SimStatusMsg(40, 400, 2.0, 0.1, -0.2, 0, False, (1, 0, 2, 1, 5, 2, 9, 3)),
    SenseMsg(1, (0.1, 0.2, 0.3, 0.4)),
    FacesMsg(1, (2, -1, -1, 5)),
    ClockMsg(100, 0.4166, 4, 0.05),
    ActMsg(2, 9, (0.0, 0.01, 0.0, 0.0, 0.03, 0.0, 0.0, 0.0), 3, 1.5),
    FaultMsg(2, "sensor:2:stuck:1.0"),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.TYPE)
def test_round_trip(msg):
    assert type(msg).from_wire(msg.to_wire()) == msg


def act(ticks):
    return ActMsg(2, 9, tuple(round(0.001 * k, 3) for k in range(8 * ticks)), 3, 1.5)


@pytest.mark.parametrize("ticks", [1, 12, MAX_CONTROL_TICKS])
def test_act_up_to_max_control_ticks_round_trips(ticks):
    msg = act(ticks)
    assert ActMsg.from_wire(msg.to_wire()) == msg


def test_act_longer_than_max_control_ticks_is_refused():
    with pytest.raises(WireError):
        ActMsg.from_wire(act(MAX_CONTROL_TICKS + 1).to_wire())


def test_other_lists_keep_their_own_limit():
    """The unpack limit fits a full ActMsg; the other lists stay at MAX_ITEMS."""
    info = InfoMsg(1, 2, ("k",) * (MAX_ITEMS + 1), {}, 0, 0, 10)
    with pytest.raises(WireError, match="subscriptions"):
        InfoMsg.from_wire(info.to_wire())
    from module_node.protocol import ProtocolConfig
    from module_node.wire.config import run_settings

    settings = run_settings(ProtocolConfig(module=0), ())
    run = RunMsg("#", "single", {**settings, "faults": ["sensor:0:nan"] * (MAX_ITEMS + 1)}, 1000)
    with pytest.raises(WireError, match="faults"):
        RunMsg.from_wire(run.to_wire())
    ok = replace(run, settings={**settings, "faults": ["sensor:0:nan"] * MAX_ITEMS})
    assert RunMsg.from_wire(ok.to_wire()) == ok


def pack(d):
    return msgpack.packb(d, use_bin_type=True)


GOOD = {"v": SCHEMA, "t": "state", "module": 1, "seq": 2, "direction": 1, "confidence": 0.5,
        "tie": 0.0, "sensed": 0.5, "phase": 0.0, "heading": 1, "src": 4, "stamp": 2, "stale": 0,
        "age": 1, "gone_src": -1, "gone_stamp": -1}


@pytest.mark.parametrize("payload, what", [
    (b"", "not msgpack"), (b"\xc1", "not msgpack"), (pack([1, 2]), "expected a map"),
    (pack({**GOOD, "v": SCHEMA + 1}), "schema version"), (pack({**GOOD, "t": "act"}), "expected a 'state'"),
    (pack({**GOOD, "v": float(SCHEMA)}), "schema version"), (pack({**GOOD, "v": True}), "schema version"),
    (pack({**GOOD, "confidence": math.nan}), "not finite"),
    (pack({**GOOD, "phase": math.inf}), "not finite"),
    (pack({**GOOD, "confidence": 1.5}), "outside"),
    (pack({**GOOD, "direction": 7}), "outside"),
    (pack({**GOOD, "seq": 1.5}), "whole number"),
    (pack({**GOOD, "module": True}), "expected a number"),
    (pack({**GOOD, "hop": 1 << 16}), "outside"), (pack({**GOOD, "lead": -2}), "outside"),
    (pack({**GOOD, "dhat": 2.0}), "whole number"), (pack({**GOOD, "step": math.nan}), "not finite"),
    (pack({**GOOD, "under": -2}), "outside"),
    (pack({k: v for k, v in GOOD.items() if k != "tie"}), "missing"),
    (b"\x00" * (MAX_BYTES + 1), "exceeds"),
])
def test_bad_payloads_raise_wire_error(payload, what):
    with pytest.raises(WireError, match=what):
        StateMsg.from_wire(payload)


@settings(max_examples=400)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_only_raise_wire_error(data):
    for cls in (StateMsg, SenseMsg, FacesMsg, ClockMsg, ActMsg, FaultMsg):
        try:
            cls.from_wire(data)
        except WireError:
            pass


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=8), children, max_size=6),
    max_leaves=20)


@settings(max_examples=400)
@given(st.dictionaries(st.sampled_from(list(GOOD) + ["x"]), json_like, max_size=10))
def test_fuzz_structured_maps_only_raise_wire_error(d):
    try:
        m = StateMsg.from_wire(pack(d))
    except WireError:
        return
    assert all(math.isfinite(x) for x in (m.confidence, m.tie, m.phase))


@pytest.mark.parametrize("key", ["amorph/r/mod/05/state", "amorph/r/mod/\u0663/state", "amorph/r/alive/07",
                                 "amorph/r/sim/+3/sense"])
def test_module_ids_in_keys_are_written_one_way(key):
    """No leading zeros, no other digits: a key names a module only as Keys writes it."""
    with pytest.raises(WireKeyError):
        parse_key(key)


def test_state_of_a_paper_module_may_leave_out_the_adaptive_fields():
    """A module of the paper's rule (written from docs/protocol.md alone) sends only the
    paper's fields: it decodes, and it walks the direction it holds."""
    body = {"v": SCHEMA, "t": "state", "module": 3, "seq": 7, "direction": 2,
            "confidence": 0.5, "tie": 0.1, "sensed": None, "phase": 1.0}
    m = StateMsg.from_wire(msgpack.packb(body))
    assert (m.heading, m.src, m.stamp, m.stale, m.age, m.gone_src, m.gone_stamp) == (2, -1, 0, 0, 0, -1, -1)
    assert (m.step, m.lead) == (0.0, -1)  # no step, and no estimate: the accelerated rule does not hear one
    del body["phase"]  # the paper's fields stay required
    with pytest.raises(WireError, match="missing"):
        StateMsg.from_wire(msgpack.packb(body))


@pytest.mark.parametrize("latches, what", [((1, 0, 2), "four numbers"), ((1, 4, 2, 1), "slot"),
                                           ((1, 0, -2, 1), "outside"), ((1.5, 0, 2, 1), "whole number")])
def test_bad_latches_in_a_status_raise_wire_error(latches, what):
    good = SimStatusMsg(1, 2, 0.1, 0.0, 0.0, 0, False)
    wire = msgpack.unpackb(good.to_wire())
    with pytest.raises(WireError, match=what):
        SimStatusMsg.from_wire(msgpack.packb({**wire, "latches": list(latches)}))
    assert SimStatusMsg.from_wire(good.to_wire()).latches == ()  # left out: none


def test_a_message_of_the_older_schema_is_refused_by_name_and_act_carries_phase_y():
    with pytest.raises(WireError, match="schema version 2, expected 3: a module of an older schema"):
        StateMsg.from_wire(pack({**GOOD, "v": 2}))
    a = ActMsg(1, 5, (0.0,) * 8, 1, 0.5, heading=0.7, phase_y=-2.25)
    assert ActMsg.from_wire(a.to_wire()) == a
    assert ActMsg.from_wire(ActMsg(1, 5, (0.0,) * 8, 1, 0.5).to_wire()).phase_y is None
