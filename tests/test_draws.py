"""Keyed draws (module_node/core/draws.py): a value is a function of who draws it, for
what and when, never of how many draw at once or in which order."""
import numpy as np
from hypothesis import given, settings, strategies as st

from module_node.core import compiled
from module_node.core.direction import pick_of
from module_node.core.draws import Draws, gauss_of, key_of, lost, row_key, uniforms

seeds = st.integers(0, 2**63 - 1)


@settings(max_examples=50)
@given(seeds, st.integers(1, 5), st.lists(st.integers(0, 10**6), min_size=1, max_size=30, unique=True),
       st.integers(0, 10**6), st.data())
def test_a_module_draws_alike_alone_or_in_any_batch(seed, stream, ids, round_, data):
    ids = np.array(ids)
    order = np.array(data.draw(st.permutations(range(len(ids)))))
    many = Draws(seed, stream, ids, round_)
    shuffled = Draws(seed, stream, ids[order], round_)
    a_n, a_r = many.normal(0, 1, size=len(ids)), many.random((len(ids), 6))
    b_n, b_r = shuffled.normal(0, 1, size=len(ids)), shuffled.random((len(ids), 6))
    np.testing.assert_array_equal(a_n[order], b_n)
    np.testing.assert_array_equal(a_r[order], b_r)
    k = int(data.draw(st.integers(0, len(ids) - 1)))
    one = Draws(seed, stream, [ids[k]], round_)
    assert one.normal(0, 1, size=1)[0] == a_n[k] and (one.random((1, 6))[0] == a_r[k]).all()


def test_rows_of_a_draw_are_those_rows_of_the_whole_draw():
    d1, d2 = Draws(3, 1, np.arange(50), 9), Draws(3, 1, np.arange(50), 9)
    rows = np.array([2, 7, 40])
    np.testing.assert_array_equal(d1.normal(0, 2, size=50)[rows], d2.normal(0, 2, size=50, rows=rows))
    np.testing.assert_array_equal(d1.random((50, 4))[rows], d2.random((50, 4), rows=rows))


def test_calls_rounds_streams_and_seeds_are_keyed_apart():
    base = Draws(1, 1, [5], 3).random((1, 8))
    d = Draws(1, 1, [5], 3)
    d.random((1, 8))
    assert not (d.random((1, 8)) == base).any()  # the second call
    for other in (Draws(1, 1, [5], 4), Draws(1, 2, [5], 3), Draws(2, 1, [5], 3), Draws(1, 1, [6], 3)):
        assert not (other.random((1, 8)) == base).any()


def test_uniform_and_normal_have_their_moments():
    d = Draws(0, 1, np.arange(200_000), 0)
    u, z = d.random(200_000), d.normal(size=200_000)
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.var() - 1 / 12) < 0.002 and u.min() >= 0 and u.max() < 1
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01


def test_a_normal_of_some_rows_matches_a_full_draw_there():
    rows = np.flatnonzero(np.random.default_rng(0).random(300) < 0.4)
    lazy = Draws(7, 1, np.arange(300), 2)
    z = lazy.normal(0.0, 1.0, size=300, rows=rows)
    np.testing.assert_array_equal(z, Draws(7, 1, np.arange(300), 2).normal(size=300)[rows])
    np.testing.assert_array_equal(np.flatnonzero(lazy.drawn), rows)


def test_a_value_keyed_one_at_a_time_is_the_vectorised_draw():
    """What a compiled rule draws value by value (key_of, uniforms, gauss_of) is what
    Draws draws for the same row, call and index; the normal to within numpy's log."""
    d = Draws(11, 1, np.arange(50), 3)
    u = d.random((50, 6))
    z = d.normal(0.0, 2.0, size=50)
    seed, stream, ids, rounds, first = Draws(11, 1, np.arange(50), 3).claim(2)
    with np.errstate(over="ignore"):
        row = row_key(seed, stream, ids, rounds)
        one = np.array([[uniforms(key_of(row[b], np.uint64(first), np.uint64(i))) for i in range(6)] for b in range(50)])
        g = np.array([gauss_of(key_of(row[b], np.uint64(first + 1), np.uint64(0)), 0.0, 2.0) for b in range(50)])
    np.testing.assert_array_equal(one, u)
    np.testing.assert_allclose(g, z, rtol=1e-14)


def _picks(top, row, out):
    ranks = np.arange(top.shape[1])
    for b in range(top.shape[0]):
        out[b] = pick_of(top[b], ranks, True, row[b], np.uint64(0), np.zeros((0, 0)), b)


def test_pick_is_uniform_among_ties_and_keyed_by_rank():
    top = np.zeros((60_000, 6), bool)
    top[:, [1, 3, 4]] = True
    row = Draws(1, 1, np.arange(60_000), 0)._row
    out = np.zeros(60_000, np.int64)
    compiled.compiled(_picks)(top, row, out)
    counts = np.bincount(out, minlength=6)
    assert counts[[0, 2, 5]].sum() == 0 and (abs(counts[[1, 3, 4]] - 20_000) < 600).all()
    # entry i takes the ranks[i]-th key: the keys the vectorised draw gives that row
    keys = Draws(1, 1, np.arange(60_000), 0).random((60_000, 6))
    np.testing.assert_array_equal(out, np.argmax(np.where(top, keys, -1.0), axis=1))


def test_loss_has_its_rate_and_repeats_are_drawn_anew():
    got = lost(5, np.arange(100_000), 1, 3, 0.3)
    assert abs(got.mean() - 0.3) < 0.01
    again = lost(5, np.arange(100_000), 1, 3, 0.3, sending=1)
    assert 0.05 < (got & again).mean() < 0.13  # independent: about 0.09
    assert not lost(5, np.arange(10), 1, 3, 0.0).any()
