"""Random draws as a pure function of who draws, for what, and when.

Every random value a module uses is ``hash(seed, stream, module, round, call, index)``: a
counter-based generator (SplitMix64 finalisers chained over the key, as Philox and
Threefry do with rounds of their own). So a value does not depend on how many modules draw
in one call, in which order they update, or what other modules drew before: module 7's tie
break in round 12 is the same number whether the module process draws it alone, the batch
engine draws it beside 10,000 others in one vectorised call, or an async sweep reaches
module 7 first or last. That is what lets the batch engine be the protocol's rules over
arrays and not a second story with streams of its own.

:class:`Draws` has the three methods of :class:`numpy.random.Generator` the cores call
(``random``, ``uniform``, ``normal``), so a core takes either. A draw's first axis is the
batch: row ``b`` belongs to module ``ids[b]`` in round ``rounds[b]``; the ``call``-th draw
of one :class:`Draws` gets its own key, so two draws in one update never share values.
"""
from __future__ import annotations

import math

import numpy as np

#: What a module draws for. Each stream is keyed apart, so adding a draw to one never
#: shifts another.
STREAM_ROUND = 1  # the direction rule in a round: tie breaks, picks among equals
STREAM_START = 2  # the direction rule's initial state (the adaptive rule's tie key)
STREAM_PHASE = 3  # the initial phase
STREAM_SENSOR = 4  # a noisy sensor's reading in a round
STREAM_LINK = 5  # whether a message on a link is lost

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))


