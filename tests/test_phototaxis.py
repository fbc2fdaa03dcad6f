"""Phototaxis while walking, on the adaptive direction rule: a robot reaches a light past a
stuck sensor and rests there, reaches one off the axes and stays, turns round when the
light jumps to its other side. The default suite runs one of each kind (the stuck sensor:
on L turned at random under the heading gait here, and L's stuck front sensor on the
paper's gait in the phototaxis experiment, tests/test_experiments.py); the rest of the
cases are marked slow (``scripts/test -m slow -k phototaxis``)."""
from __future__ import annotations

import numpy as np
import pytest

from orchestrator import api
from orchestrator.experiments import phototaxis as ph
from tests.helpers import read_json

SIDE = 0.16


def centroid_track(out) -> np.ndarray:
    """(frames, 3): t and the robot's centroid (modules) at each recorded frame."""
    traj = api.load_trajectory(out)
    ts = np.unique(traj["t"])
    return np.array([(t, traj["x"][traj["t"] == t].mean() / SIDE, traj["y"][traj["t"] == t].mean() / SIDE)
                     for t in ts])


def walk(out, shape, light, faults=(), cycles=18, seed=0, light_path=None, engine="inprocess"):
    cc = api.consensus_config(shape, light=light, faults=list(faults), seed=seed, direction="adaptive")
    rc = api.run_config(cc, cycles=cycles, warmup=0, light_path=light_path)
    return api.run(rc, out, engine=engine)


def reached_and_rested(s, stay: float = 1.5) -> None:
    """The nearest module centre came within 1 module of the light, the robot rested, it
    stayed within ``stay`` modules from then on, and it rests at the end. Resting retracts
    every actuator, so a robot several modules long gets shorter and its front gives way a
    little (0.10-0.15 module on the comb, whose front ends 1.0-1.06 modules away)."""
    h = s.crawl.direction_history
    assert s.crawl.arrived_s is not None, "it never rested at the light"
    nearest = min(x["light_distance_m"] for x in h) / SIDE
    assert nearest <= 1.0, nearest
    after = max(x["light_distance_m"] for x in h if x["t"] >= s.crawl.arrived_s) / SIDE
    assert after <= stay, after
    assert h[-1]["resting"] == 1.0  # and rests there at the end


@pytest.mark.e2e
def test_a_stuck_sensor_on_a_turned_module_is_never_followed(tmp_path):
    """The run that failed on the paper's rule (docs/phototaxis.md: a sensor stuck at 1.0
    toward west is an outlier at the start; as the robot nears the light, honest readings
    come close to it, and the paper's rule then follows it for good), on `amorph run`'s
    defaults (the heading gait) and with every module of L turned at random: the front
    module's sensor is stuck on its own face that looks west in the world (the quick
    experiment's stuck-front). In process, which the processes walk to 1e-6
    (test_turned_robots.py). The robot agrees on a frame from its faces, reaches the
    light, rests there, and never heads west."""
    from module_node.core.compass import WEST, direction_name
    from module_node.core.frames import turn_face
    from module_node.shapes import resolve_shape
    from orchestrator.config import MAIN_JOB

    spec = "L+turns:5"
    sh = resolve_shape(spec)
    light = ph.light_at(sh, "near")
    module = int(ph.fault_spec(sh, light, "stuck-front").split(":")[1])
    assert sh.turn[module] % 2 == 1  # its own west is the world's north or south
    own = direction_name(turn_face(WEST, -int(sh.turn[module])))
    cc = api.consensus_config(spec, light=f"{light[0]:g},{light[1]:g}", faults=[f"sensor:{module}:stuck:1.0:{own}"],
                              seed=0, **MAIN_JOB)
    s = api.run(api.run_config(cc, cycles=10, warmup=0), tmp_path / "run", engine="inprocess")
    reached_and_rested(s)
    track = centroid_track(tmp_path / "run")
    assert track[:, 1].min() - track[0, 1] > -0.5, "it walked west"
    walked = [h["heading_deg"] for h in s.crawl.direction_history if h["resting"] < 1 and h.get("heading_deg") is not None]
    assert walked and all(abs(abs(h) - 180) > 45 for h in walked)  # never toward the west


CASES = [(shape, where) for shape in ("fig4", "comb") for where in ("front", "middle", "back")]


@pytest.mark.slow
@pytest.mark.parametrize("shape, where", CASES)
def test_a_stuck_sensor_anywhere_in_the_robot_is_never_followed(tmp_path, shape, where):
    from module_node.shapes import resolve_shape

    sh = resolve_shape(shape)
    light = ph.light_at(sh, "near")
    fault = ph.fault_spec(sh, light, f"stuck-{where}")
    s = walk(tmp_path, shape, f"{light[0]:g},{light[1]:g}", [fault])
    reached_and_rested(s)
    track = centroid_track(tmp_path)
    assert track[:, 1].min() - track[0, 1] > -0.5, f"it followed {fault} west"


@pytest.mark.slow
def test_a_light_off_the_axes_is_reached_and_the_robot_stays_there(tmp_path):
    """fig4's nearest module starts 7.8 modules from the light, 6 west and 5 north of it. A
    robot that walks along the axes only covers about 10 modules, at most a third of a
    module a cycle (one module's own speed): 30 cycles or more. It turns about fifteen
    times on that staircase, each turn costing about a cycle and a half of phase
    re-coordination, so 60 cycles (seed 0 arrives at 487 s, in cycle 47)."""
    s = walk(tmp_path, "fig4", "-4,5", cycles=60)
    reached_and_rested(s, stay=1.5)


