"""The heading gait's two phase fields (module_node.rounds.GAITS): each coordinated in
every round with its own fixed offsets, whichever way the robot walks."""
import math

import numpy as np
import pytest

from hypothesis import given, strategies as st

from module_node.core import Reading, quarter_lock, quarter_offset
from module_node.core.phase import TARGET_RATIO
from module_node.faults import parse_fault
from module_node.rounds import initial_phase, phase_fields
from module_node.shapes import resolve_shape
from orchestrator.engines.batch import Fleet, Rounds


def _run(shape, direction, mode, phase_rule, gait="heading", seed=3):
    d = np.full(shape.n, direction)
    return Rounds(Fleet.of([shape]), Reading.of(d, np.full(shape.n, 0.5)), mode, phase_rule=phase_rule,
                  alpha=0.2, seeds=seed, schedule=np.random.default_rng(seed), gait=gait)


@pytest.mark.parametrize("phase_rule", ["paper", "accelerated"])
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_both_fields_reach_their_offsets_whatever_the_direction(mode, phase_rule):
    shape = resolve_shape("comb")
    runs = [_run(shape, d, mode, phase_rule) for d in (1, 3)]  # walking east, walking north
    eps0 = [[r.errors(field=f)[0] for f in (0, 1)] for r in runs]
    assert min(min(e) for e in eps0) > 0
    for _ in range(120):
        for r in runs:
            r.iterate()
    for r, e0 in zip(runs, eps0):
        for f in (0, 1):
            assert r.errors(field=f)[0] < TARGET_RATIO * e0[f], (f, r.errors(field=f)[0], e0[f])
    # The fields' offsets do not depend on the direction: the same seed gives the same phases.
    np.testing.assert_allclose(runs[0].phi, runs[1].phi, atol=1e-12)
    np.testing.assert_allclose(runs[0].phi_y, runs[1].phi_y, atol=1e-12)


@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=20),
       st.floats(0.001, 0.5))
def test_the_quarter_lock_moves_each_module_toward_a_quarter_cycle_and_keeps_its_mean(pairs, gain):
    phi = np.array(pairs, float)
    out = quarter_lock(phi, gain)
    np.testing.assert_allclose(out.sum(axis=1), phi.sum(axis=1), atol=1e-9)  # mean phase kept
    before, after = np.abs(quarter_offset(*phi.T)), np.abs(quarter_offset(*out.T))
    assert (after <= before + 1e-9).all()
    near = np.abs(before - math.pi / 2) > 1e-6  # off the repeller: strictly nearer
    assert (after[near & (before > 1e-6)] < before[near & (before > 1e-6)]).all()


@pytest.mark.parametrize("phase_rule", ["paper", "accelerated"])
@pytest.mark.parametrize("shape", ["comb", "random-30"])
def test_the_fields_come_in_step_and_a_quarter_cycle_apart(shape, phase_rule):
    """φy − φx starts anywhere; after the rounds the fields are in step and every module's
    φy sits a quarter cycle after its φx (mod π), where the diagonal gait walks best.
    Without the pull, this seed leaves every module 0.5–1.3 rad from it."""
    run = _run(resolve_shape(shape), 1, "sync", phase_rule, seed=4)
    assert np.abs(quarter_offset(run.phi, run.phi_y)).max() > 0.5
    eps0 = [run.errors(field=f)[0] for f in (0, 1)]
    for _ in range(300):
        run.iterate()
    assert max(run.errors(field=f)[0] / eps0[f] for f in (0, 1)) < TARGET_RATIO
    assert np.abs(quarter_offset(run.phi, run.phi_y)).max() < 0.1


def test_the_paper_gait_keeps_one_field_and_its_first_draw():
    shape = resolve_shape("fig4")
    one = _run(shape, 1, "sync", "paper", gait="paper")
    two = _run(shape, 1, "sync", "paper")
    np.testing.assert_array_equal(one.phi, two.phi)  # φx is the paper gait's φ as drawn
    assert not one.phi_y.any() and two.phi_y.any()
    assert phase_fields("paper") == ("phase",)
    assert phase_fields("accelerated", "heading")[:4] == ("phase", "phase_y", "step", "step_y")
    drawn = initial_phase(5, np.arange(4), "coordinated", fields=2)
    assert drawn.shape == (4, 2) and np.array_equal(drawn[:, 0], initial_phase(5, np.arange(4), "coordinated"))
    assert ((0 <= drawn) & (drawn < 2 * math.pi)).all()


