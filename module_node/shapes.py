"""Robot shapes: the text-grid format, the built-ins, and the module graph they make.

A shape is a text grid, one row per line, north at the top: ``.`` an empty cell, and a
module's character the way its own north faces (its *turn*, see
:mod:`module_node.core.frames`): ``#`` or ``^`` unturned, ``>`` a quarter turn clockwise
(its north faces east), ``v`` half a turn, ``<`` three quarters. Module ids are 0…N−1 in
reading order (top line first, left to right). A module's neighbour slots are its faces:
slot k−1 holds the id on face k (1 east, 2 west, 3 north, 4 south) or −1, in the world's
frame (``neighbours``) or in the module's own (``own_neighbours``). Module (row 0, col 0)
sits at the origin, x east, y north, 1 unit a module.

A shape name ``SPEC+turns:SEED`` is the shape SPEC names with every module turned at
random from SEED (see :func:`resolve_shape`).
"""
from __future__ import annotations

import operator
import re
from collections import deque
from dataclasses import dataclass
from functools import cache, cached_property
from itertools import chain
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from module_node.core.frames import faces_told

# (d_row, d_col) of the cell on face k, in slot order (east, west, north, south).
FACE_STEPS = ((0, 1), (0, -1), (-1, 0), (1, 0))

#: A module's character in a shape grid by its turn (what ``to_text`` writes), and the
#: turn of each character a grid may hold.
TURN_CHARS = "#>v<"
CHAR_TURNS = {"#": 0, "^": 0, ">": 1, "v": 2, "<": 3}
#: Each turn's arrow: the way a module's own north faces, as ``amorph shapes`` draws it.
TURN_ARROWS = "^>v<"


