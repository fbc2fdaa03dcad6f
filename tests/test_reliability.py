"""Crashed, hung and restarted modules (small seeded versions on square-3, nine processes;
the square-6 ones are slow)."""
from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from orchestrator.conformance import expected_directions
from module_node.sensing import Light, sense_grid
from module_node.shapes import resolve_shape
from module_node.wire.messages import SCHEMA
from orchestrator.cli import app
from orchestrator.experiments.reliability import DETECT_BOUND_S, LEASE_S
from orchestrator.supervision.launch import module_processes, pid_alive
from tests.helpers import read_json, unique_light

pytestmark = pytest.mark.e2e
# Detections are judged by who noticed what, in which order, and against bounds derived
# from the lease every process is given (orchestrator/experiments/reliability.py), not
# against the milliseconds an idle machine takes: every neighbour of the module, and no
# other module, notices it go exactly once, after the fault and within two leases (which
# holds by construction on a busy machine); a hung one not before half a lease, since its
# link stays open until the lease runs out (a busy machine only makes that later).
HUNG_NOT_BEFORE_S = 0.5 * LEASE_S
runner = CliRunner()


def run_with(tmp_path, shape, mode, *faults, light=None, period=0.03):
    light = light or unique_light(shape)
    args = ["consensus", "--engine", "processes", "--shape", shape, "--mode", mode, "--light", light,
            "--period", str(period), "--timeout", "120", "--no-live", "--out", str(tmp_path)]
    for f in faults:
        args += ["--fault", f]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    s = read_json(tmp_path / "summary.json")
    assert not any(pid_alive(p) for p in s["pids"] if p), "a module outlived the command"
    assert module_processes(s["robot"]) == []
    return s, light


def sensed_expected(shape_name, light):
    """Directions a live or dead non-outlier module sensed as the highest."""
    shape = resolve_shape(shape_name)
    x, y = (float(v) for v in light.split(","))
    d, c = sense_grid(Light(x, y), shape.positions)
    return expected_directions(d, c, shape.neighbours, 0.4)


def assert_noticed(s, victim: int, neighbours: set[int], events: list[str], earliest: float = 0.0):
    """Every module in ``neighbours`` saw ``victim``'s liveliness go through ``events`` (in
    that order: "lost", or "lost" then "back"), each after the fault it follows, a loss in
    [``earliest``, two leases); no other module saw anything of it."""
    seen = {}
    for d in s["detections"]:
        if d["neighbour"] == victim:
            seen.setdefault(d["module"], []).append(d)
    assert set(seen) == neighbours, seen
    for m, ds in seen.items():
        assert [d["event"] for d in ds] == events, (m, ds)
        for d in ds:
            assert d["fault"] is not None and d["after_fault_s"] is not None and d["after_fault_s"] >= 0, d
            if d["event"] == "lost":
                assert d["fault"].startswith(("kill", "stop")) and earliest <= d["after_fault_s"] < DETECT_BOUND_S, d
            else:
                assert d["fault"].startswith(("restart", "cont")), d


def survivors_agree(s):
    dirs = {m["final"]["direction"] for m in s["modules"] if m["alive"]}
    return dirs


# A kill during direction consensus and after agreement. The sync kill after agreement is the
# reliability experiment's R1 scenario on square-3: its quick run (tests/test_experiments.py)
# is judged with the helpers above, as are its R2 (SIGSTOP) and R3 (kill, then restart), so
# these three are not run again here.
@pytest.mark.parametrize("mode, when", [("sync", 0.0), ("async", 0.0), ("async", 2.0)])
def test_r1_killed_module_is_detected_and_the_rest_agree(tmp_path, mode, when):
    s, light = run_with(tmp_path, "square-3", mode, f"kill:4@{when}")
    assert s["status"] == "converged"
    assert s["alive"] == [i for i in range(9) if i != 4]
    assert s["modules"][4]["alive"] is False
    assert_noticed(s, 4, {1, 3, 5, 7}, ["lost"])  # every neighbour, once
    assert len(survivors_agree(s)) == 1 and survivors_agree(s) <= sensed_expected("square-3", light)
    assert s["phase_error_ratio"] < 0.05
    assert len(s["reagreement_iterations"]) == 1
    if when > 0:  # agreed before the kill: the figure is the first agreement's, and the kill broke nothing
        [victim] = [m for m in s["modules"] if not m["alive"]]
        assert s["direction_iterations"] <= victim["final"]["updates"]
        assert s["reagreement_iterations"] == [0.0]


def test_r1_three_kills_split_the_robot_and_each_part_agrees(tmp_path):
    # Kill the middle column (the last a little later), splitting {0, 3, 6} from {2, 5, 8}.
    s, light = run_with(tmp_path, "square-3", "async", "kill:1@1", "kill:4@1", "kill:7@1.2")
    assert s["status"] == "converged"
    assert set(s["alive"]) == set(range(9)) - {1, 4, 7}
    left = {s["modules"][i]["final"]["direction"] for i in (0, 3, 6)}
    right = {s["modules"][i]["final"]["direction"] for i in (2, 5, 8)}
    assert len(left) == 1 and len(right) == 1
    for victim, live_neighbours in ((1, {0, 2}), (4, {3, 5}), (7, {6, 8})):  # as the survivors saw it
        assert_noticed(s, victim, live_neighbours, ["lost"])
    assert s["phase_error_ratio"] < 0.05


