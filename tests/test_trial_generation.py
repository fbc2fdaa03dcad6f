"""Fig. 10's trials and the graph measures of their shapes, made the fast way, against the
plain way kept here: a call of rng.integers per cell, a dict for the neighbours, a BFS per
module for the eccentricities, sense_grid per robot. Same seed, same trials, to the bit."""
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from module_node.core import DirectionParams
from module_node.sensing import Light, sense_grid
from module_node.shapes import (
    FACE_STEPS, Shape, _Draws, _pcg64_agrees, cache_graphs, random_shape, random_shapes, resolve_shape,
)
from orchestrator.experiments import direction_scaling as ds

PARAMS = DirectionParams()


def plain_random_cells(n: int, rng: np.random.Generator) -> tuple:
    """random_shape's cells as the growth was first written."""
    cells = {(0, 0)}
    frontier = list(FACE_STEPS)
    listed = set(frontier)
    while len(cells) < n:
        k = int(rng.integers(len(frontier)))
        frontier[k], frontier[-1] = frontier[-1], frontier[k]
        pick = frontier.pop()
        cells.add(pick)
        for dr, dc in FACE_STEPS:
            q = (pick[0] + dr, pick[1] + dc)
            if q not in cells and q not in listed:
                listed.add(q)
                frontier.append(q)
    r0 = min(r for r, _ in cells)
    c0 = min(c for _, c in cells)
    return tuple(sorted((r - r0, c - c0) for r, c in cells))


def plain_neighbours(cells) -> np.ndarray:
    index = {rc: i for i, rc in enumerate(cells)}
    return np.array([[index.get((r + dr, c + dc), -1) for dr, dc in FACE_STEPS] for r, c in cells],
                    dtype=np.int64).reshape(-1, 4)


def plain_eccentricities(nb) -> list[int]:
    """The most hops from each module to one it reaches, by a BFS from each."""
    nb, out = np.asarray(nb).tolist(), []
    for source in range(len(nb)):
        dist, queue = {source: 0}, deque([source])
        while queue:
            i = queue.popleft()
            for j in nb[i]:
                if j >= 0 and j not in dist:
                    dist[j] = dist[i] + 1
                    queue.append(j)
        out.append(max(dist.values()))
    return out


def plain_trial(rng: np.random.Generator, params=PARAMS, sizes=ds.SIZES, outlier_share=ds.OUTLIER_SHARE):
    """make_trial as first written: (cells, light, direction, confidence, outlier, neighbours)."""
    n = int(rng.integers(sizes[0], sizes[1] + 1))
    cells = plain_random_cells(n, rng)
    positions = np.array([(c, -r) for r, c in cells], dtype=float).reshape(-1, 2)
    lo, hi = positions.min(axis=0) - 3, positions.max(axis=0) + 3
    light = Light(*rng.uniform(lo, hi))
    d, c = sense_grid(light, positions)
    nb = plain_neighbours(cells)
    outlier = None
    if rng.random() < outlier_share:
        nb_max = np.where(nb >= 0, c[np.where(nb >= 0, nb, 0)], -np.inf).max(axis=1)
        eligible = np.flatnonzero((nb >= 0).any(axis=1) & (nb_max < 1.0 - params.outlier_margin))
        if eligible.size:
            outlier = int(rng.choice(eligible))
            d[outlier] = int(rng.integers(1, 5))
            c[outlier] = 1.0
    return cells, light, d, c, outlier, nb


def assert_same_trial(trial: ds.Trial, plain) -> None:
    cells, light, d, c, outlier, nb = plain
    assert trial.shape.cells == cells and trial.shape.name == f"random-{len(cells)}"
    assert trial.light == light
    assert type(trial.light.x) is type(light.x) and type(trial.light.y) is type(light.y)
    assert trial.outlier == outlier
    for new, old in ((trial.direction, d), (trial.confidence, c), (trial.shape.neighbours, nb)):
        assert new.dtype == old.dtype and new.shape == old.shape
        np.testing.assert_array_equal(new, old)
    np.testing.assert_array_equal(trial.shape.positions, np.array([(x, -r) for r, x in cells], float))
    ecc = plain_eccentricities(nb)
    assert trial.shape.eccentricities.tolist() == ecc and trial.shape.diameter == max(ecc)


