"""End-to-end: real module processes over real zenoh on loopback."""
from __future__ import annotations

import signal
import uuid

import pytest
from typer.testing import CliRunner


from orchestrator.conformance import check_summary
from module_node.transport import ZenohOptions, open_session
from module_node.wire.keys import Keys
from orchestrator.cli import app
from orchestrator.supervision.host import query_infos, query_states
from orchestrator.supervision.launch import module_processes, pid_alive
from tests.helpers import amorph, read_json, start_amorph, unique_light, wait_for

pytestmark = pytest.mark.e2e
runner = CliRunner()


def robot_id() -> str:
    return "t" + uuid.uuid4().hex[:10]


def consensus(out, *args):
    r = runner.invoke(app, ["consensus", "--out", str(out), "--no-live", *map(str, args)])
    assert r.exit_code == 0, r.output
    return read_json(out / "summary.json")


# Sync on every shape: the same rounds as the batch engine, round for round. Async, where
# only the outcome can be compared, on the two hardest robots: fig4 with a stuck sensor and
# the 30 modules of random-30 (async module processes on square-3 are also run by
# tests/test_link.py and tests/test_reliability.py, on fig4 by the accelerated rule's test below).
CASES = [(s, "sync") for s in ("single", "pair-along", "L", "fig4", "square-4", "random-30")] + \
    [("fig4", "async"), ("random-30", "async")]


@pytest.mark.parametrize("shape, mode", CASES)
def test_processes_agree_with_batch(tmp_path, shape, mode):
    light = unique_light(shape)
    fault = ["--fault", "sensor:3:stuck:1.0:north"] if shape in ("fig4", "random-30") else []
    common = ["--shape", shape, "--mode", mode, "--light", light, "--seed", 4, *fault]
    batch = consensus(tmp_path / "batch", "--engine", "batch", *common)
    robot = robot_id()
    # 30 processes at 50 updates/s would be near what two cores carry (docs/benchmarks.md):
    # starved for a lease, a module would be taken for dead. Rounds, not seconds, are judged.
    period = 0.05 if shape == "random-30" else 0.02
    proc = consensus(tmp_path / "proc", "--engine", "processes", "--robot", robot,
                     "--period", period, "--timeout", 120, *common)
    assert proc["engine"] == "processes" and proc["status"] == "converged"
    assert proc["agreed"] and proc["agreed_direction"] == batch["agreed_direction"]
    assert proc["phase_error_ratio"] < 0.05
    # The engine-equivalence table's processes cell: one set of rules and keyed draws, so
    # the same start, and in sync rounds the same rounds (tests/test_equivalence.py has the rest).
    for mine, theirs in zip(proc["modules"], batch["modules"]):
        assert abs(mine["initial"]["phase"] - theirs["initial"]["phase"]) <= 1e-9
    if mode == "sync":
        assert (proc["direction_iterations"], proc["phase_t_min"]) == \
            (batch["direction_iterations"], batch["phase_t_min"])
    report = check_summary(proc)
    assert report.ok, report.problems
    assert len(proc["pids"]) == proc["modules"].__len__()
    assert isinstance(proc["wall_seconds"], float) and proc["dropped_messages"] == 0
    assert not any(pid_alive(p) for p in proc["pids"]), "a module outlived the command"
    assert module_processes(robot) == []


@pytest.mark.parametrize("mode, loss", [("sync", 0.0), ("async", 0.3)])
def test_accelerated_phase_rule_over_processes(tmp_path, mode, loss):
    """fig4 as module processes, from the same initial phases under both rules (each module
    draws its own from the seed): the accelerated rule falls into step in fewer rounds than
    Alg. 1, sync, and async with 30 % of the neighbour states lost."""
    t = {}
    for rule in ("paper", "accelerated"):
        robot = robot_id()
        # The accelerated rule measures lags in its own update intervals, so a module starved
        # of CPU beside the suite's other process tests skews them: at 50 updates/s it once
        # fell behind Alg. 1 there (136 against 128 rounds), at 20/s a stall is a smaller
        # share of a period. Rounds, not seconds, are judged either way.
        s = consensus(tmp_path / rule, "--engine", "processes", "--robot", robot, "--shape", "fig4",
                      "--mode", mode, "--loss", loss, "--seed", 2, "--period", 0.05, "--timeout", 120,
                      "--phase-rule", rule)
        assert s["status"] == "converged" and s["phase_rule"] == rule
        assert s["phase_error_ratio"] < 0.05 and module_processes(robot) == []
        t[rule] = s["phase_t_min"]
    assert 0 < t["accelerated"] < t["paper"], t


