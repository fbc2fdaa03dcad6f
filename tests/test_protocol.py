"""The module protocol driven directly with scripted events: no process, no zenoh, no clock."""
import math

import numpy as np
import pytest

from module_node.faults import SensorFault
from module_node.protocol import Ask, ModuleProtocol, ProtocolConfig, Publish, Unwatch, Watch, Wakeup
from module_node.wire.messages import ActMsg, ClockMsg, FacesMsg, FaultMsg, SenseMsg, StateMsg

# Module 1 in a row 0-1-2: neighbour 0 on its west face, 2 on its east face.
FACES = (2, 0, -1, -1)
BRIGHT_EAST = (0.8, 0.2, 0.5, 0.5)  # reads 0.8 toward east


def module(**kw) -> ModuleProtocol:
    cfg = ProtocolConfig(module=1, **({"mode": "sync", "period": 0.1} | kw))
    p = ModuleProtocol(cfg, now=0.0)
    p.receive("faces", FacesMsg(1, FACES).to_wire(), 0.0)
    p.receive("sense", SenseMsg(1, BRIGHT_EAST).to_wire(), 0.0)
    return p


def state(nid, seq, direction=3, confidence=0.5, sensed=0.5, phase=0.0, tie=0.0) -> bytes:
    return StateMsg(nid, seq, direction, confidence, tie, sensed, phase, heading=direction).to_wire()


def published(p, topic="state"):
    return [StateMsg.from_wire(o.payload) if topic == "state" else ActMsg.from_wire(o.payload)
            for o in p.take() if isinstance(o, Publish) and o.topic == topic]


def alive(p, *nids, now=0.0):
    for n in nids:
        p.liveliness(n, True, now)


def started(**kw) -> ModuleProtocol:
    """A module whose neighbours 0 and 2 are alive, started at t = 0 (its first state taken)."""
    p = module(**kw)
    alive(p, 0, 2)
    p.advance(0.0)
    published(p)
    return p


def test_faces_ask_to_watch_the_neighbours_and_to_forget_those_gone():
    p = ModuleProtocol(ProtocolConfig(module=1), 0.0)
    p.receive("faces", FacesMsg(1, FACES).to_wire(), 0.0)
    assert p.take() == [Watch(0), Watch(2)]
    p.receive("faces", FacesMsg(1, (2, -1, 5, -1)).to_wire(), 0.0)
    assert p.take() == [Unwatch(0), Watch(5)]
    assert set(p.neighbours) == {2, 5}


def test_starts_once_it_has_faces_and_a_reading():
    p = ModuleProtocol(ProtocolConfig(module=1, period=0.1), 0.0)
    p.advance(0.0)
    assert p.state is None and published(p) == []
    p.receive("faces", FacesMsg(1, FACES).to_wire(), 0.0)
    p.advance(0.0)
    assert p.state is None
    p.receive("sense", SenseMsg(1, BRIGHT_EAST).to_wire(), 0.0)
    p.advance(0.0)
    (first,) = published(p)
    assert (first.seq, first.direction, first.confidence, first.sensed) == (0, 1, 0.8, 0.8)


def test_sync_barrier_waits_for_every_present_neighbours_round():
    p = started()
    p.receive("state", state(0, 0), 0.05, sender=0)
    p.advance(0.2)
    assert published(p) == [] and p.seq == 0  # 2's round 0 is not in
    assert p.wakeup().on_message  # blocked: any message may release it
    p.receive("state", state(2, 0, direction=4, confidence=0.9, sensed=0.6), 0.21, sender=2)
    p.advance(0.21)
    (msg,) = published(p)
    assert msg.seq == 1 and (msg.direction, msg.confidence) == (4, 0.9)


def test_sync_round_uses_the_round_r_message_not_a_later_one():
    p = started()
    p.receive("state", state(0, 0, direction=2, confidence=0.5), 0.0, sender=0)
    p.receive("state", state(2, 0, direction=2, confidence=0.5), 0.0, sender=2)
    p.receive("state", state(2, 1, direction=4, confidence=0.9, sensed=0.7), 0.0, sender=2)  # its next round, early
    p.advance(0.2)
    (msg,) = published(p)
    assert msg.seq == 1 and msg.confidence == 0.8  # round 0 values: its own 0.8 is best