class ShapeError(ValueError):
    """A shape that cannot be used; ``line``/``column`` (1-based) point at the fault."""

    def __init__(self, message: str, source: str = "<shape>", line: int | None = None,
                 column: int | None = None):
        self.source, self.line, self.column, self.reason = source, line, column, message
        where = source + (f":{line}" if line else "") + (f":{column}" if column else "")
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Shape:
    """An immutable robot shape. ``cells[i]`` is (row, col) of module i; ``turns[i]`` its
    turn 0–3 (quarter turns clockwise of its own north from the world's), or ``()``: every
    module unturned. Turns all 0 are kept as ``()``, so such a shape equals the unturned
    one."""

    name: str
    cells: tuple[tuple[int, int], ...]
    turns: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.turns:
            return
        try:
            turns = tuple(operator.index(t) for t in self.turns)
        except TypeError:
            raise ValueError(f"turns must be whole numbers 0-3, got {self.turns!r}") from None
        if len(turns) != len(self.cells):
            raise ValueError(f"turns must give one turn a module: {len(turns)} turns for "
                             f"{len(self.cells)} modules")
        bad = next((t for t in turns if not 0 <= t <= 3), None)
        if bad is not None:
            raise ValueError(f"a turn is 0-3 quarter turns, got {bad}")
        object.__setattr__(self, "turns", turns if any(turns) else ())

    @property
    def n(self) -> int:
        return len(self.cells)

    @property
    def turned(self) -> bool:
        """Whether any module is turned."""
        return bool(self.turns)

    @cached_property
    def turn(self) -> np.ndarray:
        """(N,) every module's turn 0–3 (all 0 for an unturned shape)."""
        out = np.array(self.turns, dtype=np.int64) if self.turns else np.zeros(self.n, dtype=np.int64)
        out.setflags(write=False)
        return out

    def _cache(self, **values: np.ndarray) -> Shape:
        """Give cached properties values worked out elsewhere (what they would compute),
        read-only as theirs are; a value already cached stays."""
        for key, value in values.items():
            value.setflags(write=False)
            self.__dict__.setdefault(key, value)  # where cached_property keeps it
        return self

    @cached_property
    def neighbours(self) -> np.ndarray:
        """(N, 4) neighbour ids by face slot, −1 where the face is free."""
        out = _neighbours([self.cells])[0]
        out.setflags(write=False)
        return out

    @cached_property
    def own_neighbours(self) -> np.ndarray:
        """(N, 4) neighbour ids by each module's own face slot (slot k−1: its own face k),
        −1 where the face is free: ``neighbours`` read in the module's own face order. The
        same array as ``neighbours`` for an unturned shape."""
        return self._told[0]

    @cached_property
    def neighbour_faces(self) -> np.ndarray:
        """(N, 4) by each module's own face slot, the neighbour's own face (1–4) that
        touches it, −1 where the face is free. For an unturned shape, the opposite face
        wherever there is a neighbour."""
        return self._told[1]

    @cached_property
    def _told(self) -> tuple[np.ndarray, np.ndarray]:
        nb, touching = faces_told(self.neighbours, self.turn)
        if not self.turns:
            nb = self.neighbours
        for a in (nb, touching):
            a.setflags(write=False)
        return nb, touching

    def told(self, i: int) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int] | None]:
        """What module ``i`` is told of its faces: the neighbour on each of its own faces
        (−1 free) and, if the shape has turned modules, by which of its own faces each
        neighbour touches (else None: the opposite one)."""
        faces = tuple(int(f) for f in self.own_neighbours[i])
        return faces, (tuple(int(f) for f in self.neighbour_faces[i]) if self.turns else None)

    @cached_property
    def part_of(self) -> np.ndarray:
        """(N,) the part (connected component: a robot of its own) of every module,
        numbered by their smallest id; all 0 for a connected shape."""
        out = np.zeros(self.n, dtype=np.int64)
        for k, comp in enumerate(components(self.neighbours, set(range(self.n)))):
            out[comp] = k
        out.setflags(write=False)
        return out

    @property
    def parts(self) -> int:
        """How many robots the shape holds (1 unless parsed with ``parts``)."""
        return int(self.part_of.max(initial=0)) + 1

    @cached_property
    def positions(self) -> np.ndarray:
        """(N, 2) module centres (x, y) in module units: x = col, y = −row."""
        p = np.array([(c, -r) for r, c in self.cells], dtype=float).reshape(-1, 2)
        p.setflags(write=False)
        return p

    @property
    def degrees(self) -> np.ndarray:
        return (self.neighbours >= 0).sum(axis=1)

    @property
    def max_degree(self) -> int:
        return int(self.degrees.max(initial=0))

    def faces(self, i: int) -> dict[int, int | None]:
        """{face 1-4: neighbour id or None} of module i, faces in the world's frame."""
        return face_map(self.neighbours[i])

    def own_faces(self, i: int) -> dict[int, int | None]:
        """{face 1-4: neighbour id or None} of module i, faces in its own frame."""
        return face_map(self.own_neighbours[i])

    def distances(self, source: int) -> np.ndarray:
        """Hop distances from ``source`` (BFS over shared edges)."""
        dist = np.full(self.n, -1, dtype=np.int64)
        dist[source] = 0
        queue = deque([source])
        nb = self.neighbours
        while queue:
            i = queue.popleft()
            for j in nb[i]:
                if j >= 0 and dist[j] < 0:
                    dist[j] = dist[i] + 1
                    queue.append(j)
        return dist

    @cached_property
    def eccentricities(self) -> np.ndarray:
        """Eccentricity of every module: the most hops from it to a module of its part."""
        return _eccentricities([self.neighbours])[0]

    @cached_property
    def diameter(self) -> int:
        """Graph diameter of the module graph (0 for one module)."""
        return int(self.eccentricities.max())

    def to_text(self) -> str:
        rows = max(r for r, _ in self.cells) + 1
        cols = max(c for _, c in self.cells) + 1
        grid = [["."] * cols for _ in range(rows)]
        for (r, c), t in zip(self.cells, self.turn.tolist()):
            grid[r][c] = TURN_CHARS[t]
        return "\n".join("".join(row) for row in grid)


