"""Direction consensus (§IV-B): adoption, tie-breaking, both outlier rules, invariants."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from orchestrator.conformance import expected_directions
from module_node.core import (
    DirectionParams, NeighbourOffers, Reading, direction_update, initial_direction_state,
)
from module_node.sensing import Light, sense_grid
from module_node.shapes import random_shape, resolve_shape
from orchestrator.engines.batch import Fleet, agreement, direction_steps, run_direction

P = DirectionParams()


def offers(*rows, slots=4):
    """NeighbourOffers for one module from (id, direction, confidence, sensed[, seq, tie])."""
    o = NeighbourOffers.empty(1, slots)
    for k, row in enumerate(rows):
        nid, d, c, s, *rest = row
        seq = rest[0] if rest else 0
        tie = rest[1] if len(rest) > 1 else 0.0
        o.present[0, k], o.id[0, k], o.direction[0, k] = True, nid, d
        o.confidence[0, k], o.sensed[0, k], o.seq[0, k], o.tie[0, k] = c, s, seq, tie
    return o


def step(state, reading, offer, rng=None):
    return direction_update(state, reading, offer, P, rng or np.random.default_rng(0))


def test_adopts_highest_of_self_and_neighbours():
    r = Reading.of(1, 0.5)
    s = step(initial_direction_state(r), r, offers((1, 3, 0.7, 0.6), (2, 4, 0.6, 0.55)))
    assert (s.direction[0], s.confidence[0]) == (3, 0.7)
    assert not s.from_sensor[0]


def test_keeps_own_when_best():
    r = Reading.of(2, 0.8)
    s = step(initial_direction_state(r), r, offers((1, 3, 0.7, 0.7)))
    assert (s.direction[0], s.confidence[0]) == (2, 0.8) and s.from_sensor[0]


def test_far_travelled_value_is_not_delayed():
    """A best value far above my reading is normal when the neighbour's *reading* is close."""
    r = Reading.of(1, 0.2)
    s = step(initial_direction_state(r), r, offers((1, 3, 0.95, 0.3)))
    assert (s.direction[0], s.confidence[0]) == (3, 0.95)


def test_rule1_own_outlier_is_discarded():
    r = Reading.of(4, 1.0)  # neighbours read 0.3 and 0.35: 1.0 is a fault
    s0 = initial_direction_state(r)
    s = step(s0, r, offers((1, 1, 0.3, 0.3), (2, 3, 0.35, 0.35)))
    assert (s.direction[0], s.confidence[0]) == (3, 0.35)
    # And it never comes back while the reading stays an outlier.
    s = step(s, r, offers((1, 1, 0.3, 0.3), (2, 3, 0.35, 0.35)))
    assert (s.direction[0], s.confidence[0]) == (3, 0.35)


def test_rule2_single_high_neighbour_waits_one_update():
    r = Reading.of(1, 0.3)
    s = initial_direction_state(r)
    high = (7, 4, 1.0, 1.0, 0)  # neighbour 7 reads 1.0 next to my 0.3 and 0.35
    s = step(s, r, offers(high, (8, 2, 0.35, 0.35)))
    assert (s.direction[0], s.confidence[0]) == (2, 0.35), "adopted a suspect value at once"
    # The same message again (no update of the neighbour in between): still waiting.
    s = step(s, r, offers(high, (8, 2, 0.35, 0.35)))
    assert s.confidence[0] == 0.35
    # The neighbour updated and still offers it: it persisted, adopt.
    s = step(s, r, offers((7, 4, 1.0, 1.0, 1), (8, 2, 0.35, 0.35)))
    assert (s.direction[0], s.confidence[0]) == (4, 1.0)


def test_rule2_value_that_is_withdrawn_is_never_adopted():
    r = Reading.of(1, 0.3)
    s = initial_direction_state(r)
    s = step(s, r, offers((7, 4, 1.0, 1.0, 0), (8, 2, 0.35, 0.35)))
    # The neighbour discarded its outlier at its first update and offers my side's value.
    s = step(s, r, offers((7, 2, 0.35, 1.0, 1), (8, 2, 0.35, 0.35)))
    assert s.confidence[0] == 0.35 and s.direction[0] == 2


def test_two_high_neighbours_are_no_outlier():
    """'Exactly one' much-higher neighbour triggers the wait; two agreeing ones do not."""
    r = Reading.of(1, 0.1)
    s = step(initial_direction_state(r), r, offers((1, 3, 0.9, 0.9), (2, 3, 0.85, 0.85)))
    assert (s.direction[0], s.confidence[0]) == (3, 0.9)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.1, 1.5])