def test_sync_waits_no_longer_than_the_period_allows_and_repeats_while_blocked():
    p = started(period=0.1)
    assert p.wakeup() == Wakeup(0.1, False)  # the next round is due at 0.1: sleep through
    p.advance(0.2)  # blocked: nobody spoke
    assert published(p) == [] and p.wakeup() == Wakeup(0.25, True)
    p.advance(0.25)
    (repeat,) = published(p)  # the republish interval passed: the state again, same round
    assert repeat.seq == 0


def test_a_neighbour_lost_mid_round_is_not_waited_for():
    p = started()
    p.receive("state", state(0, 0), 0.05, sender=0)
    p.advance(0.2)
    assert published(p) == []
    p.liveliness(2, False, 0.25)
    p.advance(0.25)
    (msg,) = published(p)
    assert msg.seq == 1
    assert p.detections == [(2, 0.25, False)]
    p.liveliness(2, True, 0.5)  # and back: noted too
    assert p.detections[-1] == (2, 0.5, True)


def test_never_seen_neighbour_is_waited_for_only_during_the_grace_period():
    p = module(neighbour_grace=0.2)
    alive(p, 0)
    p.advance(0.0)
    published(p)
    p.receive("state", state(0, 0), 0.0, sender=0)
    p.advance(0.15)
    assert published(p) == []  # 2 may still come
    p.advance(0.22)
    assert [m.seq for m in published(p)] == [1]



def test_the_grace_runs_from_the_start_when_the_inputs_come_late():
    """A module process learns its faces when it is launched; its reading comes once the
    orchestrator has seen every token, which on a loaded machine can be after the grace.
    Its neighbours' tokens can reach it later still: it must wait for them as at any start.
    Updated alone it could not see that its stuck reading is an outlier, and a neighbour
    would take the unchanged stuck value of its next state for one that persisted."""
    cfg = ProtocolConfig(module=1, mode="async", period=0.1, jitter=0.0,
                         faults=(SensorFault(1, "stuck", 1.0, 3),))
    p = ModuleProtocol(cfg, now=0.0)
    p.receive("faces", FacesMsg(1, FACES).to_wire(), 0.0)
    p.take()
    late = cfg.neighbour_grace + 1.0
    p.receive("sense", SenseMsg(1, (0.1, 0.1, 0.1, 0.1)).to_wire(), late)
    p.advance(late)
    (first,) = published(p)
    assert (first.seq, first.direction, first.confidence) == (0, 3, 1.0)
    p.advance(late + 0.3)
    assert [m.seq for m in published(p)] == [0]  # its start state again; its neighbours are waited for
    for nid in (0, 2):
        p.receive("state", state(nid, 0, direction=2, confidence=0.1, sensed=0.1), late + 0.3, sender=nid)
    p.advance(late + 0.31)
    (msg,) = published(p)
    assert msg.seq == 1 and msg.sensed == 1.0 and (msg.direction, msg.confidence) == (2, 0.1)

def test_catch_up_after_a_restart_takes_the_robots_round():
    p = module()
    alive(p, 0, 2)
    p.receive("state", state(0, 40), 0.0, sender=0)  # a running robot, heard before starting
    p.receive("state", state(2, 40), 0.0, sender=2)
    p.advance(0.0)
    (first,) = published(p)
    assert first.seq == 40  # joins at the robot's round instead of waiting for their round 0
    p.receive("state", state(0, 43), 0.1, sender=0)
    p.advance(0.2)
    (jump,) = published(p)
    assert jump.seq == 43  # fell behind by more than a round: takes it without an update


def test_duplicate_late_and_missing_messages():
    p = started()
    for seq in (0, 0, 3, 1):  # a duplicate, a gap, a late one
        p.receive("state", state(0, seq), 0.0, sender=0)
    nb = p.neighbours[0]
    assert nb.latest.seq == 3  # a late message never replaces a newer one
    assert set(nb.by_round) == {0, 1, 3}
    assert p.missed == 2  # 1 and 2 were missing when 3 came (1 came late anyway)
    p.receive("state", state(7, 0), 0.0, sender=0)  # another module's state on 0's key
    p.receive("state", state(2, 0), 0.0, sender=9)  # on the key of a module that is no neighbour
    p.receive("state", b"\x93\x01\x02", 0.0, sender=0)  # not a state at all
    assert p.dropped == 3


