"""What a module's light sensors read, and how a faulty sensor distorts it.

A point light at (x, y) (module units, see :mod:`module_node.shapes`) gives the sensor on
each face I(d) = 1 / (1 + (d/s)²), d the horizontal distance from the face centre to the
light and s = :data:`LIGHT_SCALE`. The field is smooth: adjacent modules' best readings
differ by at most 0.30 (measured over 3000 random lights on a 20×20 square; below
:data:`~module_node.core.direction.DEFAULT_OUTLIER_MARGIN`).
A far light in a compass direction u (a sun) reads (1 + n·u)/2 on the face with normal n.

A module's preferred direction is its brightest face; its confidence is that reading,
rounded to the nearest value of the sensor's grid of :data:`STEP` (half up). The grid is
for deciding which module is nearest the light. Where the light is, the module reads at the
sensor's full resolution (:data:`SENSOR_RESOLUTION`): its :func:`bearing` is the direction of
(east − west, north − south).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from module_node.core.compass import DIRECTIONS, FACE_VECTORS, NONE, direction_name, parse_direction
from module_node.core.direction import GRID_EPS

LIGHT_SCALE = 2.5
STEP = 0.05
#: What a face sensor tells apart: one part in 4096 of its range (a 12-bit converter).
SENSOR_RESOLUTION = 2.0**-12
#: A bearing is told once east − west or north − south is at least this many steps of the
#: resolution, so it is good to about 1/8 rad at worst and far better nearer the light.
BEARING_STEPS = 8


@dataclass(frozen=True)
class Light:
    """A point light at (x, y), or a far light (``direction`` 1-4) when ``direction`` is set."""

    x: float = 0.0
    y: float = 0.0
    direction: int | None = None

    def describe(self) -> str:
        return direction_name(self.direction) if self.direction else f"{self.x:g},{self.y:g}"

    def spec(self) -> str:
        """Text that :func:`parse_light` reads back as this light, exactly."""
        return direction_name(self.direction) if self.direction else f"{self.x!r},{self.y!r}"

    def at(self, t: float) -> "Light":
        """Where the light is at sim time ``t``: a fixed light is always here."""
        return self


@dataclass(frozen=True)
class LightPath:
    """A point light that moves: through ``points`` (x, y, t) — module units and sim
    seconds, t increasing — piecewise linear, at the first point before it and held at the
    last after it."""

    points: tuple[tuple[float, float, float], ...]

    def __post_init__(self):
        if not self.points:
            raise ValueError("a light path needs at least one point")
        ts = [p[2] for p in self.points]
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise ValueError(f"light path times must increase, got {ts}")

    def at(self, t: float) -> Light:
        x, y, ts = (np.array([p[k] for p in self.points]) for k in range(3))
        return Light(float(np.interp(t, ts, x)), float(np.interp(t, ts, y)))

    def describe(self) -> str:
        return ";".join(f"{x:g},{y:g}@{t:g}" for x, y, t in self.points)

    def spec(self) -> str:
        return ";".join(f"{x!r},{y!r}@{t!r}" for x, y, t in self.points)

    @property
    def direction(self) -> None:  # a moving light is always a point light
        return None


def parse_light(text: str) -> Light:
    """``X,Y`` in module units or a compass name (``east`` …); ValueError saying why."""
    t = text.strip()
    if "," in t:
        parts = t.split(",")
        if len(parts) != 2:
            raise ValueError(f"light must be X,Y or east|west|north|south, got {text!r}")
        try:
            x, y = float(parts[0]), float(parts[1])
        except ValueError:
            raise ValueError(f"light X,Y must be two numbers, got {text!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"light X,Y must be finite, got {text!r}")
        return Light(x, y)
    try:
        direction = parse_direction(t)
    except ValueError:
        direction = None
    if direction is None or t.isdigit():  # a direction number 1-4 is not a compass name
        raise ValueError(f"light must be X,Y or east|west|north|south, got {text!r}")
    return Light(direction=direction)


def parse_light_path(text: str) -> LightPath:
    """``X,Y@T;X,Y@T;…`` (module units, sim seconds, T ≥ 0 increasing); ValueError saying
    which point is wrong and why."""
    points = []
    for k, part in enumerate(p for p in text.strip().split(";") if p.strip()):
        where, at, when = part.partition("@")
        if not at:
            raise ValueError(f"light path point {k + 1} {part!r}: expected X,Y@T")
        light = parse_light(where)
        if light.direction:
            raise ValueError(f"light path point {k + 1} {part!r}: a path is of points X,Y, not compass names")
        try:
            t = float(when)
        except ValueError:
            raise ValueError(f"light path point {k + 1} {part!r}: T {when!r} is not a number") from None
        if not (math.isfinite(t) and t >= 0):
            raise ValueError(f"light path point {k + 1} {part!r}: T must be a number of sim seconds ≥ 0")
        points.append((light.x, light.y, t))
    if not points:
        raise ValueError(f"light path {text!r}: expected X,Y@T;X,Y@T;…")
    return LightPath(tuple(points))


def parse_light_spec(text: str) -> Light | LightPath:
    """A fixed light (``X,Y`` or a compass name) or a path (``X,Y@T;…``)."""
    return parse_light_path(text) if "@" in text else parse_light(text)


def grid_faces(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face centres (N, 4, 2) and outward normals (N, 4, 2) of undeformed modules at
    ``positions`` (N, 2), faces in slot order (east, west, north, south)."""
    normals = np.broadcast_to(FACE_VECTORS[1:], (len(positions), 4, 2))
    return np.asarray(positions, float)[:, None, :] + 0.5 * normals, normals.copy()


