"""Crashed, hung and restarted modules (small seeded versions; the square-6 ones are slow)."""
from __future__ import annotations

import pytest
from typer.testing import CliRunner

from module_node.conformance import expected_directions
from module_node.sensing import Light, sense_grid
from module_node.shapes import resolve_shape
from orchestrator.cli import app
from tests.helpers import module_processes, pid_alive, read_json, unique_light

pytestmark = pytest.mark.e2e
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


def survivors_agree(s):
    dirs = {m["final"]["direction"] for m in s["modules"] if m["alive"]}
    return dirs


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("when", [0.0, 2.0])  # during direction consensus, and after agreement
def test_r1_killed_module_is_detected_and_the_rest_agree(tmp_path, mode, when):
    s, light = run_with(tmp_path, "square-4", mode, f"kill:5@{when}")
    assert s["status"] == "converged"
    assert s["alive"] == [i for i in range(16) if i != 5]
    assert s["modules"][5]["alive"] is False
    lost = [d for d in s["detections"] if d["neighbour"] == 5 and d["event"] == "lost"]
    assert {d["module"] for d in lost} == {1, 4, 6, 9}  # every neighbour noticed
    assert all(d["after_fault_s"] is not None and d["after_fault_s"] < 0.1 for d in lost), lost
    assert len(survivors_agree(s)) == 1 and survivors_agree(s) <= sensed_expected("square-4", light)
    assert s["phase_error_ratio"] < 0.05
    assert len(s["reagreement_iterations"]) == 1


def test_r1_three_kills_split_the_robot_and_each_part_agrees(tmp_path):
    # Killing 1, 5 and 9 of a 4-wide square... leaves column 0 (0, 4, 8, 12 minus 4, 8?) —
    # here: kill the whole of column 1 but 13, splitting {0, 4, 8, 12} from the rest.
    s, light = run_with(tmp_path, "square-4", "async", "kill:1@1", "kill:5@1", "kill:9@1", "kill:13@1.2")
    assert s["status"] == "converged"
    assert set(s["alive"]) == set(range(16)) - {1, 5, 9, 13}
    left = {s["modules"][i]["final"]["direction"] for i in (0, 4, 8, 12)}
    right = {s["modules"][i]["final"]["direction"] for i in (2, 3, 6, 7, 10, 11, 14, 15)}
    assert len(left) == 1 and len(right) == 1
    assert s["phase_error_ratio"] < 0.05


def test_r2_hung_module_is_detected_and_the_rest_converge(tmp_path):
    s, _ = run_with(tmp_path, "square-4", "sync", "stop:6@1.5")
    assert s["status"] == "converged" and 6 not in s["alive"]
    lost = [d for d in s["detections"] if d["neighbour"] == 6 and d["event"] == "lost"]
    assert lost and all(d["after_fault_s"] < 1.5 for d in lost), lost
    assert s["phase_error_ratio"] < 0.05


def test_r3_restarted_module_rejoins_and_falls_into_phase(tmp_path):
    s, light = run_with(tmp_path, "square-4", "async", "kill:6@1.5", "restart:6@3")
    assert s["status"] == "converged" and 6 in s["alive"]
    assert [d["event"] for d in s["detections"] if d["module"] == 2 and d["neighbour"] == 6] == ["lost", "back"]
    assert len(survivors_agree(s)) == 1 and survivors_agree(s) <= sensed_expected("square-4", light)
    assert s["phase_error_ratio"] < 0.05


def test_process_faults_need_processes(tmp_path):
    r = runner.invoke(app, ["consensus", "--shape", "L", "--fault", "kill:1@1", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--engine processes" in r.output