def test_async_first_update_waits_until_every_present_neighbour_was_heard():
    p = started(mode="async", period=0.1, jitter=0.0)
    start = p.wakeup().at
    assert 0.0 <= start <= 0.1 and not p.wakeup().on_message
    p.receive("state", state(0, 5), 0.0, sender=0)
    p.advance(start)
    assert published(p) == [] and p.wakeup().at == pytest.approx(start + 0.01)  # 2 not heard yet
    p.receive("state", state(2, 9, direction=4, confidence=0.9, sensed=0.7), 0.0, sender=2)
    p.advance(start + 0.01)
    (msg,) = published(p)
    assert msg.seq == 1 and msg.confidence == 0.9
    assert p.wakeup().at == pytest.approx(start + 0.11)  # the next one a period later (no jitter)


def test_noisy_sensor_draws_once_per_round_whatever_arrives_between():
    """Noise must not depend on how many sense messages arrive: a round-trip of the same
    rounds with 1 and with 5 sense messages between rounds perceives the same readings."""
    def readings(senses_per_round):
        p = ModuleProtocol(ProtocolConfig(module=0, faults=(SensorFault(0, "noise", 0.05),)), 0.0)
        p.receive("faces", FacesMsg(0, (-1, -1, -1, -1)).to_wire(), 0.0)
        out = []
        for r in range(6):
            for _ in range(senses_per_round):
                p.receive("sense", SenseMsg(0, BRIGHT_EAST).to_wire(), r * 0.1)
            p.advance(r * 0.1)
            out += [m.sensed for m in published(p)]
        return out

    once, often = readings(1), readings(5)
    assert once == often and len(set(once)) > 1  # noisy, and the same noise


def test_injected_faults_and_bad_fault_messages():
    p = module()
    p.advance(0.0)
    assert published(p)[0].sensed == 0.8
    p.receive("fault", FaultMsg(1, "sensor:1:stuck:0.3:north").to_wire(), 0.0)
    assert p.fault == SensorFault(1, "stuck", 0.3, 3)
    for bad in (FaultMsg(1, "kill:1@2"), FaultMsg(1, "sensor:4:nan"), FaultMsg(2, "sensor:2:nan"),
                FaultMsg(1, "sensor:1:wobble")):
        p.receive("fault", bad.to_wire(), 0.0)
    assert p.dropped == 4 and p.fault.kind == "stuck"  # a process fault is no sensor fault
    p.receive("fault", FaultMsg(1, "sensor:1:clear").to_wire(), 0.0)
    assert p.fault is None


def test_clocked_round_then_setpoints_for_every_tick_of_the_step():
    p = module(clocked=True)
    alive(p, 0, 2)
    p.receive("clock", ClockMsg(0, 0.0, 4, 0.05).to_wire(), 0.0)
    p.advance(0.0)
    out = [o for o in p.take() if isinstance(o, Publish)]
    states = [StateMsg.from_wire(o.payload) for o in out if o.topic == "state"]
    (act,) = [ActMsg.from_wire(o.payload) for o in out if o.topic == "act"]
    assert [s.seq for s in states] == [0] and act.tick == 0 and act.ticks == 4
    assert act.direction == 1  # no round at tick 0: its own reading
    p.receive("clock", ClockMsg(4, 0.2, 4, 0.05).to_wire(), 0.2)
    p.advance(0.2)
    assert published(p, "act") == []  # the barrier holds the step: neighbours' round 0 missing
    p.receive("state", state(0, 0), 0.2, sender=0)
    p.receive("state", state(2, 0, direction=4, confidence=0.9, sensed=0.6), 0.2, sender=2)
    p.advance(0.2)
    (act,) = published(p, "act")
    assert act.tick == 4 and act.direction == 4 and len(act.setpoints) == 32


