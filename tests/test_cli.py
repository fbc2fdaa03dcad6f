"""The `amorph` CLI through its real entry point (typer's CliRunner)."""
import json
import signal
from pathlib import Path

import pytest
from typer.testing import CliRunner

from orchestrator.conformance import check_summary
from orchestrator.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_help_lists_commands():
    r = run("--help")
    assert r.exit_code == 0
    for cmd in ("consensus", "shapes", "experiment"):
        assert cmd in r.output


def test_experiment_help_gives_each_command_its_first_sentence():
    r = runner.invoke(app, ["experiment", "--help"], terminal_width=300)
    assert r.exit_code == 0
    assert "Fig. 10: iterations to agree on a direction against graph diameter, sync and async." in r.output
    assert "Fig. 7B / 9: 1-4 modules along" in r.output


def test_shapes_lists_and_draws():
    r = run("shapes")
    assert r.exit_code == 0 and "fig4" in r.output and "random-N" in r.output
    assert "(1 module, diameter 0)" in r.output
    r = run("shapes", "nosuch")
    assert r.exit_code == 2 and "amorph shapes nosuch: no built-in shape" in r.output
    r = run("shapes", "L")
    assert r.exit_code == 0 and "5 modules" in r.output
    assert r.output.splitlines()[-1].split() == ["2", "3", "4"]


SCHEMA_MODULE_KEYS = {"id", "row", "col", "faces", "faulty", "initial", "final"}


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_consensus_batch_writes_summary(tmp_path, mode):
    r = run("consensus", "--engine", "batch", "--shape", "fig4", "--mode", mode, "--light", "4,-1",
            "--fault", "sensor:13:stuck:1.0:west", "--alpha", "0.2", "--seed", 3, "--out", tmp_path)
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["engine"] == "batch" and s["mode"] == mode and s["shape"] == "fig4"
    assert s["seed"] == 3 and s["alpha"] == 0.2
    assert isinstance(s["direction_iterations"], int) and isinstance(s["phase_t_min"], int)
    assert len(s["modules"]) == 14
    for m in s["modules"]:
        assert SCHEMA_MODULE_KEYS <= set(m)
        assert set(m["faces"]) == {"1", "2", "3", "4"}
        assert {"direction", "confidence"} <= set(m["initial"])
        assert {"direction", "confidence", "phase"} <= set(m["final"])
    assert [m["faulty"] for m in s["modules"]].count(True) == 1
    assert s["modules"][13]["initial"] == {**s["modules"][13]["initial"], "direction": 2, "confidence": 1.0}
    # Module 13 is an outlier (its neighbours read far less): nobody follows it west.
    assert s["agreed"] and s["agreed_direction"] != 2
    report = check_summary(s)
    assert report.ok, report.problems


@pytest.mark.parametrize("rule", ["paper", "adaptive"])
def test_the_summary_names_the_rules_and_a_cleared_sensor_is_not_faulty(tmp_path, rule):
    r = run("consensus", "--shape", "L", "--direction", rule, "--fault", "sensor:1:nan", "--fault", "sensor:1:clear",
            "--fault", "sensor:2:nan", "--out", tmp_path)
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["direction_rule"] == rule and s["phase_rule"] == "paper"
    assert [m["id"] for m in s["modules"] if m["faulty"]] == [2]