def cache_graphs(shapes: Iterable[Shape]) -> None:
    """Work out the neighbours and eccentricities of many shapes in one pass over all of
    them, into each shape's cache: what its own properties would give, at a fraction of the
    cost for thousands of small shapes."""
    todo = [s for s in shapes if "eccentricities" not in s.__dict__]
    bare = [s for s in todo if "neighbours" not in s.__dict__]
    for s, nb in zip(bare, _neighbours([s.cells for s in bare])):
        s._cache(neighbours=nb)
    for s, ecc in zip(todo, _eccentricities([s.neighbours for s in todo])):
        s.__dict__["eccentricities"] = ecc  # writable, as the property's own


def _neighbours(shapes_cells: list) -> list[np.ndarray]:
    """Of each shape's ``cells``, the (N, 4) ids on each module's faces (−1 free); of two
    modules in one cell, the later. All shapes' cells are placed apart on one grid and
    found by a sorted search there."""
    sizes = np.array([len(cells) for cells in shapes_cells], dtype=np.int64)
    rc = np.fromiter(chain.from_iterable(chain.from_iterable(shapes_cells)), dtype=np.int64,
                     count=2 * int(sizes.sum())).reshape(-1, 2)
    if not len(rc):
        return [np.full((0, 4), -1, dtype=np.int64) for _ in shapes_cells]
    first = (np.cumsum(sizes) - sizes)[sizes > 0]  # each non-empty shape's first module
    shape_of = np.repeat(np.arange(len(first)), sizes[sizes > 0])
    # Each shape from row, col 1 on, so that every face is at row, col ≥ 0 …
    rc -= np.minimum.reduceat(rc, first, axis=0)[shape_of] - 1
    width = int(rc[:, 1].max()) + 2
    tall = np.maximum.reduceat(rc[:, 0], first) + 2
    # … and below the one before: a face is dr * width + dc away and stays in its shape.
    code = ((np.cumsum(tall) - tall)[shape_of] + rc[:, 0]) * width + rc[:, 1]
    order = np.argsort(code, kind="stable")
    sorted_code = code[order]
    face = code[:, None] + np.array([dr * width + dc for dr, dc in FACE_STEPS])
    # The last of equal codes (the later id); a face before every code gets −1, which
    # reads the last code: not equal.
    at = np.searchsorted(sorted_code, face, side="right") - 1
    nb = np.where(sorted_code[at] == face, order[at] - first[shape_of][:, None], -1)
    return np.split(nb, np.cumsum(sizes)[:-1])


def _eccentricities(neighbours: list[np.ndarray]) -> list[np.ndarray]:
    """Of each shape's neighbours array (N, 4), the eccentricity of every module: BFS from
    every module of every shape at once, shapes that need as many 64-bit words together."""
    sizes = np.array([len(nb) for nb in neighbours], dtype=np.int64)
    ecc = np.zeros(int(sizes.sum()), dtype=np.int64)
    words = (sizes + 63) // 64
    for w in np.unique(words[sizes > 0]):
        group = words == w
        ecc[np.repeat(group, sizes)] = _bitset_bfs([neighbours[t] for t in np.flatnonzero(group)], int(w))
    return np.split(ecc, np.cumsum(sizes)[:-1])


