"""Phase coordination (paper §IV-C, Alg. 1) and its convergence measure (§V-E).

Phases are unwrapped real numbers; they are wrapped only inside the gait's f. Wrapping the
differences would break the convergence proof (Appendix) and can trap grids in vortices.
Neighbour slots are faces: slot k holds the neighbour on face k+1 (1 east … 4 south).

Besides Alg. 1 (:func:`phase_update`), a prototype of a faster rule: Alg. 1's step plus
momentum (:func:`accelerated_update`), whose β each module learns from a diameter estimate
flooded by its neighbours (:func:`estimate_update`). See docs/phase_accelerated.md.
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
    """Return α if 0 < α < 1/max_degree (0 < α ≤ 1 for a lone module), else raise
    :class:`AlphaError` saying why."""
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha)) or alpha <= 0:
        raise AlphaError(f"alpha must be a number with 0 < alpha < 1/max_degree, got {alpha!r}")
    if max_degree > 0 and alpha >= 1.0 / max_degree:
        raise AlphaError(f"alpha must satisfy 0 < alpha < 1/max_degree = 1/{max_degree} "
                         f"= {1.0 / max_degree:.4g} for this shape, got {alpha:g}")
    if max_degree == 0 and alpha > 1:  # a lone module: α multiplies nothing, but stays a gain
        raise AlphaError(f"alpha must satisfy 0 < alpha ≤ 1 for a lone module, got {alpha:g}")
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


def face_sum(terms, present) -> np.ndarray:
    """Σ over a module's faces of ``terms`` (B, K) where ``present``, summed in the order of
    the values, not of the faces: floating-point addition is not associative, and a module
    turned a quarter turn holds the same terms on other faces, so summed face by face its
    new phase would differ from the unturned module's in the last bits (which contact then
    amplifies). Sorted, the same terms give the same sum to the bit."""
    return np.sort(np.where(present, terms, 0.0), axis=1).sum(axis=1)


def phase_update(phi, neighbour_phi, offsets, present, alpha: float) -> np.ndarray:
    """Alg. 1 line 11 for a batch: φ_i + α Σ_{j present} (φ_j − φ_i − φ*_ij).

    ``phi`` (B,), the others (B, K). Absent slots contribute nothing.
    """
    phi = np.asarray(phi, float)
    diff = np.asarray(neighbour_phi, float) - phi[:, None] - offsets
    return phi + alpha * face_sum(diff, present)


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


# ---- accelerated rule: momentum with a flooded diameter estimate -------------------------

#: β(D̂) = (1 − MOMENTUM_GAIN/(D̂ + 1))² = (D̂/(D̂+1))² at gain 1.
MOMENTUM_GAIN = 1.0
#: Weight of each neighbour's step in the smoothed step u = v + s·Σ(v_j − v): 1/8 keeps
#: I − s·L positive semi-definite on any 4-face shape (λ_max(L) ≤ 8), so momentum cannot
#: feed the high-frequency (checkerboard) modes.
STEP_SMOOTHING = 0.125
#: A held neighbour value is moved along its reported step by at most this many updates.
LAG_CAP = 2.0
#: D̂ is read as at most this: β ≤ (255/256)², whatever a (faulty) estimate says.
DIAMETER_CAP = 255
#: A module drops its leader after this many own updates, plus its hop count, without a
#: newer heartbeat.
LEADER_TIMEOUT = 12
#: A module forgets a leader it gave up once the beat offered for it has risen this often
#: (it is alive after all: restarted, or the record was wrong).
RISES_TO_FORGET = 3
#: Hop counts at or above this are not believed (no robot is that long).
HOP_LIMIT = 1 << 16


def momentum(diameter, gain: float = MOMENTUM_GAIN) -> np.ndarray:
    """β from a diameter estimate D̂: (max(0, 1 − gain/(D̂+1)))², with D̂ read in
    [0, DIAMETER_CAP] (a non-finite estimate counts as 0)."""
    d = np.asarray(diameter, float)
    d = np.where(np.isfinite(d), np.clip(d, 0, DIAMETER_CAP), 0.0)
    return np.maximum(0.0, 1.0 - gain / (d + 1.0)) ** 2


def accelerated_update(phi, neighbour_phi, offsets, present, alpha, phi_prev, diameter, *,
                       neighbour_step=None, lag=None, gain: float = MOMENTUM_GAIN,
                       smoothing: float = STEP_SMOOTHING, clamp: bool = True,
                       step_clip: bool = False) -> np.ndarray:
    """Alg. 1's step plus momentum, for a batch (shapes as :func:`phase_update`):

        v_i = φ_i − φ_i^prev                                 own last step
        a_ij = φ_j + clip(lag_ij, ±LAG_CAP)·v_j − φ*_ij      neighbour, moved to my time
        g_i = α Σ_{j present} (a_ij − φ_i)                   Alg. 1's step
        u_i = v_i + s Σ_{j present} (v_j − v_i)              smoothed step
        φ_i ← clip(φ_i + g_i + β(D̂_i)·u_i,  lo_i, hi_i)

    lo_i/hi_i: the least/greatest of φ_i and the *held* targets φ_j − φ*_ij (no shift), so
    each new phase lies among values that were really published.

    ``phi_prev`` (B,): the phase before the module's previous update (= ``phi`` for a
    module that has just started: no momentum). ``diameter`` (B,): its estimate D̂.
    ``neighbour_step`` (B, K): each neighbour's own last step v_j as it reported it (None:
    all 0). ``lag`` (B, K): by how many update periods the held value of j is older than
    the module's own φ_i (negative if newer; None: 0, as in a lossless sync round).
    ``step_clip``: believe a neighbour's step only up to |v_i| + |Alg. 1's step| (halves
    what a neighbour reporting wild steps stirs up, costs 20–25 % of speed under loss).

    With no momentum (``phi_prev`` = ``phi`` and every neighbour step 0) this is exactly
    :func:`phase_update`: the clamp never binds on Alg. 1's step, a convex combination.
    """
    phi = np.asarray(phi, float)
    nphi = np.asarray(neighbour_phi, float)
    step = np.zeros(nphi.shape) if neighbour_step is None else np.asarray(neighbour_step, float)
    # A neighbour whose phase or step is not a finite number is not heard.
    present = np.asarray(present, bool) & np.isfinite(nphi) & np.isfinite(step)
    target = np.where(present, nphi, 0.0) - offsets
    step = np.where(present, step, 0.0)
    v = phi - np.asarray(phi_prev, float)
    if step_clip:
        g0 = alpha * face_sum(target - phi[:, None], present)
        bound = (np.abs(v) + np.abs(g0))[:, None]
        step = np.clip(step, -bound, bound)
    aligned = target
    if lag is not None:
        lag = np.nan_to_num(np.asarray(lag, float), nan=0.0)
        aligned = target + np.clip(lag, -LAG_CAP, LAG_CAP) * step
    g = alpha * face_sum(aligned - phi[:, None], present)
    u = v + smoothing * face_sum(step - v[:, None], present)
    new = phi + g + momentum(diameter, gain) * u
    if clamp:
        lo = np.minimum(phi, np.where(present, target, np.inf).min(axis=1))
        hi = np.maximum(phi, np.where(present, target, -np.inf).max(axis=1))
        new = np.clip(new, lo, hi)
    return new


#: The fields of the estimate a state message carries, beside the phase.
ESTIMATE_FIELDS = ("lead", "hop", "beat", "far", "dhat")


@dataclass
class DiameterEstimate:
    """Per-module state of the diameter estimate, one row per module (arrays (B,), int64).

    Carried in the state message (:data:`ESTIMATE_FIELDS`): ``lead`` the smallest id heard
    that is still alive (the leader); ``hop`` hops to it; ``beat`` the leader's heartbeat
    as last heard; ``far`` the greatest hop in the module's subtree of the leader's hop
    tree; ``dhat`` the leader's ``far`` passed down the tree (its eccentricity). Kept
    locally: ``quiet``, own updates since a newer beat last came, and two records of a
    leader given up: ``dead`` (the leader it last timed out) and ``gone`` (the last leader
    that vanished from around it), each with ``*_beat`` (the beat it had of it then),
    ``*_seen`` (the last beat offered for it since) and ``*_rises`` (how often that rose).
    """

    lead: np.ndarray
    hop: np.ndarray
    beat: np.ndarray
    quiet: np.ndarray
    far: np.ndarray
    dhat: np.ndarray
    dead: np.ndarray
    dead_beat: np.ndarray
    dead_seen: np.ndarray
    dead_rises: np.ndarray
    gone: np.ndarray
    gone_beat: np.ndarray
    gone_seen: np.ndarray
    gone_rises: np.ndarray

    @staticmethod
    def fresh(ids) -> "DiameterEstimate":
        """A module that knows only itself: its own leader, D̂ = 0."""
        ids = np.atleast_1d(np.asarray(ids, np.int64))
        z = np.zeros_like(ids)
        none = np.full_like(ids, -1)
        return DiameterEstimate(ids.copy(), *(z.copy() for _ in range(5)),
                                none.copy(), z.copy(), z.copy(), z.copy(),
                                none.copy(), z.copy(), z.copy(), z.copy())

    @property
    def diameter(self) -> np.ndarray:
        """D̂ for the momentum: the leader's eccentricity once known; before that, the
        greatest hop the module knows of in its subtree (a lower bound of it)."""
        return np.maximum(self.dhat, self.far)

    def take(self, idx) -> "DiameterEstimate":
        return DiameterEstimate(*(getattr(self, f.name)[idx].copy() for f in fields(self)))

    def put(self, idx, sub: "DiameterEstimate") -> None:
        for f in fields(self):
            getattr(self, f.name)[idx] = getattr(sub, f.name)


def timeout_of(hop, timeout: int = LEADER_TIMEOUT):
    """Quiet updates after which a module ``hop`` hops from its leader drops it."""
    return timeout + np.asarray(hop, np.int64)


def estimate_update(state: DiameterEstimate, ids, present, lead, hop, beat, far, dhat,
                    timeout: int = LEADER_TIMEOUT) -> DiameterEstimate:
    """One update of the diameter estimate for a batch: ``state`` and ``ids`` (B,); the
    fields of the neighbours' last messages, ``lead`` … ``dhat``, and ``present`` (B, K).
    Every rule reads only the module's own state and those messages.

    * Leader: the smallest of the module's own id and the leaders offered, except two it
      remembers: the leader it last timed out and the last one that vanished from around
      it (no neighbour offers it any more: a phantom, an id its owner gave up and its
      followers pass around). Their offers are ignored unless they bring a newer beat than
      the module had when it gave them up, so a leader that has gone, a stuck one
      (publishing, not beating) or a phantom is not taken again and again. A record is
      forgotten once the beat offered for its leader has risen :data:`RISES_TO_FORGET`
      times (it is alive: restarted, or the record was wrong).
    * The leader counts its own updates as its heartbeat ``beat``, with hop 0.
    * The others, when an offer of their leader brings a newer beat than the one they hold
      (or when they take a new leader), take the newest beat offered and hop = 1 + the
      fewest hops offered for their leader; otherwise they keep hop and beat (so hops
      cannot count upwards) and count the update in ``quiet``. After more than
      :func:`timeout_of` (12 + hop) quiet updates a module is its own leader again.
    * ``far`` = the greatest of the module's hop and the ``far`` of its children (neighbours
      of its leader one hop further): the deepest hop below it. ``dhat`` = the leader's own
      ``far``, passed down from parent (one hop nearer) to child; kept when no parent is heard.

    Everything follows the hops, so a wrong value (a faulty sender, a shape that changed)
    washes out. In synchronous lossless rounds from fresh states every module holds
    dhat = ecc(leader) after at most 3·ecc(leader) rounds, and D/2 ≤ ecc(leader) ≤ D.
    """
    ids = np.atleast_1d(np.asarray(ids, np.int64))
    present = np.asarray(present, bool)
    lead, hop, beat, far, dhat = (np.asarray(a, np.int64) for a in (lead, hop, beat, far, dhat))
    sane = lambda a: (a >= 0) & (a < HOP_LIMIT)  # noqa: E731
    ok = present & (lead >= 0) & (beat >= 0) & sane(hop) & sane(far) & sane(dhat)
    for who, when in ((state.dead, state.dead_beat), (state.gone, state.gone_beat)):
        ok &= ~((lead == who[:, None]) & (beat <= when[:, None]))
    big = np.iinfo(np.int64).max
    new_lead = np.minimum(ids, np.where(ok, lead, big).min(axis=1))
    mine = ok & (lead == new_lead[:, None])
    leader = new_lead == ids
    same = new_lead == state.lead
    heard = np.where(mine, beat, -1).max(axis=1)
    news = ~leader & (~same | (heard > state.beat))
    fewest = np.where(mine, hop, HOP_LIMIT - 1).min(axis=1) + 1
    new_hop = np.where(leader, 0, np.where(news, fewest, state.hop))
    new_beat = np.where(leader, np.where(same, state.beat, 0) + 1,
                        np.where(news, heard, state.beat))
    new_quiet = np.where(leader | news, 0, state.quiet + 1)
    child = mine & (hop == new_hop[:, None] + 1)
    new_far = np.maximum(new_hop, np.where(child, far, 0).max(axis=1))
    parent = mine & (hop == new_hop[:, None] - 1)
    from_parent = np.where(parent, dhat, -1).max(axis=1)
    new_dhat = np.where(leader, new_far,
                        np.where(from_parent >= 0, from_parent, np.where(same, state.dhat, 0)))

    def record(who, when, seen, rises, now_who, now_when, event):
        """A record of a leader given up: set on ``event``; forgotten once the beat offered
        for it has risen RISES_TO_FORGET times."""
        offered = np.where(present & (lead == who[:, None]) & (who[:, None] >= 0), beat, -1).max(axis=1)
        rose = (offered > seen) & (seen >= 0)
        rises = rises + rose
        seen = np.where(offered >= 0, offered, seen)
        alive = rises >= RISES_TO_FORGET
        return (np.where(event, now_who, np.where(alive, -1, who)),
                np.where(event, now_when, np.where(alive, 0, when)),
                np.where(event, now_when, np.where(alive, 0, seen)),
                np.where(event | alive, 0, rises))

    drop = new_quiet > timeout_of(new_hop, timeout)
    # A leader nobody around offers any more (the id rises without a timeout): a phantom,
    # remembered so that it cannot be passed back and forth.
    lost = new_lead > state.lead
    out = DiameterEstimate(new_lead, new_hop, new_beat, new_quiet, new_far, new_dhat,
                           *record(state.dead, state.dead_beat, state.dead_seen, state.dead_rises,
                                   new_lead, new_beat, drop),
                           *record(state.gone, state.gone_beat, state.gone_seen, state.gone_rises,
                                   state.lead, state.beat, lost))
    if drop.any():
        out.lead = np.where(drop, ids, out.lead)
        for f in ("hop", "beat", "quiet", "far", "dhat"):
            setattr(out, f, np.where(drop, 0, getattr(out, f)))
    return out


# ---- the heading gait's two fields, a quarter cycle apart ---------------------------------

#: The rate at which the heading gait pulls each module's φy − φx toward a quarter cycle
#: (mod half a cycle): near it, 2 % of what is left per round. Weak beside Alg. 1's α, so
#: the fields come in step first (docs/phototaxis.md has the trials that chose it).
QUARTER_GAIN = 0.02


def quarter_offset(phi_x, phi_y) -> np.ndarray:
    """How far φy − φx is from a quarter cycle, modulo half a cycle: in [−π/2, π/2).

    Two coordinated fields have the same φy − φx modulo π in every module (each field's
    offsets are 0 or ±π, and they differ by π on every face), so this is one number for a
    robot whose fields are in step."""
    d = np.asarray(phi_y, float) - np.asarray(phi_x, float) - math.pi / 2
    return (d + math.pi / 2) % math.pi - math.pi / 2


def quarter_lock(phi, gain: float = QUARTER_GAIN) -> np.ndarray:
    """The fields ``phi`` (B, 2) — φx, φy — after a pull of δ = φy − φx toward π/2 (mod π),
    half on each field: δ moves by (gain/2)·sin 2δ.

    Smooth in δ, so modules whose fields are nearly in step are pulled nearly alike, and
    a pull much weaker than the coordination cannot hold two parts of a robot on opposite
    sides of δ ≡ 0 (a wrapped, proportional pull of 0.1 did: the comb's fields stayed 10–17 %
    out of step). The pull moves each module's mean phase by nothing."""
    phi = np.asarray(phi, float)
    pull = 0.25 * gain * np.sin(2 * (phi[:, 1] - phi[:, 0]))
    return phi + np.stack([-pull, pull], axis=1)


