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
from module_node.core.draws import Draws, id_rank, pick
from module_node.core.rules import RULES
from module_node.shapes import resolve_shape
from orchestrator.cli import app
from orchestrator.config import consensus_config, direction_iteration_cap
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
    a, b = out
    assert a.agreed and b.agreed and a.agreed_direction == b.agreed_direction in (1, 3)
    assert (a.direction_iterations, a.phase_t_min) == (b.direction_iterations, b.phase_t_min)
    np.testing.assert_allclose([m.final.phase for m in a.modules], [m.final.phase for m in b.modules], atol=1e-9)
    assert [m.final.direction for m in a.modules] == [m.final.direction for m in b.modules]


@settings(max_examples=60)
@given(st.permutations(range(4)), st.integers(0, 2**32))
def test_a_tie_between_neighbours_is_drawn_by_their_ids_whichever_faces_they_touch(perm, seed):
    """Which of several equally good neighbours' values a module takes depends on the
    neighbours, not on the faces they came in by."""
    ids = np.array([[7, 3, 9, 5]])
    top = np.array([[False, True, True, False, True, True]])  # own candidates, then faces
    perm = list(perm)
    draws = Draws(seed, 1, [0], [4])
    c = pick(draws, top, id_rank(ids, np.ones((1, 4), bool), 2))[0]
    c2 = pick(Draws(seed, 1, [0], [4]), top[:, [0, 1] + [2 + p for p in perm]],
              id_rank(ids[:, perm], np.ones((1, 4), bool), 2))[0]
    who = lambda col, order: "own" if col < 2 else int(ids[0, order[col - 2]])
    assert who(c, [0, 1, 2, 3]) == who(c2, perm)


@pytest.mark.parametrize("args, what", [
    (["run", "--shape", "fig4+turns:3"], "turned"),
    (["consensus", "--engine", "processes", "--shape", "L+turns:1"], "turned"),
    (["experiment", "direction-scaling", "--engine", "processes", "--turn-modules", "1"], "--turn-modules"),
])
def test_engines_that_do_not_turn_modules_yet_refuse_a_turned_robot(tmp_path, args, what):
    r = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and what in r.output, r.output
    assert not (tmp_path / "x").exists()


def test_a_turned_shape_still_walks_the_same_world_graph():
    s = resolve_shape("fig4+turns:5")
    assert s.turns and sorted(map(sorted, s.own_neighbours.tolist())) == sorted(map(sorted, resolve_shape("fig4").neighbours.tolist()))