def test_a_clocked_module_repeats_its_state_only_while_its_step_waits_and_asks_whom_it_waits_for():
    """Between control steps a clocked module has nothing new to say: however long the
    physics takes (here 2 s a step), it puts each round once. Held at the barrier, it asks
    the neighbour whose round is missing, every ``republish`` seconds, and puts its own
    state again (a restarted neighbour may need it); once the round is made, it stops."""
    p = module(clocked=True)
    alive(p, 0, 2)
    p.receive("clock", ClockMsg(0, 0.0, 4, 0.05).to_wire(), 0.0)
    p.advance(0.0)
    assert [type(o) for o in p.take()] == [Watch, Watch, Publish, Publish]  # state of round 0, act of tick 0
    for t in (0.3, 1.0, 1.9):
        p.advance(t)
        assert p.take() == [] and p.wakeup() == Wakeup(None, True)
    for nid in (0, 2):
        p.receive("state", state(nid, 0), 2.0, sender=nid)
    p.receive("clock", ClockMsg(4, 0.2, 4, 0.05).to_wire(), 2.0)
    p.advance(2.0)
    assert [m.seq for m in published(p)] == [1]  # (and the act)
    p.receive("clock", ClockMsg(8, 0.4, 4, 0.05).to_wire(), 4.0)
    p.receive("state", state(0, 1), 4.0, sender=0)
    p.advance(4.0)
    assert published(p, "act") == []  # held: 2's round 1 is missing
    assert p.wakeup() == Wakeup(4.25, True)
    p.advance(4.25)
    out = p.take()
    assert Ask(2) in out and Ask(0) not in out
    assert [StateMsg.from_wire(o.payload).seq for o in out if isinstance(o, Publish)] == [1]  # its own, again
    p.advance(4.3)
    assert p.take() == []
    p.advance(4.5)
    assert [o for o in p.take() if isinstance(o, Ask)] == [Ask(2)]  # still waiting: asks again
    p.receive("state", state(2, 1), 4.6, sender=2)
    p.advance(4.6)
    assert [m.seq for m in published(p)] == [2]
    for t in (5.0, 6.0):
        p.advance(t)
        assert p.take() == []  # no repeats, no asks between steps


def test_a_clocked_step_waits_for_the_readings_that_go_with_its_clock():
    """Readings marked for tick 0 are held when the clock of tick 4 arrives first (messages on
    two keys can cross): no round until tick 4's readings are in, and the round uses them."""
    p = module(clocked=True)
    alive(p, 0, 2)
    p.receive("sense", SenseMsg(1, BRIGHT_EAST, 0).to_wire(), 0.0)
    p.receive("clock", ClockMsg(0, 0.0, 4, 0.05).to_wire(), 0.0)
    p.advance(0.0)
    assert published(p, "act")[0].tick == 0
    p.receive("state", state(0, 0), 0.1, sender=0)
    p.receive("state", state(2, 0), 0.1, sender=2)
    p.receive("clock", ClockMsg(4, 0.2, 4, 0.05).to_wire(), 0.2)
    p.advance(0.2)
    assert published(p, "act") == [] and p.seq == 0  # tick 4's readings are not in yet
    p.receive("sense", SenseMsg(1, (0.1, 0.9, 0.2, 0.2), 4).to_wire(), 0.21)  # now the light is west
    p.advance(0.21)
    (act,) = published(p, "act")
    assert act.tick == 4 and p.seq == 1 and p.reading.confidence[0] == pytest.approx(0.9)
    p.receive("sense", SenseMsg(1, BRIGHT_EAST).to_wire(), 0.3)  # unmarked readings: any step
    p.receive("clock", ClockMsg(8, 0.4, 4, 0.05).to_wire(), 0.4)
    p.receive("state", state(0, 1), 0.4, sender=0)
    p.receive("state", state(2, 1), 0.4, sender=2)
    p.advance(0.4)
    assert published(p, "act")[0].tick == 8


def test_initial_phase_schemes():
    assert module(phases="synchronized").phase == 0.0
    p = module(phases="random", seed=3)
    p.advance(0.0)
    q = module(phases="random", seed=3)
    q.advance(0.0)
    assert p.phase == q.phase and 0.0 <= p.phase < 2 * math.pi
    r = module(initial_phase=1.25)
    r.advance(0.0)
    assert r.phase == 1.25


