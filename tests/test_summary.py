"""The typed summary every engine writes, and the judge that the observing engines share."""
import json

import numpy as np
import pytest

from module_node.sensing import parse_light
from module_node.shapes import resolve_shape
from module_node.wire.messages import StateMsg
from orchestrator.config import ConsensusConfig
from orchestrator.conformance import check_summary
from orchestrator.engines.batch import run_batch
from orchestrator.summary import CrawlReport, Detection, ProcessReport, Summary
from orchestrator.supervision.judge import Judge, Observation


def test_round_trip_through_json_with_every_part():
    s = run_batch(ConsensusConfig(shape=resolve_shape("L"), light=parse_light("9,-1"), seed=1))
    assert s.processes is None and s.crawl is None
    again = Summary.from_dict(json.loads(json.dumps(s.to_dict())))
    assert again == s
    full = Summary(**{**s.__dict__,
                      "processes": ProcessReport("r1", "tcp/127.0.0.1:1", [1, 2], 0.5, 2.0, "converged", 0,
                                                 [Detection(0, 1, "lost", 0.01, "kill:1@2")]),
                      "crawl": CrawlReport(1, 0, "coordinated", 0.6, 1, 0.1, 0.0, 30.0, 0.8, [30.0], 0.0,
                                           10.4, 2.0, 0, {"side": 0.16})})
    flat = full.to_dict()
    assert flat["robot"] == "r1" and flat["efficiency"] == 0.8 and flat["detections"][0]["event"] == "lost"
    assert Summary.from_dict(json.loads(json.dumps(flat))) == full
    assert check_summary(flat).ok == check_summary(full).ok


def state(m, seq, direction=1, phase=0.0):
    return StateMsg(m, seq, direction, 0.5, 0.0, 0.5, phase, heading=direction)


def test_sync_judge_takes_a_caught_up_modules_next_round():
    """A module that skipped rounds (it caught up after a restart or a hang) has no state
    for them: the judge takes its next one, as its neighbours' barrier does, instead of
    waiting for ever."""
    cfg = ConsensusConfig(shape=resolve_shape("pair-along"))
    obs, judge = Observation(2), Judge(cfg, until="direction")
    for m, seqs in ((0, (0, 1, 2, 3)), (1, (0, 3))):
        for q in seqs:
            obs.add(state(m, q, direction=2 if (m, q) == (0, 0) else 1), sync=True)
    assert judge.update(obs)  # agreed at round 1, with module 1's round 3 standing in
    assert judge.agree_iter == 1


def test_sync_judge_waits_for_a_round_still_to_come():
    cfg = ConsensusConfig(shape=resolve_shape("pair-along"))
    obs, judge = Observation(2), Judge(cfg, until="direction")
    obs.add(state(0, 0, 2), sync=True)
    obs.add(state(1, 0, 1), sync=True)
    obs.add(state(0, 1, 1), sync=True)
    assert not judge.update(obs)  # module 1's round 1 is not in
    obs.add(state(1, 1, 1), sync=True)
    assert judge.update(obs) and judge.agree_iter == 1


def test_missing_fields_are_an_error():
    s = run_batch(ConsensusConfig(shape=resolve_shape("single"))).to_dict()
    del s["agreed"]
    with pytest.raises(KeyError):
        Summary.from_dict(s)


PI = 3.141592653589793


def feed(obs, sync, rounds):
    """Each (seq, (dir0, dir1), (φ0, φ1)) as both modules of pair-along report it."""
    for seq, dirs, phases in rounds:
        for m in (0, 1):
            obs.add(state(m, seq, dirs[m], phases[m]), sync=sync)


AGREED = ((1, 1), (0.0, PI))  # agreed on east, and in phase (module 1 is east of 0)
BEFORE = [(0, (2, 1), (0.0, 0.0)), (1, (1, 1), (0.0, 0.0))] + [(r, *AGREED) for r in (2, 3, 4)]


def judged(mode, before, after):
    """The summary of a pair-along run fed ``before``, a process fault, then ``after``
    (judging as often as the engines do: after each state, or each round)."""
    from orchestrator.summary import observed_summary

    cfg = ConsensusConfig(shape=resolve_shape("pair-along"), mode=mode)
    obs, judge = Observation(2), Judge(cfg)
    sync = mode == "sync"
    for part in (before, after):
        for row in part:
            feed(obs, sync, [row])
            judge.update(obs)
        if part is before:
            judge.rearm(obs)
    return observed_summary(cfg, obs, judge, "processes"), judge


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_fault_that_breaks_nothing_leaves_the_figures_and_costs_nothing(mode):
    """Agreed at update 1 and in phase at 2; a process fault at 4 that leaves both
    standing: the figures stay those of the start, and no re-agreement is counted."""
    s, judge = judged(mode, BEFORE, [(r, *AGREED) for r in (5, 6, 7)])
    assert (s.direction_iterations, s.phase_t_min) == (1, 2)
    assert s.agreed and s.agreed_direction == 1
    assert (judge.reagreement, judge.rephase) == ([0.0], [0.0])


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_fault_that_breaks_agreement_is_counted_from_the_fault(mode):
    """Module 1 restarts on its own reading (west) and a new phase: agreement and phase
    come back, and what that took is counted from the first update after the fault."""
    after = [(5, (1, 2), (0.0, 5.0)), (6, (1, 1), (0.0, 5.0)), (7, *AGREED), (8, *AGREED)]
    s, judge = judged(mode, BEFORE, after)
    assert (s.direction_iterations, s.phase_t_min) == (1, 2)
    if mode == "sync":  # rounds: the first after the fault is 5
        assert (judge.reagreement, judge.rephase) == ([1.0], [2.0])
    else:  # the mean update count when judged, from 4 at the fault
        assert (judge.reagreement, judge.rephase) == ([2.0], [3.0])


