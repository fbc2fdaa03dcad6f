"""An experiment's trials on a Dask distributed cluster (``amorph experiment … --cluster
ADDRESS``): the trials not yet kept go to the scheduler at ADDRESS, its workers run them,
and :func:`~orchestrator.experiments.trials.run_trials` keeps each result on this machine
as it arrives, as it keeps the local pool's. Only this module imports Dask.

Before any work is sent, every worker is asked what would decide a trial's result there
(:func:`identity`: the code fingerprint that stamps kept trials, the libraries' versions,
Python's); one that differs from this client is refused by name. A worker that joins later
checks itself before its first trial. A worker lost mid-trial costs only that trial's
time: the scheduler runs it again on another worker, and its result arrives once.

:class:`LoopbackCluster` starts a scheduler and workers as processes on this machine (the
tests and ``bench/cluster.py`` use it)."""
from __future__ import annotations

import json
import logging
import os
import platform
import queue
import signal
import subprocess
import sys
import time
from concurrent.futures import CancelledError
from pathlib import Path
from typing import Callable, Iterator

from distributed import Client, KilledWorker, get_worker

from orchestrator.config import ConfigError
from orchestrator.experiments import trials as trials_common

#: The Dask event topic on which a worker says it started a trial.
TOPIC = "amorph-trial"
#: How long to wait for the scheduler to answer, and for its first worker to join.
CONNECT_S = 20.0
WORKER_WAIT_S = 120.0
#: How often the progress line is brought up to date while no trial finishes.
REFRESH_S = 0.5


class WorkerMismatch(RuntimeError):
    """A worker whose code or libraries differ from the client's (raised on the worker)."""


def identity() -> dict:
    """What decides a trial's result on this interpreter: the code fingerprint of every
    kept trial's stamp, the versions of the libraries it covers, and Python's."""
    return {"fingerprint": trials_common.code_fingerprint(), "libraries": trials_common.library_versions(),
            "python": platform.python_version()}


def differences(theirs: dict, ours: dict) -> list[str]:
    """What differs between a worker's :func:`identity` and the client's, in words."""
    said = []
    for lib, mine in ours["libraries"].items():
        other = theirs.get("libraries", {}).get(lib, "none")
        if other != mine:
            said.append(f"{lib} {other} (here {mine})")
    # The fingerprint covers the libraries' versions too: it says something of its own only
    # where they are the same.
    if theirs.get("fingerprint") != ours["fingerprint"] and not said:
        said.append(f"code fingerprint {theirs.get('fingerprint')} (here {ours['fingerprint']}): "
                    "its amorph source differs from this checkout's")
    if theirs.get("python") != ours["python"]:
        said.append(f"Python {theirs.get('python')} (here {ours['python']})")
    return said


def refusal(worker: str, said: list[str]) -> str:
    return (f"--cluster: worker {worker} runs other code than this client: {'; '.join(said)}. "
            "Install the same amorph checkout and libraries on it, or stop it")


def _worker_name(address: str, name) -> str:
    return address if name in (None, "", address) else f"{name!r} ({address})"


def check_workers(client: Client, ours: dict) -> int:
    """Refuse (ConfigError naming each one) the workers whose :func:`identity` differs from
    ``ours``; the number of workers checked."""
    found = client.run(identity, on_error="return")
    names = {a: w.get("name") for a, w in client.scheduler_info(n_workers=-1)["workers"].items()}
    wrong = []
    for address, theirs in sorted(found.items()):
        who = _worker_name(address, names.get(address))
        if isinstance(theirs, BaseException):
            wrong.append(refusal(who, [f"it cannot import amorph ({theirs!r})"]))
        elif said := differences(theirs, ours):
            wrong.append(refusal(who, said))
    if wrong:
        raise ConfigError("\n".join(wrong))
    return len(found)


def run_checked(run_one: Callable[[object], dict], trial, ours: dict):
    """On a worker: ``run_one(trial)`` once this worker's :func:`identity` is ``ours`` (a
    worker that joined after the client's check); says on :data:`TOPIC` that it started.
    Returns the result and the seconds the trial took."""
    worker = get_worker()
    said = differences(identity(), ours)
    if said:
        raise WorkerMismatch(refusal(_worker_name(worker.address, worker.name), said))
    worker.log_event(TOPIC, {"key": trial.key, "worker": worker.address})
    t0 = time.perf_counter()
    result = run_one(trial)
    return result, time.perf_counter() - t0