def test_random_and_synchronized_phases_never_move():
    for scheme in ("random", "synchronized"):
        p = module(phases=scheme)
        alive(p, 0, 2)
        p.advance(0.0)
        phi = p.phase
        for r in range(3):
            p.receive("state", state(0, r, phase=2.0), 0.0, sender=0)
            p.receive("state", state(2, r, phase=-1.0), 0.0, sender=2)
            p.advance(0.1 * (r + 1))
        assert p.seq == 3 and p.phase == phi


def test_coordinated_phase_follows_alg_1():
    p = module(alpha=0.2, initial_phase=0.0)
    alive(p, 0, 2)
    p.advance(0.0)
    # Direction east (its own 0.8 wins): 2 on the east face is in front (φ* = π), 0 behind (−π).
    p.receive("state", state(0, 0, direction=1, confidence=0.8, phase=-3.0), 0.0, sender=0)
    p.receive("state", state(2, 0, direction=1, confidence=0.8, phase=3.5), 0.0, sender=2)
    p.advance(0.1)
    want = 0.2 * ((3.5 - 0 - math.pi) + (-3.0 - 0 + math.pi))
    assert p.phase == pytest.approx(want)


def test_same_script_same_outputs():
    def script():
        p = module(mode="async", seed=11)
        alive(p, 0, 2)
        outs = []
        for k in range(30):
            p.receive("state", state(0, k, direction=2, confidence=0.55), k * 0.03, sender=0)
            p.receive("state", state(2, k, direction=4, confidence=0.6, sensed=0.6), k * 0.03, sender=2)
            p.advance(k * 0.03)
            outs += [o.payload for o in p.take() if isinstance(o, Publish)]
        return outs

    assert script() == script() and len(script()) > 5


def test_config_is_checked():
    for bad in (dict(mode="sometimes"), dict(phases="wild"), dict(period=0), dict(jitter=1.0),
                dict(alpha=0.0), dict(round_steps=0), dict(faults=(SensorFault(2, "nan"),))):
        with pytest.raises(ValueError):
            ProtocolConfig(module=1, **bad)
    assert np.isclose(ProtocolConfig(module=0).alpha, 0.2)


def test_sensor_noise_has_its_own_stream():
    """A noise fault of σ = 0 draws from the sensor stream and changes nothing else: the
    tie-breaks, start offset and jitter of the consensus stream stay where they were."""
    def run(faults):
        p = module(mode="async", seed=4, faults=faults)
        alive(p, 0, 2)
        outs = []
        for k in range(20):
            p.receive("state", state(0, k, direction=2, confidence=0.8, sensed=0.8), k * 0.04, sender=0)
            p.receive("state", state(2, k, direction=4, confidence=0.8, sensed=0.8), k * 0.04, sender=2)
            p.advance(k * 0.04)
            outs += [(m.seq, m.direction, m.tie, m.phase) for m in published(p)]
        return outs

    assert run(()) == run((SensorFault(1, "noise", 0.0),))


def test_a_neighbour_back_from_the_dead_is_heard_afresh():
    p = module(mode="async", period=0.1, jitter=0.0)
    alive(p, 0, 2)
    p.receive("state", state(0, 0), 0.0, sender=0)
    p.receive("state", state(2, 0), 0.0, sender=2)
    p.advance(0.0)
    p.advance(p.wakeup().at)
    assert p.seq == 1
    p.liveliness(2, False, 0.2)
    p.liveliness(2, True, 0.3)  # restarted: what it said before is stale
    p.advance(p.wakeup().at)
    assert p.seq == 1  # waits to hear it again
    p.receive("state", state(2, 5), 0.3, sender=2)
    p.advance(p.wakeup().at)
    assert p.seq == 2


def test_node_args_give_back_the_config():
    """What a launcher writes on a module's command line is what the module then runs."""
    from module_node.cli import build_parser, config_from_args, node_args
    from module_node.core import DirectionParams
    from module_node.link import LinkFaults
    from module_node.node import NodeConfig
    from module_node.transport import ZenohOptions

    proto = ProtocolConfig(module=7, mode="async", period=0.07, jitter=0.1, seed=5, alpha=0.125,
                           params=DirectionParams(outlier_margin=0.3), phases="random", initial_phase=1.5,
                           faults=(SensorFault(7, "stuck", 0.9, 2),), clocked=True, round_steps=2,
                           gait_L=0.05, cycle_seconds=9.0, arrive_at=0.9)
    cfg = NodeConfig("r1", ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",), lease_ms=500),
                     proto, faces=(3, -1, 4, -1), link=LinkFaults(0.1, 0.02, 0.2))
    assert config_from_args(build_parser().parse_args(node_args(cfg))) == cfg


