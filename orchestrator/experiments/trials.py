"""Independent physics trials of an experiment: run in parallel over the machine's cores,
each written to ``OUT/trials/<key>.json`` as it finishes, so a repeated command with the
same ``--out`` runs only what is missing.

A kept result is used again only if it carries the same :func:`stamp`: the same code made it
from the same parameters (a shape file's contents included). Anything else (an edited model,
another seed, a shape file rewritten under the same name) runs again and replaces it."""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import multiprocessing as mp
import os
from importlib import metadata
from pathlib import Path
from typing import Callable

from orchestrator.output import write_json

#: The packages whose source decides what a trial gives.
PACKAGES = ("module_node", "sim_bridge", "orchestrator")
#: The libraries whose version does.
LIBRARIES = ("pybullet", "numpy", "eclipse-zenoh", "msgpack")


@functools.cache
def code_fingerprint() -> str:
    """16 hex digits of this checkout's source (every ``.py`` of :data:`PACKAGES`) and of the
    versions of :data:`LIBRARIES`."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]
    for package in PACKAGES:
        for f in sorted((root / package).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    for lib in LIBRARIES:
        try:
            h.update(f"{lib}={metadata.version(lib)}\0".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{lib}=none\0".encode())
    return h.hexdigest()[:16]


def _plain(value):
    """``value`` as JSON-able data: dataclasses as dicts, arrays as lists, and a string that
    names a file together with a hash of what the file holds."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    if isinstance(value, str) and value and Path(value).is_file():
        return [value, hashlib.sha256(Path(value).read_bytes()).hexdigest()]
    return value if value is None or isinstance(value, (bool, int, float, str)) else repr(value)


def stamp(what) -> str:
    """What made a kept result: the code (:func:`code_fingerprint`) and ``what`` (a trial,
    or the parameters of a run), as 16 hex digits."""
    text = json.dumps([code_fingerprint(), _plain(what)], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_kept(path: Path, want: str) -> dict | None:
    """The result kept in ``path`` (without its stamp) if it carries the stamp ``want``; None
    if there is none, it is torn (a killed run) or something else made it."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.pop("stamp", None) != want:
        return None
    return data


def keep(path: Path, result: dict, made_by: str) -> None:
    """Keep ``result`` in ``path`` with the stamp ``made_by`` (:func:`load_kept` reads it)."""
    write_json(path, {**result, "stamp": made_by})


def kept_or_made(path: Path, what, make: Callable[[], dict]) -> dict:
    """The result kept in ``path`` if the same code made it from ``what`` (see :func:`stamp`);
    else ``make()``, kept there."""
    made_by = stamp(what)
    result = load_kept(path, made_by)
    if result is None:
        result = make()
        keep(path, result, made_by)
    return result


def body_fingerprint() -> str:
    """8 hex digits of the default body parameters (all but the ground friction): part of
    every trial's key, so a changed model never resumes from trials of another."""
    from sim_bridge.params import BodyParams

    d = BodyParams().to_dict()
    d.pop("ground_friction")
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


def _import_pybullet_quietly() -> None:
    """A worker's first step: import PyBullet with its "pybullet build time" line (printed
    by its C code, once per worker, through the progress bar) silenced."""
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            import pybullet  # noqa: F401
    finally:
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)


def run_trials(trials: list, out: Path, run_one: Callable[[object], dict],
               progress: Callable[[str, int, int], None] | None = None, label: str = "trials",
               workers: int | None = None) -> dict:
    """Run ``run_one`` on every trial (each with a ``key``) not already in ``out/trials``
    with its :func:`stamp`; returns {key: result}. ``run_one`` must be a module-level
    function (it runs in a fresh interpreter) and return a dict holding the trial's ``key``."""
    tdir = out / "trials"
    tdir.mkdir(parents=True, exist_ok=True)
    stamps = {t.key: stamp(t) for t in trials}
    results, todo = {}, []
    for t in trials:
        kept = load_kept(tdir / f"{t.key}.json", stamps[t.key])
        if kept is None:
            todo.append(t)
        else:
            results[t.key] = kept
    done = len(results)
    if progress:
        progress(label, done, len(trials))
    if todo:
        workers = workers or max(1, min(len(todo), os.cpu_count() or 1))
        ctx = mp.get_context("spawn")  # a clean interpreter per worker (PyBullet, zenoh threads)
        with ctx.Pool(workers, initializer=_import_pybullet_quietly) as pool:
            for res in pool.imap_unordered(run_one, todo):
                keep(tdir / f"{res['key']}.json", res, stamps[res["key"]])
                results[res["key"]] = res
                done += 1
                if progress:
                    progress(label, done, len(trials))
    return results
