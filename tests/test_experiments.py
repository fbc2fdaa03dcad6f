"""Small seeded versions of the scaling experiments (Fig. 10, 11); the full ones are slow."""
import json

import pytest
from typer.testing import CliRunner

from orchestrator.cli import app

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


def test_phase_scaling_small(tmp_path):
    r = runner.invoke(app, ["experiment", "phase-scaling", "--inits", "8", "--max-modules", "40",
                            "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "results.json").read_text())
    sq, rd = res["connectivities"]["square"], res["connectivities"]["random"]
    assert sq["unconverged"] == 0 and rd["unconverged"] == 0
    assert sq["fit_means"]["slope"] > 0 and sq["fit_means"]["r2"] >= 0.9
    assert res["square_mean_over_random_mean"] < 1.0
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