def _bitset_bfs(neighbours: list[np.ndarray], words: int) -> np.ndarray:
    """Eccentricities of the modules of shapes of at most 64 · ``words`` modules, one after
    another. Module i's row holds, one bit a module of its shape, the modules within k hops
    of it, in ``words`` planes of uint64 (plane p: modules 64p to 64p + 63); a step ORs the
    row with its neighbours' rows. A row grows at every step until it holds the module's
    part, and then never again: the eccentricity is the number of steps it grew. Only the
    rows that may still grow are stepped (those that stopped are dropped a batch at a time:
    a row stepped again reads the same)."""
    sizes = np.array([len(nb) for nb in neighbours], dtype=np.int64)
    total = int(sizes.sum())
    first = np.repeat(np.cumsum(sizes) - sizes, sizes)  # each row's shape's first row
    nb = np.concatenate(neighbours)
    faces = np.where(nb >= 0, nb + first[:, None], total).T.copy()  # row `total` is empty
    rows = np.arange(total)
    local = rows - first
    planes = np.zeros((words, total + 1), dtype=np.uint64)
    planes[local >> 6, rows] = np.left_shift(np.uint64(1), (local & 63).astype(np.uint64))
    ecc = np.zeros(total, dtype=np.int64)
    while rows.size:
        news, grew = [], np.zeros(rows.size, dtype=bool)
        for plane in planes:
            now = plane.take(rows)
            new = now | plane.take(faces[0])
            for f in faces[1:]:
                new |= plane.take(f)
            grew |= new != now
            news.append(new)
        for plane, new in zip(planes, news):  # every new row read before any is written
            plane[rows] = new
        ecc[rows] += grew
        if 4 * np.count_nonzero(grew) < 3 * rows.size:
            rows, faces = rows[grew], faces[:, grew]
    return ecc


def parse_shape(text: str, name: str = "<shape>", source: str | None = None,
                parts: bool = False) -> Shape:
    """Parse and validate a text grid named ``name``. Raises :class:`ShapeError` with line
    and column in ``source`` (where the text came from; default the name).

    A module's character is the way its own north faces (``#`` or ``^`` unturned, ``>``,
    ``v``, ``<`` a quarter, a half, three quarters turn clockwise); ``.`` is empty.

    A shape must be connected, unless ``parts``: then each connected part is a robot of its
    own, and no two parts may touch, not even at a corner (a corner would be a shared node).

    Blank lines before the first and after the last row are ignored; trailing spaces are
    ignored; rows may be of different lengths (missing cells are empty).
    """
    where = source or name
    lines = text.splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.strip()), None)
    if first is None:
        raise ShapeError("shape is empty: no '#' module in it", where)
    last = max(i for i, ln in enumerate(lines) if ln.strip())
    cells, turns = [], []
    for li in range(first, last + 1):
        row = lines[li].rstrip()
        for ci, ch in enumerate(row):
            turn = CHAR_TURNS.get(ch)
            if turn is not None:
                cells.append((li - first, ci))
                turns.append(turn)
            elif ch != ".":
                shown = repr(ch)
                raise ShapeError(f"unexpected character {shown}: use '#' (or '^') for a module, "
                                 "'>', 'v' or '<' for one turned a quarter, a half or three "
                                 "quarters clockwise (the way its own north faces), and '.' for "
                                 "an empty cell", where, li + 1, ci + 1)
    if not cells:
        raise ShapeError("shape is empty: no '#' module in it", where)
    shape = Shape(name, tuple(cells), tuple(turns))
    if parts:
        _check_parts_apart(shape, where, first)
        return shape
    reach = shape.distances(0)
    if (reach < 0).any():
        r, c = cells[int(np.flatnonzero(reach < 0)[0])]
        raise ShapeError("shape is disconnected: this module shares no edge path with the "
                         f"module at line {first + cells[0][0] + 1}, column {cells[0][1] + 1}",
                         where, first + r + 1, c + 1)
    return shape


def _check_parts_apart(shape: Shape, where: str, first: int) -> None:
    part = shape.part_of
    index = {rc: i for i, rc in enumerate(shape.cells)}
    for i, (r, c) in enumerate(shape.cells):
        for dr, dc in ((1, 1), (1, -1)):
            j = index.get((r + dr, c + dc))
            if j is not None and part[j] != part[i]:
                raise ShapeError("two parts touch at a corner here (they would share a node): leave a "
                                 "cell free between parts", where, first + r + dr + 1, c + dc + 1)


BUILTIN_TEXT: dict[str, str] = {
    "single": "#",
    "pair-along": "##",
    "pair-across": "#\n#",
    "L": "#..\n#..\n###",
    "ladder": "#####\n#.#.#\n#####",
    "fig4": "..##..\n.####.\n##..##\n.#...#\n.##...",
    "T": "###\n.#.\n.#.",
    "comb": "#####\n#.#.#",
}

