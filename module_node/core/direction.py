"""Direction consensus (paper §IV-B), one update of a batch of modules.

Each module holds (direction, confidence) and repeatedly adopts the best of itself and its
neighbours. "Best" orders by (confidence, tie): ``tie`` is the zero-mean tie-break value of
the paper, kept beside the confidence instead of added to it, so that reported confidences
stay on the sensor's grid and a perturbation can never push a value above the largest real
reading. Comparing (confidence, tie) lexicographically is the same as adding a tie value
smaller than any confidence step.

Outliers (a sensor fault, not a real peak) are judged on *sensed* readings only, which every
message carries beside the best value it holds (the field is smooth, so only a fault makes
one reading jump; a best value far above a module's own reading is normal once it has
travelled from a bright region):

* rule 1 — a module whose own reading is more than ``outlier_margin`` above every heard
  neighbour's reading discards it (and any best value that came from it) and adopts the
  best neighbour;
* rule 2 — if exactly one neighbour's reading is more than ``outlier_margin`` above the
  module's own, that neighbour's offer is adopted only once it has persisted across one of
  that neighbour's own updates (a faulty neighbour discards its value at its first update).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from module_node.core.compass import NONE
from module_node.core.draws import id_rank, normal_where, pick

#: Default "much higher" margin. Adjacent modules' readings of the light field
#: (module_node.sensing) differ by at most 0.30, steps included; 0.4 leaves room.
DEFAULT_OUTLIER_MARGIN = 0.4
#: Readings and bands lie on the sensor's grid (module_node.sensing.STEP), whose values floats
#: do not hold exactly (0.9 is not 18 × 0.05): a comparison with a grid value allows this much.
GRID_EPS = 1e-9


@dataclass(frozen=True)
class DirectionParams:
    """``outlier_margin``: how much higher a reading must be to count as "much higher".
    ``tie_noise``: standard deviation of the zero-mean tie-break draw."""

    outlier_margin: float = DEFAULT_OUTLIER_MARGIN
    tie_noise: float = 1e-3

    def __post_init__(self):
        if not (np.isfinite(self.outlier_margin) and self.outlier_margin > 0):
            raise ValueError(f"outlier_margin must be a positive number, got {self.outlier_margin!r}")
        if not (np.isfinite(self.tie_noise) and self.tie_noise > 0):
            raise ValueError(f"tie_noise must be a positive number, got {self.tie_noise!r}")


@dataclass(frozen=True)
class Reading:
    """A module's own sensed (direction, confidence), shape (B,), and the light's ``bearing``
    (radians from east, NaN: none told; all NaN if not given). A confidence that is not
    finite or not in [0, 1], or a direction outside 1-4, is no reading at all."""

    direction: np.ndarray
    confidence: np.ndarray
    bearing: np.ndarray | None = None

    def __post_init__(self):
        if self.bearing is None:
            object.__setattr__(self, "bearing", np.full(np.shape(self.confidence), np.nan))

    @staticmethod
    def of(direction, confidence, bearing=None) -> "Reading":
        direction = np.atleast_1d(np.asarray(direction, dtype=np.int64))
        return Reading(direction, np.atleast_1d(np.asarray(confidence, dtype=float)),
                       None if bearing is None else np.broadcast_to(np.asarray(bearing, float), direction.shape).copy())

    def valid(self) -> np.ndarray:
        c = self.confidence
        with np.errstate(invalid="ignore"):
            return np.isfinite(c) & (c >= 0.0) & (c <= 1.0) & (self.direction >= 1) & (self.direction <= 4)


class BatchState:
    """A rule's per-module state as a dataclass of arrays with one row per module: the
    batch engine gathers rows with :meth:`take` and scatters them back with :meth:`put`."""

    def take(self, idx):
        """The sub-batch at ``idx`` (copies, even for a slice)."""
        # A slice would index to views: a snapshot of them changes with the next put.
        return type(self)(*(getattr(self, f.name)[idx].copy() for f in fields(self)))

    def put(self, idx, sub) -> None:
        """Write ``sub`` into rows ``idx`` in place (the batch engine's scatter)."""
        for f in fields(self):
            getattr(self, f.name)[idx] = getattr(sub, f.name)

    def unchanged(self, other, but: tuple[str, ...] = ("seq",)) -> np.ndarray:
        """(B,) rows equal in ``other`` on every field but ``but`` (NaN equals NaN)."""
        same = np.ones(len(self.seq), bool)
        for f in fields(self):
            if f.name in but:
                continue
            a, b = getattr(self, f.name), getattr(other, f.name)
            eq = a == b
            if a.dtype.kind == "f":
                eq |= np.isnan(a) & np.isnan(b)
            same &= eq.reshape(len(same), -1).all(axis=1)
        return same


@dataclass(frozen=True)
class DirectionState(BatchState):
    """Per-module consensus state, all arrays of shape (B,).

    ``from_sensor``: the held value is the module's own reading. ``seq``: updates done so
    far. ``pending_*``: the offer of a suspect neighbour (rule 2) waiting to persist.
    """

    direction: np.ndarray
    confidence: np.ndarray
    tie: np.ndarray
    from_sensor: np.ndarray
    seq: np.ndarray
    pending_id: np.ndarray
    pending_seq: np.ndarray
    pending_direction: np.ndarray
    pending_confidence: np.ndarray
    pending_tie: np.ndarray
    bearing: np.ndarray  # the light's bearing where the held value was sensed (NaN: none told)


@dataclass(frozen=True)
class NeighbourOffers:
    """What a module holds of each neighbour's latest state message, shape (B, K).

    ``present`` is False for an empty face or a neighbour not heard from (yet). ``sensed``
    is the neighbour's own reading (NaN if it has none); ``bearing`` goes with the value.
    """

    present: np.ndarray
    id: np.ndarray
    direction: np.ndarray
    confidence: np.ndarray
    tie: np.ndarray
    sensed: np.ndarray
    seq: np.ndarray
    bearing: np.ndarray

    @staticmethod
    def empty(batch: int, slots: int = 4) -> "NeighbourOffers":
        z = np.zeros((batch, slots))
        return NeighbourOffers(np.zeros((batch, slots), bool), np.full((batch, slots), -1),
                               np.zeros((batch, slots), np.int64), z, z.copy(),
                               np.full((batch, slots), np.nan), np.zeros((batch, slots), np.int64),
                               np.full((batch, slots), np.nan))


def initial_direction_state(reading: Reading) -> DirectionState:
    """State before any update: the module's own reading, or no direction if it has none."""
    ok = reading.valid()
    b = ok.shape[0]
    return DirectionState(
        direction=np.where(ok, reading.direction, NONE).astype(np.int64),
        confidence=np.where(ok, reading.confidence, 0.0),
        tie=np.zeros(b),
        from_sensor=ok.copy(),
        seq=np.zeros(b, np.int64),
        pending_id=np.full(b, -1, np.int64),
        pending_seq=np.zeros(b, np.int64),
        pending_direction=np.zeros(b, np.int64),
        pending_confidence=np.zeros(b),
        pending_tie=np.zeros(b),
        bearing=np.where(ok, reading.bearing, np.nan),
    )


def own_outlier(sensed, neighbour_sensed, margin: float) -> np.ndarray:
    """Rule 1: own reading more than ``margin`` above every neighbour's known reading.

    ``sensed`` (B,), ``neighbour_sensed`` (B, K) with NaN where unknown. A module that knows
    no neighbour's reading is never an outlier.
    """
    sensed = np.asarray(sensed, float)
    nb = np.asarray(neighbour_sensed, float)
    known = np.isfinite(nb)
    nb_max = np.where(known, nb, -np.inf).max(axis=1, initial=-np.inf)
    with np.errstate(invalid="ignore"):
        return np.isfinite(sensed) & known.any(axis=1) & (sensed > nb_max + margin)


def max_of_others(x: np.ndarray) -> np.ndarray:
    """For each slot, the max over the other slots of its row (-inf if none)."""
    x = np.where(np.isfinite(x), x, -np.inf)
    if x.shape[1] < 2:
        return np.full_like(x, -np.inf)
    first = np.argmax(x, axis=1)[:, None]  # the largest; another as large makes top2 = top1
    is_top = np.arange(x.shape[1])[None, :] == first
    top1 = np.take_along_axis(x, first, 1)
    top2 = np.where(is_top, -np.inf, x).max(axis=1, keepdims=True)
    return np.where(is_top, top2, top1)


def suspect_reference(r_ok, r_conf, nb_sensed) -> np.ndarray:
    """Rule 2's yardstick per face (B, K): the module's own reading, or where it has none,
    the best reading among its other neighbours (computed for those rows alone)."""
    ref = np.repeat(np.asarray(r_conf, float)[:, None], nb_sensed.shape[1], axis=1)
    blind = np.flatnonzero(~np.asarray(r_ok, bool))
    ref[blind] = max_of_others(nb_sensed[blind])
    return ref


def direction_update(state: DirectionState, reading: Reading, offers: NeighbourOffers,
                     params: DirectionParams, rng: np.random.Generator) -> DirectionState:
    """One update of §IV-B for a batch of modules; returns the new state.

    ``rng``: keyed :class:`~module_node.core.draws.Draws` (what the engines pass: only the
    rows that tie draw), or a Generator, drawn from the same amount on every call (B normal
    + B·(K+2) uniform values), so a run is reproducible from its seed whatever the data.
    """
    b, k = offers.present.shape
    margin = params.outlier_margin

    r_ok = reading.valid()
    r_conf = np.where(r_ok, reading.confidence, np.nan)
    offered = offers.present & (offers.direction != NONE)
    nb_sensed = np.where(offers.present & np.isfinite(offers.sensed), offers.sensed, np.nan)

    # Rule 1: is my own reading an outlier?
    outlier = own_outlier(r_conf, nb_sensed, margin)

    # Rule 2: exactly one neighbour reading far above mine (or, with no reading of my own,
    # far above every other neighbour's) is suspect; its offer must persist to be adopted.
    ref = suspect_reference(r_ok, r_conf, nb_sensed)
    with np.errstate(invalid="ignore"):
        suspect = offered & np.isfinite(nb_sensed) & np.isfinite(ref) & (nb_sensed > ref + margin)
    gated = suspect.sum(axis=1) == 1
    s = np.argmax(suspect, axis=1)
    rows = np.arange(b)
    s_id, s_seq = offers.id[rows, s], offers.seq[rows, s]
    s_dir, s_conf, s_tie = offers.direction[rows, s], offers.confidence[rows, s], offers.tie[rows, s]
    same = ((state.pending_id == s_id) & (state.pending_direction == s_dir)
            & (state.pending_confidence == s_conf) & (state.pending_tie == s_tie))
    persisted = same & (s_seq > state.pending_seq)
    blocked = gated & ~persisted
    renew = gated & ~same

    # Candidates: 0 = held value, 1 = own reading, 2.. = neighbours' offers.
    held_ok = (state.direction != NONE) & ~(outlier & state.from_sensor)
    with np.errstate(invalid="ignore"):
        read_ok = r_ok & ~outlier & ~(held_ok & (state.confidence >= r_conf))
    nb_ok = offered & ~(blocked[:, None] & (np.arange(k)[None, :] == s[:, None]))
    ok = np.concatenate([held_ok[:, None], read_ok[:, None], nb_ok], axis=1)
    cdir = np.concatenate([state.direction[:, None], reading.direction[:, None], offers.direction], axis=1)
    cconf = np.concatenate([state.confidence[:, None], np.nan_to_num(r_conf)[:, None], offers.confidence], axis=1)
    ctie = np.concatenate([state.tie[:, None], np.zeros((b, 1)), offers.tie], axis=1)
    cbear = np.concatenate([state.bearing[:, None], reading.bearing[:, None], offers.bearing], axis=1)
    cconf = np.where(ok, cconf, -np.inf)

    top = best_candidates(ok, cconf, ctie)
    first_dir = np.take_along_axis(cdir, np.argmax(top, axis=1)[:, None], 1)
    differ = (top & (cdir != first_dir)).any(axis=1)
    # A tie with a different direction that involves me: perturb my own tie value.
    mine = differ[:, None] & top[:, :2]
    noise = normal_where(rng, 0.0, params.tie_noise, b, np.flatnonzero(differ))
    ctie[:, :2] = np.where(mine, ctie[:, :2] + noise[:, None], ctie[:, :2])
    tied = np.flatnonzero(differ)  # only a perturbed tie can change the best
    top[tied] = best_candidates(ok[tied], cconf[tied], ctie[tied])
    # The best candidates share confidence and tie; where they share the direction and the
    # bearing too and would leave the value equally the module's own reading or not, which
    # one is taken changes nothing, so the first is taken and nothing is drawn.
    own = np.concatenate([state.from_sensor[:, None], np.ones((b, 1), bool), np.zeros((b, k), bool)], axis=1)
    first = np.argmax(top, axis=1)[:, None]
    b0 = np.take_along_axis(cbear, first, 1)
    alike = ~(top & ((cdir != np.take_along_axis(cdir, first, 1))
                     | (own != np.take_along_axis(own, first, 1))
                     | ((cbear != b0) & ~(np.isnan(cbear) & np.isnan(b0))))).any(axis=1)
    c = pick(rng, top & ~(alike[:, None] & (np.arange(k + 2)[None, :] != first)),
             id_rank(offers.id, offers.present, 2))  # by neighbour id: the same whichever face
    any_ok = ok.any(axis=1)

    new_tie = np.where(mine[:, 0], ctie[:, 0], state.tie)  # my perturbation is kept
    return DirectionState(
        direction=np.where(any_ok, cdir[rows, c], NONE).astype(np.int64),
        confidence=np.where(any_ok, cconf[rows, c], 0.0),
        tie=np.where(any_ok, ctie[rows, c], new_tie),
        from_sensor=any_ok & ((c == 1) | ((c == 0) & state.from_sensor)),
        seq=state.seq + 1,
        pending_id=np.where(gated, np.where(renew, s_id, state.pending_id), -1),
        pending_seq=np.where(gated & renew, s_seq, np.where(gated, state.pending_seq, 0)),
        pending_direction=np.where(gated & renew, s_dir, np.where(gated, state.pending_direction, 0)),
        pending_confidence=np.where(gated & renew, s_conf, np.where(gated, state.pending_confidence, 0.0)),
        pending_tie=np.where(gated & renew, s_tie, np.where(gated, state.pending_tie, 0.0)),
        bearing=np.where(any_ok, cbear[rows, c], np.nan),
    )


def direction_settled(old: DirectionState, new: DirectionState, drawn: np.ndarray) -> np.ndarray:
    """Rows whose update was a fixed point of §IV-B: it changed nothing but the update count,
    drew nothing, and waits for no suspect neighbour (the one input whose update count
    matters). Such a row's next update, from the same reading and the same offers (their
    counts aside), is the same computation again, so it changes nothing either: the batch
    engine can count it without running it."""
    return old.unchanged(new) & ~np.asarray(drawn, bool) & (new.pending_id < 0)


def best_candidates(ok, conf, tie):
    """Mask of the candidates that are best by (confidence, tie)."""
    mc = conf.max(axis=1, keepdims=True)
    at = ok & (conf == mc)
    mt = np.where(at, tie, -np.inf).max(axis=1, keepdims=True)
    return at & (tie == mt)


__all__ = ["DEFAULT_OUTLIER_MARGIN", "DirectionParams", "Reading", "BatchState", "DirectionState",
           "NeighbourOffers", "initial_direction_state", "own_outlier", "max_of_others", "suspect_reference",
           "best_candidates", "direction_update", "direction_settled"]