def test_a_fault_before_agreement_counts_both_from_the_start_and_from_the_fault():
    before = [(0, (2, 1), (0.0, 0.0))]
    after = [(1, (2, 1), (0.0, 0.0)), (2, (1, 1), (0.0, 0.0)), (3, *AGREED), (4, *AGREED)]
    s, judge = judged("sync", before, after)
    assert (s.direction_iterations, s.phase_t_min) == (2, 3)
    assert (judge.reagreement, judge.rephase) == ([1.0], [2.0])


def test_a_fault_in_the_hold_counts_from_the_modules_round_not_the_last_judged():
    """Once a sync run has converged the processes keep only the latest states, not the
    rounds (the judge has stopped at round 2); a fault at round 9 that breaks agreement is
    counted from round 10, the first after it, not from the last round judged."""
    from orchestrator.summary import observed_summary

    cfg = ConsensusConfig(shape=resolve_shape("pair-along"))
    obs, judge = Observation(2), Judge(cfg)
    feed(obs, True, BEFORE[:3])
    assert judge.update(obs)
    feed(obs, False, [(r, *AGREED) for r in range(3, 10)])
    judge.rearm(obs)
    feed(obs, True, [(10, (1, 2), (0.0, 5.0)), (11, (1, 1), (0.0, 5.0)), (12, *AGREED)])
    judge.update(obs)
    assert (judge.reagreement, judge.rephase) == ([1.0], [2.0])
    s = observed_summary(cfg, obs, judge, "processes")
    assert (s.direction_iterations, s.phase_t_min) == (1, 2)


def _history(headings, dt=0.5, resting=0.0):
    return [{"t": k * dt, "direction": 1, "fraction": 1.0, "resting": resting, "light_distance_m": None,
             "heading_deg": h, "no_heading": 0.0 if h is not None else 1.0} for k, h in enumerate(headings)]


def test_a_turn_is_found_and_costs_the_time_until_a_cycle_walks_the_new_way_again():
    """East for 20 s at 0.01 m/s, then north: at once (cost 0), or after a 3 s stand."""
    from orchestrator.summary import turns_report

    T, dt = 4.0, 0.5
    hist = _history([0.0] * 40 + [90.0] * 40, dt)
    for stand, cost in ((0.0, 0.0), (3.0, 3.0)):
        ts = np.arange(0, 40.01, 0.1)
        x = np.minimum(ts, 20.0) * 0.01
        y = np.clip(ts - 20.0 - stand, 0, None) * 0.01
        turns = turns_report(hist, np.stack([ts, x, y], axis=1), T)
        assert len(turns) == 1 and turns[0]["t"] == 20.0 and turns[0]["to_deg"] == 90.0
        assert turns[0]["steady_m_per_s"] == pytest.approx(0.01) and turns[0]["cost_s"] == pytest.approx(cost, abs=0.21)
    assert turns_report(_history([0.0] * 40 + [20.0] * 40, dt), np.stack([ts, x, y], axis=1), T) == []  # no turn
    assert turns_report(_history([None] * 80, dt), np.stack([ts, x, y], axis=1), T) == []  # the paper's gait


def test_the_history_carries_the_heading_and_a_robot_with_none_says_why_it_stopped():
    from orchestrator.summary import direction_history, stopped_reason

    steps = [[0.0, {"0": [1, False, 0.5], "1": [1, False, 0.7]}, 1.0],
             [0.5, {"0": [1, False, None], "1": [1, False, None]}, 1.0]]
    h = direction_history(steps)
    assert h[0]["heading_deg"] == pytest.approx(np.degrees(0.6), abs=1e-3) and h[0]["no_heading"] == 0.0
    assert h[1]["heading_deg"] is None and h[1]["no_heading"] == 1.0
    assert "no bearing" in stopped_reason(h) and stopped_reason(h[:1]) is None
    old = direction_history([[0.0, {"0": [3, True]}, None]])  # a record from before the heading gait
    assert old[0]["direction"] == 3 and "heading_deg" not in old[0] and stopped_reason(old) is None
