"""Alg. 1 (§IV-C): offsets, the update, ε and t_min, and the bounds on α."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from module_node.core import (
    AlphaError, accelerated_update, check_alpha, default_alpha, desired_offsets, phase_error, phase_update, t_min,
)
from module_node.shapes import random_shape, resolve_shape
from orchestrator.engines.batch import Fleet, run_phase


def test_desired_offsets_by_face():
    # Travel east: the east neighbour is in front (π), the west one behind (−π).
    np.testing.assert_allclose(desired_offsets(1)[0], [math.pi, -math.pi, 0, 0])
    np.testing.assert_allclose(desired_offsets(4)[0], [0, 0, -math.pi, math.pi])
    np.testing.assert_allclose(desired_offsets(0)[0], [0, 0, 0, 0])


def test_pair_along_reaches_pi_offset():
    shape = resolve_shape("pair-along")
    fleet = Fleet.of([shape])
    res = run_phase(fleet, np.array([0.3, 2.0]), np.array([1, 1]), np.full(2, 0.4), "sync",
                    np.random.default_rng(0), 500)
    # Module 1 is east of module 0, i.e. in front when travelling east: φ1 − φ0 → π.
    assert res.phase[1] - res.phase[0] == pytest.approx(math.pi, abs=0.05 * abs(2.0 - 0.3 - math.pi))


@given(alpha=st.one_of(st.floats(max_value=0.0), st.floats(min_value=0.25, max_value=1e9),
                       st.just(math.nan), st.just(math.inf)),
       degree=st.just(4))
def test_bad_alpha_is_refused(alpha, degree):
    with pytest.raises(AlphaError):
        check_alpha(alpha, degree)


@given(degree=st.integers(1, 4), frac=st.floats(0.001, 0.999))
def test_alpha_inside_bound_is_accepted(degree, frac):
    a = frac / degree
    assert check_alpha(a, degree) == a
    assert 0 < default_alpha(degree) < 1 / degree


def test_alpha_error_names_the_bound():
    with pytest.raises(AlphaError, match=r"1/4 = 0.25"):
        check_alpha(0.3, 4)


@st.composite
def robot(draw):
    n = draw(st.integers(1, 40))
    shape = random_shape(n, np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
    seed = draw(st.integers(0, 2**32 - 1))
    return shape, np.random.default_rng(seed)


@settings(max_examples=60)
@given(robot(), st.integers(1, 4), st.floats(0.05, 0.95))
def test_sync_update_conserves_phase_sum(r, d, frac):
    """Appendix: with φ*_ij = −φ*_ji and synchronous lossless updates, Σφ is conserved."""
    shape, rng = r
    nb = shape.neighbours
    present = nb >= 0
    alpha = frac / max(shape.max_degree, 1)
    offsets = desired_offsets(np.full(shape.n, d))
    phi = rng.uniform(-20, 20, shape.n)
    total = phi.sum()
    for _ in range(25):
        phi = phase_update(phi, phi[np.where(present, nb, 0)], offsets, present, alpha)
        assert phi.sum() == pytest.approx(total, abs=1e-8 * max(1.0, abs(total)) + 1e-8)


@settings(max_examples=40)
@given(robot(), st.integers(1, 4), st.sampled_from(["sync", "async"]))
def test_connected_graph_reaches_offsets(r, d, mode):
    """Theorem 1: on a connected graph, every φ_j − φ_i → φ*_ij."""
    shape, rng = r
    fleet = Fleet.of([shape])
    phase0 = rng.uniform(0, 2 * math.pi, shape.n)
    res = run_phase(fleet, phase0, np.full(shape.n, d),
                    np.full(shape.n, default_alpha(shape.max_degree)), mode, rng, 50_000)
    assert res.t_min[0] >= 0
    assert res.eps[0] < 0.05 * res.eps0[0] or res.eps0[0] == 0
    offsets = desired_offsets(np.full(shape.n, d))
    assert phase_error(res.phase, shape.neighbours, offsets) == pytest.approx(res.eps[0])


def test_t_min():
    assert t_min([10, 5, 1, 0.4, 0.1]) == 3
    assert t_min([0.0, 0.0]) == 0
    assert t_min([1.0, 0.9]) is None
    assert t_min([]) is None


def test_unwrapped_phases_escape_vortex_like_start():
    """A 5×5 grid started in a winding pattern still converges on unwrapped reals."""
    shape = resolve_shape("square-5")
    pos = shape.positions - shape.positions.mean(axis=0)
    winding = np.arctan2(pos[:, 1], pos[:, 0] + 1e-9)  # one full turn round the centre
    res = run_phase(Fleet.of([shape]), winding, np.full(shape.n, 1),
                    np.full(shape.n, default_alpha(shape.max_degree)), "sync",
                    np.random.default_rng(0), 20_000)
    assert res.t_min[0] >= 0


_angle = st.floats(-20.0, 20.0, allow_nan=False)


@settings(max_examples=200)
@given(st.lists(st.tuples(_angle, st.sampled_from([0.0, math.pi, -math.pi]), _angle, st.booleans()),
                min_size=4, max_size=4),
       _angle, _angle, st.permutations(range(4)))
def test_an_update_is_the_same_to_the_bit_whichever_faces_hold_the_neighbours(slots, phi, prev, perm):
    """A module turned a quarter turn holds the same neighbours on other faces: Alg. 1's
    step and the accelerated rule's must not depend on the order of its faces, not even in
    the last bit (in physics such a bit grows, by contact, to centimetres within a minute)."""
    nphi, off, step, present = (np.array([[s[k] for s in slots]]) for k in range(4))
    present = present.astype(bool)
    p = list(perm)
    assert phase_update([phi], nphi, off, present, 0.2)[0] == \
        phase_update([phi], nphi[:, p], off[:, p], present[:, p], 0.2)[0]
    lag = np.array([[0.5, -1.0, 2.5, 0.0]])
    one = accelerated_update([phi], nphi, off, present, 0.2, [prev], [6], neighbour_step=step, lag=lag,
                             step_clip=True)
    other = accelerated_update([phi], nphi[:, p], off[:, p], present[:, p], 0.2, [prev], [6],
                               neighbour_step=step[:, p], lag=lag[:, p], step_clip=True)
    assert one[0] == other[0]