def connect(address: str) -> Client:
    """A client of the scheduler at ``address``; ConfigError if none answers there."""
    try:
        return Client(address, timeout=CONNECT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--cluster {address}: no Dask scheduler answers there ({exc})") from None


class Tally:
    """Which trials have started where (from the workers' events) and which have finished:
    the progress line's running and waiting counts, and how many ran again."""

    def __init__(self, keys):
        self.keys = set(keys)
        self.running: dict[str, str] = {}  # trial key → worker address
        self.starts: dict[str, int] = {}
        self.finished: set[str] = set()

    def started(self, key: str, worker: str) -> None:
        if key in self.keys and key not in self.finished:
            self.running[key] = worker
            self.starts[key] = self.starts.get(key, 0) + 1

    def finish(self, key: str) -> None:
        self.finished.add(key)
        self.running.pop(key, None)

    def note(self, workers: set[str]) -> str:
        running = sum(1 for w in self.running.values() if w in workers)
        waiting = len(self.keys) - len(self.finished) - running
        return f"{running} running, {waiting} waiting, {len(workers)} worker{'s' * (len(workers) != 1)}"

    @property
    def rerun(self) -> int:
        """Trials started more than once (their worker was lost mid-trial)."""
        return sum(1 for n in self.starts.values() if n > 1)


def run_on_cluster(address: str, todo: list, run_one: Callable[[object], dict], stamps: dict[str, str],
                   show: Callable[[str], None], timings: list | None = None) -> Iterator[dict]:
    """Run ``run_one`` on each of ``todo`` on the cluster at ``address``; yields each result
    as it arrives, once per trial. ``show(note)`` is told the trials running and waiting and
    the workers; ``timings`` (if given) gets each trial's seconds on its worker."""
    ours = identity()
    _dask_quiet()
    with connect(address) as client:
        show(f"waiting for a worker at {address}")
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError:
            raise ConfigError(f"--cluster {address}: no worker joined the scheduler within "
                              f"{WORKER_WAIT_S:g} s") from None
        check_workers(client, ours)
        # One inbox for both: a worker saying it started a trial, and a trial's future done.
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        client.subscribe_topic(TOPIC, lambda event: inbox.put(("started", event[1])))
        tally = Tally(t.key for t in todo)
        futures = {}
        for t in todo:
            # The Dask key names the code and parameters (the stamp): two clients asking for
            # the same trial of the same code share one run.
            f = client.submit(run_checked, run_one, t, ours, pure=False, key=f"amorph-{t.key}-{stamps[t.key]}")
            futures[f.key] = t.key
            f.add_done_callback(lambda f: inbox.put(("done", f)))
        kept, last, workers = 0, 0.0, set()
        while kept < len(futures):
            try:
                what, item = inbox.get(timeout=REFRESH_S)
            except queue.Empty:
                what = None
            if what == "started":
                tally.started(item["key"], item["worker"])
            elif what == "done":
                result, seconds = _result(item, address, kept, len(futures))
                tally.finish(futures[item.key])
                if timings is not None:
                    timings.append(seconds)
                yield result
                kept += 1
            now = time.monotonic()
            if now - last >= REFRESH_S:  # asking the scheduler costs a round trip
                workers, last = _workers(client, address, kept, len(futures)), now
            if what or now == last:
                show(tally.note(workers))
        if tally.rerun:
            show(f"done; {tally.rerun} trial{'s' * (tally.rerun != 1)} ran again (a worker was lost)")


def _dask_quiet() -> None:
    """Dask's own log lines off the terminal, for the rest of this process: a lost
    scheduler's reconnect tracebacks, some logged as the process ends. What went wrong is
    said once, by the error :func:`run_on_cluster` raises."""
    for name in ["distributed", *list(logging.root.manager.loggerDict)]:
        if name == "distributed" or name.startswith("distributed."):
            logging.getLogger(name).setLevel(logging.CRITICAL)


def _result(future, address: str, kept: int, total: int):
    """A finished future's (result, seconds); a worker of other code is refused by name, a
    lost scheduler said as such."""
    try:
        return future.result()
    except WorkerMismatch as exc:
        raise ConfigError(str(exc)) from None
    except KilledWorker as exc:
        raise trials_common.ClusterError(
            f"Dask gave up a trial whose workers died while running it ({exc}); "
            f"{kept} of the {total} trials sent had come back") from None
    except (CancelledError, OSError, TimeoutError) as exc:  # Dask's cancelled futures are the first
        raise _lost(address, kept, total, exc) from None


def _workers(client: Client, address: str, kept: int, total: int) -> set[str]:
    """The addresses of the scheduler's workers now."""
    try:
        return set(client.scheduler_info(n_workers=-1)["workers"])
    except (OSError, TimeoutError) as exc:
        raise _lost(address, kept, total, exc) from None


def _lost(address: str, kept: int, total: int, exc: BaseException) -> trials_common.ClusterError:
    return trials_common.ClusterError(
        f"the Dask scheduler at {address} went away ({type(exc).__name__}) after {kept} of the {total} "
        "trials sent had come back")


# ---- a cluster on this machine, for trying --cluster, the tests and the benchmark ----------

def _until(predicate, timeout: float, what: str):
    """``predicate()``'s first truthy value, asked every 50 ms; TimeoutError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what} within {timeout:g} s")
        time.sleep(0.05)


class LoopbackCluster:
    """A real ``dask scheduler`` and ``dask worker`` processes (one thread each, no nanny, so
    a SIGKILL ends a worker for good) on free loopback ports, each in its own process group;
    :meth:`close` (or leaving the ``with``) stops every one of them, also on Ctrl-C. Their
    logs go to ``workdir``."""

    def __init__(self, workdir: Path, workers: int = 0, env: dict | None = None):
        self.workdir, self.env = Path(workdir), env
        self.procs: dict[str, subprocess.Popen] = {}
        self.workdir.mkdir(parents=True, exist_ok=True)
        info = self.workdir / "scheduler.json"
        info.unlink(missing_ok=True)
        _dask_quiet()  # a scheduler stopped on purpose is no error to print
        try:
            self._start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                      "--scheduler-file", str(info)])
            self.address = _until(lambda: _address_in(info), 60, "scheduler address")
            self.client = Client(self.address, timeout=CONNECT_S, set_as_default=False)
            for k in range(workers):
                self.start_worker(f"worker-{k + 1}")
        except BaseException:
            self.close()
            raise

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _start(self, name: str, args: list[str], env: dict | None = None) -> subprocess.Popen:
        dask = Path(sys.executable).with_name("dask")  # installed with distributed, beside python
        with open(self.workdir / f"{name}.log", "w") as log:
            self.procs[name] = subprocess.Popen([str(dask), *args], cwd=self.workdir, stdout=log,
                                                stderr=subprocess.STDOUT, env=env or self.env,
                                                start_new_session=True)
        return self.procs[name]

    def start_worker(self, name: str, env: dict | None = None) -> str:
        """Start a worker called ``name`` (``env``: its environment); its address once joined."""
        self._start(name, ["worker", self.address, "--name", name, "--nthreads", "1", "--no-nanny",
                           "--no-dashboard", "--host", "127.0.0.1", "--local-directory", str(self.workdir / name)],
                    env)
        return _until(lambda: self.worker(name), 60, f"worker {name} joined")

    def worker(self, name: str) -> str | None:
        """The address of the worker called ``name`` if it is joined now."""
        workers = self.client.scheduler_info(n_workers=-1)["workers"]
        return next((a for a, w in workers.items() if w.get("name") == name), None)

    def stop(self, name: str, sig: int = signal.SIGTERM) -> None:
        """Stop ``name`` (a worker or "scheduler") with ``sig``; a worker is waited for until
        the scheduler has let it go."""
        _stop_group(self.procs.pop(name), sig)
        if name != "scheduler":
            _until(lambda: self.worker(name) is None, 60, f"worker {name} gone from the scheduler")

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        for name in sorted(self.procs, key=lambda n: n == "scheduler"):  # the scheduler last
            _stop_group(self.procs.pop(name), signal.SIGTERM)


def _address_in(info: Path) -> str | None:
    try:
        return json.loads(info.read_text()).get("address")
    except (OSError, ValueError):
        return None  # not written yet, or half written


def _stop_group(proc: subprocess.Popen, sig: int) -> None:
    """Send ``sig`` to ``proc``'s process group; SIGKILL it if it has not ended in 15 s."""
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=15)