def _mix(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser: a bijection of uint64 that spreads every input bit."""
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


_IV = np.uint64(0x6A09E667F3BCC908)
_UNIT = 1.0 / 9007199254740992.0  # 2**-53


def _fold(h, p):
    """A key ``h`` with one more part ``p`` (uint64 values) folded in."""
    return _mix(h + _GOLDEN + p)


def key(*parts) -> np.ndarray:
    """One uint64 key from integers or integer arrays (broadcast): each part is folded in
    with a mix, so (1, 2) and (2, 1) differ."""
    with np.errstate(over="ignore"):
        h = _IV
        for p in parts:
            p = np.asarray(p)
            if p.dtype.kind == "u":
                p = p.astype(np.uint64)
            else:
                p = p.astype(np.int64).astype(np.uint64)  # two's complement: −1 is a key too
            h = _fold(h, p)
        return h


def row_key(seed, stream, module, round_):
    """``key(seed, stream, module, round_)`` of uint64 values (arrays broadcast): the key of
    a :class:`Draws` row. Plain arithmetic, so a compiled rule calls it too."""
    return _fold(_fold(_fold(_fold(_IV, seed), stream), module), round_)


def key_of(a, c, i):
    """``key(a, c, i)`` of uint64 values (arrays broadcast): the key of draw ``i`` of call
    ``c`` of a row keyed ``a``. Plain arithmetic, so a compiled rule calls it too."""
    return _fold(_fold(_fold(_IV, a), c), i)


def uniforms(k):
    """Floats in [0, 1) from uint64 keys (arrays or one): their top 53 bits."""
    return (k >> _S11) * _UNIT


def gauss_of(k, loc: float, scale: float) -> float:
    """One normal value from one key, by :meth:`Draws.normal`'s Box–Muller but with the C
    library's ``log`` and ``cos``: a rule compiled by numba gets these, and the same rule
    run as plain Python must get the same bits (numpy's vectorised ``log`` differs from
    the C library's in the last bit of one value in a few hundred)."""
    u1 = 1.0 - uniforms(k)
    u2 = uniforms(_mix(k ^ _GOLDEN))
    return loc + scale * math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


class Draws:
    """The draws of modules ``ids`` (B,) in rounds ``rounds`` (B,) of ``stream``, under
    ``seed``. Each call of :meth:`random`, :meth:`uniform` or :meth:`normal` is keyed by how
    many calls came before it. ``drawn`` (B,) marks the rows that have drawn anything: an
    update that drew nothing was a function of its inputs alone."""

    __slots__ = ("_parts", "_key", "_b", "_calls", "drawn")

    def __init__(self, seed: int, stream: int, ids, rounds):
        ids = np.atleast_1d(np.asarray(ids, np.int64))
        u = lambda x: np.broadcast_to(np.asarray(x).astype(np.int64).astype(np.uint64), ids.shape)  # noqa: E731
        self._parts = (u(seed), np.uint64(stream), u(ids), u(rounds))  # as key() takes them
        self._key = None  # each row's key, made when first drawn from
        self._b = ids.shape[0]
        self._calls = 0
        self.drawn = np.zeros(self._b, bool)

    @property
    def _row(self) -> np.ndarray:
        if self._key is None:
            with np.errstate(over="ignore"):
                self._key = row_key(*self._parts)
        return self._key

    def _bits(self, size, rows=None) -> np.ndarray:
        scalar = size is None
        shape = (self._b,) if scalar else ((size,) if np.ndim(size) == 0 else tuple(size))
        if shape[0] != self._b:
            raise ValueError(f"a draw's first axis is the batch ({self._b}), got shape {shape}")
        if scalar and self._b != 1:
            raise ValueError("a scalar draw needs a batch of one")
        row = self._row if rows is None else self._row[rows]
        self.drawn[slice(None) if rows is None else rows] = True
        rest = int(np.prod(shape[1:], dtype=np.int64))
        idx = np.arange(rest, dtype=np.uint64)
        with np.errstate(over="ignore"):
            k = key_of(row[:, None], np.uint64(self._calls), idx[None, :])
        self._calls += 1
        k = k.reshape((row.shape[0],) + shape[1:])
        return k[0] if scalar else k

    def claim(self, calls: int) -> tuple:
        """For a rule that draws value by value (compiled): what keys each row — seeds (B,),
        the stream, ids (B,) and rounds (B,), as uint64, whose :func:`row_key` is row b's key —
        and the index of the first of the ``calls`` calls it takes; draw ``i`` of call ``c``
        of row ``b`` is then keyed ``key_of(row_key(...), c, i)``, as this class keys it.
        The caller marks :attr:`drawn`."""
        first = self._calls
        self._calls += calls
        return (*self._parts, first)

    def random(self, size=None, rows=None):
        """Uniform floats in [0, 1) of shape ``size``; ``rows``: only those rows of it (the
        values those rows would have in the whole draw)."""
        u = uniforms(self._bits(size, rows))
        return float(u) if size is None else u

    def uniform(self, low=0.0, high=1.0, size=None, rows=None):
        u = low + (high - low) * uniforms(self._bits(size, rows))
        return float(u) if size is None else u

    def normal(self, loc=0.0, scale=1.0, size=None, rows=None):
        """Box–Muller from two keyed uniforms per value (the cosine half only: each value
        stands alone, so none depends on a neighbour's)."""
        k = self._bits(size, rows)
        with np.errstate(over="ignore"):
            u1 = 1.0 - uniforms(k)  # (0, 1]: log is finite
            u2 = uniforms(_mix(k ^ _GOLDEN))
        z = loc + scale * np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
        return float(z) if size is None else z


def lost(seed: int, receiver, sender, seq, loss: float, sending: int = 0) -> np.ndarray:
    """Whether the message ``sender`` sent as its round ``seq`` is lost on its way to
    ``receiver`` (arrays broadcast), each with probability ``loss`` on its own; ``sending``
    tells a repeat of one message from the first."""
    if not loss:
        return np.zeros(np.broadcast(np.asarray(receiver), np.asarray(sender), np.asarray(seq)).shape, bool)
    return uniforms(key(seed, STREAM_LINK, receiver, sender, seq, sending)) < loss


__all__ = ["STREAM_ROUND", "STREAM_START", "STREAM_PHASE", "STREAM_SENSOR", "STREAM_LINK",
           "Draws", "key", "row_key", "key_of", "uniforms", "gauss_of", "lost"]
