"""amorph from Python: the functions behind ``amorph consensus``, ``amorph run`` and
``amorph experiment``, taking the same frozen configs the CLI builds and returning the
same typed :class:`~orchestrator.summary.Summary` it writes.

>>> from orchestrator import api
>>> cc = api.consensus_config("fig4", light="4,-1", faults=["sensor:13:stuck:1.0:west"], seed=3)
>>> s = api.consensus(cc)
>>> s.agreed, s.agreed_direction != 2   # agreed, and not on the stuck sensor's west
(True, True)

See docs/api.md for a session: a batch sweep, a physics run, reading its trajectory.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from orchestrator.config import (  # noqa: F401  (the API's configs, re-exported)
    MAIN_JOB, RUN_TIMEOUT_S, ConfigError, ConsensusConfig, ProcessOptions, RunConfig, check_physics_cpu, check_processes_fit,
    consensus_config, run_config,
)
from orchestrator.experiments.presets import PRESETS, run_experiment
from orchestrator.output import previous_run_kept
from orchestrator.summary import Summary

ENGINES = {"consensus": ("batch", "processes"), "run": ("processes", "inprocess")}


def consensus(config: ConsensusConfig, engine: str = "batch", out: Path | None = None,
              options: ProcessOptions | None = None, on_tick=None) -> Summary:
    """Direction consensus and phase coordination, no physics. ``engine`` "batch" (this
    process, the pure cores) or "processes" (one OS process per module over zenoh; needs
    ``out`` for its logs and run.json). With ``out``, writes ``out/summary.json``."""
    if engine == "batch":
        if config.process_faults:
            raise ConfigError(f"--fault {config.process_faults[0].spec()}: process faults need "
                              "--engine processes")
        from orchestrator.engines.batch import run_batch

        summary = run_batch(config)
        if out is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            summary.write(Path(out) / "summary.json")
        return summary
    if engine == "processes":
        if out is None:
            raise ConfigError("--out: the processes engine needs a directory for its logs")
        from orchestrator.engines.processes import run_processes

        options = options or ProcessOptions()
        check_processes_fit(options.local_modules(config.shape.n))
        with previous_run_kept(Path(out), RUN_FILES):
            return run_processes(config, options, Path(out), on_tick=on_tick)
    raise ConfigError(f"--engine: expected one of {ENGINES['consensus']}, got {engine!r}")


def run(config: RunConfig, out: Path, engine: str = "processes", options: ProcessOptions | None = None,
        on_progress=None, pictures: bool = False) -> Summary:
    """The physics run: ``engine`` "processes" (the bridge and one process per module, as
    `amorph run`) or "inprocess" (the same modules' protocols and the same physics in this
    process; sync only, no process faults). Writes summary.json, trajectory.csv, frames.npz
    and sim.json into ``out`` (and run.gif, final.png with ``pictures``)."""
    out = Path(out)
    if engine not in ENGINES["run"]:
        raise ConfigError(f"--engine: expected one of {ENGINES['run']}, got {engine!r}")
    if engine == "processes":
        options = options or ProcessOptions(timeout=RUN_TIMEOUT_S)
        check_processes_fit(options.local_modules(config.consensus.shape.n))
        check_physics_cpu(options.physics_cpu, "physics_cpu")
    # An earlier run in OUT stays whole until this one has written all of its data; its
    # pictures go with it (they would mislead beside this run's data).
    with previous_run_kept(out, RUN_FILES + PICTURES):
        if engine == "processes":
            from orchestrator.engines.physics import run_robot

            summary = run_robot(config, options, out, on_progress)
        else:
            from orchestrator.engines.inprocess import run_in_process

            try:
                summary = run_in_process(config, out, on_progress)
            except ValueError as exc:
                raise ConfigError(f"--engine inprocess: {exc}") from None
    if pictures:
        draw(config, out)
    return summary


#: The pictures of a run: the GIF, and its last frame.
PICTURES = ("run.gif", "final.png")
#: What a run writes into OUT besides its pictures (and a consensus over processes, a part of it).
RUN_FILES = ("summary.json", "trajectory.csv", "frames.npz", "sim.json", "run.json", "shape.txt", "logs")


def draw(config: RunConfig, out: Path) -> None:
    """run.gif and final.png of a finished run in ``out`` (from its frames.npz)."""
    from orchestrator.render import render_run

    gif, final = (Path(out) / name for name in PICTURES)
    render_run(Path(out) / "frames.npz", config.consensus.light, gif, final, title=run_title(config))


def run_title(config: RunConfig) -> str:
    """What the pictures of a run are titled: the shape's name and the phase scheme."""
    return f"{config.consensus.shape.name} ({config.phases})"


def experiment(name: str, out: Path, quick: bool = False, progress=None, cluster: str | None = None,
               **changes) -> dict:
    """Run experiment ``name`` (see :data:`~orchestrator.experiments.presets.PRESETS`) into
    ``out``, full-size or ``quick``, with any of its options changed (``trials=500``);
    writes results.json and its figure, returns the results. ``cluster``: the address of a
    Dask scheduler whose workers run the physics trials (docs/cluster.md); without it, the
    environment variable AMORPH_CLUSTER's, else this machine's cores."""
    from dataclasses import replace

    if name not in PRESETS:
        raise ConfigError(f"experiment {name!r}: expected one of {', '.join(PRESETS)}")
    preset = PRESETS[name]
    try:
        config = replace(preset.quick if quick else preset.full, **changes)
    except TypeError as exc:
        raise ConfigError(f"experiment {name}: {exc}") from None
    return run_experiment(config, Path(out), progress, cluster)


TRAJECTORY = np.dtype([("t", float), ("module", int), ("x", float), ("y", float), ("yaw", float)])


def load_trajectory(out: Path) -> np.ndarray:
    """``out/trajectory.csv`` as a structured array with fields t, module, x, y, yaw (sim
    seconds, metres, radians), one row per module per recorded frame."""
    with open(Path(out) / "trajectory.csv", newline="") as fh:
        rows = [(float(r["t"]), int(r["module"]), float(r["x"]), float(r["y"]), float(r["yaw"]))
                for r in csv.DictReader(fh)]
    return np.array(rows, dtype=TRAJECTORY)
