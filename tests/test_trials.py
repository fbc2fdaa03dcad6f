"""Kept trials are used again only when the same code made them from the same parameters
(orchestrator/experiments/trials.py): the file a trial names, its parameters and the code all
count."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from orchestrator.experiments import trials
from orchestrator.output import replacing


@dataclass(frozen=True)
class Probe:
    """A trial that only reads the shape file it names (cheap; runs in a spawned worker)."""

    shape: str
    seed: int

    @property
    def key(self) -> str:
        return f"{Path(self.shape).name}-s{self.seed}"


def read_shape(t: Probe) -> dict:
    return {"key": t.key, "text": Path(t.shape).read_text(), "seed": t.seed}


def kept(out: Path) -> dict[str, float]:
    return {f.name: f.stat().st_mtime_ns for f in (out / "trials").glob("*.json")}


def test_a_kept_trial_is_used_again_only_if_the_same_code_made_it_from_the_same_file(tmp_path, monkeypatch):
    shape = tmp_path / "s.txt"
    shape.write_text("#\n")
    out = tmp_path / "out"
    first = trials.run_trials([Probe(str(shape), 0)], out, read_shape, workers=1)
    assert first["s.txt-s0"] == {"key": "s.txt-s0", "text": "#\n", "seed": 0}
    before = kept(out)
    assert trials.run_trials([Probe(str(shape), 0)], out, read_shape, workers=1) == first
    assert kept(out) == before  # the same: used again, not run

    shape.write_text("##\n")  # the same name, another robot
    again = trials.run_trials([Probe(str(shape), 0)], out, read_shape, workers=1)
    assert again["s.txt-s0"]["text"] == "##\n"
    stored = json.loads((out / "trials" / "s.txt-s0.json").read_text())
    assert stored["text"] == "##\n" and stored["stamp"] == trials.stamp(Probe(str(shape), 0))

    before = kept(out)
    monkeypatch.setattr(trials, "code_fingerprint", lambda: "another checkout")
    trials.run_trials([Probe(str(shape), 0)], out, read_shape, workers=1)
    assert kept(out) != before  # other code: run again

    (out / "trials" / "s.txt-s0.json").write_text('{"key": "s.txt-s0", "te')  # torn by a kill
    assert trials.run_trials([Probe(str(shape), 0)], out, read_shape, workers=1)["s.txt-s0"]["text"] == "##\n"


def test_the_stamp_sees_every_parameter_and_the_code():
    a = trials.stamp(Probe("L", 0))
    assert a == trials.stamp(Probe("L", 0))
    assert a != trials.stamp(Probe("L", 1)) and a != trials.stamp(Probe("T", 0))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trials, "code_fingerprint", lambda: "0" * 16)
        assert trials.stamp(Probe("L", 0)) != a


@pytest.mark.parametrize("failure", [RuntimeError("the run failed"), KeyboardInterrupt()])
def test_a_run_that_fails_gives_back_what_was_in_its_folder(tmp_path, failure):
    run_dir = tmp_path / "runs" / "R0"
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text("the earlier run")
    with pytest.raises(type(failure)):
        with replacing(run_dir):
            assert not run_dir.exists()  # the new run starts in an empty folder
            run_dir.mkdir()
            (run_dir / "half.log").write_text("half a run")
            raise failure
    assert [p.name for p in run_dir.iterdir()] == ["summary.json"]
    assert (run_dir / "summary.json").read_text() == "the earlier run"
    assert [p.name for p in run_dir.parent.iterdir()] == ["R0"]


def test_a_run_that_succeeds_replaces_what_was_in_its_folder(tmp_path):
    run_dir = tmp_path / "R0"
    run_dir.mkdir()
    (run_dir / "old.log").write_text("another robot's log")
    with replacing(run_dir):
        run_dir.mkdir()
        (run_dir / "summary.json").write_text("the new run")
    assert [p.name for p in run_dir.iterdir()] == ["summary.json"]
    assert [p.name for p in tmp_path.iterdir()] == ["R0"]



def _files(root: Path) -> dict[str, str]:
    return {str(f.relative_to(root)): f.read_text() for f in sorted(root.rglob("*")) if f.is_file()}


def test_an_interrupted_run_leaves_the_earlier_run_in_out_whole(tmp_path):
    """orchestrator.output.previous_run_kept, as `amorph run` and `consensus` use it."""
    from orchestrator.output import previous_run_kept

    out = tmp_path
    (out / "logs").mkdir()
    earlier = {"summary.json": "earlier", "logs/module-0.log": "earlier log", "notes.txt": "not a run's"}
    for name, text in earlier.items():
        (out / name).write_text(text)
    with pytest.raises(KeyboardInterrupt):
        with previous_run_kept(out, ("summary.json", "trajectory.csv", "logs")):
            assert _files(out) == {"notes.txt": "not a run's", ".previous-run/summary.json": "earlier",
                                   ".previous-run/logs/module-0.log": "earlier log"}
            (out / "logs").mkdir()
            (out / "logs" / "bridge.log").write_text("new")
            (out / "trajectory.csv").write_text("half")
            raise KeyboardInterrupt
    assert _files(out) == earlier
    with previous_run_kept(out, ("summary.json", "trajectory.csv", "logs")):
        (out / "summary.json").write_text("new")
    assert _files(out) == {"summary.json": "new", "notes.txt": "not a run's"}


def test_a_run_killed_outright_is_undone_when_the_next_starts(tmp_path):
    from orchestrator.output import PREVIOUS, previous_run_kept

    (tmp_path / PREVIOUS).mkdir()
    (tmp_path / PREVIOUS / "summary.json").write_text("the last run that finished")
    (tmp_path / "summary.json").write_text("half of a killed run's")
    with pytest.raises(RuntimeError):
        with previous_run_kept(tmp_path, ("summary.json",)):
            assert _files(tmp_path) == {f"{PREVIOUS}/summary.json": "the last run that finished"}
            raise RuntimeError("this one fails too")
    assert _files(tmp_path) == {"summary.json": "the last run that finished"}


def test_what_a_killed_trial_left_aside_waits_for_that_trial_only(tmp_path):
    """Trials share their parent's .previous-run: one trial run puts back and drops only its own."""
    from orchestrator.output import PREVIOUS

    (tmp_path / PREVIOUS / "R3").mkdir(parents=True)
    (tmp_path / PREVIOUS / "R3" / "summary.json").write_text("R3's last finished run")
    with replacing(tmp_path / "R0") as r0:
        r0.mkdir()
        (r0 / "summary.json").write_text("R0")
    assert _files(tmp_path) == {"R0/summary.json": "R0", f"{PREVIOUS}/R3/summary.json": "R3's last finished run"}
    with pytest.raises(RuntimeError):
        with replacing(tmp_path / "R3"):
            raise RuntimeError("R3 fails again")
    assert _files(tmp_path) == {"R0/summary.json": "R0", "R3/summary.json": "R3's last finished run"}
