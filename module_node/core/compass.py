"""Directions and faces, numbered as in the paper's Fig. 3A.

1 = +x (east), 2 = -x (west), 3 = +y (north), 4 = -y (south). Face/link k is the side of
the square that faces direction k. 0 means "no direction" (a module with no valid reading
that has heard nothing yet).
"""
from __future__ import annotations

import numpy as np

NONE, EAST, WEST, NORTH, SOUTH = 0, 1, 2, 3, 4
DIRECTIONS = (EAST, WEST, NORTH, SOUTH)
#: A module's faces (a square's sides): the slots of every table a module keeps of its neighbours.
FACES = len(DIRECTIONS)

_NAMES = {EAST: "east", WEST: "west", NORTH: "north", SOUTH: "south"}
_BY_NAME = {v: k for k, v in _NAMES.items()} | {"e": EAST, "w": WEST, "n": NORTH, "s": SOUTH}

#: Unit outward normal of face k, indexed by k (row 0 is unused).
FACE_VECTORS = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])

#: The angle of face k's normal, radians counter-clockwise from east, indexed by k (row 0:
#: no direction, NaN).
FACE_ANGLES = np.arctan2(FACE_VECTORS[:, 1], FACE_VECTORS[:, 0])
FACE_ANGLES[NONE] = np.nan

_OPPOSITE = np.array([NONE, WEST, EAST, SOUTH, NORTH])


def opposite(d):
    """d' of the paper: opposite(1)=2, opposite(3)=4. Works on ints and integer arrays."""
    out = _OPPOSITE[d]
    return int(out) if np.ndim(out) == 0 else out


def gamma(d: int) -> tuple[int, int]:
    """Γ(d): the two links parallel to travel direction d (they actuate; the others rest)."""
    if d in (EAST, WEST):
        return (NORTH, SOUTH)
    if d in (NORTH, SOUTH):
        return (EAST, WEST)
    raise ValueError(f"direction must be 1-4, got {d!r}")


def parse_direction(text: str) -> int:
    """'1'..'4' or a compass name ('east', 'w', ...) -> 1..4; ValueError otherwise."""
    t = text.strip().lower()
    if t in _BY_NAME:
        return _BY_NAME[t]
    if t in {"1", "2", "3", "4"}:
        return int(t)
    raise ValueError(f"direction must be 1-4 or east/west/north/south, got {text!r}")


def direction_name(d: int | None) -> str:
    return _NAMES.get(d, "none") if d is not None else "none"
