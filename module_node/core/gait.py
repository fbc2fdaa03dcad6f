"""The single-module gait: paper Eqs. 1-5 and Fig. 3.

Actuator x_{i,j} is the extension of link i's actuator at the end next to link j. A module
has eight: two per link. For travel direction d, only the links in Γ(d) move; in each,
the actuator at the front end follows f(θ+φ) and the one at the back end f(θ+φ−π/2).

:func:`heading_setpoints` walks toward any heading with two phase fields: φx drives the
east/west gait on the N/S links, φy the north/south gait on the E/W links, both at once.
"""
from __future__ import annotations

import math

import numpy as np

from module_node.core.compass import EAST, NORTH, SOUTH, WEST, opposite

#: Fixed order of the eight actuators (link i, end next to link j) in every setpoint vector.
ACTUATORS: tuple[tuple[int, int], ...] = (
    (EAST, NORTH), (EAST, SOUTH),
    (WEST, NORTH), (WEST, SOUTH),
    (NORTH, EAST), (NORTH, WEST),
    (SOUTH, EAST), (SOUTH, WEST),
)

_TWO_PI = 2.0 * math.pi

#: The hardware's actuators (paper §V-A): each extends 0…L = 6 cm, at up to 2.3 cm/s.
MAX_EXTENSION = 0.06
VMAX = 0.023


def cycle_seconds(L: float = MAX_EXTENSION, vmax: float = VMAX) -> float:
    """The gait's period 2π/ω when its peak actuator speed λω equals vmax: 4L/vmax."""
    return 4.0 * L / vmax


CYCLE_SECONDS = cycle_seconds()  # 10.43 s


def actuation(z, L: float):
    """f(z) of Eq. 3 with λ = 2L/π: rise to L over [0, π/2], fall to 0 over (π/2, π], rest after.

    ``z`` is wrapped into [0, 2π) here, so callers may pass unwrapped phases.
    """
    z = np.mod(np.asarray(z, dtype=float), _TWO_PI)
    lam = 2.0 * L / math.pi
    return np.where(z <= math.pi / 2, lam * z, np.where(z <= math.pi, lam * (math.pi - z), 0.0))


# For each direction d: (index into ACTUATORS, is_front) of the four moving actuators.
def _moving(d: int) -> list[tuple[int, bool]]:
    back = opposite(d)
    return [(k, j == d) for k, (i, j) in enumerate(ACTUATORS) if j in (d, back) and i not in (d, back)]


_MOVING = {d: _moving(d) for d in (EAST, WEST, NORTH, SOUTH)}


def setpoints(theta, phi, d, L: float) -> np.ndarray:
    """The eight setpoints x_{i,j} (order :data:`ACTUATORS`) for θ = ωt, phase φ, direction d.

    Eqs. 4-5: x_{i,d} = f(θ+φ), x_{i,d'} = f(θ+φ−π/2) for i in Γ(d); 0 for the other links.
    ``theta``, ``phi`` and ``d`` broadcast over a batch: the result has shape (..., 8).
    """
    theta, phi, d = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float),
                                        np.asarray(d, int))
    out = np.zeros(theta.shape + (8,))
    z = theta + phi
    front, back = actuation(z, L), actuation(z - math.pi / 2, L)
    for dirn, moving in _MOVING.items():
        sel = d == dirn
        if not np.any(sel):
            continue
        for k, is_front in moving:
            out[..., k] = np.where(sel, front if is_front else back, out[..., k])
    return out


def step_setpoints(t0: float, dt: float, ticks: int, phi, d, cycle_seconds: float, L: float) -> np.ndarray:
    """Setpoints (ticks, 8) for the ticks of one control step: tick i at sim time t0 + i·dt,
    θ = 2π t / cycle_seconds. The module process and the in-process engine both call this."""
    theta = _TWO_PI * (t0 + dt * np.arange(ticks)) / cycle_seconds
    return setpoints(theta, phi, d, L)


# ---- walking toward any heading (two phase fields) ----------------------------------------
#: How :func:`heading_setpoints` shares a heading between the two gaits (see there).
HEADING_SCHEMES = ("split", "full", "both", "shared")

# A heading component this small is taken as zero, so that h = π/2 (cos h ≈ 6e-17) is the
# paper's north gait exactly.
_AXIS_EPS = 1e-9


def heading_components(heading):
    """(cos h, sin h) of a heading h (radians from east, counter-clockwise), with components
    within 1e-9 of zero made exactly zero."""
    h = np.asarray(heading, float)
    c, s = np.cos(h), np.sin(h)
    return np.where(np.abs(c) < _AXIS_EPS, 0.0, c), np.where(np.abs(s) < _AXIS_EPS, 0.0, s)