_PARAMETRIC = {
    "square-K": "K×K square of modules (1 ≤ K ≤ 100)",
    "line-N": "N modules in a row along x (1 ≤ N ≤ 10000)",
    "random-N[:SEED]": "seeded random connected shape of N modules, 1 ≤ N ≤ 10000 (seed 0 unless given)",
}

#: Suffixes any shape name (or file) takes.
_SUFFIXES = {
    "SPEC+turns:SEED": "shape SPEC (any above, or a file) with every module turned at random "
                       "from SEED, 0 ≤ SEED < 2**63 (e.g. fig4+turns:3)",
}

_DESCRIPTIONS = {
    "single": "one module",
    "pair-along": "two modules in a row along x",
    "pair-across": "two modules stacked along y",
    "L": "L-shape (paper Fig. 1A)",
    "ladder": "two rails joined by three rungs (paper Fig. 1B)",
    "fig4": "an asymmetric assembly like the paper's Fig. 4",
    "T": "T-shape",
    "comb": "a bar with three teeth",
}


def builtin_catalogue() -> list[tuple[str, str]]:
    """(name, description) of every built-in, parametric ones last, then the suffixes a
    shape name takes."""
    return [(k, _DESCRIPTIONS[k]) for k in BUILTIN_TEXT] + list(_PARAMETRIC.items()) + list(_SUFFIXES.items())


def square(k: int) -> Shape:
    return Shape(f"square-{k}", tuple((r, c) for r in range(k) for c in range(k)))


