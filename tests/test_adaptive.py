"""Adaptive direction consensus (module_node.core.adaptive): each rule on one module, the
paper's answer in a static field (properties over random robots), and a changing world
(a passed or moved light, a stuck sensor, modules leaving, joining and restarting, message
loss, walking without physics). The robots run through the batch engine's own iteration
(sync: everyone from the previous iteration; async: a fresh random order per robot), on the
adaptive rule and on the paper's rule alike."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from module_node.core import (
    FACE_VECTORS, DirectionParams, Reading,
)
from module_node.core.adaptive import (
    AdaptiveOffers, AdaptiveParams, adaptive_update, initial_adaptive_state,
)
from module_node.core.rules import RULES
from module_node.sensing import Light, sense_grid
from module_node.shapes import random_shape, resolve_shape
from orchestrator import conformance
from orchestrator.engines.batch import Fleet, agreement

P = AdaptiveParams()
K = P.stale_limit


# --- a plain driver of the core: each module sees its neighbours' current state ---------


def direction_iteration(fleet: Fleet, state, reading: Reading, mode: str, params, rng, *, rule,
                        loss: float = 0.0, schedule_rng=None) -> None:
    """One iteration of ``rule`` in place over ``state``, outside any engine: sync from the
    previous iteration's states, async in a fresh random order per robot; with ``loss`` a
    neighbour is unheard for that update. The rule's own properties are tested through
    this; the engines' message model is the equivalence test's (tests/test_equivalence.py)."""
    sched = rng if schedule_rng is None else schedule_rng
    sensed = np.where(reading.valid(), reading.confidence, np.nan)
    if mode == "sync":
        steps = [np.arange(fleet.modules)]
    else:
        pos = fleet.positions(sched)
        order = np.lexsort((fleet.robot, pos))
        steps = np.split(order, np.cumsum(np.bincount(pos))[:-1])
    for idx in steps:
        nb = fleet.neighbours[idx]
        present = nb >= 0
        if loss:
            present = present & (sched.random(nb.shape) >= loss)
        j = np.where(nb >= 0, nb, 0)
        carried = {f: (sensed if f == "sensed" else getattr(state, f))[j] for f in rule.carried}
        offers = rule.offers(present=present, id=np.where(present, nb, -1), **carried)
        sub = rule.update(state.take(idx), Reading(reading.direction[idx], reading.confidence[idx]),
                          offers, params, rng)
        state.put(idx, sub)


class Engine:
    """Either rule over a :class:`Fleet` through the batch engine. ``rng`` feeds the core,
    ``sched`` the orders and the losses, so both rules can be run on one schedule."""

    def __init__(self, kind: str, params=P, seed: int = 0):
        self.rule = RULES[kind]
        self.params = self.rule.params(params)
        self.rng, self.sched = np.random.default_rng(seed), np.random.default_rng(seed + 10_000)

    def init(self, reading: Reading):
        return self.rule.initial(reading, np.arange(len(reading.confidence)), self.params, self.rng)

    def step(self, robots: Fleet, state, reading: Reading, mode: str, loss: float = 0.0, neighbours=None):
        fleet = robots if neighbours is None else replace(robots, neighbours=neighbours)
        direction_iteration(fleet, state, reading, mode, self.params, self.rng, rule=self.rule,
                            loss=loss, schedule_rng=self.sched)


def expected_directions(direction, confidence, neighbours, margin=P.outlier_margin) -> set[int]:
    return conformance.expected_directions(direction, confidence, neighbours, margin)


def sense(shape, light: Light) -> Reading:
    d, c = sense_grid(light, shape.positions)
    return Reading.of(d, c.astype(float))


def settle(engine, robots, state, reading, mode, rounds, loss=0.0, field="heading", neighbours=None):
    """Run ``rounds`` iterations; the iteration from which robot 0 agreed to the end (−1)."""
    first = -1
    for t in range(1, rounds + 1):
        engine.step(robots, state, reading, mode, loss, neighbours)
        ok = bool(agreement(robots, getattr(state, field))[0])
        first = (t if first < 0 else first) if ok else -1
    return first


# --- one module -------------------------------------------------------------------------

ME = 0


def module(direction=1, confidence=0.5, params=P, seed=0):
    r = Reading.of(direction, confidence)
    return r, initial_adaptive_state(r, [ME], params, np.random.default_rng(seed))


def offers(*rows) -> AdaptiveOffers:
    """Offers to one module; a row is a dict with id, src, stamp, direction, confidence and
    optionally sensed (default: confidence), stale, age, tie, seq, gone."""
    o = AdaptiveOffers.empty(1)
    for k, row in enumerate(rows):
        o.present[0, k], o.id[0, k], o.src[0, k] = True, row["id"], row.get("src", row["id"])
        o.stamp[0, k], o.direction[0, k], o.confidence[0, k] = row["stamp"], row["direction"], row["confidence"]
        o.sensed[0, k] = row.get("sensed", row["confidence"])
        o.stale[0, k], o.age[0, k], o.tie[0, k] = row.get("stale", 0), row.get("age", 1), row.get("tie", 0.0)
        o.seq[0, k] = row.get("seq", row["stamp"])
        o.gone_src[0, k], o.gone_stamp[0, k] = row.get("gone", (-1, -1))
    return o


def step(state, reading, offer, params=P, seed=0):
    return adaptive_update(state, reading, offer, params, np.random.default_rng(seed))


def held(s):
    return int(s.src[0]), int(s.stamp[0]), int(s.direction[0]), round(float(s.confidence[0]), 6)


def nb(id, stamp, confidence, direction=3, **kw):
    return dict(id=id, stamp=stamp, confidence=confidence, direction=direction, **kw)


def test_adopts_the_best_of_own_reading_and_offers():
    r, s = module(1, 0.5)
    s = step(s, r, offers(nb(1, 3, 0.7, sensed=0.6), nb(2, 9, 0.6, 4, src=5, sensed=0.55)))
    assert held(s) == (1, 3, 3, 0.7)
    assert s.stale[0] == 0 and s.age[0] == 2  # news of a source I did not know, fresh where it came from


def test_offers_of_other_than_four_faces_are_refused():
    """The rule's loops run over the four faces and R records, constants it is compiled
    with: offers of another width are an error, not a silent misread."""
    r, s = module()
    o = offers({"id": 1, "stamp": 3, "direction": 2, "confidence": 0.9})
    three = replace(o, **{f: getattr(o, f)[:, :3] for f in o.__dataclass_fields__})
    with pytest.raises(ValueError, match="4 faces"):
        step(s, r, three)
    with pytest.raises(ValueError, match="records"):
        step(replace(s, rec_src=s.rec_src[:, :2], rec_stamp=s.rec_stamp[:, :2]), r, o)


def test_own_reading_is_offered_with_own_count_as_stamp():
    r, s = module(2, 0.8)
    for t in (1, 2, 3):
        s = step(s, r, offers(nb(1, t, 0.6, sensed=0.6)))
        assert held(s) == (ME, t, 2, 0.8) and s.seq[0] == t and s.stale[0] == 0 and s.age[0] == 0


def test_echo_of_my_own_reading_is_never_a_candidate():
    r, s = module(1, 0.3)
    s = step(s, r, offers(nb(1, 0, 0.9, src=ME, sensed=0.4)))  # my old, higher reading
    assert held(s) == (ME, 1, 1, 0.3)


def test_a_restarted_module_counts_on_above_its_old_stamps():
    r, s = module(1, 0.3)
    s = step(s, r, offers(nb(1, 40, 0.9, src=ME, sensed=0.4)))
    assert s.seq[0] == 41 and held(s) == (ME, 41, 1, 0.3)


def adopt(src=7, stamp=5, confidence=0.9, direction=3, params=P):
    """A module reading 0.3 that holds (src, stamp) taken from neighbour 1."""
    r, s = module(1, 0.3, params)
    s = step(s, r, offers(nb(1, stamp, confidence, direction, src=src, sensed=0.5)), params)
    assert held(s) == (src, stamp, direction, confidence)
    return r, s


def test_newer_news_of_a_source_replaces_it_even_when_lower():
    r, s = adopt()
    s = step(s, r, offers(nb(1, 6, 0.6, src=7, sensed=0.5)))
    assert held(s) == (7, 6, 3, 0.6) and s.stale[0] == 0


def test_an_older_copy_of_the_held_source_is_ignored():
    r, s = adopt()
    s = step(s, r, offers(nb(1, 6, 0.6, src=7, sensed=0.5)))
    s = step(s, r, offers(nb(1, 6, 0.6, src=7, sensed=0.5), nb(2, 5, 0.9, src=7, sensed=0.5)))
    assert held(s) == (7, 6, 3, 0.6)


def other(t, id=2):
    """A new message (count t) from neighbour ``id`` holding its own low reading."""
    return nb(id, t, 0.2, 2, sensed=0.4)


def test_held_copy_expires_after_K_updates_of_evidence_without_news_and_stays_dead():
    p = AdaptiveParams(stale_limit=3)
    r, s = adopt(params=p)
    for q, t in ((1, 1), (2, 2)):
        s = step(s, r, offers(other(t)), p)
        assert held(s)[0] == 7 and s.stale[0] == q
    s = step(s, r, offers(other(3)), p)  # q would reach K = 3
    assert held(s)[0] == ME  # my 0.3 beats its 0.2
    assert (7, 5) in zip(s.rec_src[0], s.rec_stamp[0])
    assert s.gone_src[0] == ME  # no tombstone for 7 (it expired); mine went when I first adopted 7
    s = step(s, r, offers(nb(1, 5, 0.9, src=7, sensed=0.5, seq=9), other(4)), p)  # an echo of the dead value
    assert held(s)[0] == ME
    s = step(s, r, offers(nb(1, 6, 0.9, src=7, sensed=0.5, seq=10), other(5)), p)  # news of it: alive again
    assert held(s) == (7, 6, 3, 0.9) and s.stale[0] == 0


def test_lost_repeated_and_downstream_messages_are_no_evidence():
    r, s = adopt(stamp=5)
    s = step(s, r, offers(other(1)))
    assert s.stale[0] == 1
    for o in (offers(), offers(other(1)), offers(nb(3, 4, 0.9, src=7, sensed=0.5, seq=30))):
        s = step(s, r, o)  # nothing heard; the same message again; an older copy of 7
        assert s.stale[0] == 1 and held(s)[0] == 7


def test_a_module_that_hears_nobody_for_K_updates_lets_its_copy_go():
    p = AdaptiveParams(stale_limit=3)
    r, s = adopt(params=p)
    for _ in range(2):
        s = step(s, r, offers(), p)
        assert held(s)[0] == 7 and s.stale[0] == 0
    s = step(s, r, offers(), p)
    assert held(s)[0] == ME


def test_a_neighbour_holding_the_same_stamp_vouches_for_it():
    r, s = adopt()
    s = step(s, r, offers(other(1)))
    s = step(s, r, offers(other(2)))
    assert s.stale[0] == 2
    s = step(s, r, offers(nb(1, 5, 0.9, src=7, sensed=0.5, stale=0, seq=8), other(3)))
    assert held(s) == (7, 5, 3, 0.9) and s.stale[0] == 1


def test_news_from_a_stale_copy_does_not_restart_the_clock():
    r, s = adopt()
    s = step(s, r, offers(nb(1, 6, 0.9, src=7, sensed=0.5, stale=P.fresh_limit)))
    assert held(s) == (7, 6, 3, 0.9) and s.stale[0] == P.fresh_limit + 1
    s = step(s, r, offers(nb(1, 7, 0.9, src=7, sensed=0.5, stale=P.fresh_limit - 1)))
    assert s.stale[0] == 0


def test_an_unknown_source_inherits_the_neighbours_staleness():
    r, s = module(1, 0.3)
    assert step(s, r, offers(nb(1, 3, 0.9, src=9, sensed=0.5, stale=4))).stale[0] == 5
    assert step(s, r, offers(nb(1, 3, 0.9, src=9, sensed=0.5, stale=0))).stale[0] == 0
    assert held(step(s, r, offers(nb(1, 3, 0.9, src=9, sensed=0.5, stale=K - 1))))[0] == ME  # would expire


def test_a_tombstone_drops_the_source_and_is_passed_on():
    r, s = adopt()
    older = step(s, r, offers(nb(2, 8, 0.5, 4, src=2, sensed=0.5, gone=(7, 4))))
    assert held(older)[0] == 7  # a tombstone older than my copy says nothing about it
    s = step(s, r, offers(nb(2, 8, 0.5, 4, src=2, sensed=0.5, gone=(7, 5))))
    assert held(s) == (2, 8, 4, 0.5)
    assert (s.gone_src[0], s.gone_stamp[0]) == (7, 5)
    s = step(s, r, offers(nb(1, 5, 0.9, src=7, sensed=0.5), nb(2, 9, 0.5, 4, src=2, sensed=0.5)))
    assert held(s)[0] == 2  # the copy it killed does not come back


def test_copies_older_than_max_age_are_dropped():
    p = AdaptiveParams(max_age=10)
    r, s = module(1, 0.3, p)
    assert held(step(s, r, offers(nb(1, 3, 0.9, sensed=0.5, age=9)), p))[0] == 1
    assert held(step(s, r, offers(nb(1, 3, 0.9, sensed=0.5, age=10)), p))[0] == ME


def test_rule1_a_suspect_stays_suspect_while_its_reading_is_unchanged():
    r, s = module(4, 1.0)  # neighbours read 0.3 and 0.35: 1.0 is a fault
    low = offers(nb(1, 1, 0.3, 1, sensed=0.3), nb(2, 1, 0.35, 3, sensed=0.35))
    s = step(s, r, low)
    assert s.suspect[0] and held(s) == (2, 1, 3, 0.35)
    assert (s.gone_src[0], s.gone_stamp[0]) == (ME, 0)  # my value is withdrawn
    # The robot walks toward a light: honest readings come close to 1.0; still suspect.
    close = offers(nb(1, 2, 0.8, 1, sensed=0.8), nb(2, 2, 0.75, 3, sensed=0.75))
    for _ in range(5):
        s = step(s, r, close)
        assert s.suspect[0] and held(s)[0] != ME
    # The direction of a stuck sensor may follow the real brightest face: still suspect.
    s = step(s, Reading.of(2, 1.0), close)
    assert s.suspect[0] and held(s)[0] != ME
    # Its reading changes and is consistent with its neighbours: trusted again.
    r2 = Reading.of(1, 0.85)
    s = step(s, r2, close)
    assert not s.suspect[0] and held(s) == (ME, s.seq[0], 1, 0.85)


def test_rule2_a_single_much_higher_neighbour_waits_one_of_its_updates():
    r, s = module(1, 0.3)
    high = nb(7, 0, 1.0, 4, sensed=1.0, seq=0)
    s = step(s, r, offers(high, nb(8, 0, 0.35, 2, sensed=0.35)))
    assert held(s) == (8, 0, 2, 0.35)
    s = step(s, r, offers(high, nb(8, 1, 0.35, 2, sensed=0.35)))  # no update of 7 in between
    assert held(s)[0] == 8
    # 7 updated and offers the same value again (its stamp renewed): it persisted.
    s = step(s, r, offers(nb(7, 1, 1.0, 4, sensed=1.0, seq=1), nb(8, 2, 0.35, 2, sensed=0.35)))
    assert held(s) == (7, 1, 4, 1.0)


def test_rule2_a_withdrawn_value_is_never_adopted():
    r, s = module(1, 0.3)
    s = step(s, r, offers(nb(7, 0, 1.0, 4, sensed=1.0, seq=0), nb(8, 0, 0.35, 2, sensed=0.35)))
    s = step(s, r, offers(nb(7, 1, 0.35, 2, src=8, sensed=1.0, seq=1), nb(8, 1, 0.35, 2, sensed=0.35)))
    assert held(s)[0] == 8 and held(s)[2] == 2


def test_ties_are_decided_by_the_sources_keys_and_stay_decided():
    r, s = module(1, 0.6)
    s = s.take(slice(None))
    s.key[0] = 0.0  # my own key
    row = lambda t, tie: nb(1, t, 0.6, 3, sensed=0.6, tie=tie)  # noqa: E731
    for t in range(1, 6):
        assert held(step(s, r, offers(row(t, 1e-3)), seed=t))[0] == 1
        assert held(step(s, r, offers(row(t, -1e-3)), seed=t))[0] == ME
    assert step(s, r, offers(row(1, 1e-3))).confidence[0] == 0.6  # confidences stay on the grid


def test_heading_follows_direction_after_the_hold_and_ignores_a_flicker():
    p = AdaptiveParams(hold=3)
    r, s = module(1, 0.3, p)
    better = offers(nb(1, 1, 0.6, 3, sensed=0.5))
    headings = []
    for _ in range(4):
        s = step(s, r, better, p)
        headings.append(int(s.heading[0]))
    assert int(s.direction[0]) == 3 and headings == [1, 1, 3, 3]
    r, s = module(1, 0.3, p)
    s = step(s, r, better, p)  # one update on 3 …
    s = step(s, r, offers(nb(1, 2, 0.2, 3, sensed=0.2, gone=(1, 1))), p)  # … then back to my 1
    assert [int(s.direction[0]), int(s.heading[0])] == [1, 1]


def test_reading_hysteresis_small_changes_wait_big_ones_do_not():
    p = AdaptiveParams(band=0.1, dwell=3)
    r, s = module(1, 0.5, p)
    quiet = offers(nb(1, 1, 0.2, 2, sensed=0.4))
    offered = []
    for _ in range(4):
        s = step(s, Reading.of(1, 0.55), quiet, p)
        offered.append(round(float(s.confidence[0]), 2))
    assert offered == [0.5, 0.5, 0.55, 0.55]  # one grid step: offered once it lasted 3 updates
    s = step(s, Reading.of(1, 0.7), quiet, p)
    assert round(float(s.confidence[0]), 2) == 0.7  # three steps: at once
    for _ in range(2):  # a brightest face that spins under a light is not followed
        for d in (3, 2, 4):
            s = step(s, Reading.of(d, 0.7), quiet, p)
            assert s.direction[0] == 1
    off = AdaptiveParams(band=0.0)
    r, s = module(1, 0.5, off)
    assert step(s, Reading.of(3, 0.55), quiet, off).direction[0] == 3


def test_a_reading_that_rises_to_prompt_is_offered_at_once():
    """The heading gait's robot rests on a reading it holds only while it passes the light."""
    quiet = offers(nb(1, 1, 0.2, 2, sensed=0.9))  # a neighbour close behind: no outlier
    for prompt, offered in ((None, [0.95, 0.95, 1.0]), (1.0, [1.0, 1.0, 1.0])):
        p = AdaptiveParams(band=0.1, dwell=3, prompt=prompt)
        r, s = module(1, 0.95, p)
        got = []
        for _ in range(3):
            s = step(s, Reading.of(1, 1.0), quiet, p)
            got.append(round(float(s.confidence[0]), 2))
        assert got == offered, prompt
        for _ in range(2):  # another face at the same reading still waits
            s = step(s, Reading.of(3, 1.0), quiet, p)
            assert s.direction[0] == 1