@pytest.mark.parametrize("shape, jump, cycles", [("L", 20, 10), pytest.param("fig4", 40, 14, marks=pytest.mark.slow),
                                                 pytest.param("square-4", 40, 14, marks=pytest.mark.slow)])
def test_the_robot_turns_round_when_the_light_jumps_to_its_other_side(tmp_path, shape, jump, cycles):
    """East of the robot for ``jump`` seconds, then west of it: the robot heads east, turns
    round, and walks at least 2 modules back west. (L, seed 0: 0.6 module east by 20 s,
    turned at 24 s, 2.7 modules back west by the end of cycle 10.)"""
    from module_node.shapes import resolve_shape

    sh = resolve_shape(shape)
    x0, x1 = sh.positions[:, 0].min(), sh.positions[:, 0].max()
    cy = sh.positions[:, 1].mean()
    path = f"{x1 + 4:g},{cy:g}@0;{x1 + 4:g},{cy:g}@{jump};{x0 - 6:g},{cy:g}@{jump + 0.2:g}"
    s = walk(tmp_path, shape, "east", cycles=cycles, light_path=path)
    track = centroid_track(tmp_path)
    east = track[track[:, 0] <= jump]
    assert east[-1, 1] - east[0, 1] > 0.3, "it did not head east first"
    turn = east[-1, 1]
    assert track[-1, 1] <= turn - 2.0, (turn, track[-1, 1])
    later = [h["direction"] for h in s.crawl.direction_history if h["t"] > jump + 20]
    assert later.count(2) / len(later) > 0.8  # it walks west from then on


def test_arrival_is_in_the_summary(tmp_path):
    s = walk(tmp_path, "pair-along", "4.5,0", cycles=8)
    d = read_json(tmp_path / "summary.json")
    assert d["arrived_s"] == s.crawl.arrived_s and d["arrived_s"] > 0
    assert d["light_distance_m"] == pytest.approx(s.crawl.light_distance_m)
    h = d["direction_history"]
    ticks = api.run_config(api.consensus_config("pair-along"), cycles=8, warmup=0).ticks
    assert len(h) == -(-ticks // 4)  # one entry per control step of 4 ticks
    assert {"t", "direction", "fraction", "resting", "light_distance_m"} <= set(h[0])
    assert h[0]["resting"] == 0.0 and h[-1]["resting"] == 1.0
    dist = [x["light_distance_m"] for x in h]
    assert dist[-1] < dist[0]


@pytest.mark.parametrize("shape", ["single", "fig4", "comb", "square-4"])
def test_a_light_at_a_bearing_lies_on_its_ray_at_its_distance(shape):
    """``bB-dD``: on the ray at B degrees from the robot's centre, D modules from the
    nearest module centre; ``spread`` draws B in 0–90° and D in 3–10 from the trial's seed."""
    from module_node.shapes import resolve_shape

    s = resolve_shape(shape)
    centre = s.positions.mean(axis=0)
    for placement, b, d in (("b30-d6", 30.0, 6.0), ("b-45-d3.5", -45.0, 3.5), ("b90-d10", 90.0, 10.0)):
        light = np.array(ph.light_at(s, placement))
        assert np.linalg.norm(s.positions - light, axis=1).min() == pytest.approx(d, abs=1e-3)
        v = light - centre
        assert np.degrees(np.arctan2(v[1], v[0])) == pytest.approx(b, abs=1e-3)
    drawn = [ph.aim(s, "spread", seed) for seed in range(20)]
    assert drawn == [ph.aim(s, "spread", seed) for seed in range(20)]  # the seed's, every time
    assert all(0 <= b <= 90 and 3 <= d <= 10 for b, d in drawn) and len(set(drawn)) == 20
    assert ph.aim(s, "near") is None and ph.light_at(s, "near") == ph.light_at(s, "near", seed=5)


def test_placements_are_checked_and_the_ideal_leaves_the_broken_sensor_out():
    from module_node.shapes import resolve_shape

    for good in ("near", "spread", "moving", "b22.5-d8", "b-10-d1"):
        assert ph.check_placement(good) == good
    for bad in ("b30", "b30-d0.5", "d6", "sideways", "b30-d6x"):
        with pytest.raises(ValueError, match="bB-dD"):
            ph.check_placement(bad)
    s = resolve_shape("L")
    light = ph.light_at(s, "near")
    front = ph.faulty_module(s, light, "stuck-front")
    assert ph.straight_line(s, light, front) > ph.straight_line(s, light) + 0.5  # the next face is farther
    assert ph.straight_line(s, light, ph.faulty_module(s, light, "none")) == ph.straight_line(s, light)


def test_two_gaits_are_compared_on_the_trials_both_ran(tmp_path):
    def row(shape, seed, t):
        return {"shape": shape, "placement": "spread", "fault": "none", "seed": seed, "bearing_deg": 10.0 * seed,
                "time_over_ideal": t}

    runs = {"heading": {"rows": [row("L", 0, 1.0), row("L", 1, None), row("fig4", 0, 1.1)]},
            "paper": {"rows": [row("L", 0, 1.6), row("L", 1, 1.4)]}}
    rows = ph.compare_gaits(runs)
    assert [(r["shape"], r["seed"], r["heading"], r["paper"]) for r in rows] == [("L", 0, 1.0, 1.6), ("L", 1, None, 1.4)]
    ph.plot_gaits(runs, tmp_path / "gaits.png")
    assert (tmp_path / "gaits.png").stat().st_size > 1000
