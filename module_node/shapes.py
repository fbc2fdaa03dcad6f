"""Robot shapes: the text-grid format, the built-ins, and the module graph they make.

A shape is a text grid: ``#`` a module, ``.`` empty, one row per line, north at the top.
Module ids are 0…N−1 in reading order (top line first, left to right). A module's
neighbour slots are its faces: slot k−1 holds the id on face k (1 east, 2 west, 3 north,
4 south) or −1. Module (row 0, col 0) sits at the origin, x east, y north, 1 unit a module.
"""
from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

# (d_row, d_col) of the cell on face k, in slot order (east, west, north, south).
FACE_STEPS = ((0, 1), (0, -1), (-1, 0), (1, 0))


class ShapeError(ValueError):
    """A shape that cannot be used; ``line``/``column`` (1-based) point at the fault."""

    def __init__(self, message: str, source: str = "<shape>", line: int | None = None,
                 column: int | None = None):
        self.source, self.line, self.column, self.reason = source, line, column, message
        where = source + (f":{line}" if line else "") + (f":{column}" if column else "")
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Shape:
    """An immutable robot shape. ``cells[i]`` is (row, col) of module i."""

    name: str
    cells: tuple[tuple[int, int], ...]

    @property
    def n(self) -> int:
        return len(self.cells)

    @cached_property
    def neighbours(self) -> np.ndarray:
        """(N, 4) neighbour ids by face slot, −1 where the face is free."""
        index = {rc: i for i, rc in enumerate(self.cells)}
        out = np.full((self.n, 4), -1, dtype=np.int64)
        for i, (r, c) in enumerate(self.cells):
            for s, (dr, dc) in enumerate(FACE_STEPS):
                out[i, s] = index.get((r + dr, c + dc), -1)
        out.setflags(write=False)
        return out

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
        """{face 1-4: neighbour id or None} of module i."""
        return face_map(self.neighbours[i])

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
        """Eccentricity of every module: BFS from all sources at once, one hop a step."""
        n, nb = self.n, self.neighbours
        reached = np.eye(n, dtype=bool)
        frontier = reached.copy()
        ecc = np.zeros(n, dtype=np.int64)
        safe = np.where(nb >= 0, nb, 0)
        step = 0
        while frontier.any():
            step += 1
            # A node is newly reached from source s if one of its neighbours was on s's frontier.
            nxt = (frontier[:, safe] & (nb >= 0)[None]).any(axis=2) & ~reached
            ecc[nxt.any(axis=1)] = step
            reached |= nxt
            frontier = nxt
        return ecc

    @property
    def diameter(self) -> int:
        """Graph diameter of the module graph (0 for one module)."""
        return int(self.eccentricities.max())

    def to_text(self) -> str:
        rows = max(r for r, _ in self.cells) + 1
        cols = max(c for _, c in self.cells) + 1
        grid = [["."] * cols for _ in range(rows)]
        for r, c in self.cells:
            grid[r][c] = "#"
        return "\n".join("".join(row) for row in grid)


def parse_shape(text: str, name: str = "<shape>", source: str | None = None,
                parts: bool = False) -> Shape:
    """Parse and validate a text grid named ``name``. Raises :class:`ShapeError` with line
    and column in ``source`` (where the text came from; default the name).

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
    cells = []
    for li in range(first, last + 1):
        row = lines[li].rstrip()
        for ci, ch in enumerate(row):
            if ch == "#":
                cells.append((li - first, ci))
            elif ch != ".":
                shown = repr(ch)
                raise ShapeError(f"unexpected character {shown}: use '#' for a module and "
                                 "'.' for an empty cell", where, li + 1, ci + 1)
    if not cells:
        raise ShapeError("shape is empty: no '#' module in it", where)
    shape = Shape(name, tuple(cells))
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
    """(name, description) of every built-in, parametric ones last."""
    return [(k, _DESCRIPTIONS[k]) for k in BUILTIN_TEXT] + list(_PARAMETRIC.items())


def square(k: int) -> Shape:
    return Shape(f"square-{k}", tuple((r, c) for r in range(k) for c in range(k)))


def rows_filled(n: int, width: int | None = None) -> Shape:
    """n modules added row by row into rows of ``width`` (default ⌈√n⌉): a near-square."""
    w = width or int(np.ceil(np.sqrt(n)))
    return Shape(f"rows-{n}", tuple((i // w, i % w) for i in range(n)))


def random_shape(n: int, rng: np.random.Generator, name: str | None = None) -> Shape:
    """A connected shape of n modules grown one cell at a time from a seed cell, each new
    cell drawn uniformly from the free cells that touch the shape."""
    if n < 1:
        raise ValueError("a random shape needs at least one module")
    cells = {(0, 0)}
    frontier = list(FACE_STEPS)  # free cells touching the shape, each listed once
    listed = set(frontier)
    while len(cells) < n:
        k = int(rng.integers(len(frontier)))
        frontier[k], frontier[-1] = frontier[-1], frontier[k]
        pick = frontier.pop()
        cells.add(pick)
        for dr, dc in FACE_STEPS:
            q = (pick[0] + dr, pick[1] + dc)
            if q not in cells and q not in listed:
                listed.add(q)
                frontier.append(q)
    r0 = min(r for r, _ in cells)
    c0 = min(c for _, c in cells)
    ordered = tuple(sorted((r - r0, c - c0) for r, c in cells))
    return Shape(name or f"random-{n}", ordered)


#: The largest parametric shapes: a robot of 10,000 modules runs in the batch engine.
MAX_SQUARE, MAX_MODULES = 100, 10_000
_PARAM_RE = re.compile(r"^(square|line|random)-(\d+)(?::(\d+))?$")


def resolve_shape(spec: str, parts: bool = False) -> Shape:
    """A built-in name (``L``, ``square-4``, ``random-30:7`` …) or a path to a shape file
    (``parts``: which may hold several robots, see :func:`parse_shape`)."""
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