def heading_amplitudes(theta, phi_x, phi_y, heading, scheme: str = "full"):
    """(a_x, a_y) in [0, 1]: the share of L the east/west gait (N/S links, phase φx) and the
    north/south gait (E/W links, phase φy) move with at θ, for heading h; each of the
    broadcast shape of the four arguments.

    ``split``: a_x = |cos h|, a_y = |sin h|. ``full``: the same divided by the larger, so the
    dominant gait moves at full stroke. ``both``: 1 for every non-zero component.
    ``shared``: whole cycles of one gait or the other, x-cycles in the proportion
    |cos h| / (|cos h| + |sin h|), spread evenly (cycle k of a gait is its k-th since θ+φ = 0,
    φ taken in [0, 2π), so a gait switches only where both its actuators rest).
    """
    theta, phi_x, phi_y, heading = np.broadcast_arrays(
        *(np.asarray(a, float) for a in (theta, phi_x, phi_y, heading)))
    c, s = heading_components(heading)
    ax, ay = np.abs(c), np.abs(s)
    if scheme == "split":
        pass
    elif scheme == "full":
        top = np.maximum(ax, ay)
        ax, ay = ax / top, ay / top
    elif scheme == "both":
        ax, ay = (ax > 0).astype(float), (ay > 0).astype(float)
    elif scheme == "shared":
        p = ax / (ax + ay)

        def x_cycle(phi):  # is the gait with phase phi in an x-cycle at θ?
            k = np.floor((theta + np.mod(phi, _TWO_PI)) / _TWO_PI)
            return np.floor((k + 1) * p + 0.5) - np.floor(k * p + 0.5) >= 1

        ax = np.where(x_cycle(phi_x), 1.0, 0.0) * (ax > 0)
        ay = np.where(x_cycle(phi_y), 0.0, 1.0) * (ay > 0)
    else:
        raise ValueError(f"scheme must be one of {', '.join(HEADING_SCHEMES)}, got {scheme!r}")
    shape = theta.shape
    return np.broadcast_to(ax, shape).astype(float), np.broadcast_to(ay, shape).astype(float)


def heading_setpoints(theta, phi_x, phi_y, heading, L: float, scheme: str = "full") -> np.ndarray:
    """The eight setpoints (order :data:`ACTUATORS`) for walking toward heading h.

    The N/S links walk the east gait if cos h > 0 (west if < 0) with phase φx, the E/W links
    the north gait if sin h > 0 (south if < 0) with phase φy, each as in :func:`setpoints`
    with its stroke scaled by :func:`heading_amplitudes`. On an axis (h = 0, π/2, π, 3π/2)
    every scheme is the paper's gait for that direction. All arguments broadcast over a
    batch: the result has shape (..., 8).

    ``full`` walks best between the axes (bench/gait_heading.py), and best with the two gaits
    a quarter cycle apart in every module (φy − φx ≡ π/2 mod π): it then bears within 5° of
    h (off toward the north/south axis) at up to 1.7 times the east gait's speed; with
    φy − φx ≡ 0 it is 11-37 % slower and bears up to 9° off.
    """
    c, s = heading_components(heading)
    ax, ay = heading_amplitudes(theta, phi_x, phi_y, heading, scheme)
    dx = np.where(c < 0, WEST, EAST)
    dy = np.where(s < 0, SOUTH, NORTH)
    x = setpoints(theta, phi_x, dx, L) * ax[..., None]
    y = setpoints(theta, phi_y, dy, L) * ay[..., None]
    return x + y


#: The scheme the heading gait walks with (see :func:`heading_amplitudes`): the dominant
#: gait at full stroke and the other in proportion, which walked fastest along every
#: heading measured, 2° off it on average and at most 5° (bench/gait_heading.py).
HEADING_SCHEME = "full"


def step_heading_setpoints(t0: float, dt: float, ticks: int, phi_x, phi_y, heading, cycle_seconds: float,
                           L: float, scheme: str = HEADING_SCHEME) -> np.ndarray:
    """:func:`heading_setpoints` (ticks, 8) for the ticks of one control step, as
    :func:`step_setpoints` gives the paper gait's."""
    theta = _TWO_PI * (t0 + dt * np.arange(ticks)) / cycle_seconds
    return heading_setpoints(theta, phi_x, phi_y, heading, L, scheme)
