"""The suite's tiers (tests/conftest.py): a test that starts a process, a zenoh session or
PyBullet is marked e2e from what it calls, or fails if it is not; `scripts/test --fast`
runs the rest. Held on a small suite of its own, run by pytest in a process of its own."""
from __future__ import annotations

import pytest

from tests.helpers import ROOT

pytest_plugins = ["pytester"]
pytestmark = pytest.mark.e2e  # it runs pytest in a process of its own

SUITE = '''
import importlib

import pytest


def hidden(module, name):  # a path the marking cannot see
    return getattr(importlib.import_module(module), name)


def test_a_hidden_process():
    hidden("subprocess", "run")(["true"])


def test_a_hidden_process_whose_error_is_swallowed():
    try:
        hidden("subprocess", "run")(["true"])
    except Exception:
        pass


def test_a_hidden_pybullet():
    hidden("sim_bridge.world", "disconnect")(hidden("sim_bridge.world", "connect")())


def test_a_hidden_zenoh_session():
    from module_node.transport import ZenohOptions

    hidden("module_node.transport", "open_session")(ZenohOptions(mode="peer")).close()


def _nothing():
    pass


def test_a_hidden_worker_process():
    ctx = hidden("multiprocessing", "get_context")("spawn")
    p = ctx.Process(target=_nothing)
    p.start()
    p.join()


def spawn_helper():
    import subprocess

    subprocess.run(["true"], check=True)


def test_through_a_helper():
    spawn_helper()


@pytest.fixture
def session():
    from module_node.transport import ZenohOptions, open_session

    with open_session(ZenohOptions(mode="peer")) as s:
        yield s


def test_through_a_fixture(session):
    assert session is not None


@pytest.mark.e2e
def test_marked():
    hidden("subprocess", "run")(["true"], check=True)


def test_pure():
    assert sum(range(4)) == 6
'''

HIDDEN = ["test_a_hidden_process", "test_a_hidden_process_whose_error_is_swallowed", "test_a_hidden_pybullet",
          "test_a_hidden_zenoh_session", "test_a_hidden_worker_process"]


@pytest.fixture
def suite(pytester, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    pytester.makepyfile(test_suite=SUITE)
    pytester.makeini("[pytest]\nmarkers =\n    e2e: starts things\n    slow: long\n")
    return pytester


def outcomes(result) -> dict[str, str]:
    out = {}
    for line in result.outlines:
        for word in ("PASSED", "FAILED", "ERROR"):
            if line.startswith(word + " ") and "::" in line:
                out[line.split("::")[1].split(" ")[0]] = word
    return out


def test_a_test_that_starts_something_unmarked_fails_and_one_that_shows_it_is_marked(suite):
    r = suite.runpytest_subprocess("-p", "tests.conftest", "-rA", "-p", "no:cacheprovider")
    assert outcomes(r) == {**{name: "FAILED" for name in HIDDEN}, "test_through_a_helper": "PASSED",
                           "test_through_a_fixture": "PASSED", "test_marked": "PASSED",
                           "test_pure": "PASSED"}, r.outlines
    said = "\n".join(r.outlines)
    for what in ("starts subprocess.Popen true", "starts pybullet.connect", "starts zenoh.open",
                 "starts multiprocessing SpawnProcess"):
        assert f"is not marked e2e but {what}: mark it @pytest.mark.e2e" in said, what


def test_the_fast_tier_leaves_out_what_is_marked(suite):
    r = suite.runpytest_subprocess("-p", "tests.conftest", "-m", "not e2e and not slow", "--collect-only", "-q",
                                   "-p", "no:cacheprovider")
    collected = {line.split("::")[1] for line in r.outlines if "::" in line}
    assert collected == {*HIDDEN, "test_pure"}, r.outlines
