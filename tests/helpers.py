"""Shared helpers for the end-to-end tests."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from module_node.conformance import expected_directions
from module_node.sensing import Light, sense_grid
from module_node.shapes import resolve_shape

ROOT = Path(__file__).resolve().parents[1]


def unique_light(shape_name: str) -> str:
    """A light (as a --light value) whose highest reading is unique for this shape, and
    that not every module already points at (so the consensus has work to do)."""
    shape = resolve_shape(shape_name)
    lo, hi = shape.positions.min(axis=0) - 2, shape.positions.max(axis=0) + 2
    for x in np.arange(lo[0], hi[0] + 0.01, 0.5):
        for y in np.arange(lo[1], hi[1] + 0.01, 0.5):
            d, c = sense_grid(Light(x, y), shape.positions)
            exp = expected_directions(d, c, shape.neighbours, 0.4)
            if len(exp) == 1 and (shape.n == 1 or len(set(d)) > 1):
                return f"{x:g},{y:g}"
    raise AssertionError(f"no light with a unique winner for {shape_name}")


def amorph(*args, timeout=300, check=True, **kw) -> subprocess.CompletedProcess:
    """Run the real CLI in a subprocess."""
    r = subprocess.run([sys.executable, "-m", "orchestrator.cli", *map(str, args)], cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout, **kw)
    if check and r.returncode != 0:
        raise AssertionError(f"amorph {' '.join(map(str, args))} exited {r.returncode}:\n{r.stdout}\n{r.stderr}")
    return r


def start_amorph(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "orchestrator.cli", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    """Poll ``predicate`` until it returns something truthy, or fail after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie is dead for our purposes.
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def module_processes(robot: str) -> list[int]:
    """PIDs of module processes of this robot still running anywhere on the machine."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"module_node" in cmd and robot.encode() in cmd and pid_alive(int(entry.name)):
            out.append(int(entry.name))
    return out
