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
    assert (tmp_path / "out" / "aggregation" / "results.json").is_file()
