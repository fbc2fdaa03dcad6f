"""Robots whose modules are turned: every module reads its sensors and its neighbours'
values in its own frame and turns each value by what the touching faces tell
(module_node.core.frames), and the robot does what the same robot unturned does."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from module_node.core import DirectionParams, Reading
from module_node.core.draws import Draws
from module_node.core.direction import NeighbourOffers, direction_update, initial_direction_state
from module_node.core.rules import RULES
from module_node.shapes import resolve_shape
from orchestrator.cli import app
from orchestrator.config import MAIN_JOB, consensus_config, direction_iteration_cap
from orchestrator.engines.batch import Fleet, run_batch, run_direction
from orchestrator.experiments.direction_scaling import _expected, make_trials, turned


@pytest.mark.parametrize("rule", ["paper", "adaptive"])
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_fig10_trials_on_turned_robots_agree_on_the_same_world_direction_in_the_same_rounds(rule, mode):
    """Fig. 10's trials (random robots, lights and stuck sensors), every module turned at
    random: each trial agrees in exactly as many iterations as unturned, on the world
    direction of the highest non-outlier reading."""
    params = RULES[rule].params(DirectionParams())
    made = make_trials(80, 4, params)
    runs = []
    for trials in (made, turned(made, 9)):
        fleet = Fleet.of([t.shape for t in trials])
        assert (fleet.turn is None) == (trials is made)
        reading = fleet.own_reading(Reading.of(np.concatenate([t.direction for t in trials]),
                                               np.concatenate([t.confidence for t in trials])))
        res = run_direction(fleet, reading, mode, params, np.random.default_rng(2),
                            direction_iteration_cap(int(fleet.sizes.max())), rule=RULES[rule])
        final = fleet.world_direction(getattr(res.state, RULES[rule].walks))[fleet.starts]
        runs.append((res.iterations, [bool(res.agreed[k]) and int(final[k]) in _expected(t, params)
                                      for k, t in enumerate(trials)]))
    (it0, ok0), (it1, ok1) = runs
    assert all(ok0) and all(ok1)
    np.testing.assert_array_equal(it0, it1)


@pytest.mark.parametrize("shape, phase_rule, mode", [("fig4", "paper", "sync"), ("L", "accelerated", "async"),
                                                      ("square-3", "paper", "async")])
def test_a_turned_robot_reads_its_own_faces_and_agrees_and_coordinates_as_unturned(shape, phase_rule, mode):
    """One robot in the batch engine (`amorph consensus --engine batch`), its modules
    turned, reading the light by its own faces: the same world direction, the same rounds,
    and the same phases (to rounding) as unturned, under both phase rules."""
    out = []
    for spec in (shape, shape + "+turns:5"):
        cc = consensus_config(spec, mode=mode, light="7.3,2.1", seed=3, phase_rule=phase_rule)
        assert bool(cc.shape.turns) == ("+" in spec)
        out.append(run_batch(cc))
        assert [m.turn for m in out[-1].modules] == cc.shape.turn.tolist()  # summary.json says how each is turned
    a, b = out
    assert any(m.turn for m in b.modules)
    assert a.agreed and b.agreed and a.agreed_direction == b.agreed_direction in (1, 3)
    assert (a.direction_iterations, a.phase_t_min) == (b.direction_iterations, b.phase_t_min)
    np.testing.assert_allclose([m.final.phase for m in a.modules], [m.final.phase for m in b.modules], atol=1e-9)
    assert [m.final.direction for m in a.modules] == [m.final.direction for m in b.modules]


@settings(max_examples=60)
@given(st.permutations(range(4)), st.integers(0, 2**32))
def test_a_tie_between_neighbours_is_drawn_by_their_ids_whichever_faces_they_touch(perm, seed):
    """Which of several equally good neighbours' values a module takes depends on the
    neighbours, not on the faces they came in by."""
    ids, dirs = np.array([7, 3, 9, 5]), np.array([1, 2, 3, 4])
    reading = Reading.of([1], [0.2])

    def taken(order):
        offers = NeighbourOffers(np.ones((1, 4), bool), ids[None, order], dirs[None, order], np.full((1, 4), 0.8),
                                 np.zeros((1, 4)), np.full((1, 4), 0.5), np.ones((1, 4), np.int64),
                                 np.full((1, 4), np.nan))
        new = direction_update(initial_direction_state(reading), reading, offers, DirectionParams(),
                               Draws(seed, 1, [0], [4]))
        return int(new.direction[0])

    assert taken(list(perm)) == taken([0, 1, 2, 3])


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 60), st.integers(0, 2**16))
def test_the_frame_flood_gives_every_module_the_smallest_ids_frame(n, seed):
    """Rounds of frame_update over a random shape with random turns: every module ends on
    lead 0, turned from it as it is turned from module 0, within a diameter of rounds."""
    from module_node.core.frames import fresh_frame, frame_update, frames_agree, relative_turn

    rng = np.random.default_rng(seed)
    base = resolve_shape(f"random-{n}:{seed % 97}")
    shape = type(base)(base.name, base.cells, tuple(int(x) for x in rng.integers(0, 4, base.n)))
    nb = shape.own_neighbours
    q = np.where(nb >= 0, relative_turn(np.arange(1, 5)[None, :], shape.neighbour_faces), -1)
    present = nb >= 0
    j = np.maximum(nb, 0)
    frame = fresh_frame(np.arange(shape.n))
    for _ in range(shape.diameter):
        frame = frame_update(frame, np.where(present, frame[j, 0], -1), frame[j, 1], q, present)
    assert (frame[:, 0] == 0).all()
    np.testing.assert_array_equal(frame[:, 1], (shape.turn - shape.turn[0]) % 4)
    assert (frames_agree(frame, frame[j, 1], q, present) == present).all()


@pytest.mark.parametrize("phase_rule", ["paper", "accelerated"])
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_turned_robots_coordinate_both_fields_of_the_heading_gait(phase_rule, mode):
    """The heading gait on robots turned at random (batch engine): both phase fields, the
    robot's x and y in its agreed frame, come in step (ε/ε(0) < 5 %) in about the rounds
    of the unturned robot, which every unturned robot's run is unchanged by."""
    for shape in ("fig4", "square-4", "comb"):
        runs = [run_batch(consensus_config(spec, mode=mode, light="7.3,2.1", seed=3, phase_rule=phase_rule,
                                           gait="heading", direction="adaptive"))
                for spec in (shape, shape + "+turns:5")]
        for s in runs:
            assert s.agreed and s.phase_t_min is not None and s.phase_error_ratio < 0.05, (shape, s.shape)
        a, b = runs
        assert a.agreed_direction == b.agreed_direction
        assert b.phase_t_min <= 2 * a.phase_t_min + 10, (shape, a.phase_t_min, b.phase_t_min)


