"""The light field and sensor faults."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from module_node.core import DirectionParams
from module_node.faults import FaultSpecError, SensorFault, apply_sensor_fault, parse_fault
from module_node.sensing import Light, STEP, face_readings, parse_light, sense_grid
from module_node.shapes import resolve_shape


def test_parse_light():
    assert parse_light("3,-2.5") == Light(3.0, -2.5)
    assert parse_light("east") == Light(direction=1)
    assert parse_light("S") == Light(direction=4)
    for bad in ["1,2,3", "a,b", "up", "nan,1", "", "4", " 1"]:
        with pytest.raises(ValueError):
            parse_light(bad)


def test_brightest_face_points_at_the_light():
    shape = resolve_shape("square-5")
    centre = shape.positions[12]
    for light, want in [((centre[0] + 10, centre[1]), 1), ((centre[0] - 10, centre[1]), 2),
                        ((centre[0], centre[1] + 10), 3), ((centre[0], centre[1] - 10), 4)]:
        d, _ = sense_grid(Light(*light), shape.positions)
        assert d[12] == want


def test_far_light_reads_one_toward_it():
    d, c = sense_grid(Light(direction=3), resolve_shape("L").positions)
    assert set(d) == {3} and set(c) == {1.0}


def test_confidence_on_grid_and_falls_with_distance():
    shape = resolve_shape("line-8")
    _, c = sense_grid(Light(-0.5, 0.0), shape.positions)
    assert np.all(np.diff(c) <= 0) and c[0] >= 0.95 and c[-1] < 0.2
    np.testing.assert_allclose(c / STEP, np.round(c / STEP), atol=1e-9)


@settings(max_examples=200)
@given(st.floats(-5, 12), st.floats(-12, 5))
def test_field_is_smooth_against_the_outlier_margin(x, y):
    """Adjacent modules never differ by a "much higher" margin: only faults are outliers."""
    shape = resolve_shape("square-8")
    _, c = sense_grid(Light(x, y), shape.positions)
    nb = shape.neighbours
    diff = np.abs(c[:, None] - np.where(nb >= 0, c[np.where(nb >= 0, nb, 0)], c[:, None]))
    assert diff.max() < DirectionParams().outlier_margin


def test_parse_faults():
    assert parse_fault("sensor:3:stuck:0.9") == SensorFault(3, "stuck", 0.9, None)
    assert parse_fault("sensor:3:stuck:0.9:north") == SensorFault(3, "stuck", 0.9, 3)
    assert parse_fault("sensor:0:stuck:1:2") == SensorFault(0, "stuck", 1.0, 2)
    assert parse_fault("sensor:1:nan").kind == "nan"
    assert parse_fault("sensor:1:noise:0.1").value == 0.1
    assert parse_fault("sensor:1:clear").kind == "clear"
    assert parse_fault("sensor:2:stuck:0.5:w").spec() == "sensor:2:stuck:0.5:2"
    for spec in ("sensor:1:nan", "sensor:1:clear", "sensor:1:noise:0.1", "sensor:3:stuck:inf"):
        assert parse_fault(parse_fault(spec).spec()) == parse_fault(spec)  # specs round-trip


@pytest.mark.parametrize("spec, what", [
    ("sensor:x:nan", "not a whole number"), ("sensor:5:nan", "not in 0..4"),
    ("sensor:1:stuck", "stuck:VALUE"), ("sensor:1:stuck:high", "not a number"),
    ("sensor:1:stuck:1:up", "direction"), ("sensor:1:melt", "unknown sensor fault"),
    ("sensor:1:noise:-1", "SIGMA"), ("motor:1:nan", "expected"), ("sensor:1:nan:3", "no arguments"),
    ("sensor:-1:nan", "not in"),
])
def test_bad_fault_specs(spec, what):
    with pytest.raises(FaultSpecError, match=what):
        parse_fault(spec, 5)


def test_apply_faults():
    rng = np.random.default_rng(0)
    assert apply_sensor_fault(2, 0.4, None, rng) == (2, 0.4)
    assert apply_sensor_fault(2, 0.4, SensorFault(0, "stuck", 1.0), rng) == (2, 1.0)
    assert apply_sensor_fault(2, 0.4, SensorFault(0, "stuck", 1.0, 4), rng) == (4, 1.0)
    assert math.isnan(apply_sensor_fault(2, 0.4, SensorFault(0, "nan"), rng)[1])
    assert apply_sensor_fault(2, 0.4, SensorFault(0, "clear"), rng) == (2, 0.4)
    noisy = [apply_sensor_fault(1, 0.5, SensorFault(0, "noise", 0.1), rng)[1] for _ in range(500)]
    assert 0.0 <= min(noisy) and max(noisy) <= 1.0 and abs(np.mean(noisy) - 0.5) < 0.02


def test_light_path_moves_piecewise_linearly_and_holds():
    from module_node.sensing import LightPath, parse_light_path, parse_light_spec

    p = parse_light_path("0,0@0; 4,2@2;4,-2@4")
    assert p.points == ((0.0, 0.0, 0.0), (4.0, 2.0, 2.0), (4.0, -2.0, 4.0))
    assert p.at(-1.0) == p.at(0.0) == Light(0.0, 0.0)  # at the first point before it
    assert p.at(1.0) == Light(2.0, 1.0) and p.at(3.0) == Light(4.0, 0.0)
    assert p.at(100.0) == Light(4.0, -2.0)  # held after the last
    assert parse_light_spec(p.spec()) == p and parse_light_spec("east") == parse_light("east")
    assert parse_light_spec(Light(-4.25, 5.0).spec()) == Light(-4.25, 5.0)
    assert p.direction is None and p.describe() == "0,0@0;4,2@2;4,-2@4"
    assert isinstance(parse_light_spec("-4,5@0"), LightPath)


@pytest.mark.parametrize("text, what", [
    ("1,2", "expected X,Y@T"), ("1,2@x", "not a number"), ("1,2@-1", "≥ 0"),
    ("east@0", "points X,Y"), ("1,2@3;2,2@3", "must increase"), (";", "expected X,Y@T"),
    ("a,b@1", "two numbers"),
])
def test_bad_light_paths_say_why(text, what):
    from module_node.sensing import parse_light_path

    with pytest.raises(ValueError, match=what):
        parse_light_path(text)


def test_confidence_is_the_nearest_grid_value():
    from module_node.sensing import perceive

    d, c = perceive(np.array([[0.8712, 0.3, 0.5, 0.6], [0.3, 0.88, 0.5, 0.6], [0.3, 0.2, 0.976, 0.6],
                              [0.3, 0.2, 0.974, 0.6]]))
    assert list(d) == [1, 2, 3, 3] and list(c) == [0.85, 0.9, 1.0, 0.95]
    # Near the light a face reads 1.0: within 0.4 module of it (I ≥ 0.975).
    assert perceive(face_readings(Light(0.0, 0.0), np.array([[[0.39, 0.0]] * 4]), np.zeros((1, 4, 2))))[1][0] == 1.0


def test_face_hysteresis_keeps_a_face_that_still_reads_the_best_on_the_grid():
    """``keep``: a face stays the direction while it equals the brightest on the grid, and
    gives way as soon as another face reads a grid step more; without it the raw maximum
    wins, so two faces near 0.95 swap at every small move."""
    from module_node.sensing import perceive

    r = np.array([[0.934, 0.2, 0.933, 0.5],    # east brighter raw, both 0.95 on the grid
                  [0.929, 0.2, 0.946, 0.5],    # north brighter raw, both 0.95
                  [0.929, 0.2, 0.976, 0.5]])   # north reads 1.0: a grid step more
    assert list(perceive(r)[0]) == [1, 3, 3]
    assert list(perceive(r, keep=1)[0]) == [1, 1, 3]
    assert list(perceive(r, keep=3)[0]) == [3, 3, 3]
    assert list(perceive(r, keep=np.array([0, 2, 4]))[0]) == [1, 3, 3]  # 0: none; a dimmer face is not kept
    assert list(perceive(r, keep=1)[1]) == list(perceive(r)[1]) == [0.95, 0.95, 1.0]


def _true_bearing(light, positions):
    return np.arctan2(light.y - positions[:, 1], light.x - positions[:, 0])


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 2 * math.pi), st.floats(2.0, 15.0))
def test_bearing_points_at_the_light_to_a_degree(angle, distance):
    from module_node.sensing import bearing, grid_faces

    light = Light(distance * math.cos(angle), distance * math.sin(angle))
    pos = np.zeros((1, 2))
    got = bearing(face_readings(light, *grid_faces(pos)))[0]
    err = (got - _true_bearing(light, pos)[0] + math.pi) % (2 * math.pi) - math.pi
    # the sensor's resolution, not the method, bounds the error of a far light
    assert abs(err) < math.radians(1.0 if distance <= 8 else 4.0), (got, angle, distance)


def test_a_far_sun_reads_its_own_direction_and_a_light_out_of_reach_none():
    from module_node.sensing import BEARING_STEPS, SENSOR_RESOLUTION, bearing, grid_faces

    pos = np.zeros((1, 2))
    assert bearing(face_readings(parse_light("north"), *grid_faces(pos)))[0] == pytest.approx(math.pi / 2)
    assert bearing(face_readings(parse_light("west"), *grid_faces(pos)))[0] == pytest.approx(math.pi)
    # east − west is eight steps of the resolution about 18.5 modules out of a face, and
    # about 16.5 on a diagonal
    assert 2 * 2.5**2 / 18.5**3 == pytest.approx(BEARING_STEPS * SENSOR_RESOLUTION, rel=0.05)
    for d, near, far in ((1.0, 17.5, 20.0), (math.sqrt(0.5), 15.5, 18.0)):
        got = [bearing(face_readings(Light(x * d, x * math.sqrt(1 - d * d)), *grid_faces(pos)))[0] for x in (near, far)]
        assert got[0] == pytest.approx(math.acos(d), abs=0.1) and math.isnan(got[1]), (d, got)
    # right over the module: every face alike, nothing to tell
    assert math.isnan(bearing(face_readings(Light(0.0, 0.0), *grid_faces(pos)))[0])


def test_a_faulty_sensor_reads_the_bearing_it_claims():
    from module_node.faults import fault_bearing

    assert fault_bearing(0.3, None) == 0.3
    assert fault_bearing(0.3, SensorFault(0, "noise", 0.1)) == 0.3
    assert fault_bearing(0.3, SensorFault(0, "stuck", 1.0, 2)) == pytest.approx(math.pi)  # west
    assert fault_bearing(0.3, SensorFault(0, "stuck", 1.0)) == 0.3
    assert math.isnan(fault_bearing(0.3, SensorFault(0, "nan")))
