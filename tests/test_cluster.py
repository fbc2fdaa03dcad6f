"""Experiments on a Dask distributed cluster (orchestrator/experiments/cluster.py): a real
``dask scheduler`` and ``dask worker`` processes (one thread each) on loopback. The trials
sent there give results.json byte for byte as the local pool does, a worker SIGKILLed
mid-trial costs nothing but time, a worker on changed code is refused by name, and without
--cluster Dask is never imported."""
from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT, amorph, start_amorph, wait_for


PHASE_SCHEMES = ("phase-schemes", "--quick")
# One module to one light: a phototaxis trial through the cluster as cheaply as it comes
# (L's, the --quick ones, run in tests/test_experiments.py).
PHOTOTAXIS = ("phototaxis", "--shapes", "single", "--placements", "near", "--faults", "none", "--seeds", "1")
# The commands' environment: a local run must not be sent to a cluster by $AMORPH_CLUSTER.
ENV = {k: v for k, v in os.environ.items() if k != "AMORPH_CLUSTER"}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """One scheduler and two workers for every check of this file that can share them."""
    from orchestrator.experiments.cluster import LoopbackCluster

    with LoopbackCluster(tmp_path_factory.mktemp("cluster")) as c:
        c.start_worker("good-1")
        c.start_worker("good-2")
        yield c


def _trial_files(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "trials").glob("*.json"))


def test_a_worker_is_told_what_differs_from_the_client():
    from orchestrator.experiments.cluster import differences, identity

    ours = identity()
    assert differences(ours, ours) == []
    older = {**ours, "libraries": {**ours["libraries"], "numpy": "1.26.0"}}
    assert differences(older, ours) == [f"numpy 1.26.0 (here {ours['libraries']['numpy']})"]
    other = {**ours, "fingerprint": "0123456789abcdef"}
    assert "code fingerprint 0123456789abcdef" in differences(other, ours)[0]
    assert differences({**ours, "python": "3.12.0"}, ours) == [f"Python 3.12.0 (here {ours['python']})"]
    both = differences({**other, "python": "3.12.0"}, ours)
    assert len(both) == 2 and "code fingerprint" in both[0] and both[1].startswith("Python 3.12.0"), both


@pytest.mark.parametrize("name, cluster, said", [
    ("phase-scaling", "tcp://127.0.0.1:8786", "runs no physics trials"),
    ("phase-schemes", "", "expected a Dask scheduler's address"),
])
def test_cluster_is_refused_where_it_cannot_apply(tmp_path, name, cluster, said):
    from orchestrator import api

    with pytest.raises(api.ConfigError, match=said):
        api.experiment(name, tmp_path / "out", quick=True, cluster=cluster)
    assert not (tmp_path / "out").exists()


