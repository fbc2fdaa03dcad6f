"""The two-field gait toward a heading: the paper's gait on the axes, strokes within 0…L,
and the shares of the two gaits each scheme promises."""
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from module_node.core.compass import EAST, NORTH, SOUTH, WEST
from module_node.core.gait import (
    ACTUATORS, HEADING_SCHEMES, heading_amplitudes, heading_components, heading_setpoints, setpoints,
)

L = 0.06
THETA = np.linspace(-3 * math.pi, 9 * math.pi, 1201)
NS = [k for k, (i, _) in enumerate(ACTUATORS) if i in (NORTH, SOUTH)]
EW = [k for k, (i, _) in enumerate(ACTUATORS) if i in (EAST, WEST)]
phases = st.floats(-20.0, 20.0)
headings = st.floats(-10.0, 10.0)


@pytest.mark.parametrize("scheme", HEADING_SCHEMES)
@pytest.mark.parametrize("turns, d", [(0, EAST), (1, NORTH), (2, WEST), (3, SOUTH), (4, EAST), (-1, SOUTH)])
def test_on_an_axis_every_scheme_is_the_paper_gait(scheme, turns, d):
    """h = 0, 90, 180, 270° (and a turn further): exactly setpoints() for E, N, W, S, with
    the phase of the field that drives that direction's links."""
    phi_x, phi_y = 0.7, -2.3
    got = heading_setpoints(THETA, phi_x, phi_y, turns * math.pi / 2, L, scheme)
    want = setpoints(THETA, phi_x if d in (EAST, WEST) else phi_y, d, L)
    np.testing.assert_array_equal(got, want)


def test_an_unknown_scheme_is_refused():
    with pytest.raises(ValueError, match="scheme"):
        heading_setpoints(0.0, 0.0, 0.0, 0.3, L, "diagonal")


def test_it_broadcasts_over_time_and_modules():
    """θ (T, 1) against per-module phases and headings (N,): (T, N, 8), each module as if
    computed alone."""
    theta = THETA[:50, None]
    phi_x, phi_y = np.array([0.0, math.pi, 1.0]), np.array([0.5, 0.5, -1.0])
    h = np.array([0.3, 2.0, -1.2])
    for scheme in HEADING_SCHEMES:
        got = heading_setpoints(theta, phi_x, phi_y, h, L, scheme)
        assert got.shape == (50, 3, 8)
        for i in range(3):
            alone = heading_setpoints(THETA[:50], phi_x[i], phi_y[i], h[i], L, scheme)
            np.testing.assert_array_equal(got[:, i], alone)


@given(phases, phases, headings, st.sampled_from(HEADING_SCHEMES))
def test_strokes_stay_within_0_and_L(phi_x, phi_y, h, scheme):
    sp = heading_setpoints(THETA, phi_x, phi_y, h, L, scheme)
    assert sp.min() >= 0.0 and sp.max() <= L * (1 + 1e-12)


@given(phases, phases, headings, st.sampled_from(HEADING_SCHEMES))
def test_each_link_set_is_its_gait_scaled(phi_x, phi_y, h, scheme):
    """The N/S links are the east (west) gait in φx, the E/W links the north (south) gait in
    φy, each scaled by its amplitude in [0, 1]."""
    c, s = heading_components(h)
    ax, ay = heading_amplitudes(THETA, phi_x, phi_y, h, scheme)
    assert ax.min() >= 0 and ax.max() <= 1 and ay.min() >= 0 and ay.max() <= 1
    sp = heading_setpoints(THETA, phi_x, phi_y, h, L, scheme)
    x = setpoints(THETA, phi_x, WEST if c < 0 else EAST, L)
    y = setpoints(THETA, phi_y, SOUTH if s < 0 else NORTH, L)
    np.testing.assert_allclose(sp[:, NS], x[:, NS] * ax[:, None], atol=1e-15)
    np.testing.assert_allclose(sp[:, EW], y[:, EW] * ay[:, None], atol=1e-15)


@given(headings)
def test_split_and_full_share_the_heading_in_its_proportion(h):
    c, s = heading_components(h)
    ax, ay = heading_amplitudes(0.0, 0.0, 0.0, h, "split")
    assert (float(ax), float(ay)) == pytest.approx((abs(c), abs(s)))
    fx, fy = heading_amplitudes(0.0, 0.0, 0.0, h, "full")
    assert max(fx, fy) == 1.0
    assert float(fx) * abs(s) == pytest.approx(float(fy) * abs(c))


@pytest.mark.parametrize("deg", [22.5, 45.0, 60.0, 135.0])
def test_shared_runs_whole_cycles_in_the_heading_proportion(deg):
    """Over 40 cycles each gait gets whole cycles (its amplitude changes only where both its
    actuators rest), x-cycles |cos h| / (|cos h| + |sin h|) of them to within one."""
    h = math.radians(deg)
    theta = np.linspace(0.0, 80 * math.pi, 40 * 720, endpoint=False)
    phi_x, phi_y = math.pi, 0.0
    ax, ay = heading_amplitudes(theta, phi_x, phi_y, h, "shared")
    sp = heading_setpoints(theta, phi_x, phi_y, h, L, "shared")
    step = 2 * math.pi / 720
    for a, phi, links in ((ax, phi_x, NS), (ay, phi_y, EW)):
        switch = np.flatnonzero(np.diff(a)) + 1
        assert len(switch) > 0
        z = np.mod(theta[switch] + phi, 2 * math.pi)
        assert np.all(np.minimum(z, 2 * math.pi - z) <= 1.001 * step)  # θ + φ = 0 (mod 2π), to a sample
        # Both actuators are at rest on either side of a switch (to within one sample).
        assert np.all(sp[switch - 1][:, links] == 0)
        assert np.all(sp[switch][:, links] <= 1.001 * 2 * L / math.pi * step)
    c, s = abs(math.cos(h)), abs(math.sin(h))
    assert ax.mean() == pytest.approx(c / (c + s), abs=1 / 40)
    assert ay.mean() == pytest.approx(s / (c + s), abs=1 / 40)


@pytest.mark.e2e  # bench.gait_heading connects to PyBullet
def test_the_heading_benchmark_walks_one_module():
    """bench/gait_heading.py on one module for two cycles: the baselines and a scheme at
    h = 0 walk the same, and every figure it reports is there."""
    from bench.gait_heading import METRICS, bench

    out = bench(["line-1"], [0.0], ["split"], cycles=2, repeats=1, offsets=[math.pi / 2])
    east, north, split = out["results"]
    assert [r["scheme"] for r in out["results"]] == ["paper-east", "paper-north", "split"]
    assert split["all"] == {**east["all"], "ratio": 1.0}
    for r in out["results"]:
        assert set(METRICS) <= set(r["all"]) and set(METRICS) <= set(r["steady"])
    assert east["all"]["along"] > 0.1 and abs(east["all"]["bearing_deg"]) < 10
    assert north["all"]["along"] > 0.1 and abs(north["all"]["bearing_deg"] - 90) < 10
