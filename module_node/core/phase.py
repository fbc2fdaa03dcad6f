"""Phase coordination (paper §IV-C, Alg. 1) and its convergence measure (§V-E).

Phases are unwrapped real numbers; they are wrapped only inside the gait's f. Wrapping the
differences would break the convergence proof (Appendix) and can trap grids in vortices.
Neighbour slots are faces: slot k holds the neighbour on face k+1 (1 east … 4 south).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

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


# ---- accelerated rule: heavy-ball momentum with a flooded diameter estimate ---------------

#: β(D̂) = (1 − MOMENTUM_GAIN/(D̂ + 1))², clipped to [0, MOMENTUM_CAP].
MOMENTUM_GAIN = 2.0
#: β never exceeds β(DIAMETER_CAP): whatever the estimate says, a little damping is left.
DIAMETER_CAP = 255
#: A module drops its leader after this many own updates without a new heartbeat.
LEADER_TIMEOUT = 12
#: Hop counts at or above this are not believed (no robot is that long).
HOP_LIMIT = 1 << 16


def momentum(diameter, gain: float = MOMENTUM_GAIN) -> np.ndarray:
    """β from a diameter estimate: (1 − gain/(D̂+1))², 0 for D̂ < gain − 1, and never above
    β(DIAMETER_CAP) (negative or non-finite estimates count as 0)."""
    d = np.asarray(diameter, float)
    d = np.where(np.isfinite(d), np.clip(d, 0, DIAMETER_CAP), 0.0)
    return np.maximum(0.0, 1.0 - gain / (d + 1.0)) ** 2


def accelerated_update(phi, neighbour_phi, offsets, present, alpha, phi_prev, diameter, *,
                       gain: float = MOMENTUM_GAIN, restart: bool = True,
                       clamp: bool = True, beta_scale=1.0, shift=0.0, neighbour_step=None,
                       smooth: float = 0.125) -> np.ndarray:
    """Alg. 1's step plus heavy-ball momentum, for a batch (shapes as :func:`phase_update`):

        g_i = α Σ_{j present} (φ_j − φ_i − φ*_ij)            (Alg. 1, line 11)
        m_i = β(D̂_i) (φ_i − φ_i^prev)                        (the module's own last change)
        m_i = 0 if m_i·g_i < 0 (restart) or no neighbour is present
        φ_i ← clip(φ_i + g_i + m_i, lo_i, hi_i)

    with lo_i/hi_i the least/greatest of φ_i and the targets φ_j − φ*_ij of the present
    neighbours (clamp). ``phi_prev`` is the module's phase before its previous update
    (= ``phi`` after a restart: no momentum); ``diameter`` its estimate D̂ (B,).
    """
    phi = np.asarray(phi, float)
    prev = np.asarray(phi_prev, float)
    present = np.asarray(present, bool)
    target = np.asarray(neighbour_phi, float) - offsets
    g = alpha * np.where(present, target + shift - phi[:, None], 0.0).sum(axis=1)
    v = phi - prev
    if neighbour_step is not None:
        v = v + smooth * np.where(present, np.asarray(neighbour_step, float) - v[:, None], 0.0).sum(axis=1)
    m = momentum(diameter, gain) * beta_scale * v
    if restart:
        m = np.where(m * g < 0, 0.0, m)
    m = np.where(present.any(axis=1), m, 0.0)
    new = phi + g + m
    if clamp:
        lo = np.minimum(phi, np.where(present, target, np.inf).min(axis=1))
        hi = np.maximum(phi, np.where(present, target, -np.inf).max(axis=1))
        new = np.clip(new, lo, hi)
    return new


#: The fields of the estimate a state message carries, beside the phase.
ESTIMATE_FIELDS = ("lead", "hop", "beat", "far")


@dataclass
class DiameterEstimate:
    """Per-module state of the diameter estimate, one row per module (arrays (B,), int64).

    Carried in the state message: ``lead`` (the smallest live id heard: the leader), ``hop``
    (hops to it), ``beat`` (the leader's heartbeat as last heard), ``far`` (the largest hop
    count flooded within this leader's tree: the estimate D̂). Kept locally: ``quiet``
    (own updates since the beat last rose), ``dead``/``dead_beat`` (the leader this module
    last timed out, and its beat then: offers of it no newer than that are ignored).
    """

    lead: np.ndarray
    hop: np.ndarray
    beat: np.ndarray
    far: np.ndarray
    quiet: np.ndarray
    dead: np.ndarray
    dead_beat: np.ndarray

    @staticmethod
    def fresh(ids) -> "DiameterEstimate":
        """A module that knows only itself: its own leader, D̂ = 0."""
        ids = np.atleast_1d(np.asarray(ids, np.int64))
        z = np.zeros_like(ids)
        return DiameterEstimate(ids.copy(), z.copy(), z.copy(), z.copy(), z.copy(),
                                np.full_like(ids, -1), z.copy())

    def take(self, idx) -> "DiameterEstimate":
        return DiameterEstimate(*(getattr(self, f.name)[idx].copy() for f in fields(self)))

    def put(self, idx, sub: "DiameterEstimate") -> None:
        for f in fields(self):
            getattr(self, f.name)[idx] = getattr(sub, f.name)


def estimate_update(state: DiameterEstimate, ids, present, lead, hop, beat, far,
                    timeout: int = LEADER_TIMEOUT) -> DiameterEstimate:
    """One update of the diameter estimate for a batch: ``state`` and ``ids`` (B,), the
    neighbours' carried fields ``lead``, ``hop``, ``beat``, ``far`` and ``present`` (B, K).

    Leader: the smallest of the module's id and the leaders its neighbours offer (offers of
    a leader it timed out, no newer than the beat it timed out at, are ignored). A leader
    counts its own updates as its heartbeat; the others take the newest heartbeat offered
    and hop = 1 + the fewest hops offered for their leader. ``far`` = the greatest of the
    module's hop and the ``far`` offered for its leader, kept while the leader stays (reset
    when it changes): on the leader's tree it is the leader's eccentricity, D/2 ≤ D̂ ≤ D.
    A module that hears no newer heartbeat for ``timeout`` of its updates drops its leader.
    """
    ids = np.atleast_1d(np.asarray(ids, np.int64))
    present = np.asarray(present, bool)
    lead, hop, beat, far = (np.asarray(a, np.int64) for a in (lead, hop, beat, far))
    ok = present & (lead >= 0) & (hop >= 0) & (hop < HOP_LIMIT) & (beat >= 0) & (far >= 0)
    ok &= ~((lead == state.dead[:, None]) & (beat <= state.dead_beat[:, None]))
    big = np.iinfo(np.int64).max
    new_lead = np.minimum(ids, np.where(ok, lead, big).min(axis=1))
    mine = ok & (lead == new_lead[:, None])
    leader = new_lead == ids
    same = new_lead == state.lead
    new_hop = np.where(leader, 0, np.where(mine, hop, big - 1).min(axis=1) + 1)
    heard = np.where(mine, beat, -1).max(axis=1)
    new_beat = np.where(leader, np.where(same, state.beat + 1, 1),
                        np.where(same, np.maximum(state.beat, heard), heard))
    rose = leader | ~same | (heard > state.beat)
    quiet = np.where(rose, 0, state.quiet + 1)
    offered = np.where(mine, far, 0).max(axis=1)
    new_far = np.maximum(np.maximum(new_hop, offered), np.where(same, state.far, 0))
    out = DiameterEstimate(new_lead, new_hop, new_beat, new_far, quiet,
                           state.dead.copy(), state.dead_beat.copy())
    drop = quiet > timeout
    if drop.any():
        out.dead = np.where(drop, new_lead, out.dead)
        out.dead_beat = np.where(drop, new_beat, out.dead_beat)
        out.lead = np.where(drop, ids, out.lead)
        for f in ("hop", "beat", "far", "quiet"):
            setattr(out, f, np.where(drop, 0, getattr(out, f)))
    return out
