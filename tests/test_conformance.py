"""The conformance checker catches each kind of failure."""
import copy

import numpy as np
import pytest

from orchestrator.conformance import check_summary, expected_directions
from module_node.shapes import resolve_shape
from module_node.sensing import parse_light
from orchestrator.config import ConsensusConfig
from orchestrator.engines.batch import Fleet, run_batch


@pytest.fixture(scope="module")
def good():
    return run_batch(ConsensusConfig(shape=resolve_shape("ladder"), light=parse_light("6,-1"), seed=2)).to_dict()


def test_good_run_conforms(good):
    r = check_summary(good)
    assert r.ok and r.expected == {1}, r.problems


def test_disagreement_is_caught(good):
    bad = copy.deepcopy(good)
    bad["modules"][0]["final"]["direction"] = 1 if good["agreed_direction"] != 1 else 2
    r = check_summary(bad)
    assert not r.ok and not r.agreed


def test_wrong_direction_is_caught(good):
    bad = copy.deepcopy(good)
    wrong = 1 if good["agreed_direction"] != 1 else 2
    for m in bad["modules"]:
        m["final"]["direction"] = wrong
    bad["agreed_direction"] = wrong
    r = check_summary(bad)
    assert r.agreed and not r.direction_ok and not r.ok


def test_unsatisfied_phases_are_caught(good):
    bad = copy.deepcopy(good)
    for m in bad["modules"]:
        m["final"]["phase"] = m["initial"]["phase"]
    r = check_summary(bad)
    assert not r.phase_ok and not r.ok


def test_the_expected_directions_of_many_robots_are_each_robots_own():
    """Rule 1 judged over many robots at once gives each robot what it gives alone."""
    from orchestrator.conformance import expected_directions_of

    rng = np.random.default_rng(3)
    robots, shapes = [], []
    for k in range(40):
        shape = resolve_shape(f"random-{rng.integers(1, 30)}:{k}")
        shapes.append(shape)
        conf = rng.integers(0, 6, shape.n) / 5.0
        conf[rng.random(shape.n) < 0.1] = np.nan
        conf[rng.integers(shape.n)] = 1.0  # now and then an outlier
        robots.append((rng.integers(1, 5, shape.n), conf, shape.neighbours))
    want = [expected_directions(d, c, nb, 0.4) for d, c, nb in robots]
    fleet = Fleet.of(shapes)
    got = expected_directions_of(np.concatenate([d for d, _, _ in robots]), np.concatenate([c for _, c, _ in robots]),
                                 fleet.neighbours, fleet.starts, 0.4)
    assert got == want
    assert sum(len(w) > 1 for w in want) and sum(not w for w in want) == 0
