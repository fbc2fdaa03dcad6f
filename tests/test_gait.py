"""The gait of Eqs. 1-5 has the shapes of the paper's Fig. 3C."""
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from module_node.core import ACTUATORS, DIRECTIONS, actuation, gamma, opposite, setpoints

L = 0.05
THETA = np.linspace(0, 2 * math.pi, 721)


def column(d, link, end):
    return setpoints(THETA, 0.0, d, L)[:, ACTUATORS.index((link, end))]


def test_opposite_and_gamma():
    assert [opposite(d) for d in (1, 2, 3, 4)] == [2, 1, 4, 3]
    assert gamma(1) == gamma(2) == (3, 4)
    assert gamma(3) == gamma(4) == (1, 2)
    with pytest.raises(ValueError):
        gamma(0)


def test_f_rises_falls_and_rests():
    assert actuation(0.0, L) == 0.0
    assert actuation(math.pi / 2, L) == pytest.approx(L)
    assert actuation(math.pi, L) == pytest.approx(0.0)
    assert actuation(3 * math.pi / 2, L) == 0.0
    assert actuation(math.pi / 4, L) == pytest.approx(L / 2)
    # Wrapped: an unwrapped phase gives the same value.
    assert actuation(math.pi / 4 + 6 * math.pi, L) == pytest.approx(L / 2)


@pytest.mark.parametrize("d", DIRECTIONS)
def test_fig3c_shapes(d):
    back = opposite(d)
    for link in gamma(d):
        front_arm, back_arm = column(d, link, d), column(d, link, back)
        # Both peak at L, the front one at θ = π/2, the back one a quarter cycle later.
        assert front_arm.max() == pytest.approx(L)
        assert back_arm.max() == pytest.approx(L)
        assert THETA[np.argmax(front_arm)] == pytest.approx(math.pi / 2)
        assert THETA[np.argmax(back_arm)] == pytest.approx(math.pi)
        # π/2 apart: x_{i,d'}(θ) = x_{i,d}(θ − π/2).
        np.testing.assert_allclose(back_arm, setpoints(THETA - math.pi / 2, 0.0, d, L)[
            :, ACTUATORS.index((link, d))], atol=1e-12)
        # One quarter of the cycle all at rest.
        rest = (THETA > 3 * math.pi / 2) & (THETA < 2 * math.pi)
        assert np.all(front_arm[rest] == 0) and np.all(back_arm[rest] == 0)
        assert np.mean((front_arm == 0) & (back_arm == 0)) == pytest.approx(0.25, abs=0.01)
    # Links outside Γ(d) stay at 0.
    for link in set(DIRECTIONS) - set(gamma(d)):
        for end in gamma(link):
            assert np.all(column(d, link, end) == 0)


@given(theta=st.floats(-50, 50), phi=st.floats(-50, 50), d=st.sampled_from(DIRECTIONS))
def test_phase_shifts_theta(theta, phi, d):
    """Eqs. 4-5: the phase φ only shifts θ; setpoints stay within [0, L]."""
    a = setpoints(theta, phi, d, L)
    np.testing.assert_allclose(a, setpoints(theta + phi, 0.0, d, L), atol=1e-9)
    assert np.all(a >= 0) and np.all(a <= L + 1e-12)


def test_batch_matches_single():
    theta = np.linspace(0, 7, 9)
    phi = np.linspace(-3, 3, 9)
    d = np.array([1, 2, 3, 4, 1, 2, 3, 4, 1])
    batch = setpoints(theta, phi, d, L)
    for k in range(9):
        np.testing.assert_array_equal(batch[k], setpoints(theta[k], phi[k], d[k], L))