@pytest.mark.parametrize("seed, trials", [(0, 200), (1, 50), (2026, 50)])
def test_make_trials_makes_the_plain_trials(seed, trials):
    made = ds.make_trials(trials, seed, PARAMS)
    assert len(made) == trials
    for trial, child in zip(made, np.random.SeedSequence(seed).spawn(trials)):
        assert_same_trial(trial, plain_trial(np.random.default_rng(child)))
    assert any(t.outlier is not None for t in made) and any(t.outlier is None for t in made)


@pytest.mark.slow
def test_the_5000_trials_of_fig_10_are_the_plain_ones():
    made = ds.make_trials(5000, 0, PARAMS)
    for trial, child in zip(made, np.random.SeedSequence(0).spawn(5000)):
        assert_same_trial(trial, plain_trial(np.random.default_rng(child)))


@pytest.mark.parametrize("bits", [np.random.PCG64, np.random.MT19937, np.random.SFC64])
def test_make_trial_draws_as_the_plain_one_and_leaves_the_generator_alike(bits):
    for seed in range(20):
        new, old = np.random.Generator(bits(seed)), np.random.Generator(bits(seed))
        if seed % 2:  # a half of a 64-bit output kept for the next 32-bit word
            new.integers(9), old.integers(9)
        assert_same_trial(ds.make_trial(new, PARAMS, outlier_share=0.5), plain_trial(old, outlier_share=0.5))
        assert new.integers(2**40, size=4).tolist() == old.integers(2**40, size=4).tolist()
        if bits is np.random.PCG64:
            assert new.bit_generator.state == old.bit_generator.state


def test_make_trials_reports_progress_to_the_last_trial():
    seen = []
    ds.make_trials(250, 3, PARAMS, progress=lambda *a: seen.append(a))
    assert seen == [("generate", 100, 250), ("generate", 200, 250), ("generate", 250, 250)]
    assert ds.make_trials(0, 3, PARAMS) == []


def test_random_shapes_are_random_shape_in_turn():
    sizes = [1, 2, 5, 150, 37, 300]
    one = [np.random.default_rng(s) for s in range(len(sizes))]
    many = [np.random.default_rng(s) for s in range(len(sizes))]
    expected = [random_shape(n, rng) for n, rng in zip(sizes, one)]
    got = random_shapes(sizes, many, ["a", None, None, None, None, "b"])
    assert [s.name for s in got] == ["a", "random-2", "random-5", "random-150", "random-37", "b"]
    for a, b, rng_a, rng_b in zip(expected, got, one, many):
        assert a.cells == b.cells
        np.testing.assert_array_equal(a.neighbours, b.neighbours)
        np.testing.assert_array_equal(a.positions, b.positions)
        assert not (b.neighbours.flags.writeable or b.positions.flags.writeable)
        assert rng_a.bit_generator.state == rng_b.bit_generator.state
    with pytest.raises(ValueError):
        random_shapes([3, 0], [np.random.default_rng(0)] * 2)


@settings(max_examples=60)
@given(st.integers(1, 400), st.integers(0, 2**32 - 1), st.booleans())
def test_random_shape_is_the_plain_growth(n, seed, kept):
    new, old = np.random.default_rng(seed), np.random.default_rng(seed)
    if kept:
        new.integers(3), old.integers(3)
    shape = random_shape(n, new)
    assert shape.cells == plain_random_cells(n, old)
    assert new.bit_generator.state == old.bit_generator.state
    np.testing.assert_array_equal(shape.neighbours, plain_neighbours(shape.cells))
    plain = np.array([(c, -r) for r, c in shape.cells], dtype=float)
    np.testing.assert_array_equal(shape.positions, plain)
    np.testing.assert_array_equal(np.signbit(shape.positions), np.signbit(plain))  # no −0.0