def test_a_turned_shape_still_walks_the_same_world_graph():
    s = resolve_shape("fig4+turns:5")
    assert s.turns and sorted(map(sorted, s.own_neighbours.tolist())) == sorted(map(sorted, resolve_shape("fig4").neighbours.tolist()))


def test_what_a_module_is_told_of_its_faces_matches_the_world():
    """faces_told: each module's own-face neighbours and the face each touches by, from the
    world's table; world_actuators: a turned module's own actuator k is the world's."""
    from module_node.core.frames import faces_told, relative_turn, turn_face, world_actuators
    from module_node.core.gait import ACTUATORS

    s = resolve_shape("fig4+turns:5")
    nb, touching = faces_told(s.neighbours, s.turn)
    np.testing.assert_array_equal(nb, s.own_neighbours)
    for i in range(s.n):
        for k in range(4):
            j = nb[i, k]
            if j >= 0:
                assert relative_turn(k + 1, touching[i, k]) == (s.turn[j] - s.turn[i]) % 4
    acts = world_actuators(s.turn)
    for i in range(s.n):
        for k, (a, b) in enumerate(ACTUATORS):
            assert ACTUATORS[acts[i, k]] == (turn_face(a, s.turn[i]), turn_face(b, s.turn[i]))


def test_the_faces_message_and_the_module_command_line_carry_the_touching_faces():
    from module_node.cli import build_parser, config_from_args, node_args
    from module_node.wire.messages import FacesMsg

    m = FacesMsg(3, (4, -1, 1, -1), (3, -1, 2, -1))
    assert FacesMsg.from_wire(m.to_wire()) == m
    assert b"touching" not in FacesMsg(3, (4, -1, 1, -1)).to_wire()  # unturned: the bytes of before
    import msgpack
    from module_node.wire.messages import WireError

    for bad in ([3, 0, 2, -1], [3, 1, 2, -1], [3, -1, -1, -1]):  # 0 is no face; −1 only where free
        with pytest.raises(WireError, match="touching"):
            FacesMsg.from_wire(msgpack.packb({"v": 3, "t": "faces", "module": 3, "faces": [4, -1, 1, -1],
                                              "touching": bad}))
    argv = ["--robot", "r1", "--id", "3", "--zenoh-mode", "peer", "--faces", "4,-1,1,-1", "--touching", "3,-1,2,-1"]
    cfg = config_from_args(build_parser().parse_args(argv))
    assert cfg.touching == (3, -1, 2, -1)
    assert config_from_args(build_parser().parse_args(node_args(cfg))) == cfg
    with pytest.raises(ValueError, match="free here exactly"):
        config_from_args(build_parser().parse_args(["--robot", "r1", "--id", "3", "--zenoh-mode", "peer", "--faces", "4,-1,1,-1",
                                                    "--touching", "3,1,2,-1"]))


