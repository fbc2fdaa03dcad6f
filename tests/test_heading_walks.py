"""The heading gait (``--gait heading``) in the physics, in this process: a far light off the
axes is walked to and one below the sensors' floor stops the robot; a light that jumps a
quarter turn is followed with both phase fields in step; a light that circles the robot is
followed. The phototaxis experiment (``--gait heading``) measures the rest."""
from __future__ import annotations

import math

import numpy as np
import pytest

from orchestrator import api

SIDE = 0.16


def walk(out, shape, light, cycles, seed=0, light_path=None):
    cc = api.consensus_config(shape, light=light, seed=seed, direction="adaptive", gait="heading",
                              phase_rule="accelerated")
    return api.run(api.run_config(cc, cycles=cycles, warmup=0, light_path=light_path), out, engine="inprocess")


def centroids(out) -> np.ndarray:
    """(frames, 3): t and the robot's centroid (modules) at each recorded frame."""
    traj = api.load_trajectory(out)
    ts = np.unique(traj["t"])
    return np.array([(t, traj["x"][traj["t"] == t].mean() / SIDE, traj["y"][traj["t"] == t].mean() / SIDE)
                     for t in ts])


@pytest.mark.e2e
def test_a_light_15_modules_off_the_axes_is_walked_to_and_one_below_the_floor_stops_the_robot(tmp_path):
    """15 modules away at 30°, a bearing is still told (docs/phototaxis.md: up to about 16.5
    modules on a diagonal): one module walks the straight line and rests there. 40 modules
    away every face reads alike to the sensor's resolution: it stands still and says so."""
    from orchestrator.experiments import phototaxis as ph
    from module_node.shapes import resolve_shape

    light = ph.light_at(resolve_shape("single"), "b30-d15")
    s = walk(tmp_path / "far", "single", f"{light[0]:g},{light[1]:g}", cycles=44)
    assert s.crawl.arrived_s is not None, s.crawl.light_distance_m / SIDE
    track = centroids(tmp_path / "far")
    moved = track[-1, 1:] - track[0, 1:]
    assert abs(math.degrees(math.atan2(moved[1], moved[0])) - 30.0) < 5.0
    # arrived within 1.15 of the straight line at one module's speed (0.0346 module/s)
    assert s.crawl.arrived_s <= 1.15 * ph.straight_line(resolve_shape("single"), light) / 0.0346
    assert s.crawl.stopped is None

    beyond = ph.light_at(resolve_shape("single"), "b45-d40")
    s = walk(tmp_path / "beyond", "single", f"{beyond[0]:g},{beyond[1]:g}", cycles=2)
    track = centroids(tmp_path / "beyond")
    assert np.linalg.norm(track[-1, 1:] - track[0, 1:]) < 0.02
    assert s.crawl.stopped is not None and "no bearing" in s.crawl.stopped
    assert s.crawl.arrived_s is None
    assert all(h["no_heading"] == 1.0 for h in s.crawl.direction_history)


@pytest.mark.e2e
def test_a_light_that_jumps_a_quarter_turn_is_followed_with_no_re_coordination(tmp_path):
    """L walks east toward a light 12 modules out; at 60 s the light jumps to 12 modules
    north. Both phase fields are in step before the jump and stay within 5 % of their start
    error through it (neither field's offsets change), and a gait cycle starting within one
    cycle of the turn walks north at 90 % of the speed it walked east."""
    from module_node.shapes import resolve_shape

    p = resolve_shape("L").positions
    cx, cy = p.mean(axis=0)
    x1, y1 = p[:, 0].max(), p[:, 1].max()
    path = f"{x1 + 12:g},{cy:g}@0;{x1 + 12:g},{cy:g}@60;{cx:g},{y1 + 12:g}@60.01"
    s = walk(tmp_path, "L", "east", cycles=10, light_path=path)
    f = s.crawl.fields
    assert f["in_step_s"] is not None and f["in_step_s"] < 60
    assert max(f["max_ratio_after_in_step"]) < 0.05, f["max_ratio_after_in_step"]
    turns = [t for t in s.crawl.turns if 60 <= t["t"] <= 70]
    assert len(turns) == 1 and 60 <= turns[0]["to_deg"] <= 120, s.crawl.turns
    from sim_bridge.params import BodyParams

    T = BodyParams().cycle_seconds
    assert turns[0]["cost_s"] is not None and turns[0]["cost_s"] <= T, turns[0]


@pytest.mark.e2e
def test_a_light_that_circles_the_robot_is_followed(tmp_path):
    """A light 5 modules from the module's start, going round it once in 300 s (faster than
    a module walks): the heading the module walks follows the light's bearing from it."""
    r, period, cycles = 5.0, 300.0, 30
    points = [(r * math.cos(2 * math.pi * t / period), r * math.sin(2 * math.pi * t / period), t)
              for t in np.arange(0.0, cycles * 10.5 + 10, 5.0)]
    path = ";".join(f"{x:.4f},{y:.4f}@{t:g}" for x, y, t in points)
    s = walk(tmp_path, "single", "east", cycles=cycles, light_path=path)
    track = centroids(tmp_path)
    errors = []
    for h in s.crawl.direction_history:
        if h["t"] < 10 or h["heading_deg"] is None:
            continue
        k = min(np.searchsorted(track[:, 0], h["t"]), len(track) - 1)
        lx, ly = np.interp(h["t"], [q[2] for q in points], [q[0] for q in points]), \
            np.interp(h["t"], [q[2] for q in points], [q[1] for q in points])
        true = math.degrees(math.atan2(ly - track[k, 2], lx - track[k, 1]))
        errors.append(abs((h["heading_deg"] - true + 180) % 360 - 180))
    assert len(errors) > 100
    assert np.median(errors) < 10 and np.percentile(errors, 95) < 25, (np.median(errors), np.percentile(errors, 95))
    turned = np.unwrap(np.radians([h["heading_deg"] for h in s.crawl.direction_history if h["heading_deg"] is not None]))
    assert turned[-1] - turned[0] > math.radians(300)  # it went round with the light


@pytest.mark.e2e
def test_the_phototaxis_experiment_walks_the_heading_gait_to_a_light_off_the_axes(tmp_path):
    """`amorph experiment phototaxis --gait heading`: one module, a light 3 modules off at
    45°, arrives within 1.15 of the straight line; the trial is kept under its own key."""
    from typer.testing import CliRunner

    from orchestrator.cli import app
    from tests.helpers import read_json

    r = CliRunner().invoke(app, ["experiment", "phototaxis", "--shapes", "single", "--placements", "b45-d3",
                                 "--faults", "none", "--seeds", "1", "--gait", "heading", "--phase-rule",
                                 "accelerated", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert "off the axes: 100% of 1 arrived" in r.output
    res = read_json(tmp_path / "results.json")
    assert (res["gait"], res["phase_rule"]) == ("heading", "accelerated")
    (row,) = res["rows"]
    assert row["off_axis"] and row["bearing_deg"] == 45.0 and row["arrived"]
    assert row["time_over_ideal"] <= 1.15, row["time_over_ideal"]
    (kept,) = (tmp_path / "trials").glob("*.json")
    assert "-heading-accelerated-" in kept.name