@pytest.mark.parametrize("kept", [False, True])
@pytest.mark.parametrize("expected", [120, 200])
def test_draws_are_rng_integers(kept, expected):
    """Bounds that reject half their words (2³¹ + 1), the largest bound and small ones, as
    many draws as expected or fewer: the numbers and the generator after them."""
    bounds = np.random.default_rng(7).choice([2, 3, 4, 7, 150, 2**31 + 1, 2**32 - 1, 10**9], 120).tolist()
    calls, raw = np.random.default_rng(11), np.random.default_rng(11)
    if kept:
        calls.integers(5), raw.integers(5)
    draws, got = _Draws(raw, expected, checked=True), []  # the raw-output way, whatever the check says
    for k in bounds:
        m = draws.word() * k
        got.append((draws.reject(m, k) if m & 0xFFFFFFFF < k else m) >> 32)
    draws.done(len(bounds))
    assert got == [int(calls.integers(k)) for k in bounds]
    assert raw.bit_generator.state == calls.bit_generator.state


def test_the_draws_are_taken_from_the_raw_output_on_this_numpy():
    """Else random_shape calls rng.integers per cell: the same shapes, several times slower."""
    assert _pcg64_agrees()


def bfs_eccentricities(shape: Shape) -> list[int]:
    return [int(shape.distances(i).max()) for i in range(shape.n)]


@settings(max_examples=60)
@given(st.integers(1, 120), st.integers(0, 2**32 - 1))
def test_eccentricities_are_the_bfs_distances_on_random_shapes(n, seed):
    shape = random_shape(n, np.random.default_rng(seed))
    assert shape.eccentricities.tolist() == bfs_eccentricities(shape)
    assert shape.diameter == max(bfs_eccentricities(shape))


@pytest.mark.parametrize("spec", ["random-200:1", "random-400:2", "square-12", "line-130", "fig4"])
def test_eccentricities_of_shapes_of_many_words(spec):
    shape = resolve_shape(spec)
    assert shape.eccentricities.tolist() == plain_eccentricities(plain_neighbours(shape.cells))


cell_sets = st.lists(st.tuples(st.integers(-4, 8), st.integers(-3, 9)), min_size=1, max_size=70, unique=True)


@settings(max_examples=80)
@given(cell_sets)
def test_eccentricities_and_neighbours_of_any_cells_in_any_order(cells):
    """Cells in no order, off the origin, in several parts: a module's eccentricity is the
    most hops to a module of its own part."""
    shape = Shape("cells", tuple(cells))
    np.testing.assert_array_equal(shape.neighbours, plain_neighbours(cells))
    assert shape.eccentricities.tolist() == bfs_eccentricities(shape)


@settings(max_examples=25)
@given(st.lists(cell_sets, min_size=1, max_size=12), st.lists(st.integers(1, 160), max_size=6),
       st.integers(0, 2**32 - 1))
def test_cache_graphs_gives_what_each_shape_works_out(many_cells, sizes, seed):
    rng = np.random.default_rng(seed)
    shapes = [Shape("cells", tuple(c)) for c in many_cells] + [random_shape(n, rng) for n in sizes]
    shapes.insert(len(shapes) // 2, Shape("none", ()))
    fresh = [Shape(s.name, s.cells) for s in shapes]
    cache_graphs(fresh)
    for s, f in zip(shapes, fresh):
        assert {"neighbours", "eccentricities"} <= f.__dict__.keys()
        np.testing.assert_array_equal(f.neighbours, s.neighbours)
        assert f.neighbours.dtype == np.int64 and not f.neighbours.flags.writeable
        if s.n:
            np.testing.assert_array_equal(f.eccentricities, s.eccentricities)