def face_readings(light: Light, centres: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Raw readings in [0, 1] of the sensors at ``centres`` facing ``normals`` (..., 4, 2)."""
    if light.direction:
        u = FACE_VECTORS[light.direction]
        return (1.0 + normals @ u) / 2.0
    d2 = ((centres - np.array([light.x, light.y])) ** 2).sum(axis=-1)
    return 1.0 / (1.0 + d2 / LIGHT_SCALE**2)


def perceive(readings: np.ndarray, step: float = STEP, keep=None) -> tuple[np.ndarray, np.ndarray]:
    """(direction 1-4, confidence on the sensor grid) from per-face readings (..., 4).

    The brightest face wins; a tie goes to the lowest face number. ``keep`` (directions,
    0 for none), face hysteresis: that face stays the direction while its reading equals the
    brightest on the grid, so two faces that read alike (a light off a module's diagonal,
    or right over it) do not swap at every small move.
    """
    r = np.asarray(readings, float)
    best = np.argmax(r, axis=-1)
    conf = _on_grid(np.take_along_axis(r, best[..., None], -1)[..., 0], step)
    if keep is not None:
        keep = np.broadcast_to(np.asarray(keep, np.int64), best.shape)
        slot = np.clip(keep - 1, 0, 3)  # faces in slot order: direction k in slot k - 1
        kept = _on_grid(np.take_along_axis(r, slot[..., None], -1)[..., 0], step)
        best = np.where((keep != NONE) & (kept >= conf), slot, best)
    return (np.asarray(DIRECTIONS)[best]).astype(np.int64), np.round(conf, 10)


def bearing(readings, resolution: float = SENSOR_RESOLUTION, steps: int = BEARING_STEPS) -> np.ndarray:
    """The light's bearing from each module's face readings (..., 4) (slot order east, west,
    north, south), radians counter-clockwise from east: the direction of (east − west,
    north − south), each reading taken to the nearest step of ``resolution``. NaN where
    both differences are below ``steps`` steps: the faces cannot tell where the light is
    (it is too far, or right over the module).

    For a point light the two differences are the light's offset from the module's centre,
    each scaled by a factor that differs between them only by the light's distance across
    the module, so the bearing is off by under a degree within a few modules. A light at
    distance D reads east − west ≈ 2·s²/D³ straight out of a face (s = LIGHT_SCALE): eight
    steps of the resolution at D ≈ 18.5 modules, and on a diagonal (each difference 1/√2
    of that) at D ≈ 16.5. Beyond, the robot cannot follow the light.
    """
    q = np.round(np.asarray(readings, float) / resolution)
    dx, dy = q[..., 0] - q[..., 1], q[..., 2] - q[..., 3]
    with np.errstate(invalid="ignore"):
        told = np.maximum(np.abs(dx), np.abs(dy)) >= steps
    return np.where(told, np.arctan2(dy, dx), np.nan)


#: A module has the light under it when every one of its four faces reads at least this (on
#: the grid): the light is inside its square, at least ~0.08 module from its edges. While
#: it rests there, one grid step less (~0.6 module from its centre) keeps it so.
UNDER_READING = 0.90


def covers(readings, step: float = STEP, held: bool = False) -> bool:
    """Whether the light is under this module, from its per-face readings (4,) on the
    sensor grid; ``held``: it was, so the lower mark applies."""
    least = float(np.min(_on_grid(np.asarray(readings, float), step)))
    return least >= UNDER_READING - (step if held else 0.0) - GRID_EPS


def _on_grid(x, step: float):
    """To the nearest grid value (half up), so that 1.0 is a reading a sensor near the
    light gives (≥ 0.975: within 0.4 module of it), not only one exactly on it."""
    return np.clip(np.floor(x / step + 0.5 + GRID_EPS) * step, 0.0, 1.0)


def sense_grid(light: Light, positions: np.ndarray, step: float = STEP):
    """(direction, confidence) of undeformed modules at ``positions``."""
    return perceive(face_readings(light, *grid_faces(positions)), step)
