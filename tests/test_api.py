"""docs/api.md's session runs as written (from a fresh directory)."""
import os
import re
import subprocess
import sys

import pytest

from tests.helpers import ROOT


@pytest.mark.e2e
def test_the_documented_session_runs(tmp_path, monkeypatch, capsys):
    text = (ROOT / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "docs/api.md has no python example"
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        exec(compile(code, "docs/api.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "sync agreed on" in printed and "module 4:" in printed
    assert (tmp_path / "out" / "api" / "L" / "trajectory.csv").is_file()
    assert (tmp_path / "out" / "api" / "fig11" / "results.json").is_file()


@pytest.mark.e2e
def test_the_documented_script_with_a_main_guard_runs(tmp_path):
    """The guarded script of docs/api.md, run as a script: its spawned workers import it
    again without running the experiment again, and it finishes."""
    text = (ROOT / "docs" / "api.md").read_text()
    (code,) = re.findall(r"```python script\n(.*?)```", text, re.S)
    script = tmp_path / "sweep.py"
    script.write_text(code)
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "schemes" / "results.json").is_file()
    assert "pybullet build time" not in r.stdout + r.stderr  # the workers import it quietly


@pytest.mark.parametrize("name, changes, what", [
    ("phase-scaling", {"inits": 0}, "inits=0: expected a whole number ≥ 1"),
    ("phase-scaling", {"inits": 2.5}, "inits=2.5: expected a whole number"),
    ("phase-schemes", {"friction": -1.0}, "friction=-1.0: expected a number > 0"),
    ("phase-schemes", {"shapes": "pair-along"}, "shapes='pair-along': expected a non-empty list"),
    ("phototaxis", {"faults": ()}, "faults=(): expected a non-empty list"),
    ("aggregation", {"frictions": [0.6, float("inf")]}, "expected positive finite numbers"),
    ("phase-scaling", {"loss": 0.95}, "loss=0.95: expected a number in [0.0, 0.9]"),
    ("direction-scaling", {"engine": "gpu"}, "engine='gpu': expected one of batch, processes"),
    ("gathering", {"split": "yes"}, "split='yes': expected True or False"),
    ("reliability", {"shape": "square-2"}, "square-3 or larger"),
])
def test_an_experiment_from_python_refuses_bad_options_by_name(tmp_path, name, changes, what):
    from orchestrator import api

    out = tmp_path / "out"
    with pytest.raises(api.ConfigError, match=re.escape(what)):
        api.experiment(name, out, quick=True, **changes)
    assert not out.exists()


def test_an_experiment_from_python_takes_a_list_for_a_tuple():
    from dataclasses import replace

    from orchestrator.experiments.presets import PRESETS, checked

    for preset in PRESETS.values():
        assert checked(preset.full) == preset.full and checked(preset.quick) == preset.quick
    config = checked(replace(PRESETS["aggregation"].quick, frictions=[0.6, 1]))
    assert config.frictions == (0.6, 1)