def rows_filled(n: int, width: int | None = None) -> Shape:
    """n modules added row by row into rows of ``width`` (default ⌈√n⌉): a near-square."""
    w = width or int(np.ceil(np.sqrt(n)))
    return Shape(f"rows-{n}", tuple((i // w, i % w) for i in range(n)))


def random_shape(n: int, rng: np.random.Generator, name: str | None = None) -> Shape:
    """A connected shape of n modules grown one cell at a time from a seed cell, each new
    cell drawn uniformly from the free cells that touch the shape."""
    return random_shapes([n], [rng], [name])[0]


def random_shapes(sizes: Sequence[int], rngs: Sequence[np.random.Generator],
                  names: Sequence[str | None] | None = None) -> list[Shape]:
    """``random_shape(n, rng, name)`` of each n, rng (and name) in turn: the same shapes,
    the generators left alike; grown one after another, then made into shapes at once."""
    sizes = [int(n) for n in sizes]
    if any(n < 1 for n in sizes):
        raise ValueError("a random shape needs at least one module")
    grown = [_grow(n, rng) for n, rng in zip(sizes, rngs, strict=True)]
    # Cell codes (see _grow) made ≥ 0, below w², and placed shape after shape: sorted, they
    # are each shape's cells in reading order.
    n = np.array(sizes, dtype=np.int64)
    w = 2 * n + 3
    span = int((w * w).max())
    total = int(n.sum())
    base = np.repeat(np.arange(len(sizes)) * span, n)
    key = np.fromiter(chain.from_iterable(grown), dtype=np.int64, count=total)
    key += np.repeat(n * (w + 1), n) + base
    key.sort()
    w_of = np.repeat(w, n)
    rows, cols = np.divmod(key - base, w_of)
    first = np.cumsum(n) - n
    rows -= np.repeat(rows[first], n)  # the first cell is on the top row
    cols -= np.repeat(np.minimum.reduceat(cols, first), n)
    # Two of each shape's properties, cheap to work out here: its positions and neighbours
    # (a face is dr · w + dc away and stays in the shape's span).
    positions = np.empty((total, 2))
    positions[:, 0], positions[:, 1] = cols, -rows
    dr, dc = np.array(FACE_STEPS).T
    face = key[:, None] + w_of[:, None] * dr + dc
    at = np.minimum(np.searchsorted(key, face), total - 1)
    nb = np.where(key[at] == face, at - np.repeat(first, n)[:, None], -1)
    rows, cols, names = rows.tolist(), cols.tolist(), names or [None] * len(sizes)
    out = []
    for size, a, name in zip(sizes, first.tolist(), names, strict=True):
        b = a + size
        shape = Shape(name or f"random-{size}", tuple(zip(rows[a:b], cols[a:b])))
        out.append(shape._cache(positions=positions[a:b], neighbours=nb[a:b]))
    return out


def _grow(n: int, rng: np.random.Generator) -> set[int]:
    """The cells of a random shape of n modules as codes row · w + col, w = 2n + 3 (cells
    are less than n from the seed cell at 0, so a face is ±1 or ±w away)."""
    w = 2 * n + 3
    s0, s1, s2, s3 = steps = tuple(dr * w + dc for dr, dc in FACE_STEPS)
    frontier = list(steps)  # free cells touching the shape, each listed once; never fewer than 4
    seen = {0, *steps}  # the shape and its frontier
    add, push, pop = seen.add, frontier.append, frontier.pop
    draws = _Draws(rng, n - 1)
    word, reject = draws.word, draws.reject
    for _ in range(n - 1):
        k = len(frontier)
        m = word() * k  # k = int(rng.integers(k)), as _Draws says
        if m & _LOW32 < k:
            m = reject(m, k)
        k = m >> 32
        pick = frontier[k]
        frontier[k] = frontier[-1]  # the last cell takes the pick's place
        pop()
        q = pick + s0
        if q not in seen:
            add(q)
            push(q)
        q = pick + s1
        if q not in seen:
            add(q)
            push(q)
        q = pick + s2
        if q not in seen:
            add(q)
            push(q)
        q = pick + s3
        if q not in seen:
            add(q)
            push(q)
    draws.done(n - 1)
    return seen.difference(frontier)


_LOW32 = 0xFFFFFFFF  # the low half of a 64-bit product


class _Draws:
    """``int(rng.integers(k))`` for 1 < k < 2³², draw after draw, split so that a loop
    does the common case itself::

        m = draws.word() * k
        if m & _LOW32 < k:
            m = draws.reject(m, k)
        drawn = m >> 32

    and calls ``draws.done(draws made)`` after the last. This is numpy's rule for such a
    bound (Lemire's method on 32-bit words, ``buffered_bounded_lemire_uint32`` in its
    distributions.c): a new word while m's low half is below (2³² − k) mod k. PCG64,
    numpy's default, makes two words of each 64-bit output, low half first, and keeps the
    high half in its state (``has_uint32``, ``uinteger``) for the next word: here the
    outputs for ``count`` draws (no fewer than will be made) are taken at once, and done()
    leaves the generator as the calls would. A call of rng.integers costs microseconds, most of a random shape's time.
    On any other generator (or a numpy that draws otherwise, see :func:`_pcg64_agrees`)
    every word is 0, so every draw goes to reject(), which calls rng.integers.
    """

    def __init__(self, rng: np.random.Generator, count: int, checked: bool = False):
        self.rng = rng
        if not (type(rng) is np.random.Generator and type(rng.bit_generator) is np.random.PCG64
                and (checked or _pcg64_agrees())):
            self.word, self.bits = int, None  # int() is 0
            return
        self.bits = rng.bit_generator
        self.saved = self.bits.state
        self.kept = self.saved["has_uint32"]
        self.words = [self.saved["uinteger"]] if self.kept else []
        self.drawn = self.extra = 0  # raw outputs drawn; words taken by rejections
        self._more((count - self.kept + 1) // 2)
        self.word = iter(self.words).__next__  # sees the words _more appends

    def _more(self, raws: int) -> None:
        if raws > 0:
            self.words.extend(self.bits.random_raw(raws).astype("<u8", copy=False).view("<u4").tolist())
            self.drawn += raws

    def reject(self, m: int, k: int) -> int:
        if self.bits is None:
            return int(self.rng.integers(k)) << 32
        least = (0x100000000 - k) % k
        while m & _LOW32 < least:
            self._more(1)  # the words drawn were for count draws only; done() puts back any unused
            self.extra += 1
            m = self.word() * k
        return m

    def done(self, draws: int) -> None:
        """Leave the generator as ``draws`` calls would have: the raw outputs whose words
        were used drawn (no more), and the unused high half of the last one kept."""
        if self.bits is None:
            return
        bits, used = self.bits, draws + self.extra
        fresh = used - self.kept  # words taken from raw outputs
        raws = (fresh + 1) // 2
        if used == 0 or raws != self.drawn:  # more drawn than used: again from the start
            bits.state = self.saved
            if used == 0:
                return
            bits.random_raw(raws)
        state = bits.state
        state["has_uint32"] = fresh % 2
        if fresh:
            state["uinteger"] = self.words[used] if fresh % 2 else self.words[used - 1]
        bits.state = state


@cache
def _pcg64_agrees() -> bool:
    """Whether :class:`_Draws` on PCG64 gives the numbers this numpy's ``rng.integers``
    gives and leaves the generator alike: with a word kept at the start or not, fewer draws
    than expected, and bounds that reject half their words."""
    bounds = [2, 3, 5, 7, 100, 2**31 + 1, 2**32 - 1, 2**31 + 1, 6] * 3
    for kept in (False, True):
        for expected in (len(bounds), len(bounds) + 5):
            calls, raw = (np.random.Generator(np.random.PCG64(2024)) for _ in range(2))
            if kept:
                calls.integers(3), raw.integers(3)
            draws, got = _Draws(raw, expected, checked=True), []
            for k in bounds:
                m = draws.word() * k
                got.append((draws.reject(m, k) if m & _LOW32 < k else m) >> 32)
            draws.done(len(bounds))
            if (got != [int(calls.integers(k)) for k in bounds]
                    or calls.bit_generator.state != raw.bit_generator.state
                    or calls.integers(1000, size=3).tolist() != raw.integers(1000, size=3).tolist()):
                return False
    return True


#: The largest parametric shapes: a robot of 10,000 modules runs in the batch engine.
MAX_SQUARE, MAX_MODULES = 100, 10_000
_PARAM_RE = re.compile(r"^(square|line|random)-(\d+)(?::(\d+))?$")
_TURNS = "+turns"


def resolve_shape(spec: str, parts: bool = False) -> Shape:
    """A built-in name (``L``, ``square-4``, ``random-30:7`` …) or a path to a shape file
    (``parts``: which may hold several robots, see :func:`parse_shape`), either with the
    suffix ``+turns:SEED``: every module turned at random, the turns
    ``np.random.default_rng(SEED).integers(0, 4, size=N)`` (in place of any the file
    gave), the shape named as the base with the suffix (``fig4+turns:3``)."""
    if _TURNS in spec and not Path(spec).is_file():
        return _turned(spec, parts)
    return _resolve(spec, parts)


def _turned(spec: str, parts: bool) -> Shape:
    """The shape ``BASE+turns:SEED`` names."""
    base, _, tail = spec.rpartition(_TURNS)
    if not base:
        raise ShapeError("+turns:SEED follows a shape name, as in fig4+turns:3", spec)
    if _TURNS in base and not Path(base).is_file():
        raise ShapeError("give +turns:SEED once", spec)
    if not tail.startswith(":") or tail == ":":
        raise ShapeError("+turns needs a seed: +turns:SEED, as in fig4+turns:3", spec)
    seed = tail[1:]
    if re.fullmatch(r"-[0-9]+", seed):
        raise ShapeError(f"the +turns seed must not be negative, got {seed}", spec)
    if not re.fullmatch(r"[0-9]+", seed):
        raise ShapeError(f"the +turns seed must be a whole number 0 ≤ SEED < 2**63, got {seed!r}", spec)
    value = int(seed)
    if value >= 2**63:
        raise ShapeError(f"the +turns seed must be below 2**63, got {seed}", spec)
    shape = _resolve(base, parts)
    return turned_at_random(shape, np.random.default_rng(value), f"{shape.name}{_TURNS}:{value}")


def turned_at_random(shape: Shape, rng: np.random.Generator, name: str | None = None) -> Shape:
    """``shape`` (named ``name``, default its own) with every module turned a random number
    of quarter turns, ``rng.integers(0, 4, size=N)``; the graphs it has measured are kept,
    as turning moves no cell."""
    turns = rng.integers(0, 4, size=shape.n)
    out = Shape(shape.name if name is None else name, shape.cells, tuple(turns.tolist()))
    out._cache(**{k: shape.__dict__[k] for k in ("neighbours", "positions", "part_of") if k in shape.__dict__})
    if "eccentricities" in shape.__dict__:  # as cache_graphs keeps them
        out.__dict__.setdefault("eccentricities", shape.__dict__["eccentricities"])
    return out


def _resolve(spec: str, parts: bool) -> Shape:
    if spec in BUILTIN_TEXT:
        return parse_shape(BUILTIN_TEXT[spec], spec)
    m = _PARAM_RE.match(spec)
    if m:
        kind, num, seed = m.group(1), int(m.group(2)), m.group(3)
        if num < 1:
            n = "K" if kind == "square" else "N"
            raise ShapeError(f"{kind}-{n} needs {n} ≥ 1", spec)
        if seed is not None and kind != "random":
            raise ShapeError(f"only random-N takes a :SEED, got {spec!r}", spec)
        if kind == "square":
            if num > MAX_SQUARE:
                raise ShapeError(f"square-K is limited to K ≤ {MAX_SQUARE}", spec)
            return square(num)
        if num > MAX_MODULES:
            raise ShapeError(f"{kind}-N is limited to N ≤ {MAX_MODULES}", spec)
        if kind == "line":
            return Shape(spec, tuple((0, c) for c in range(num)))
        return random_shape(num, np.random.default_rng(int(seed or 0)), spec)
    path = Path(spec)
    if path.is_file():
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ShapeError(f"cannot read shape file: {exc}", spec) from exc
        return parse_shape(text, path.stem, source=spec, parts=parts)  # named as the file, errors cite its path
    names = ", ".join(list(BUILTIN_TEXT) + list(_PARAMETRIC))
    raise ShapeError(f"no built-in shape of that name and no such file (built-ins: {names})", spec)


def face_map(row) -> dict[int, int | None]:
    """{face 1-4: neighbour id or None} of one row of a neighbours array (−1: free)."""
    return {s + 1: (int(j) if j >= 0 else None) for s, j in enumerate(row)}


def detached(neighbours: np.ndarray, pairs) -> np.ndarray:
    """A copy of ``neighbours`` (N, 4) in which each pair (a, b) of ``pairs`` no longer
    touches: b leaves a's row and a leaves b's."""
    nb = np.array(neighbours, dtype=np.int64)
    for a, b in pairs:
        nb[a][nb[a] == b] = -1
        nb[b][nb[b] == a] = -1
    return nb


def topology(neighbours: np.ndarray, cut, latches) -> np.ndarray:
    """A robot's neighbours array (N, 4) after connectors changed: each pair (a, b) of
    ``cut`` detached, then each latch (a, a's slot, b, b's slot) of ``latches`` joined."""
    nb = detached(neighbours, cut)
    for a, sa, b, sb in latches:
        nb[a, sa], nb[b, sb] = b, a
    return nb


def components(neighbours: np.ndarray, live: set[int]) -> list[list[int]]:
    """Connected components of the live modules (edges between live modules only)."""
    seen, out = set(), []
    for start in sorted(live):
        if start in seen:
            continue
        comp, stack = [], [start]
        seen.add(start)
        while stack:
            i = stack.pop()
            comp.append(i)
            for j in neighbours[i]:
                if j >= 0 and int(j) in live and int(j) not in seen:
                    seen.add(int(j))
                    stack.append(int(j))
        out.append(sorted(comp))
    return out