def test_a_module_rests_at_the_light():
    p = module(clocked=True, arrive_at=0.9, phases="synchronized")  # φ = 0: the gait moves at once
    alive(p, 0, 2)
    for k, (conf, want) in enumerate([(0.8, False), (0.85, False), (0.9, True), (0.95, True)]):
        # Module 1's own reading, east, is the robot's best: conf, as the round makes it.
        p.receive("sense", SenseMsg(1, (conf + 0.001, 0.1, 0.1, 0.1)).to_wire(), 0.2 * k)
        for nid in (0, 2):  # the neighbours' round for this step's barrier
            p.receive("state", state(nid, p.seq, confidence=0.5, sensed=0.7), 0.2 * k, sender=nid)
        p.receive("clock", ClockMsg(4 * k, 0.2 * k, 4, 0.05).to_wire(), 0.2 * k)
        p.advance(0.2 * k)
        (act,) = published(p, "act")
        assert act.resting is want, (k, conf)
        assert (max(act.setpoints) == 0.0) is want  # retracted while resting


def test_a_resting_module_walks_again_only_two_grid_steps_below_arrival():
    """A robot that retracts its actuators slides back a little and its best reading falls
    a grid step: that alone must not start it again, or it rests and walks in turn."""
    from module_node.protocol import rests

    resting, seen = False, []
    for held in (0.9, 0.95, 1.0, 0.95, 1.0, 0.95, 0.9, 0.95, 1.0):
        resting = rests(resting, held, 1.0)
        seen.append(resting)
    assert seen == [False, False, True, True, True, True, False, False, True]


@pytest.mark.parametrize("rule, want", [("adaptive", [1, 1, 1, 3]), ("paper", [1, 3, 1, 3])])
def test_the_adaptive_rule_keeps_its_brightest_face_while_another_only_equals_it(rule, want):
    """Face hysteresis: east and north both read 0.95 on the grid and swap raw order at every
    small move; the adaptive rule holds east until north reads a grid step more, the
    paper's rule follows the raw maximum."""
    p = started(direction=rule)
    raws = [(0.934, 0.2, 0.933, 0.5), (0.929, 0.2, 0.946, 0.5), (0.931, 0.2, 0.93, 0.5),
            (0.929, 0.2, 0.976, 0.5)]
    got = []
    for k, raw in enumerate(raws):
        p.receive("sense", SenseMsg(1, raw).to_wire(), 0.1 * k)
        for nid in (0, 2):
            p.receive("state", state(nid, p.seq, confidence=0.8, sensed=0.8), 0.1 * k, sender=nid)
        p.advance(0.1 * (k + 1))
        published(p)
        got.append(int(p.reading.direction[0]))  # this round's perception
    assert got == want


def test_a_neighbour_that_latches_while_running_is_waited_for_at_its_round_exactly():
    """Module 1 runs with only 0; 3 comes to touch its north face at round 1 (faces inside
    the readings). 3 is present at once although it has not been seen (it came within the
    grace), the round waits for 3's round 1 even when 3's round 2 arrived first, and uses
    it; from then on 3 is an ordinary neighbour."""
    p = ModuleProtocol(ProtocolConfig(module=1, mode="sync", period=0.1, neighbour_grace=10.0), now=0.0)
    p.receive("faces", FacesMsg(1, (-1, 0, -1, -1)).to_wire(), 0.0)
    p.receive("sense", SenseMsg(1, BRIGHT_EAST).to_wire(), 0.0)
    alive(p, 0)
    p.advance(0.0)
    published(p)
    p.receive("state", state(0, 0), 0.0, sender=0)
    p.advance(0.1)
    assert [m.seq for m in published(p)] == [1]
    p.receive("sense", SenseMsg(1, BRIGHT_EAST, faces=(-1, 0, 3, -1)).to_wire(), 50.0)
    assert [type(o) for o in p.take()] == [Watch]
    p.receive("state", state(0, 1), 50.0, sender=0)
    p.receive("state", state(3, 2, direction=4, confidence=0.95, sensed=0.95), 50.0, sender=3)  # ran ahead
    p.advance(50.1)
    assert {m.seq for m in published(p)} <= {1} and p.seq == 1  # (a repeat) waits for 3's round 1
    p.receive("state", state(3, 1, direction=2, confidence=0.3, sensed=0.3), 50.1, sender=3)
    p.advance(50.1)
    (msg,) = published(p)
    assert msg.seq == 2 and msg.confidence == 0.8  # round 1's values: its own 0.8 beats 3's 0.3
    p.receive("state", state(0, 3), 50.2, sender=0)
    p.receive("state", state(3, 3), 50.2, sender=3)
    p.advance(50.2)
    assert [m.seq for m in published(p)] == [3]  # a later one is used as before


