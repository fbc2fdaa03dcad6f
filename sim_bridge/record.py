"""The files a physics run leaves in its folder, written and read in one place: the
bridge process and the in-process engine write them, the orchestrator reads them back.

``trajectory.csv`` (t, module, x, y, yaw per recorded frame), ``frames.npz`` (what the
pictures are drawn from, :meth:`~sim_bridge.task.PhysicsTask.frames`) and ``sim.json``
(the physics' own account, :meth:`~sim_bridge.task.PhysicsTask.account`); each is
written whole or not at all.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

FILES = ("trajectory.csv", "frames.npz", "sim.json")


def write_record(out: Path, account: dict, frames: dict, rows) -> None:
    """Write ``rows`` (t, module, x, y, yaw), ``frames`` and ``account`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".trajectory.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["t", "module", "x", "y", "yaw"])
        wr.writerows((f"{t:.6f}", m, f"{x:.7f}", f"{y:.7f}", f"{yaw:.7f}") for t, m, x, y, yaw in rows)
    tmp.replace(out / "trajectory.csv")
    tmp = out / ".frames.tmp.npz"
    np.savez_compressed(tmp, **frames)
    tmp.replace(out / "frames.npz")
    tmp = out / ".sim.json.tmp"
    tmp.write_text(json.dumps(account, indent=1))
    tmp.replace(out / "sim.json")


def read_record(out: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(``sim.json``, ``frames.npz``) of the run in ``out``."""
    account = json.loads((out / "sim.json").read_text())
    with np.load(out / "frames.npz") as f:
        frames = {k: f[k] for k in f.files}
    return account, frames