@pytest.mark.e2e
@pytest.mark.parametrize("shape,seed,fault", [("fig4", 2, "sensor:3:stuck:1.0:north"),  # φx comes in step last
                                              ("T", 0, "sensor:1:noise:0.05")])  # φy does
def test_module_processes_run_the_batch_engines_two_fields(tmp_path, shape, seed, fault):
    """`amorph consensus --gait heading`: module processes over zenoh (sync) start from the
    batch engine's phases and count the same rounds to agree and to bring both fields in step."""
    import uuid

    from typer.testing import CliRunner

    from orchestrator.cli import app
    from tests.helpers import read_json

    def consensus(out, *args):
        r = CliRunner().invoke(app, ["consensus", "--out", str(out), "--no-live", *map(str, args)])
        assert r.exit_code == 0, r.output
        return read_json(out / "summary.json")

    common = ["--shape", shape, "--light", "5,-2", "--seed", seed, "--gait", "heading", "--phase-rule", "accelerated",
              "--fault", fault]
    batch = consensus(tmp_path / "batch", "--engine", "batch", *common)
    proc = consensus(tmp_path / "proc", "--engine", "processes", "--robot", "t" + uuid.uuid4().hex[:10],
                     "--period", 0.02, "--timeout", 120, *common)
    assert proc["status"] == "converged" and batch["phase_t_min"] > 0
    assert proc["phase_error_ratio"] < 0.05  # of the slower field, when the run stopped
    for k in ("agreed_direction", "direction_iterations", "phase_t_min"):
        assert proc[k] == batch[k], k
    for mine, theirs in zip(proc["modules"], batch["modules"]):
        assert abs(mine["initial"]["phase"] - theirs["initial"]["phase"]) <= 1e-9


@pytest.mark.e2e
def test_the_heading_gait_walks_toward_the_bearing_and_the_processes_walk_the_same_path(tmp_path):
    """In the physics: the heading gait walks toward a light off the axes (the paper gait
    walks a face), and module processes over zenoh walk the in-process engine's path to
    1e-6 with it (same seed, sync, lockstep)."""
    import uuid

    from typer.testing import CliRunner

    from module_node.sensing import parse_light
    from orchestrator.cli import app
    from orchestrator.config import ConsensusConfig, RunConfig
    from orchestrator.engines.inprocess import run_in_process
    from tests.helpers import read_json

    def walked(out):
        track = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
        first, last = track[track[:, 0] == track[0, 0]], track[track[:, 0] == track[-1, 0]]
        d = last[:, 2:4].mean(axis=0) - first[:, 2:4].mean(axis=0)
        return math.degrees(math.atan2(d[1], d[0])), track

    bearings = {}
    for gait in ("paper", "heading"):
        cc = ConsensusConfig(shape=resolve_shape("single"), light=parse_light("4,4"), seed=1, gait=gait)
        run_in_process(RunConfig(consensus=cc, cycles=2, warmup=0), tmp_path / gait)
        bearings[gait] = walked(tmp_path / gait)[0]
    assert abs(bearings["heading"] - 45.0) < 10.0 and min(abs(bearings["paper"]), abs(bearings["paper"] - 90)) < 5.0

    args = ["--shape", "L", "--light", "6,3", "--seed", 3, "--cycles", 1, "--warmup", 0, "--no-pictures",
            "--gait", "heading", "--phase-rule", "accelerated", "--fault", "sensor:4:stuck:1.0:south"]
    cc = ConsensusConfig(shape=resolve_shape("L"), light=parse_light("6,3"), seed=3, gait="heading",
                         phase_rule="accelerated", direction="adaptive",
                         faults=(parse_fault("sensor:4:stuck:1.0:south"),))
    mine = run_in_process(RunConfig(consensus=cc, cycles=1, warmup=0), tmp_path / "mine").to_dict()
    r = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "theirs"), "--robot", "t" + uuid.uuid4().hex[:10],
                                 *map(str, args)])
    assert r.exit_code == 0, r.output
    theirs = read_json(tmp_path / "theirs" / "summary.json")
    for key in ("displacement_m", "lateral_drift_m"):
        assert mine[key] == pytest.approx(theirs[key], abs=1e-6), key
    np.testing.assert_allclose(walked(tmp_path / "mine")[1], walked(tmp_path / "theirs")[1], atol=1e-6, rtol=0)
    heading = walked(tmp_path / "mine")[0]
    assert 0.0 < heading < 90.0  # off the axes, toward the light's side