def test_recent_states_are_the_last_two_rounds_a_repeat_replacing_its_own():
    p = started()
    assert [StateMsg.from_wire(w).seq for w in p.recent_states] == [0]
    for nid in (0, 2):
        p.receive("state", state(nid, 0), 0.1, sender=nid)
    p.advance(0.1)
    p.advance(0.4)  # a republish of round 1
    assert [StateMsg.from_wire(w).seq for w in p.recent_states] == [0, 1]
    for nid in (0, 2):
        p.receive("state", state(nid, 1), 0.5, sender=nid)
    p.advance(0.5)
    assert [StateMsg.from_wire(w).seq for w in p.recent_states] == [1, 2]


def test_under_hops_and_covers():
    from module_node.protocol import UNDER_HOP_CAP, under_hops
    from module_node.sensing import covers

    assert under_hops(True, [5]) == 0 and under_hops(False, [3, -1, 1]) == 2 and under_hops(False, [-1]) == -1
    assert under_hops(False, [UNDER_HOP_CAP - 1]) == UNDER_HOP_CAP and under_hops(False, [UNDER_HOP_CAP]) == -1
    light_at = lambda x, y: [1 / (1 + ((x - fx) ** 2 + (y - fy) ** 2) / 2.5 ** 2)
                             for fx, fy in ((0.5, 0), (-0.5, 0), (0, 0.5), (0, -0.5))]
    assert covers(light_at(0.0, 0.0)) and covers(light_at(0.35, 0.35))
    assert not covers(light_at(0.45, 0.0)) and not covers(light_at(0.9, 0.0))  # near its face, outside
    assert covers(light_at(0.45, 0.0), held=True) and not covers(light_at(0.75, 0.0), held=True)


def test_arrival_under_rests_only_where_the_robot_has_the_light_under_it():
    """Module 1 reads the light bright on its east face but not under it: it walks on; a
    neighbour one hop from a module the light is under makes it rest (2 hops); its own
    readings all high make it say 0."""
    p = module(clocked=True, arrive_at=1.0, arrival="under", phases="synchronized")
    alive(p, 0, 2)
    steps = [((1.0, 0.85, 0.9, 0.9), -1, False, -1), ((1.0, 0.85, 0.9, 0.9), 1, True, 2),
             ((0.96, 0.96, 0.96, 0.96), -1, True, 0)]
    for k, (readings, nb_under, want, hops) in enumerate(steps):
        p.receive("sense", SenseMsg(1, readings).to_wire(), 0.2 * k)
        for nid in (0, 2):
            p.receive("state", StateMsg(nid, p.seq, 1, 0.95, 0.0, 0.95, 0.0, heading=1,
                                        under=nb_under if nid == 2 else -1).to_wire(), 0.2 * k, sender=nid)
        p.receive("clock", ClockMsg(4 * k, 0.2 * k, 4, 0.05).to_wire(), 0.2 * k)
        p.advance(0.2 * k)
        outs = p.take()
        act = next(ActMsg.from_wire(o.payload) for o in outs if isinstance(o, Publish) and o.topic == "act")
        st = next(StateMsg.from_wire(o.payload) for o in outs if isinstance(o, Publish) and o.topic == "state")
        assert (act.resting, st.under) == (want, hops), k
