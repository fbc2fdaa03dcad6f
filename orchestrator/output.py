"""Writing results: JSON and figures, each whole or not at all (a temporary file renamed
into place), so a crash or Ctrl-C never leaves half a file where a result belongs."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path


def write_json(path: Path, data) -> None:
    """Write JSON atomically; NaN and infinities are refused (they are not JSON)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


#: Where an earlier run's files wait in OUT while a new run writes there.
PREVIOUS = ".previous-run"


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def previous_run_kept(out: Path, names: tuple[str, ...]):
    """A new run writing ``names`` (files or folders) into ``out``: an earlier run's are set
    aside in ``out/.previous-run`` meanwhile, put back if the new run fails or is
    interrupted, and dropped once it is done; anything else in ``out`` is left alone. Any of
    ``names`` found in ``.previous-run`` at the start (the last run was killed outright) is
    put back first, so ``out`` holds the last run that finished."""
    out = Path(out)
    keep = out / PREVIOUS

    def put_back():
        for name in names:
            if (keep / name).exists():
                _remove(out / name)
                (keep / name).rename(out / name)
        remove_if_empty(keep)

    put_back()
    present = [n for n in names if (out / n).exists()]
    if present:
        keep.mkdir(parents=True, exist_ok=True)
        for name in present:
            (out / name).rename(keep / name)
    try:
        yield out
    except BaseException:
        for name in names:
            _remove(out / name)
        put_back()
        raise
    for name in present:
        _remove(keep / name)
    remove_if_empty(keep)


@contextlib.contextmanager
def replacing(folder: Path):
    """:func:`previous_run_kept` for a whole folder (an experiment's run of one trial): the
    new run starts in no ``folder`` at all, and what was there comes back if it fails."""
    folder = Path(folder)
    with previous_run_kept(folder.parent, (folder.name,)):
        yield folder


def remove_if_empty(path: Path) -> None:
    """Remove folder ``path`` if it exists and holds nothing (one a command made and then
    wrote nothing to)."""
    if path.is_dir() and not any(path.iterdir()):
        path.rmdir()


def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)


def modules(n: int) -> str:
    """"1 module", "5 modules": what the commands print of a count."""
    return f"{n} module{'' if n == 1 else 's'}"