def test_process_faults_need_processes(tmp_path):
    r = runner.invoke(app, ["consensus", "--shape", "L", "--fault", "kill:1@1", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--engine processes" in r.output


def test_f2_nan_inf_and_out_of_range_sensors_are_rejected(tmp_path):
    light = unique_light("square-3")
    s, _ = run_with(tmp_path, "square-3", "sync", "sensor:1:nan", "sensor:4:stuck:inf", "sensor:7:stuck:5",
                    light=light)
    assert s["status"] == "converged" and s["alive"] == list(range(9))
    for i in (1, 4, 7):
        assert s["modules"][i]["initial"]["confidence"] is None  # no reading at all
    # The rest decide as if those three had no sensor.
    shape = resolve_shape("square-3")
    x, y = (float(v) for v in light.split(","))
    d, c = sense_grid(Light(x, y), shape.positions)
    c = c.astype(float)
    c[[1, 4, 7]] = float("nan")
    assert s["agreed_direction"] in expected_directions(d, c, shape.neighbours, 0.4)


def test_s3_malformed_messages_are_dropped_and_counted(tmp_path):
    import zenoh

    from module_node.transport import ZenohOptions, open_session
    from module_node.wire.keys import Keys
    from orchestrator.supervision.host import query_infos, query_states
    from tests.helpers import start_amorph, wait_for
    import signal

    out = tmp_path / "held"
    p = start_amorph("consensus", "--engine", "processes", "--shape", "square-3", "--light", "east",
                     "--hold", 120, "--timeout", 120, "--period", 0.02, "--no-live", "--out", out)
    try:
        run = wait_for(lambda: read_json(out / "run.json"), 60, "run.json")
        keys = Keys(run["robot"])
        with open_session(ZenohOptions(mode="client", connect=(run["endpoint"],))) as s:
            wait_for(lambda: len(query_states(s, keys)) == 9, 60, "all nine modules")
            junk = [b"", b"\xc1\xc1", b"\x93\x01\x02\x03", b"\x81\xa1v\x01", b"x" * 9000,
                    __import__("msgpack").packb({"v": SCHEMA, "t": "state", "module": 4, "seq": 1, "direction": 1,
                                                 "confidence": float("nan"), "tie": 0.0, "sensed": 0.5,
                                                 "phase": 0.0})]
            for payload in junk:
                for key in (keys.state(4), keys.sense(1), keys.faces(1), keys.fault(1)):
                    s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            # Module 1 hears 4's state key? No: its neighbours are 0, 2 and 4 — yes, 4 is below it.
            want = len(junk) * 4  # state (from "4"), sense, faces, fault: all to module 1
            infos = wait_for(lambda: (lambda i: i if i.get(1) and i[1].dropped >= want else None)(
                query_infos(s, keys)), 30, "module 1 to count the junk")
            assert infos[1].dropped == want
            assert len(query_states(s, keys)) == 9  # nobody crashed
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)
    assert module_processes(run["robot"]) == []


def _module_track(out, m):
    rows = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    return rows[rows[:, 1] == m]


def test_run_killed_module_is_passive_weight_and_a_restart_rejoins(tmp_path):
    """`amorph run` with process faults on the sim clock: the dead module's body is dragged
    along by the others, its neighbours notice within 100 ms, and its restart walks again."""
    from tests.test_physics import amorph_run

    s = amorph_run(tmp_path / "kill", "--shape", "square-3", "--light", "east", "--cycles", 2,
                   "--fault", "kill:4@2", "--no-pictures")
    assert [f["spec"] for f in s["faults"]] == ["kill:4@2"] and s["faults"][0]["done_at"] >= 2.0
    assert s["alive"] == [0, 1, 2, 3, 5, 6, 7, 8] and s["modules"][4]["alive"] is False
    lost = [d for d in s["detections"] if d["neighbour"] == 4 and d["event"] == "lost"]
    assert {d["module"] for d in lost} == {1, 3, 5, 7}
    assert len(lost) == 4 and all(0 <= d["after_fault_s"] < DETECT_BOUND_S for d in lost), lost
    assert s["agreed_direction"] == 1 and s["efficiency"] > 0.3  # the rest walk, carrying it
    dead = _module_track(tmp_path / "kill", 4)
    assert dead[-1, 2] - dead[0, 2] > 0.1  # its body came along (x, m)
    assert module_processes(s["robot"]) == []

    s = amorph_run(tmp_path / "restart", "--shape", "square-3", "--light", "east", "--cycles", 2,
                   "--fault", "kill:4@2", "--fault", "restart:4@5", "--no-pictures")
    assert 4 in s["alive"] and s["modules"][4]["alive"] is True
    assert [d["event"] for d in s["detections"] if d["module"] == 1 and d["neighbour"] == 4] == ["lost", "back"]
    assert s["modules"][4]["final"]["direction"] == 1  # it adopted the agreed direction
    assert s["phase_error_ratio"] < 0.05  # and fell back into phase
    assert module_processes(s["robot"]) == []


@pytest.mark.slow
def test_every_reliability_scenario_on_square_6(tmp_path):
    """The full-size scenarios behind docs/reliability.md (about 3 minutes)."""
    r = runner.invoke(app, ["experiment", "reliability", "--out", str(tmp_path)])
    res = read_json(tmp_path / "results.json")
    assert r.exit_code == 0, r.output
    assert res["shape"] == "square-6" and res["all_pass"] and len(res["scenarios"]) == 16
    kill3 = res["scenarios"]["R1-kill-3-during"]
    assert sorted(kill3["components"]) == [1, 32]  # module 0 cut off, agreeing on its own