def test_consensus_is_reproducible(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        assert run("consensus", "--shape", "random-30", "--mode", "async", "--light", "2,-3",
                   "--seed", 5, "--out", d).exit_code == 0
    assert (a / "summary.json").read_text() == (b / "summary.json").read_text()


@pytest.mark.parametrize("args, what", [
    (["--shape", "nosuch"], "--shape nosuch"),
    (["--shape", "L", "--alpha", "0.6"], "--alpha"),
    (["--shape", "L", "--alpha", "-1"], "--alpha"),
    (["--shape", "single", "--alpha", "5"], "--alpha"),
    (["--shape", "L", "--light", "up"], "--light"),
    (["--shape", "L", "--fault", "sensor:7:nan"], "--fault"),
    (["--shape", "L", "--fault", "sensor:1:stuck:x"], "--fault"),
    (["--shape", "L", "--fault", "sensor:-1:nan"], "module id -1 is not in 0..4"),
    (["--shape", "L", "--mode", "sometimes"], "sometimes"),
    (["--shape", "L", "--outlier-margin", "0"], "--outlier-margin"),
    (["--shape", "L", "--seed", "-1"], "--seed"),
    (["--shape", "L", "--spawn", "0-3"], "--spawn needs --engine processes"),
    (["--shape", "square-0"], "square-K needs K ≥ 1"),
    (["--shape", "L", "--engine", "processes", "--spawn", "3-2"], "3-2 runs backwards"),
    pytest.param(["--shape", "square-3", "--engine", "processes", "--listen", "tcp/192.0.2.1:1"],
                 "cannot open a zenoh session", marks=pytest.mark.e2e),  # it tries one
    (["--shape", "L", "--loss", "0.3"], "--loss needs --engine processes"),
    (["--shape", "L", "--period", "0.02"], "--period needs --engine processes"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, args, what):
    out = tmp_path / "out"
    r = run("consensus", *args, "--out", out)
    assert r.exit_code == 2, r.output
    assert what in r.output
    assert not out.exists()


@pytest.mark.parametrize("args, what", [
    (["run", "--shape", "L", "--light", "east", "--light-path", "1,1@0"], "--light and --light-path"),
    (["run", "--shape", "L", "--light", "2,1", "--light-path", "1,1@0;3,1@20"], "give one of them"),
    (["experiment", "phase-schemes", "--shapes", "L,nosuch"], "--shapes nosuch"),
    (["run", "--engine", "inprocess", "--shape", "single", "--alpha", "5"], "--alpha"),
    (["experiment", "phase-schemes", "--shapes", "pair-along", "--friction", "inf"], "--friction"),
    (["experiment", "shapes", "--friction", "inf"], "--friction"),
    (["experiment", "aggregation", "--frictions", "0.6,inf"], "--frictions"),
    (["consensus", "--shape", "L", "--light", "4"], "--light"),
    (["experiment", "gathering", "--quick", "--layouts", "head-on"], "--layouts cannot be given with --quick"),
    (["experiment", "phototaxis", "--quick", "--seeds", "3"], "--seeds cannot be given with --quick"),
    (["experiment", "direction-scaling", "--trials", "2", "--period", "0.1"], "--period needs --engine processes"),
])
def test_bad_input_of_run_and_experiments_exits_2_naming_the_option(tmp_path, args, what):
    out = tmp_path / "out"
    r = run(*args, "--out", out)
    assert r.exit_code == 2, r.output
    assert what in r.output
    assert not out.exists()


def test_more_module_processes_than_memory_is_refused_before_anything_starts(tmp_path):
    from orchestrator.config import ConfigError, available_memory_mb, check_processes_fit

    check_processes_fit(10, available_mb=1000.0)
    with pytest.raises(ConfigError, match="100 module processes need about 5.9 GiB"):
        check_processes_fit(100, available_mb=1000.0)
    avail = available_memory_mb()
    if avail is None or avail > 10_000 * 60:
        pytest.skip("this machine could hold 10,000 module processes")
    for command in (("consensus", "--engine", "processes"), ("run", "--cycles", "1")):
        out = tmp_path / command[0]
        r = run(*command, "--shape", "square-100", "--out", out)
        assert r.exit_code == 2 and "10000 module processes" in r.output, r.output
        assert not out.exists()


@pytest.mark.parametrize("args, count", [
    (["reliability", "--quick", "--shape", "square-100"], 10_000),
    (["direction-scaling", "--engine", "processes", "--trials", "1", "--max-modules", "2000"], 1605),
])
def test_an_experiment_on_more_module_processes_than_memory_is_refused_before_anything_starts(tmp_path, args, count):
    from orchestrator.config import MODULE_PROCESS_MB, available_memory_mb

    avail = available_memory_mb()
    if avail is None or avail > count * MODULE_PROCESS_MB:
        pytest.skip(f"this machine could hold {count} module processes")
    out = tmp_path / "out"
    r = run("experiment", *args, "--out", out)
    assert r.exit_code == 2 and f"{count} module processes" in r.output, r.output
    assert not out.exists()


def test_bad_shape_file_names_line_and_column(tmp_path):
    f = tmp_path / "s.txt"
    f.write_text("##\n#.#\n")
    r = run("consensus", "--shape", f, "--out", tmp_path / "o")
    assert r.exit_code == 2 and f"{f}:2:3" in r.output and "disconnected" in r.output


def test_out_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("keep me")
    r = run("consensus", "--shape", "L", "--out", f)
    assert r.exit_code == 2 and "not a directory" in r.output
    assert f.read_text() == "keep me"


def test_experiment_all_checks_every_folder_before_the_first_runs(tmp_path):
    out = tmp_path / "all"
    out.mkdir()
    (out / "gathering").write_text("keep me")  # the last experiment's folder
    r = run("experiment", "all", "--quick", "--out", out)
    assert r.exit_code == 2 and "gathering: exists and is not a directory" in r.output, r.output
    assert [p.name for p in out.iterdir()] == ["gathering"]
    assert (out / "gathering").read_text() == "keep me"


@pytest.mark.parametrize("command", ["consensus", "run", "inject"])
def test_help_shows_fault_specs_as_typed(command):
    """Rich markup would print sensor:ID:stuck as 'sensor🆔stuck', which nobody can type."""
    r = runner.invoke(app, [command, "--help"], terminal_width=200)
    assert r.exit_code == 0
    assert "sensor:ID:stuck" in r.output and "🆔" not in r.output


def test_bad_input_is_printed_as_given(tmp_path):
    """Brackets in a message are text, not markup to be swallowed."""
    r = run("consensus", "--shape", "L", "--fault", "sensor:1:stuck:[x]", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "'[x]'" in r.output


def test_a_shape_file_is_named_as_the_file(tmp_path):
    from orchestrator.api import run_title
    from orchestrator.config import consensus_config, run_config

    f = tmp_path / "ring.txt"
    f.write_text("#####\n#...#\n#...#\n#####\n")
    rc = run_config(consensus_config(str(f)))
    assert rc.consensus.shape.name == "ring" and run_title(rc) == "ring (coordinated)"
    r = run("shapes", f)
    assert r.exit_code == 0 and r.output.startswith("ring: 14 modules")
    f.write_text("###\n#.x\n")
    r = run("shapes", f)
    assert r.exit_code == 2 and f"{f}:2:3" in r.output  # errors still cite the file


def _children(pid: int) -> list[int]:
    """The live processes whose parent is ``pid``."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def test_an_experiment_ended_by_sigterm_exits_143_and_leaves_no_worker(tmp_path):
    """SIGTERM ends every command as Ctrl-C does (its trial workers stopped), with 143."""
    from orchestrator.supervision.launch import pid_alive
    from tests.helpers import start_amorph, wait_for

    p = start_amorph("experiment", "phase-schemes", "--shapes", "L,T", "--seeds", 1, "--cycles", 2,
                     "--out", tmp_path)
    try:
        workers = wait_for(lambda: _children(p.pid), 60, "the trial workers")
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 143
    wait_for(lambda: not any(pid_alive(w) for w in workers), 30, "no trial worker left")


@pytest.mark.parametrize("args, code, said", [(["--help"], 0, "usage: scripts/demo [OUT]"),
                                              (["-x"], 2, "unknown option -x"),
                                              (["a", "b"], 2, "one output directory at most")])
def test_the_demo_script_answers_help_and_refuses_options_before_setting_up(tmp_path, args, code, said):
    import subprocess

    from tests.helpers import ROOT

    r = subprocess.run(["bash", str(ROOT / "scripts" / "demo"), *args], cwd=tmp_path, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == code and said in r.stdout + r.stderr, r.stdout + r.stderr
    assert list(tmp_path.iterdir()) == []  # no folder named after an option, nothing set up