def test_invalid_reading_is_no_candidate():
    r, s = module(1, math.nan)
    assert s.direction[0] == 0 and s.src[0] == -1
    assert step(s, r, offers()).direction[0] == 0
    assert held(step(s, r, offers(nb(1, 1, 0.4, 2, sensed=0.4)))) == (1, 1, 2, 0.4)


def test_rng_draws_do_not_depend_on_data():
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    r1, r2 = Reading.of([1, 2], [0.5, 0.5]), Reading.of([3, 3], [0.1, math.nan])
    s1 = initial_adaptive_state(r1, [0, 1], P, np.random.default_rng(0))
    s2 = initial_adaptive_state(r2, [0, 1], P, np.random.default_rng(0))
    o2 = AdaptiveOffers.empty(2)
    o2.present[0, :2], o2.src[0, :2], o2.id[0, :2], o2.direction[0, :2] = True, [5, 6], [5, 6], 3
    o2.confidence[0, :2] = o2.sensed[0, :2] = 0.4
    adaptive_update(s1, r1, AdaptiveOffers.empty(2), P, a)
    adaptive_update(s2, r2, o2, P, b)
    assert a.random() == b.random()


@pytest.mark.parametrize("bad", [dict(stale_limit=0), dict(max_age=0), dict(hold=0), dict(dwell=0),
                                 dict(band=-0.1), dict(band=math.nan), dict(stale_limit=2.5),
                                 dict(outlier_margin=0), dict(prompt=0.0), dict(prompt=1.5)])