# ---- one phase update, whichever rule ----------------------------------------------------

#: ``paper``: Alg. 1 (:func:`phase_update`); ``accelerated``: :func:`accelerated_update`
#: with the diameter estimate of :func:`estimate_update`.
PHASE_RULES = ("paper", "accelerated")


def phase_step(rule: str, phi, neighbour_phi, offsets, present, alpha, *, phi_prev=None,
               estimate: DiameterEstimate | None = None, ids=None, neighbour_estimate=None,
               neighbour_step=None, lag=None):
    """One phase update of a batch of modules under ``rule``; returns (new φ, new estimate).

    The module process and the batch engine both call this, so a rule is chosen in one
    place. ``paper`` uses only φ, its neighbours' φ, the offsets and α (the estimate is
    returned as it came). ``accelerated`` also needs ``phi_prev`` (B,), the module's
    ``estimate`` and ``ids`` (B,), and what it holds of each neighbour:
    ``neighbour_estimate``, the :data:`ESTIMATE_FIELDS` as (B, K) arrays in that order (a
    ``lead`` of −1 marks a neighbour that sent none, a module on Alg. 1: the estimate does
    not hear it), ``neighbour_step`` and ``lag`` (see :func:`accelerated_update`). The
    estimate is updated first, so the momentum uses this update's D̂.
    """
    if rule == "paper":
        return phase_update(phi, neighbour_phi, offsets, present, alpha), estimate
    if rule != "accelerated":
        raise ValueError(f"phase rule must be one of {PHASE_RULES}, got {rule!r}")
    estimate = estimate_update(estimate, ids, present, *neighbour_estimate)
    return field_step(rule, phi, neighbour_phi, offsets, present, alpha, phi_prev=phi_prev,
                      diameter=estimate.diameter, neighbour_step=neighbour_step, lag=lag), estimate


def field_step(rule: str, phi, neighbour_phi, offsets, present, alpha, *, phi_prev=None, diameter=None,
               neighbour_step=None, lag=None) -> np.ndarray:
    """One update of one phase field under ``rule``, the estimate already updated (its
    ``diameter``): a module with two fields updates its estimate once a round and then
    each field (:func:`module_node.rounds.round_update`)."""
    if rule == "paper":
        return phase_update(phi, neighbour_phi, offsets, present, alpha)
    if rule != "accelerated":
        raise ValueError(f"phase rule must be one of {PHASE_RULES}, got {rule!r}")
    return accelerated_update(phi, neighbour_phi, offsets, present, alpha, phi_prev, diameter,
                              neighbour_step=neighbour_step, lag=lag)