def _held_robot(tmp_path, *args):
    """Start `amorph consensus --engine processes --hold` and wait for its run.json."""
    out = tmp_path / "held"
    robot = robot_id()
    p = start_amorph("consensus", "--engine", "processes", "--robot", robot, "--out", out,
                     "--hold", 120, "--timeout", 120, "--period", 0.02, "--no-live", *args)
    run = wait_for(lambda: read_json(out / "run.json"), 60, "run.json")
    return p, run, out


def _stop(p):
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)


def test_decentralization_each_module_hears_only_its_neighbours(tmp_path):
    shape = "fig4"
    p, run, out = _held_robot(tmp_path, "--shape", shape, "--light", unique_light(shape))
    try:
        keys = Keys(run["robot"])
        with open_session(ZenohOptions(mode="client", connect=(run["endpoint"],))) as s:
            wait_for(lambda: len(query_states(s, keys)) == 14 and
                     min(st.seq for st in query_states(s, keys).values()) > 20, 60,
                     "every module past 20 updates")
            infos = query_infos(s, keys)
        from module_node.shapes import resolve_shape

        sh = resolve_shape(shape)
        assert set(infos) == set(range(sh.n))
        for i, info in infos.items():
            nbs = [int(j) for j in sh.neighbours[i] if j >= 0]
            allowed = {keys.state(j) for j in nbs} | {keys.alive(j) for j in nbs} | \
                {keys.sense(i), keys.faces(i), keys.fault(i)}
            assert set(info.subscriptions) == allowed, (i, info.subscriptions)
            assert not any("*" in sub for sub in info.subscriptions)
            heard_states = {k for k in info.received if k.endswith("/state")}
            assert heard_states == {keys.state(j) for j in nbs}, (i, info.received)
            assert info.dropped == 0
    finally:
        _stop(p)
    assert module_processes(run["robot"]) == []


def test_status_and_inject_change_a_held_robots_outcome(tmp_path):
    # A line lit from the west: everyone agrees on west. Then module 4's sensor is made to
    # read 0.98 toward north — not an outlier next to its 0.9-ish neighbours, and higher than
    # every real reading — so the robot must swing to north.
    p, run, out = _held_robot(tmp_path, "--shape", "line-5", "--light", "-1.5,0")
    try:
        robot = run["robot"]
        keys = Keys(robot)
        with open_session(ZenohOptions(mode="client", connect=(run["endpoint"],))) as s:
            wait_for(lambda: {st.direction for st in query_states(s, keys).values()} == {2}
                     and len(query_states(s, keys)) == 5, 60, "agreement on west")
            r = amorph("status", "--robot", robot, "--connect", run["endpoint"])
            assert r.stdout.count("west") == 5
            assert amorph("status", "--robot", robot).returncode == 0  # found by robot id alone
            r = amorph("inject", "--robot", robot, "sensor:1:stuck:0.98:north")
            assert "injected sensor:1:stuck:0.98:3" in r.stdout
            wait_for(lambda: {st.direction for st in query_states(s, keys).values()} == {3}, 60,
                     "the robot to follow the injected reading north")
            bad = amorph("inject", "--robot", robot, "sensor:9:nan", check=False)
            assert bad.returncode == 2 and "no running module [9]" in bad.stderr
    finally:
        _stop(p)
    assert p.returncode == 130 or p.returncode == 0
    assert module_processes(run["robot"]) == []


