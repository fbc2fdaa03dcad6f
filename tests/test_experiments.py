"""Small seeded versions of the scaling experiments (Fig. 10, 11), and every experiment's
quick version through `amorph experiment all --quick`; the full ones are slow."""
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

import orchestrator.cli.experiment as experiment_cli
from orchestrator.cli import app
from orchestrator.experiments.presets import PRESETS
from orchestrator.experiments.reliability import DETECT_BOUND_S
from tests.helpers import read_json

runner = CliRunner()


def test_direction_scaling_small(tmp_path):
    r = runner.invoke(app, ["experiment", "direction-scaling", "--trials", "300", "--seed", "1",
                            "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["correct_fraction"] == 1.0
    assert res["trials_with_outlier"] > 0
    assert len(res["rows"]) == 600
    assert {"trial", "mode", "modules", "diameter", "iterations", "correct"} <= set(res["rows"][0])
    assert res["fits"]["async"]["slope"] < res["fits"]["sync"]["slope"] <= 1.0
    assert (tmp_path / "direction_scaling.png").stat().st_size > 10_000


@pytest.mark.e2e
def test_direction_scaling_over_processes_runs_again_what_another_seed_changed(tmp_path):
    """Kept process trials are the robots of their own seed: with another --seed into the
    same --out every trial runs again, on the robot the batch engine ran too. Every module
    of every trial is turned at random (--turn-modules): each process reads the light by its
    own faces, a stuck sensor points its own way, and each robot agrees on a right direction
    in the world."""
    def scaling(seed: int) -> dict:
        r = runner.invoke(app, ["experiment", "direction-scaling", "--engine", "processes", "--trials", "3",
                                "--max-modules", "8", "--seed", str(seed), "--turn-modules", "1",
                                "--out", str(tmp_path)])
        assert r.exit_code == 0, r.output
        res = json.loads((tmp_path / "results.json").read_text())
        rows = res["rows"]
        assert res["turn_modules"] == 1 and res["correct_fraction"] == 1.0, res
        assert all(row["correct"] for row in rows), rows
        assert {(row["engine"], row["rule"]) for row in rows} == {("batch", "paper"), ("processes", "paper")}
        batch = {row["trial"]: row["modules"] for row in rows if row["engine"] == "batch"}
        ran = {}
        for t, n in batch.items():
            summary = tmp_path / "trials" / f"{t:05d}" / "summary.json"
            assert len(json.loads(summary.read_text())["modules"]) == n, (seed, t)  # the same robot
            ran[t] = summary.stat().st_mtime_ns
        return ran

    made = scaling(0)
    remade = scaling(1)
    assert set(remade) == set(made) and all(remade[t] != made[t] for t in made)
    assert scaling(1) == remade  # the same seed again: every trial kept


def test_direction_scaling_with_too_few_robots_for_a_line(tmp_path):
    """One trial per mode has no line to fit: null in results.json (JSON has no NaN), said
    in the report, no line in the plot; not a crash."""
    r = runner.invoke(app, ["experiment", "direction-scaling", "--trials", "1", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["fits"]["sync"] == {"slope": None, "intercept": None, "r2": None, "n": 1}
    assert "no line" in r.output and (tmp_path / "direction_scaling.png").is_file()


def test_phase_scaling_small(tmp_path):
    r = runner.invoke(app, ["experiment", "phase-scaling", "--inits", "8", "--max-modules", "40",
                            "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())
    sq, rd = res["connectivities"]["square"], res["connectivities"]["random"]
    assert sq["unconverged"] == 0 and rd["unconverged"] == 0
    assert sq["fit_means"]["slope"] > 0 and sq["fit_means"]["r2"] >= 0.9
    assert res["square_mean_over_random_mean"] < 1.0
    assert res["rule"] == "paper" and "baseline" not in res
    assert (tmp_path / "phase_scaling.png").stat().st_size > 10_000


@pytest.mark.parametrize("mode,loss", [("sync", "0"), ("async", "0.3")])
def test_phase_scaling_accelerated_beside_alg1(tmp_path, mode, loss):
    """--phase-rule accelerated: both rules on the same initialisations, the accelerated one
    faster at every size from 16 on and its advantage growing from 16 to 144 modules."""
    r = runner.invoke(app, ["experiment", "phase-scaling", "--inits", "4", "--max-modules", "144",
                            "--phase-rule", "accelerated", "--mode", mode, "--loss", loss,
                            "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["rule"] == "accelerated" and res["baseline"]["rule"] == "paper"
    assert res["loss"] == float(loss) and {row["rule"] for row in res["rows"]} == {"paper", "accelerated"}
    for conn in ("square", "random"):
        assert res["connectivities"][conn]["unconverged"] == 0
        assert res["baseline"]["connectivities"][conn]["unconverged"] == 0
        ratio = res["ratio"][conn]
        assert all(v < 1 for n, v in ratio.items() if int(n) >= 16)
    sq = res["ratio"]["square"]
    assert sq["144"] < sq["16"] and sq["100"] <= 0.5
    assert (tmp_path / "phase_scaling.png").stat().st_size > 10_000


@pytest.mark.slow
def test_direction_scaling_full(tmp_path):
    """The issue's figure: 5000 trials, every one correct, sync slope ≤ 1, async below it."""
    r = runner.invoke(app, ["experiment", "direction-scaling", "--trials", "5000", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["correct_fraction"] == 1.0
    assert res["fits"]["async"]["slope"] < res["fits"]["sync"]["slope"] <= 1.0


@pytest.mark.slow
def test_phase_scaling_full(tmp_path):
    r = runner.invoke(app, ["experiment", "phase-scaling", "--inits", "100", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["connectivities"]["square"]["fit_means"]["r2"] >= 0.9
    assert res["square_below_random_fraction"] == 1.0


def _phase_schemes(out: Path) -> None:
    """pair-along and L, coordinated faster than synchronized; the same command again with
    one trial missing runs that one only and gives the same results."""
    ps = read_json(out / "results.json")
    assert set(ps["shapes"]) == {"pair-along", "L"}
    for row in ps["shapes"].values():
        assert {"coordinated", "synchronized", "random"} <= set(row)
        assert row["coordinated"]["mean"] > row["synchronized"]["mean"]
    trials = sorted((out / "trials").glob("*.json"))
    assert len(trials) == 6
    stamp = {t: t.stat().st_mtime_ns for t in trials}
    trials[0].unlink()
    r = runner.invoke(app, ["experiment", "phase-schemes", "--shapes", "pair-along,L", "--cycles", "1",
                            "--seeds", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert trials[0].is_file()  # the missing trial ran again
    assert all(t.stat().st_mtime_ns == stamp[t] for t in trials[1:])  # the others were reused
    assert read_json(out / "results.json")["shapes"] == ps["shapes"]


def _aggregation(out: Path) -> None:
    agg = read_json(out / "results.json")
    assert set(agg["by_friction"]["0.6"]) >= {"1-one", "2-along", "4-across"}


def _reliability(out: Path) -> None:
    """Every scenario passes; R1 (kill after agreement), R2 and R3 are judged on their runs
    as tests/test_reliability.py judges its own (which leaves these three to this run); the
    same seed again keeps every verdict."""
    from tests.test_reliability import HUNG_NOT_BEFORE_S, assert_noticed, sensed_expected, survivors_agree

    rel = read_json(out / "results.json")
    assert rel["shape"] == "square-3" and rel["all_pass"] and rel["seed"] == 0
    assert {r["scenario"]["group"] for r in rel["scenarios"].values()} == {"R0", "F1", "R1", "R2", "R3", "R4", "R5"}
    kill = rel["scenarios"]["R1-kill-1-after"]
    assert kill["alive"] == [0, 1, 2, 3, 5, 6, 7, 8] and 0 <= kill["detect_max_s"] < DETECT_BOUND_S
    assert all(r["leftover_processes"] == 0 for r in rel["scenarios"].values())
    light = rel["light"]
    assert [r["scenario"]["faults"] for r in (rel["scenarios"][n] for n in ("R1-kill-1-after", "R2-stop", "R3-restart"))] \
        == [["kill:4@3"], ["stop:4@1.5"], ["kill:4@1", "restart:4@3"]]  # module 4: the middle one
    s = read_json(out / "runs" / "R1-kill-1-after" / "summary.json")
    assert s["status"] == "converged" and s["modules"][4]["alive"] is False
    assert_noticed(s, 4, {1, 3, 5, 7}, ["lost"])  # every neighbour, once
    assert len(survivors_agree(s)) == 1 and survivors_agree(s) <= sensed_expected("square-3", light)
    assert s["phase_error_ratio"] < 0.05
    # agreed before the kill: the figure is the first agreement's, and the kill broke nothing
    assert s["direction_iterations"] <= s["modules"][4]["final"]["updates"]
    assert s["reagreement_iterations"] == [0.0]
    s = read_json(out / "runs" / "R2-stop" / "summary.json")
    assert s["status"] == "converged" and 4 not in s["alive"]
    assert_noticed(s, 4, {1, 3, 5, 7}, ["lost"], earliest=HUNG_NOT_BEFORE_S)  # every neighbour, once
    assert s["phase_error_ratio"] < 0.05
    s = read_json(out / "runs" / "R3-restart" / "summary.json")
    assert s["status"] == "converged" and 4 in s["alive"]
    assert_noticed(s, 4, {1, 3, 5, 7}, ["lost", "back"])
    assert len(survivors_agree(s)) == 1 and survivors_agree(s) <= sensed_expected("square-3", light)
    assert s["phase_error_ratio"] < 0.05
    # The same seed again: every verdict kept, none run again.
    kept = {f: f.stat().st_mtime_ns for f in (out / "trials").glob("*.json")}
    r = runner.invoke(app, ["experiment", "reliability", "--quick", "--seed", "0", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert len(kept) == 7 and all(f.stat().st_mtime_ns == t for f, t in kept.items())


def _phototaxis(out: Path) -> None:
    pt = read_json(out / "results.json")
    assert [(r["shape"], r["placement"], r["fault"]) for r in pt["rows"]] == [
        ("L", "near", "none"), ("L", "near", "stuck-front")]
    for row in pt["rows"]:  # both reach the light and rest there, the stuck one included
        assert row["arrived"] and row["reached"] and row["time_over_ideal"] > 1.0, row
    assert pt["rows"][1]["following_faulty"] == 0.0  # never a step the stuck sensor's way
    assert pt["summary"]["arrived_fraction"] == 1.0


def _gathering(out: Path) -> None:
    ga = read_json(out / "results.json")
    # two 2×2 robots one behind the other, the front one's modules a quarter turn round, so
    # their own faces meet east to south: they latch, rest, and follow as one
    (row,) = ga["rows"]
    assert row["layout"] == "behind-turned1" and row["ok"] and row["latches"] >= 1 and row["parts_at_end"] == 1, row
    assert row["offset_error_rad_max"] < 0.3 and row["speed_vs_one_module"] >= 0.5


#: What each experiment's quick run must show beyond its results.json and its figure.
QUICK_CHECKS = {"phase-schemes": _phase_schemes, "aggregation": _aggregation, "reliability": _reliability,
                "phototaxis": _phototaxis, "gathering": _gathering}
STARTS_NOTHING = ("direction-scaling", "phase-scaling")  # the batch engine: the fast tier runs them


@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n in STARTS_NOTHING else pytest.mark.e2e)
                                  for n in PRESETS])
def test_all_quick_and_resume(tmp_path, monkeypatch, name):
    """`amorph experiment all --quick`, one experiment at a time (the suite's two workers
    share them): each small and seeded into its folder, with its results and figure; the
    trial experiments, repeated with the same --out, reuse what finished. (That another
    seed runs kept process trials again, and the same seed keeps them, is held by the
    direction-scaling test above: the reliability scenarios are kept the same way, by
    kept_or_made on their config.)"""
    monkeypatch.setattr(experiment_cli, "PRESETS", {name: PRESETS[name]})
    r = runner.invoke(app, ["experiment", "all", "--quick", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert f"— {name}" in r.output and sorted(p.name for p in tmp_path.iterdir()) == [name]
    out = tmp_path / name
    assert (out / "results.json").is_file()
    assert (out / PRESETS[name].quick.picture).stat().st_size > 5_000
    if name in QUICK_CHECKS:
        QUICK_CHECKS[name](out)


def test_experiment_bad_input(tmp_path):
    r = runner.invoke(app, ["experiment", "phase-schemes", "--shapes", "L,nosuch", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "nosuch" in r.output
    r = runner.invoke(app, ["experiment", "aggregation", "--frictions", "0.3,x", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--frictions" in r.output
    r = runner.invoke(app, ["experiment", "reliability", "--shape", "L", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "square-N" in r.output
    r = runner.invoke(app, ["experiment", "reliability", "--shape", "square-2", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "square-3 or larger" in r.output
    r = runner.invoke(app, ["experiment", "phototaxis", "--placements", "near,sideways", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--placements" in r.output and "off-axis" in r.output
    r = runner.invoke(app, ["experiment", "phototaxis", "--faults", "stuck", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--faults" in r.output


@pytest.mark.e2e
@pytest.mark.parametrize("name, key", [("batch", "trials_per_second"), ("consensus", "sync_excess_over_eccentricity"),
                                       ("latency", "at_20hz"), ("fleet", "max_modules"), ("sim", "rtf")])
def test_bench_quick(tmp_path, name, key):
    r = runner.invoke(app, ["bench", name, "--quick", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())[name]
    assert key in res
    if name == "batch":  # the large robot's stages against the numpy floor
        big = res["large_robot"]
        assert big["modules"] == 100 and big["direction_iterations"] > 0
        assert all(big[s]["module_updates_per_second"] > 0 and big[s]["ratio_to_floor"] > 0
                   for s in ("direction", "phase"))