@pytest.mark.e2e
def test_without_cluster_dask_is_not_imported(tmp_path):
    code = f"""
import sys
from pathlib import Path
import orchestrator.api, orchestrator.cli, orchestrator.cli.experiment
import orchestrator.experiments.locomotion, orchestrator.experiments.phototaxis, orchestrator.experiments.gathering
from orchestrator.experiments import trials
from tests.test_trials import Probe, read_shape

if __name__ == "__main__":
    shape = Path({str(tmp_path / 's.txt')!r})
    shape.write_text("#\\n")
    res = trials.run_trials([Probe(str(shape), 0)], Path({str(tmp_path / 'out')!r}), read_shape, workers=1)
    assert res["s.txt-s0"]["text"] == "#\\n", res
    print(sorted(m for m in sys.modules if m.split(".")[0] in ("dask", "distributed")))
"""
    script = tmp_path / "local.py"
    script.write_text(code)
    r = subprocess.run([sys.executable, str(script)], cwd=ROOT, env={**ENV, "PYTHONPATH": str(ROOT)},
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


@pytest.mark.e2e
@pytest.mark.xdist_group("cluster")
def test_a_worker_on_changed_code_is_refused_by_name(cluster, tmp_path):
    # A copy of the source with one line added, first on the worker's path: the worker runs
    # other code, as one on a machine with an older checkout would.
    src = tmp_path / "src"
    for package in ("module_node", "sim_bridge", "orchestrator"):
        shutil.copytree(ROOT / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    with open(src / "orchestrator" / "experiments" / "common.py", "a") as fh:
        fh.write("\n# changed on this worker\n")
    cluster.start_worker("changed", env={**os.environ, "PYTHONPATH": str(src)})
    try:
        out = tmp_path / "out"
        r = amorph("experiment", *PHASE_SCHEMES, "--out", out, "--cluster", cluster.address, check=False, env=ENV)
        assert r.returncode == 2, r.stdout + r.stderr
        err = " ".join(r.stderr.split())
        assert "worker 'changed'" in err and "code fingerprint" in err, err
        assert "good-1" not in err and "good-2" not in err, err
        assert not out.exists() or _trial_files(out) == []  # nothing was sent
    finally:
        cluster.stop("changed")


@pytest.mark.e2e
@pytest.mark.xdist_group("cluster")
def test_experiments_on_the_cluster_equal_the_local_run_though_a_worker_dies_mid_trial(cluster, tmp_path):
    from orchestrator.experiments.cluster import TOPIC

    # phototaxis: local, then on the cluster
    amorph("experiment", *PHOTOTAXIS, "--out", tmp_path / "photo-local", timeout=900, env=ENV)
    amorph("experiment", *PHOTOTAXIS, "--out", tmp_path / "photo-cluster", "--cluster", cluster.address,
           timeout=900, env=ENV)
    assert (tmp_path / "photo-cluster" / "results.json").read_bytes() == \
        (tmp_path / "photo-local" / "results.json").read_bytes()

    # phase-schemes: on the cluster, good-2 SIGKILLed once a trial has started on it
    local = tmp_path / "schemes-local"
    amorph("experiment", *PHASE_SCHEMES, "--out", local, timeout=900, env=ENV)
    started: queue.SimpleQueue = queue.SimpleQueue()
    cluster.client.subscribe_topic(TOPIC, lambda event: started.put(event[1]))
    victim = cluster.worker("good-2")
    out = tmp_path / "schemes-cluster"
    proc = start_amorph("experiment", *PHASE_SCHEMES, "--out", out, "--cluster", cluster.address, env=ENV)
    try:
        seen: list[dict] = []

        def started_on_victim():
            while not started.empty():
                seen.append(started.get())
            return next((e for e in seen if e["worker"] == victim), None) or proc.poll() is not None

        killed = wait_for(started_on_victim, 600, "a trial to start on good-2")
        assert proc.poll() is None, proc.communicate()
        cluster.stop("good-2", signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stdout + stderr
    assert (out / "results.json").read_bytes() == (local / "results.json").read_bytes()
    assert _trial_files(out) == _trial_files(local) and len(_trial_files(out)) == 6
    started_on_victim()
    # the killed trial ran again on the other worker, and the command said so
    assert any(e["key"] == killed["key"] and e["worker"] != victim for e in seen), seen
    assert "ran again" in stderr and "6/6" in stderr, stderr


@pytest.mark.e2e
def test_a_lost_scheduler_keeps_what_finished_and_the_same_command_resumes(tmp_path):
    from orchestrator.experiments.cluster import TOPIC, LoopbackCluster

    out = tmp_path / "out"
    one_shape = ("phase-schemes", "--shapes", "pair-along", "--cycles", "1", "--seeds", "1", "--out", out)
    with LoopbackCluster(tmp_path / "first", workers=1) as first:
        proc = start_amorph("experiment", *one_shape, "--cluster", first.address, env=ENV)
        try:
            wait_for(lambda: _trial_files(out) or proc.poll() is not None, 600, "a first trial kept")
            assert proc.poll() is None, proc.communicate()
            first.stop("scheduler", signal.SIGKILL)
            stdout, stderr = proc.communicate(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 1, stdout + stderr
    assert "went away" in stderr and "the same command resumes" in " ".join(stderr.split()), stderr
    kept = {f: (out / "trials" / f).stat().st_mtime_ns for f in _trial_files(out)}
    assert 1 <= len(kept) < 3, kept

    with LoopbackCluster(tmp_path / "second", workers=1) as second:
        started: queue.SimpleQueue = queue.SimpleQueue()
        second.client.subscribe_topic(TOPIC, lambda event: started.put(event[1]["key"]))
        amorph("experiment", *one_shape, "--cluster", second.address, timeout=900, env=ENV)
        missing = {f[:-len(".json")] for f in _trial_files(out)} - {f[:-len(".json")] for f in kept}
        ran: set[str] = set()

        def all_started():
            while not started.empty():
                ran.add(started.get())
            return ran >= missing

        wait_for(all_started, 60, "the start of every trial that was missing")
    assert len(_trial_files(out)) == 3 and (out / "results.json").exists()
    assert {f: (out / "trials" / f).stat().st_mtime_ns for f in kept} == kept  # not run again
    assert ran == missing  # only what was missing ran