def test_invalid_reading_is_no_reading(bad):
    r = Reading.of(1, bad)
    s0 = initial_direction_state(r)
    assert s0.direction[0] == 0 and not s0.from_sensor[0]
    s = step(s0, r, offers((1, 2, 0.4, 0.4)))
    assert (s.direction[0], s.confidence[0]) == (2, 0.4)
    alone = step(s0, r, NeighbourOffers.empty(1))
    assert alone.direction[0] == 0


def test_tie_with_other_direction_perturbs_own_tie_only():
    r = Reading.of(1, 0.6)
    s = step(initial_direction_state(r), r, offers((1, 3, 0.6, 0.6)), np.random.default_rng(3))
    assert s.confidence[0] == 0.6  # the confidence stays on the grid
    assert s.direction[0] in (1, 3)
    # Same direction tie: nothing to break.
    s2 = step(initial_direction_state(r), r, offers((1, 1, 0.6, 0.6)))
    assert s2.tie[0] == 0.0


def test_tie_break_is_fair():
    """Two modules with equal confidence and different directions: each wins about half."""
    shape = resolve_shape("pair-along")
    wins = 0
    trials = 400
    fleet = Fleet.of([shape] * trials)
    reading = Reading.of(np.tile([1, 3], trials), np.full(2 * trials, 0.5))
    res = run_direction(fleet, reading, "sync", P, np.random.default_rng(11), 50)
    assert res.agreed.all()
    wins = int((res.state.direction[fleet.starts] == 1).sum())
    # Binomial(400, 0.5): 5 standard deviations either side.
    assert abs(wins - trials / 2) < 5 * math.sqrt(trials) / 2


def test_sync_agreement_takes_the_winners_eccentricity():
    """No per-hop delay: on a line with a smooth field, a value crosses one hop per round."""
    n = 10
    shape = resolve_shape(f"line-{n}")
    conf = np.round(0.9 - 0.05 * np.arange(n), 2)
    direction = np.array([3] + [1] * (n - 1))
    res = run_direction(Fleet.of([shape]), Reading.of(direction, conf), "sync", P,
                        np.random.default_rng(0), 100)
    assert res.agreed[0] and res.state.direction[0] == 3
    assert res.iterations[0] == n - 1


def test_rng_draws_do_not_depend_on_data():
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    r1, r2 = Reading.of([1, 2], [0.5, 0.5]), Reading.of([3, 3], [0.1, 0.9])
    direction_update(initial_direction_state(r1), r1, NeighbourOffers.empty(2), P, a)
    direction_update(initial_direction_state(r2), r2, NeighbourOffers.empty(2), P, b)
    assert a.random() == b.random()


def test_take_copies_even_a_slice():
    r = Reading.of([1, 2, 3], [0.2, 0.5, 0.8])
    s = initial_direction_state(r)
    for idx in (slice(None), np.arange(3)):
        sub = s.take(idx)
        assert not any(np.shares_memory(getattr(sub, f), getattr(s, f)) for f in vars(s))


def test_direction_steps_yields_snapshots():
    """Two successive yields are different states whose arrays do not alias, so a caller
    can keep a history of them."""
    shape = resolve_shape("line-4")
    reading = Reading.of([1, 1, 1, 3], [0.6, 0.7, 0.8, 0.9])
    steps = direction_steps(Fleet.of([shape]), reading, "sync", P, np.random.default_rng(0))
    a, b = next(steps), next(steps)
    assert a is not b
    assert not any(np.shares_memory(getattr(a, f), getattr(b, f)) for f in vars(a))
    assert a.direction.tolist() == [1, 1, 1, 3] and b.direction.tolist() == [1, 1, 3, 3]


# --- properties over random robots in a smooth light field with isolated outliers -----------

