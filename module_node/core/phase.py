"""Phase coordination (paper §IV-C, Alg. 1) and its convergence measure (§V-E).

Phases are unwrapped real numbers; they are wrapped only inside the gait's f. Wrapping the
differences would break the convergence proof (Appendix) and can trap grids in vortices.
Neighbour slots are faces: slot k holds the neighbour on face k+1 (1 east … 4 south).
"""
from __future__ import annotations

import math

import numpy as np

from module_node.core.compass import NONE, opposite

TARGET_RATIO = 0.05  # t_min: first t with ε(t)/ε(0) below this


class AlphaError(ValueError):
    """α outside 0 < α < 1/max_i |N_i| (Alg. 1, line 11)."""


def check_alpha(alpha: float, max_degree: int) -> float:
    """Return α if 0 < α < 1/max_degree, else raise :class:`AlphaError` saying why."""
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha)) or alpha <= 0:
        raise AlphaError(f"alpha must be a number with 0 < alpha < 1/max_degree, got {alpha!r}")
    if max_degree > 0 and alpha >= 1.0 / max_degree:
        raise AlphaError(f"alpha must satisfy 0 < alpha < 1/max_degree = 1/{max_degree} "
                         f"= {1.0 / max_degree:.4g} for this shape, got {alpha:g}")
    return float(alpha)


def default_alpha(max_degree: int) -> float:
    """1/(max_degree + 1): inside the bound, and unlike 1/max_degree it does not make
    bipartite grids oscillate."""
    return 1.0 / (max_degree + 1)


def desired_offsets(direction, slots: int = 4) -> np.ndarray:
    """φ*_ij by face: π for the neighbour in front (face d), −π behind (face d'), 0 beside.

    ``direction`` is a scalar or shape (B,); the result has shape (B, slots) (B = 1 for a
    scalar). Direction 0 (none agreed) gives all zeros.
    """
    d = np.atleast_1d(np.asarray(direction, dtype=np.int64))
    faces = np.arange(1, slots + 1)[None, :]
    front = (faces == d[:, None]) & (d[:, None] != NONE)
    back = (faces == opposite(d)[:, None]) & (d[:, None] != NONE)
    return np.where(front, math.pi, np.where(back, -math.pi, 0.0))


def phase_update(phi, neighbour_phi, offsets, present, alpha: float) -> np.ndarray:
    """Alg. 1 line 11 for a batch: φ_i + α Σ_{j present} (φ_j − φ_i − φ*_ij).

    ``phi`` (B,), the others (B, K). Absent slots contribute nothing.
    """
    phi = np.asarray(phi, float)
    diff = np.asarray(neighbour_phi, float) - phi[:, None] - offsets
    return phi + alpha * np.where(present, diff, 0.0).sum(axis=1)


def module_errors(phi, neighbours, offsets) -> np.ndarray:
    """Σ_{j∈N_i} |φ_j − φ_i − φ*_ij| for every module i: shape (..., N).

    ``neighbours`` (N, K) module indices (−1 for none), ``offsets`` (N, K) φ*; ``phi`` has
    shape (..., N), so many initialisations can be measured at once.
    """
    phi = np.asarray(phi, float)
    nb = np.asarray(neighbours)
    present = nb >= 0
    diff = phi[..., np.where(present, nb, 0)] - phi[..., :, None] - offsets
    return np.abs(np.where(present, diff, 0.0)).sum(axis=-1)


def phase_error(phi, neighbours, offsets) -> np.ndarray:
    """ε = Σ_i Σ_{j∈N_i} |φ_j − φ_i − φ*_ij| (§V-E) over a graph; shape (...,)."""
    return module_errors(phi, neighbours, offsets).sum(axis=-1)


def t_min(errors, ratio: float = TARGET_RATIO) -> int | None:
    """First t with ε(t)/ε(0) < ratio (0 if ε(0) is already 0); None if never reached."""
    e = np.asarray(errors, float)
    if e.size == 0:
        return None
    if e[0] <= 0:
        return 0
    hit = np.flatnonzero(e / e[0] < ratio)
    return int(hit[0]) if hit.size else None