@pytest.mark.e2e
def test_a_turned_robot_walks_as_unturned_and_its_processes_walk_the_in_process_path(tmp_path):
    """L with every module turned at random, the paper's gait: module processes over zenoh
    walk the in-process engine's path (1e-6, sync, same seed), and that path is the unturned
    L's, each module's yaw its own east (its turn less)."""
    from orchestrator import api

    args = dict(light="9,-1", seed=2, direction="adaptive", gait="paper")
    runs = {}
    for name, spec in (("turned", "L+turns:5"), ("plain", "L")):
        rc = api.run_config(api.consensus_config(spec, **args), cycles=1, warmup=0)
        runs[name] = api.run(rc, tmp_path / name, engine="inprocess")
    r = CliRunner().invoke(app, ["run", "--shape", "L+turns:5", "--light", "9,-1", "--seed", "2", "--gait", "paper",
                                 "--phase-rule", "paper", "--cycles", "1", "--warmup", "0", "--no-pictures",
                                 "--out", str(tmp_path / "proc")])
    assert r.exit_code == 0, r.output
    track = {n: np.loadtxt(tmp_path / n / "trajectory.csv", delimiter=",", skiprows=1) for n in ("turned", "plain", "proc")}
    np.testing.assert_allclose(track["proc"], track["turned"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(track["turned"][:, :4], track["plain"][:, :4], atol=1e-9, rtol=0)
    turn = resolve_shape("L+turns:5").turn[track["plain"][:, 1].astype(int)]
    want = np.angle(np.exp(1j * (track["plain"][:, 4] - turn * np.pi / 2)))
    np.testing.assert_allclose(np.angle(np.exp(1j * (track["turned"][:, 4] - want))), 0.0, atol=2e-7)  # the file keeps 7 decimals
    a, b = runs["turned"], runs["plain"]
    assert a.agreed_direction == b.agreed_direction == 1
    assert [m.final.direction for m in a.modules] == [m.final.direction for m in b.modules]
    assert a.crawl.direction_history == b.crawl.direction_history


def test_a_module_that_takes_a_new_frame_keeps_driving_its_links_as_before():
    """When the robot's frame reaches a module turned an odd number of quarter turns from
    the one it held, the robot's x and y change places in it: the fields that drive its own
    links carry on (Alg. 1 at a tiny α moves them by next to nothing meanwhile)."""
    from module_node.core.frames import swapped
    from orchestrator.engines.batch import Rounds
    from orchestrator.engines.batch import true_readings

    cc = consensus_config("comb+turns:5", light="7.3,2.1", seed=3, gait="heading", direction="adaptive")
    fleet = Fleet.of([cc.shape])
    run = Rounds(fleet, true_readings(cc), "sync", rule=RULES["adaptive"], alpha=1e-9, seeds=3, gait="heading")

    def own():
        return swapped(np.stack([run.phi, run.phi_y], 1), run.frame[:, 1] % 2 == 1)

    before, moved = own(), 0
    for _ in range(cc.shape.diameter + 2):
        k = run.frame[:, 1].copy()
        run.iterate()
        moved += int((run.frame[:, 1] % 2 != k % 2).sum())
        now = own()
        assert np.abs(now - before).max() < 0.1
        before = now
    assert moved > 0 and (run.frame[:, 0] == 0).all()


@pytest.mark.e2e
def test_a_turned_robot_on_the_heading_gait_walks_the_same_path_over_processes_and_in_process(tmp_path):
    """`amorph run`'s default gait on L with its modules turned at random: the modules agree
    on a frame from their faces, and module processes walk the in-process path (1e-6)."""
    from orchestrator import api

    rc = api.run_config(api.consensus_config("L+turns:5", light="6,4", seed=2, **MAIN_JOB), cycles=1, warmup=0)
    mine = api.run(rc, tmp_path / "mine", engine="inprocess")
    r = CliRunner().invoke(app, ["run", "--shape", "L+turns:5", "--light", "6,4", "--seed", "2", "--cycles", "1",
                                 "--warmup", "0", "--no-pictures", "--out", str(tmp_path / "proc")])
    assert r.exit_code == 0, r.output
    track = [np.loadtxt(tmp_path / n / "trajectory.csv", delimiter=",", skiprows=1) for n in ("mine", "proc")]
    np.testing.assert_allclose(track[0], track[1], atol=1e-6, rtol=0)
    assert mine.crawl.fields["in_step_s"] is not None  # both fields came in step
