"""A rule written once, per module, and run either way: as plain Python for a few modules,
compiled (numba) for a batch.

A rule's update is one function over rows — one module's inputs in, its new state out — in
the subset of Python that numba compiles (scalars, arrays, loops). A module process, a
batch of one, runs it as plain Python and never imports numba; the batch engine runs the
same function compiled, so 10,000 modules cost one pass over their arrays instead of a
hundred vectorised passes. The two give the same numbers to the bit (tests/test_compiled.py):
the same IEEE operations in the same order, and the same C library's ``log`` and ``cos``.
"""
from __future__ import annotations

import types

import numpy as np

#: A batch of at least this many rows runs compiled; a smaller one as plain Python.
COMPILE_FROM = 64
_compiled: dict = {}


def compiled(fn):
    """``fn`` compiled by numba, with the plain functions of this package that it calls by
    name compiled too (once per process; the machine code is cached on disk beside the
    source, so a later process loads it)."""
    got = _compiled.get(fn)
    if got is None:
        import numba

        names = dict(fn.__globals__)
        for name in fn.__code__.co_names:
            f = names.get(name)
            if isinstance(f, types.FunctionType) and f.__module__.split(".")[0] == __name__.split(".")[0]:
                names[name] = compiled(f)
        clone = types.FunctionType(fn.__code__, names, fn.__name__, fn.__defaults__, fn.__closure__)
        clone.__qualname__, clone.__module__ = fn.__qualname__, fn.__module__
        got = _compiled[fn] = numba.njit(cache=True, nogil=True)(clone)
    return got


def run(fn, batch: int, *args):
    """``fn(*args)``, compiled when ``batch`` is at least :data:`COMPILE_FROM` rows."""
    if batch >= COMPILE_FROM:
        return compiled(fn)(*args)
    with np.errstate(over="ignore"):  # a key's hash wraps around 2**64, as compiled code does
        return fn(*args)


__all__ = ["COMPILE_FROM", "compiled", "run"]
