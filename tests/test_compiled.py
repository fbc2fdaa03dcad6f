"""A rule run compiled (numba, a batch) gives the bits it gives run as plain Python (a
module alone): module_node.core.compiled."""
from __future__ import annotations

import contextlib

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from module_node.core import compiled
from module_node.core.direction import (
    DirectionParams, DirectionState, NeighbourOffers, Reading, direction_update, direction_update_rows, field_dtypes,
    in_dtypes,
)
from module_node.core.draws import Draws, gauss_of, row_key

B = 96  # at least compiled.COMPILE_FROM: the whole batch runs compiled
assert B >= compiled.COMPILE_FROM


@contextlib.contextmanager
def plain():
    """Every batch as plain Python."""
    was = compiled.COMPILE_FROM
    compiled.COMPILE_FROM = 10**9
    try:
        yield
    finally:
        compiled.COMPILE_FROM = was


def batch(seed: int):
    """Modules with much to decide: confidences on a coarse grid (ties), equal tie values,
    missing and NaN readings, stuck-high neighbours, pending offers, free faces."""
    rng = np.random.default_rng(seed)
    grid = lambda *shape: rng.integers(0, 5, shape) / 4.0  # noqa: E731
    present = rng.random((B, 4)) < 0.8
    sensed = np.where(rng.random((B, 4)) < 0.1, np.nan, grid(B, 4))
    sensed[rng.random((B, 4)) < 0.1] = 1.0
    offers = NeighbourOffers(
        present, np.where(present, rng.integers(0, 8, (B, 4)), -1), rng.integers(0, 5, (B, 4)), grid(B, 4),
        np.where(rng.random((B, 4)) < 0.5, 0.0, rng.normal(0, 1e-3, (B, 4))), sensed,
        rng.integers(0, 4, (B, 4)), np.where(rng.random((B, 4)) < 0.5, np.nan, grid(B, 4)))
    conf = np.where(rng.random(B) < 0.1, np.nan, grid(B))
    reading = Reading.of(rng.integers(0, 5, B), conf, np.where(rng.random(B) < 0.5, np.nan, grid(B)))
    pend = rng.random(B) < 0.3
    s = rng.integers(0, 4, B)
    state = DirectionState(
        direction=rng.integers(0, 5, B), confidence=grid(B), tie=np.where(rng.random(B) < 0.5, 0.0, 1e-3),
        from_sensor=rng.random(B) < 0.5, seq=rng.integers(0, 9, B),
        pending_id=np.where(pend, offers.id[np.arange(B), s], -1), pending_seq=rng.integers(0, 4, B),
        pending_direction=np.where(pend, offers.direction[np.arange(B), s], 0),
        pending_confidence=np.where(pend, offers.confidence[np.arange(B), s], 0.0),
        pending_tie=np.where(pend, offers.tie[np.arange(B), s], 0.0), bearing=grid(B))
    return state, reading, offers


def rows(x, i):
    return type(x)(*(getattr(x, f)[i:i + 1] for f in x.__dataclass_fields__))


def assert_same(a, b):
    for f in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31))
def test_the_paper_rule_compiled_on_a_batch_is_each_module_alone(seed):
    state, reading, offers = batch(seed)
    ids, rounds = np.arange(B), np.full(B, 5)
    draws = Draws(seed, 1, ids, rounds)
    whole = direction_update(state, reading, offers, DirectionParams(), draws)
    assert draws.drawn.any()  # ties were drawn
    for i in range(B):
        one = Draws(seed, 1, ids[i:i + 1], rounds[i:i + 1])
        alone = direction_update(rows(state, i), rows(reading, i), rows(offers, i), DirectionParams(), one)
        assert_same(rows(whole, i), alone)
        assert one.drawn[0] == draws.drawn[i]


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31))
def test_the_paper_rule_with_a_generator_is_the_same_compiled_or_not(seed):
    """A Generator's draws depend on the batch, so here the same batch runs both ways."""
    state, reading, offers = batch(seed)
    got = direction_update(state, reading, offers, DirectionParams(), np.random.default_rng(seed))
    with plain():
        want = direction_update(state, reading, offers, DirectionParams(), np.random.default_rng(seed))
    assert_same(got, want)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31))
def test_the_paper_rule_in_place_on_some_rows_is_their_own_update(seed):
    """The batch engine's form: rows (in any order) of a state that holds every module are
    updated in place, as each alone would be; the others are left as they are, and
    ``moved`` says whose state changed beyond its count."""
    state, reading, offers = batch(seed)
    some = np.random.default_rng(seed).permutation(B)[:compiled.COMPILE_FROM + 6]
    sub = lambda x: type(x)(*(getattr(x, f)[some] for f in x.__dataclass_fields__))  # noqa: E731
    full = in_dtypes(state, field_dtypes(state))
    draws = Draws(seed, 1, some, np.full(some.size, 5))
    moved = direction_update_rows(full, some, sub(reading), sub(offers), DirectionParams(), draws)
    want = direction_update(sub(state), sub(reading), sub(offers), DirectionParams(),
                            Draws(seed, 1, some, np.full(some.size, 5)))
    assert_same(sub(full), want)
    rest = np.setdiff1d(np.arange(B), some)
    assert_same(type(state)(*(getattr(full, f)[rest] for f in state.__dataclass_fields__)),
                type(state)(*(getattr(state, f)[rest] for f in state.__dataclass_fields__)))
    np.testing.assert_array_equal(moved, ~sub(state).unchanged(want))
    assert moved.any()


def _normals(keys, out):
    for i in range(keys.shape[0]):
        out[i] = gauss_of(keys[i], 0.0, 1.0)


def test_a_normal_drawn_compiled_is_the_plain_one_to_the_bit():
    """The C library's log and cos, both ways (numpy's vectorised log differs from it in
    the last bit of about one value in three hundred)."""
    with np.errstate(over="ignore"):
        keys = row_key(*Draws(3, 1, np.arange(100_000), 0).claim(1)[:4])
    got, want = np.empty(keys.size), np.empty(keys.size)
    compiled.compiled(_normals)(keys, got)
    with np.errstate(over="ignore"):
        _normals(keys, want)
    np.testing.assert_array_equal(got, want)


def test_a_compiled_rule_is_cached_under_what_it_calls_and_reads(monkeypatch):
    """numba checks a cache entry against its function's own file only: the entry's name
    follows the helpers' code and the constants read too, so a change to them compiles anew."""
    from module_node.core import adaptive, direction

    paper, adapt = compiled.fingerprint(direction._paper_rows), compiled.fingerprint(adaptive._adaptive_rows)

    def other(ok, conf, tie, top):
        top[:] = ok

    with monkeypatch.context() as m:
        m.setattr(direction.best_of, "__code__", other.__code__)  # a helper another file calls
        assert compiled.fingerprint(direction._paper_rows) != paper
        assert compiled.fingerprint(adaptive._adaptive_rows) != adapt
    with monkeypatch.context() as m:
        m.setattr(adaptive, "GRID_EPS", 1e-8)
        assert compiled.fingerprint(adaptive._adaptive_rows) != adapt
    assert compiled.fingerprint(direction._paper_rows) == paper
