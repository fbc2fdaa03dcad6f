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

import hashlib
import types

import numpy as np

#: A batch of at least this many rows runs compiled; a smaller one as plain Python.
COMPILE_FROM = 64
_compiled: dict = {}


def compiled(fn):
    """``fn`` compiled by numba, with the plain functions of this package that it calls by
    name compiled too (once per process; the machine code is cached on disk beside the
    source, so a later process loads it).

    numba checks a cached function against its own source file only, not against the
    functions it calls, nor the globals it read as constants; so the cache entry is named by
    a fingerprint of all of them (:func:`fingerprint`), and a change to any makes a new one."""
    got = _compiled.get(fn)
    if got is None:
        import numba

        names = dict(fn.__globals__)
        for name in fn.__code__.co_names:
            f = names.get(name)
            if _ours(f):
                names[name] = compiled(f)
        clone = types.FunctionType(fn.__code__, names, fn.__name__, fn.__defaults__, fn.__closure__)
        clone.__qualname__ = f"{fn.__qualname__}_{fingerprint(fn)}"
        clone.__module__ = fn.__module__
        got = _compiled[fn] = numba.njit(cache=True, nogil=True)(clone)
    return got


#: The packages whose plain functions a compiled function may call (compiled along with it).
PACKAGES = ("module_node", "orchestrator")


def _ours(f) -> bool:
    return isinstance(f, types.FunctionType) and f.__module__.split(".")[0] in PACKAGES


def fingerprint(fn) -> str:
    """A digest of ``fn``'s code, of the constants it reads by name, and of the same of every
    function of this package it calls, recursively."""
    h = hashlib.sha256()
    seen: set = set()

    def add(f):
        if f in seen:
            return
        seen.add(f)
        codes = [f.__code__]
        while codes:  # its inner functions' code too
            c = codes.pop()
            h.update(c.co_code)
            h.update(repr([k for k in c.co_consts if not isinstance(k, types.CodeType)]).encode())
            h.update(repr(c.co_names).encode())
            codes += [k for k in c.co_consts if isinstance(k, types.CodeType)]
        for name in f.__code__.co_names:
            g = f.__globals__.get(name)
            if _ours(g):
                add(g)
            elif isinstance(g, (int, float, np.generic)):
                h.update(f"{name}={g!r}".encode())

    add(fn)
    return h.hexdigest()[:12]


def run(fn, batch: int, *args):
    """``fn(*args)``, compiled when ``batch`` is at least :data:`COMPILE_FROM` rows."""
    if batch >= COMPILE_FROM:
        return compiled(fn)(*args)
    with np.errstate(over="ignore"):  # a key's hash wraps around 2**64, as compiled code does
        return fn(*args)


__all__ = ["COMPILE_FROM", "compiled", "fingerprint", "run"]