@st.composite
def scenario(draw):
    n = draw(st.integers(2, 45))
    shape = random_shape(n, np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
    lo, hi = shape.positions.min(axis=0) - 3, shape.positions.max(axis=0) + 3
    light = Light(draw(st.floats(lo[0], hi[0])), draw(st.floats(lo[1], hi[1])))
    d, c = sense_grid(light, shape.positions)
    c = c.astype(float)
    # Outliers: stuck at 1.0 where every neighbour reads below 1 − margin, no two within
    # distance 2 of each other (a neighbour never sees two suspects).
    k = draw(st.integers(0, 3))
    nb = shape.neighbours
    taken = []
    for cand in draw(st.permutations(range(n)))[: 3 * k]:
        if len(taken) == k:
            break
        nbs = nb[cand][nb[cand] >= 0]
        if nbs.size == 0 or c[nbs].max() >= 1.0 - P.outlier_margin:
            continue
        if any(shape.distances(cand)[t] <= 2 for t in taken):
            continue
        taken.append(int(cand))
    for t in taken:
        c[t] = 1.0
        d[t] = draw(st.integers(1, 4))
    return shape, d, c, taken, draw(st.sampled_from(["sync", "async"])), draw(st.integers(0, 2**32 - 1))


def test_property_tests_have_no_deadline():
    """An example here is a whole consensus run: its time says how busy the machine is, not
    whether the code is right (tests/conftest.py)."""
    assert settings().deadline is None


@settings(max_examples=120)
@given(scenario())
def test_confidence_never_exceeds_largest_non_outlier(sc):
    shape, d, c, outliers, mode, seed = sc
    non_outlier = np.ones(shape.n, bool)
    non_outlier[outliers] = False
    bound = c[non_outlier].max()
    fleet = Fleet.of([shape])
    steps = direction_steps(fleet, Reading.of(d, c), mode, P, np.random.default_rng(seed))
    next(steps)  # the initial state holds each module's own reading, outliers included
    for _ in range(shape.diameter + 6):
        state = next(steps)
        assert state.confidence.max() <= bound, f"a module holds {state.confidence.max()} > {bound}"


@settings(max_examples=120)
@given(scenario())
def test_agrees_on_the_highest_non_outlier(sc):
    shape, d, c, outliers, mode, seed = sc
    res = run_direction(Fleet.of([shape]), Reading.of(d, c), mode, P,
                        np.random.default_rng(seed), 4 * shape.n + 20)
    assert res.agreed[0]
    assert int(res.state.direction[0]) in expected_directions(d, c, shape.neighbours, P.outlier_margin)
    # Agreement is final (each yielded state is a snapshot, so this sees every iteration).
    it = int(res.iterations[0])
    steps = direction_steps(Fleet.of([shape]), Reading.of(d, c), mode, P, np.random.default_rng(seed))
    states = [next(steps) for _ in range(it + 6)]
    fl = Fleet.of([shape])
    apart = [k for k, s in enumerate(states) if k >= it and not agreement(fl, s.direction)[0]]
    assert not apart, f"agreed at iteration {it}, apart again at {apart}"


def test_same_seed_same_result():
    shape = resolve_shape("random-40:2")
    d, c = sense_grid(Light(3, -2), shape.positions)
    runs = [run_direction(Fleet.of([shape]), Reading.of(d, c), "async", P,
                          np.random.default_rng(9), 200) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].state.direction, runs[1].state.direction)
    np.testing.assert_array_equal(runs[0].state.tie, runs[1].state.tie)
    assert runs[0].iterations[0] == runs[1].iterations[0]


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("rule", ["paper", "adaptive"])
def test_every_module_ends_on_the_winners_bearing(mode, rule):
    """The bearing travels with the value: once the winner's value has reached every
    module, each holds the bearing of the module whose reading won, never a stuck sensor's."""
    from module_node.core.rules import RULES
    from module_node.faults import SensorFault
    from module_node.rounds import faulty_reading
    from module_node.sensing import bearing, face_readings, grid_faces, perceive

    shape = resolve_shape("square-5")
    light = Light(7.3, 2.9)
    raw = face_readings(light, *grid_faces(shape.positions))
    d, c = perceive(raw)
    b = bearing(raw)
    stuck = SensorFault(12, "stuck", 1.0, 2)
    d[12], c[12], b[12] = faulty_reading(int(d[12]), float(c[12]), stuck, 0, 12, 0, float(b[12]))
    reading = Reading.of(d, c, b)
    from orchestrator.engines.batch import direction_rounds

    run = direction_rounds(Fleet.of([shape]), reading, mode, P, np.random.default_rng(3), RULES[rule])
    for _ in range(3 * shape.diameter):  # the value, not only its face, has reached everyone
        run.iterate()
    held = run.state.bearing
    honest = np.flatnonzero(np.arange(shape.n) != 12)
    best = honest[c[honest] == c[honest].max()]
    assert np.isfinite(held).all() and np.unique(held).size == 1
    assert held[0] in b[best] and held[0] != b[12]