def test_bad_params_are_refused(bad):
    with pytest.raises(ValueError):
        AdaptiveParams(**bad)


# --- static field: the paper's answer ---------------------------------------------------

@st.composite
def static_robot(draw, max_n=30):
    n = draw(st.integers(2, max_n))
    shape = random_shape(n, np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
    lo, hi = shape.positions.min(axis=0) - 3, shape.positions.max(axis=0) + 3
    light = Light(draw(st.floats(lo[0], hi[0])), draw(st.floats(lo[1], hi[1])))
    r = sense(shape, light)
    d, c = r.direction.copy(), r.confidence.copy()
    # Stuck 1.0 outliers where every neighbour reads below 1 − margin, ≥ 3 hops apart.
    nbs = shape.neighbours
    taken = []
    for cand in draw(st.permutations(range(n)))[: draw(st.integers(0, 2))]:
        around = nbs[cand][nbs[cand] >= 0]
        isolated = all(shape.distances(cand)[t] > 2 for t in taken)
        if around.size and c[around].max() < 1.0 - P.outlier_margin and isolated:
            taken.append(int(cand))
    for t in taken:
        d[t], c[t] = draw(st.integers(1, 4)), 1.0
    return shape, Reading.of(d, c), taken, draw(st.sampled_from(["sync", "async"])), draw(st.integers(0, 2**16))


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(static_robot())
def test_static_field_agrees_on_the_paper_direction_and_stays(sc):
    shape, reading, outliers, mode, seed = sc
    robots = Fleet.of([shape])
    eng = Engine("adaptive", P, seed)
    state = eng.init(reading)
    rounds = 2 * shape.diameter + 2 * K + 10
    first = settle(eng, robots, state, reading, mode, rounds)
    exp = expected_directions(reading.direction, reading.confidence, shape.neighbours)
    assert first >= 0 and int(state.heading[0]) in exp
    assert rounds - first >= 2 * K  # and it held through 2K rounds, long enough to expire anything
    assert not np.isin(state.src, outliers).any()
    if mode == "sync":
        # No per-hop delay: the winner's eccentricity, +1 for each stuck sensor whose
        # neighbours' wait of rule 2 its value may pass through, +H−1 the hold.
        best = conformance.winning_modules(reading.confidence, shape.neighbours, P.outlier_margin)
        ecc = max(shape.eccentricities[w] for w in best)
        assert first <= ecc + len(outliers) + (P.hold - 1)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(static_robot())
def test_static_field_same_direction_as_the_papers_rule(sc):
    shape, reading, _, mode, seed = sc
    robots = Fleet.of([shape])
    got = {}
    for kind in ("paper", "adaptive"):
        eng = Engine(kind, P if kind == "adaptive" else DirectionParams(), seed)
        state = eng.init(reading)
        assert settle(eng, robots, state, reading, mode, 2 * shape.diameter + 12, field="direction") >= 0
        got[kind] = int(state.direction[0])
    exp = expected_directions(reading.direction, reading.confidence, shape.neighbours)
    assert got["adaptive"] in exp and got["paper"] in exp
    if len(exp) == 1:
        assert got["adaptive"] == got["paper"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(static_robot())
def test_confidence_never_exceeds_the_largest_non_outlier(sc):
    shape, reading, outliers, mode, seed = sc
    ok = np.ones(shape.n, bool)
    ok[outliers] = False
    bound = reading.confidence[ok].max()
    robots = Fleet.of([shape])
    eng = Engine("adaptive", P, seed)
    state = eng.init(reading)
    for _ in range(shape.diameter + 6):
        eng.step(robots, state, reading, mode)
        assert state.confidence.max() <= bound


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(static_robot(max_n=25))
def test_async_with_30_percent_loss_still_agrees_and_no_stuck_sensor_wins(sc):
    shape, reading, outliers, _, seed = sc
    robots = Fleet.of([shape])
    eng = Engine("adaptive", P, seed)
    state = eng.init(reading)
    rounds = 4 * shape.diameter + 4 * K + 40
    first = settle(eng, robots, state, reading, "async", rounds, loss=0.3)
    exp = expected_directions(reading.direction, reading.confidence, shape.neighbours)
    assert first >= 0 and int(state.heading[0]) in exp
    assert not np.isin(state.src, outliers).any()


def test_same_seed_same_result():
    shape = resolve_shape("random-40:2")
    reading = sense(shape, Light(3, -2))
    runs = []
    for _ in range(2):
        eng = Engine("adaptive", P, 9)
        state = eng.init(reading)
        settle(eng, Fleet.of([shape]), state, reading, "async", 30, loss=0.3)
        runs.append(state)
    for f in ("direction", "src", "stamp", "stale", "tie", "heading"):
        np.testing.assert_array_equal(getattr(runs[0], f), getattr(runs[1], f))


# --- a changing world ----------------------------------------------------------------------

SHAPES = ["random-30:1", "random-60:4", "L", "line-12"]


def agree_then(shape, first: Reading, mode, kind="adaptive", seed=0):
    robots = Fleet.of([shape])
    eng = Engine(kind, P if kind == "adaptive" else DirectionParams(), seed)
    state = eng.init(first)
    settle(eng, robots, state, first, mode, 2 * shape.diameter + 10, field="direction")
    return robots, eng, state


def stale(state) -> np.ndarray:
    """Modules holding a value its source does not offer now (it reads something else, or
    is suspect). What a source offers is its reading up to the hysteresis band."""
    s = np.maximum(state.src, 0)
    offered = (state.rep_direction[s] == state.direction) & (state.rep_confidence[s] == state.confidence)
    return (state.src >= 0) & (~offered | state.suspect[s])


@pytest.mark.parametrize("name", SHAPES)
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_passed_light_is_let_go_within_the_bound(name, mode):
    shape = resolve_shape(name)
    over, corner = shape.positions[shape.n // 2], shape.positions.max(axis=0)
    before, after = sense(shape, Light(*over)), sense(shape, Light(*(corner + [5.0, 5.0])))
    assert after.confidence.max() < before.confidence.max()
    robots, eng, state = agree_then(shape, before, mode)
    winner = int(state.src[0])
    bound = shape.eccentricities[winner] + K + 1
    for t in range(1, bound + 1):
        eng.step(robots, state, after, mode)
        if not stale(state).any():
            break
    assert not stale(state).any(), f"still held after {bound} rounds"
    assert settle(eng, robots, state, after, mode, P.dwell + shape.diameter + 4) >= 0
    assert int(state.heading[0]) in expected_directions(after.direction, after.confidence, shape.neighbours)
    # The paper's rule keeps the peak for good.
    robots, eng, paper = agree_then(shape, before, mode, "paper")
    for _ in range(3 * bound):
        eng.step(robots, paper, after, mode)
    assert paper.confidence.min() > after.confidence.max()


@pytest.mark.parametrize("name", SHAPES)
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_the_robot_re_decides_when_the_light_jumps_to_the_other_side(name, mode):
    shape = resolve_shape(name)
    lo, hi = shape.positions.min(axis=0), shape.positions.max(axis=0)
    east, west = sense(shape, Light(hi[0] + 0.6, lo[1])), sense(shape, Light(lo[0] - 8, hi[1]))
    assert west.confidence.max() < east.confidence.max()  # the new peak is lower than the old
    robots, eng, state = agree_then(shape, east, mode)
    bound = shape.eccentricities[int(state.src[0])] + K + 1 + shape.diameter + P.hold
    first = settle(eng, robots, state, west, mode, bound + 2 * K)
    assert 0 <= first <= bound
    assert int(state.heading[0]) in expected_directions(west.direction, west.confidence, shape.neighbours)


def stuck_robot():
    """A 5×5 square; module 12 (the centre) stuck at 1.0 toward the east."""
    shape = resolve_shape("square-5")
    return shape, 12


def with_stuck(reading: Reading, f: int, direction: int = 1) -> Reading:
    d, c = reading.direction.copy(), reading.confidence.copy()
    d[f], c[f] = direction, 1.0
    return Reading.of(d, c)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_stuck_sensor_that_was_an_outlier_never_wins_later(mode):
    shape, f = stuck_robot()
    c = shape.positions[f]
    far = with_stuck(sense(shape, Light(c[0], c[1] - 9)), f)  # the light far to the south
    near = with_stuck(sense(shape, Light(c[0] + 0.5, c[1] - 1.5)), f)  # … now at the corner below module 12
    nbrs = shape.neighbours[f][shape.neighbours[f] >= 0]
    assert far.confidence[nbrs].max() < 1 - P.outlier_margin  # an outlier at first
    assert near.confidence[nbrs].max() >= 1 - P.outlier_margin  # not one by rule 1 any more
    for kind in ("adaptive", "paper"):
        robots, eng, state = agree_then(shape, far, mode, kind)
        held_f = []
        for _ in range(3 * shape.diameter + 2 * K):
            eng.step(robots, state, near, mode)
            held_f.append((state.src == f).any() if kind == "adaptive" else (state.confidence == 1.0).any())
        if kind == "adaptive":
            assert not any(held_f)
            honest = near.confidence.copy()
            honest[f] = -1
            assert state.confidence.max() == honest.max()
        else:
            assert held_f[-1], "the paper's rule lets the stuck sensor win once honest readings come close"


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_stuck_sensor_trusted_at_first_is_dropped_once_it_is_an_outlier(mode):
    shape, f = stuck_robot()
    c = shape.positions[f]
    near = with_stuck(sense(shape, Light(c[0] + 0.5, c[1] - 1.5)), f)  # 1.0 beside honest 0.95: trusted
    far = with_stuck(sense(shape, Light(c[0], c[1] - 9)), f)  # walking east took it away from the light
    assert expected_directions(near.direction, near.confidence, shape.neighbours) == {1}  # the paper's answer too
    robots, eng, state = agree_then(shape, near, mode)
    assert (state.src == f).all() and int(state.direction[0]) == 1
    first = settle(eng, robots, state, far, mode, shape.diameter + K + 10)
    assert first >= 0 and not (state.src == f).any() and state.suspect[f]
    assert int(state.heading[0]) in expected_directions(far.direction, far.confidence, shape.neighbours)
    for _ in range(3 * shape.diameter + 2 * K):  # back near the light: still never again
        eng.step(robots, state, near, mode)
        assert not (state.src == f).any()


def restarted(direction, confidence, m: int):
    """The state of a fresh process for module ``m`` reading (direction[m], confidence[m])."""
    r = Reading(direction[m:m + 1], confidence[m:m + 1])
    return initial_adaptive_state(r, [m], P, np.random.default_rng(m))


def without(shape, gone: int) -> np.ndarray:
    """The neighbour table once module ``gone`` has left (it hears and is heard by nobody)."""
    nb = shape.neighbours.copy()
    nb[nb == gone] = -1
    nb[gone] = -1
    return nb


def components(nb: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Component label of each kept module (−1 for the others)."""
    label = np.full(len(nb), -1)
    for s0 in np.flatnonzero(keep):
        if label[s0] < 0:
            label[s0], todo = s0, [s0]
            while todo:
                i = todo.pop()
                for j in nb[i]:
                    if j >= 0 and keep[j] and label[j] < 0:
                        label[j] = s0
                        todo.append(j)
    return label


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_the_winner_leaves_and_the_rest_let_it_go(mode):
    shape = resolve_shape("random-40:3")
    reading = sense(shape, Light(*shape.positions[7]))
    robots, eng, state = agree_then(shape, reading, mode)
    w = int(state.src[0])
    nb = without(shape, w)
    keep = np.arange(shape.n) != w
    bound = shape.eccentricities[w] + K + 1
    for t in range(1, bound + 1):
        eng.step(robots, state, reading, mode, neighbours=nb)
        if not (state.src[keep] == w).any():
            break
    assert not (state.src[keep] == w).any()
    for _ in range(shape.diameter + 4):
        eng.step(robots, state, reading, mode, neighbours=nb)
    label = components(nb, keep)
    for part in set(label[keep]):
        members = label == part
        assert np.all(state.confidence[members] == reading.confidence[members].max())


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_module_that_joins_with_a_better_reading_is_followed(mode):
    shape = resolve_shape("random-40:3")
    reading = sense(shape, Light(*(shape.positions[7] + [0, 6])))
    peak = int(np.argmax(reading.confidence))
    j = int(shape.neighbours[peak][shape.neighbours[peak] >= 0][0])
    robots, eng = Fleet.of([shape]), Engine("adaptive", P, 3)
    state = eng.init(reading)
    away = without(shape, j)
    settle(eng, robots, state, reading, mode, 2 * shape.diameter + 10, neighbours=away)
    # Module j joins beside the peak, reading a bit more than anyone, toward the west.
    d, c = reading.direction.copy(), reading.confidence.copy()
    d[j], c[j] = 2, round(c.max() + 0.05, 2)
    joined = Reading.of(d, c)
    state.put(np.array([j]), restarted(d, c, j))
    first = settle(eng, robots, state, joined, mode, 2 * shape.diameter + 2 * K)
    assert first >= 0 and int(state.heading[0]) == 2 and (state.src == j).all()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_restarted_module_is_heard_again(mode):
    shape = resolve_shape("random-30:1")
    reading = sense(shape, Light(*shape.positions[4]))
    robots, eng, state = agree_then(shape, reading, mode)
    w = int(state.src[0])
    for _ in range(20):
        eng.step(robots, state, reading, mode)
    # The winner restarts (count back to 0) and now reads more, toward the south.
    d, c = reading.direction.copy(), reading.confidence.copy()
    d[w], c[w] = 4, min(1.0, c[w] + 0.05)
    now = Reading.of(d, c)
    state.put(np.array([w]), restarted(d, c, w))
    first = settle(eng, robots, state, now, mode, shape.diameter + 2 * K + 10)
    assert first >= 0 and int(state.heading[0]) == 4 and (state.src == w).all()
    assert state.seq[w] > 20  # it counted on from above its old stamps


def walk(shape, light: Light, params, mode, rounds, speed=0.02, seed=0):
    """Walking without physics: each round the robot moves by speed × the mean of its
    modules' heading vectors; returns the headings, round by round."""
    robots, eng = Fleet.of([shape]), Engine("adaptive", params, seed)
    pos, offset = shape.positions.astype(float), np.zeros(2)
    reading = lambda: sense(shape, Light(light.x - offset[0], light.y - offset[1]))  # noqa: E731
    state = eng.init(reading())
    out = []
    for _ in range(rounds):
        eng.step(robots, state, reading(), mode)
        out.append(state.heading.copy())
        offset += speed * FACE_VECTORS[state.heading].mean(axis=0)
    return np.array(out), np.linalg.norm(pos.mean(axis=0) + offset - [light.x, light.y])


def test_walking_to_a_light_it_arrives_and_settles():
    shape = resolve_shape("random-40:0")
    light = Light(*(shape.positions.mean(axis=0) + [10.0, 5.0]))
    rounds = 1400
    changes = {}
    for band in (0.0, P.band):
        hist, dist = walk(shape, light, AdaptiveParams(band=band), "sync", rounds)
        late = hist[rounds // 2:]
        changes[band] = (late[1:] != late[:-1]).sum(axis=0).mean() * 100 / len(late)
        assert dist < 4  # it got there and stayed near
    # Without hysteresis the brightest face of the module over the light spins and the robot
    # re-decides every few rounds; with it, a few times per hundred rounds.
    assert changes[P.band] < 4 and changes[P.band] < changes[0.0] / 3