def test_ctrl_c_leaves_no_process(tmp_path):
    p, run, out = _held_robot(tmp_path, "--shape", "square-3", "--light", "east")
    wait_for(lambda: len(module_processes(run["robot"])) == 9, 60, "nine module processes")
    p.send_signal(signal.SIGINT)
    p.wait(timeout=30)
    assert p.returncode == 130
    assert "interrupted" in p.stderr.read()
    wait_for(lambda: module_processes(run["robot"]) == [], 10, "no module process left")


def test_crashed_module_is_reported_and_the_rest_stopped(tmp_path):
    p, run, out = _held_robot(tmp_path, "--shape", "square-3", "--light", "east")
    pids = wait_for(lambda: module_processes(run["robot"]) if len(module_processes(run["robot"])) == 9 else None,
                    60, "nine module processes")
    import os

    victim = sorted(pids)[4]
    os.kill(victim, signal.SIGKILL)
    p.wait(timeout=60)
    err = p.stderr.read()
    assert p.returncode == 1, err
    assert "exited with code -9" in err
    wait_for(lambda: module_processes(run["robot"]) == [], 10, "no module process left")


def test_timeout_reports_no_agreement(tmp_path):
    out = tmp_path / "t"
    r = runner.invoke(app, ["consensus", "--engine", "processes", "--shape", "line-6", "--light",
                            unique_light("line-6"), "--period", 0.5, "--timeout", 0.3,
                            "--no-live", "--out", str(out)])
    assert r.exit_code == 0, r.output
    s = read_json(out / "summary.json")
    assert s["status"] == "timeout" and s["agreed"] is False and s["phase_t_min"] is None
    assert not any(pid_alive(pid) for pid in s["pids"])


def test_bad_endpoint_and_robot_id_exit_2(tmp_path):
    for args, what in [(["--listen", "nonsense"], "--listen"), (["--robot", "a/b"], "--robot"),
                       (["--spawn", "0-99"], "--spawn"),
                       (["--zenoh-config", str(tmp_path / "none.json5")], "--zenoh-config")]:
        r = runner.invoke(app, ["consensus", "--engine", "processes", "--shape", "L",
                                "--out", str(tmp_path / "o"), *args])
        assert r.exit_code == 2 and what in r.output, (args, r.output)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'router', nonsense_key: 1 }")
    r = runner.invoke(app, ["consensus", "--engine", "processes", "--shape", "L", "--out",
                            str(tmp_path / "o"), "--zenoh-config", str(bad)])
    assert r.exit_code == 2 and "--zenoh-config" in r.output


@pytest.mark.e2e
def test_launch_refuses_modules_that_already_run(tmp_path):
    """`amorph launch` of ids whose module processes are up (the orchestrator's own, or an
    earlier launch's) exits 2 and starts nothing: two processes would speak as one module."""
    robot = robot_id()
    out = tmp_path / "run"
    p = start_amorph("consensus", "--engine", "processes", "--shape", "square-3", "--robot", robot,
                     "--spawn", "0-4", "--timeout", 60, "--no-live", "--out", out)
    try:
        run = wait_for(lambda: read_json(out / "run.json"), 60, "run.json")
        wait_for(lambda: len(module_processes(robot)) == 5, 60, "the orchestrator's five modules")
        r = amorph("launch", "--robot", robot, "--connect", run["endpoint"], "--ids", "3-6",
                   "--logs", tmp_path / "b-logs", check=False)
        assert r.returncode == 2 and "modules 3, 4 of robot" in r.stderr and "already run" in r.stderr, r.stderr
        assert len(module_processes(robot)) == 5
        r = amorph("launch", "--robot", robot, "--connect", run["endpoint"], "--ids", "7-5",
                   "--logs", tmp_path / "b-logs", check=False)
        assert r.returncode == 2 and "--ids '7-5'" in r.stderr, r.stderr
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=60)
    wait_for(lambda: not module_processes(robot), 30, "no module process left")
