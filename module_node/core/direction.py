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
from module_node.core.compiled import run
from module_node.core.draws import Draws, gauss_of, key_of, row_key, uniforms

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
    """A rule's per-module state as a dataclass of arrays with one row per module. The batch
    engine keeps every module's in one, which a round updates in place on the rows it runs;
    :meth:`take` copies rows out (a snapshot) and :meth:`put` writes rows (a restart)."""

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
    """Rule 1 over a batch (:func:`sensed_outlier`, one module at a time): own reading more
    than ``margin`` above every neighbour's known reading. ``sensed`` (B,),
    ``neighbour_sensed`` (B, K) with NaN where unknown. A module that knows no neighbour's
    reading is never an outlier."""
    sensed = np.ascontiguousarray(sensed, float)
    nb = np.ascontiguousarray(np.asarray(neighbour_sensed, float).T)
    out = np.zeros(sensed.shape[0], bool)
    run(_outliers, sensed.shape[0], sensed, nb, np.ones(nb.shape, bool), float(margin), out)
    return out


def _outliers(sensed, nb, present, margin, out):
    nbs = np.zeros(nb.shape[0])
    for b in range(sensed.shape[0]):
        x = sensed[b]
        out[b] = sensed_outlier(present, nb, b, x == x and abs(x) != np.inf, x, margin, nbs)


def field_dtypes(batch) -> dict:
    """Each field's dtype of ``batch`` (a state or offers dataclass of arrays), in order."""
    return {f: x.dtype for f, x in vars(batch).items()}


#: Each state field's dtype, as the initial state has it (what the rule is compiled for).
_STATE_DTYPES = field_dtypes(initial_direction_state(Reading.of([1], [0.5])))


def direction_update(state: DirectionState, reading: Reading, offers: NeighbourOffers,
                     params: DirectionParams, rng: np.random.Generator) -> DirectionState:
    """One update of §IV-B for a batch of modules; returns the new state (``state`` is left
    as it is): :func:`direction_update_rows` on a copy."""
    return updated_copy(_paper_update, _STATE_DTYPES, state, reading, offers, params, rng)


def direction_update_rows(state: DirectionState, rows: np.ndarray, reading: Reading, offers: NeighbourOffers,
                          params: DirectionParams, rng: np.random.Generator) -> np.ndarray:
    """One update of §IV-B of modules ``rows`` of ``state``, in place: the batch engine's
    form, which keeps every module's state in one set of arrays (in the rule's dtypes,
    :func:`in_dtypes`). ``reading``, ``offers`` and the draws are the rows', in their order.
    Returns which rows' state changed in any field but ``seq`` (B,).

    ``rng``: keyed :class:`~module_node.core.draws.Draws` (what the engines pass: only the
    rows that tie draw), or a Generator, drawn from the same amount on every call (B normal
    + B·(K+2) uniform values), so a run is reproducible from its seed whatever the data.
    The rule itself is :func:`_paper_rows`, one module at a time
    (:mod:`module_node.core.compiled`: plain Python for a few modules, compiled for many).
    """
    return _paper_update(state_arrays(state, _STATE_DTYPES), rows, reading, offers, params, rng)


def _paper_update(arrays, rows, reading, offers, params, rng) -> np.ndarray:
    """:func:`direction_update_rows` on the state's field ``arrays``, in order, each contiguous
    in its dtype (as :func:`state_arrays` gives them)."""
    b, k = offers.present.shape
    rows = np.ascontiguousarray(rows, np.int64)
    # the tie's perturbation, then the pick among equals
    draws, noise, ukeys = rule_draws(rng, b, k + 2, params.tie_noise)
    drawn, moved = np.zeros(b, bool), np.zeros(b, bool)
    run(_paper_rows, b, rows, *arrays, np.asarray(reading.direction, np.int64),
        np.asarray(reading.confidence, float), np.asarray(reading.bearing, float),
        *faces_of(offers, NeighbourOffers), float(params.outlier_margin), float(params.tie_noise),
        *draws, noise, ukeys, drawn, moved)
    if isinstance(rng, Draws):
        rng.drawn |= drawn
    return moved


def in_dtypes(state, dtypes: dict):
    """A copy of ``state`` with every field a contiguous array of its dtype in ``dtypes``."""
    return type(state)(**{f: np.array(x, dtypes[f]) for f, x in vars(state).items()})


def updated_copy(update, dtypes: dict, state, *args):
    """A rule's functional update from its in-place one: ``update`` (the state's field
    arrays, the rows, then ``args``) on every row of a copy of ``state`` in ``dtypes``,
    which it returns."""
    new = in_dtypes(state, dtypes)
    update(list(vars(new).values()), np.arange(len(new.seq)), *args)
    return new


def state_arrays(state, dtypes: dict) -> list[np.ndarray]:
    """``state``'s fields in order, as a rule written per module updates them in place:
    each must be a contiguous array of its dtype (a copy would lose the update)."""
    out = []
    for f, dt in dtypes.items():
        x = getattr(state, f)
        if x.dtype != dt or not x.flags.c_contiguous:
            raise TypeError(f"state field {f!r} must be a contiguous {dt} array to update in place, "
                            f"got {x.dtype}{'' if x.flags.c_contiguous else ' (not contiguous)'}")
        out.append(x)
    return out


def rule_draws(rng, b: int, n: int, tie_noise: float | None = None):
    """What a rule written per module draws from, for ``b`` modules of ``n`` candidates:
    keyed :class:`~module_node.core.draws.Draws` — whether keyed, then the rows' key parts
    and the first of the calls it takes (the tie's normal if ``tie_noise`` is given, then
    the pick) — or a Generator's draws made beforehand, the same amount every call: a
    normal per row (if ``tie_noise``) and a uniform per candidate, (n, B)."""
    if isinstance(rng, Draws):
        seed, stream, ids, rounds, call = rng.claim(1 if tie_noise is None else 2)
        c = np.ascontiguousarray
        return (True, c(seed), stream, c(ids), c(rounds), np.uint64(call)), np.zeros(0), np.zeros((0, 0))
    zero = np.zeros(b, np.uint64)
    noise = np.zeros(0) if tie_noise is None else rng.normal(0.0, tie_noise, size=b)
    return (False, zero, np.uint64(0), zero, zero, np.uint64(0)), noise, np.ascontiguousarray(rng.random((b, n)).T)


def faces_of(offers, kind) -> list[np.ndarray]:
    """The fields of ``offers`` (a ``kind``), ``present`` first, each (K, B): face by face,
    as a rule written per module reads them, in the dtypes of ``kind``'s empty offers."""
    dtypes = _OFFER_DTYPES.get(kind)
    if dtypes is None:
        dtypes = _OFFER_DTYPES[kind] = field_dtypes(kind.empty(1))
    return [np.ascontiguousarray(np.asarray(getattr(offers, f), dt).T) for f, dt in dtypes.items()]


_OFFER_DTYPES: dict = {}  # an offers kind's field dtypes, as its empty offers have them


def valid_reading(d, c) -> bool:
    """:meth:`Reading.valid` of one reading (for a rule written per module)."""
    return c == c and abs(c) != np.inf and c >= 0.0 and c <= 1.0 and d >= 1 and d <= 4


def sensed_outlier(present, sensed, b, r_ok, rc, margin, nbs) -> bool:
    """Rule 1 for row ``b`` of offers (K, B): its reading ``rc`` more than ``margin`` above
    every neighbour reading it knows; each face's known reading (NaN: none) into ``nbs``."""
    known, most = False, -np.inf
    for j in range(nbs.shape[0]):
        x = sensed[j, b]
        nbs[j] = x if (present[j, b] and x == x and abs(x) != np.inf) else np.nan
        if nbs[j] == nbs[j]:
            known = True
            most = max(most, nbs[j])
    return r_ok and known and rc > most + margin


def suspect_faces(nbs, offered, r_ok, rc, margin):
    """Rule 2's suspects among the faces whose neighbour ``offered`` a value: readings more
    than ``margin`` above the module's own ``rc`` or, with none of its own, above the best
    of the other faces'. Returns how many, and the first (−1: none)."""
    first, top1 = 0, -np.inf
    for j in range(nbs.shape[0]):
        x = nbs[j] if nbs[j] == nbs[j] else -np.inf
        if x > top1:
            first, top1 = j, x
    top2 = -np.inf
    for j in range(nbs.shape[0]):
        x = nbs[j] if nbs[j] == nbs[j] else -np.inf
        if j != first and x > top2:
            top2 = x
    count, s = 0, -1
    for j in range(nbs.shape[0]):
        ref = rc if r_ok else (top2 if j == first else top1)
        if offered[j] and nbs[j] == nbs[j] and abs(ref) != np.inf and nbs[j] > ref + margin:
            count += 1
            if s < 0:
                s = j
    return count, s


def best_of(ok, conf, tie, top) -> None:
    """The best candidates by (confidence, tie) into ``top``, one module's: ``best_candidates``
    with a NaN leaving none, as numpy's max has it."""
    mc, nan = -np.inf, False
    for i in range(conf.shape[0]):
        if conf[i] != conf[i]:
            nan = True
        elif conf[i] > mc:
            mc = conf[i]
    mt, nan_t = -np.inf, False
    for i in range(conf.shape[0]):
        at = ok[i] and not nan and conf[i] == mc
        if at and tie[i] != tie[i]:
            nan_t = True
        elif at and tie[i] > mt:
            mt = tie[i]
    for i in range(conf.shape[0]):
        top[i] = ok[i] and not nan and conf[i] == mc and not nan_t and tie[i] == mt


def first_of(top) -> int:
    """numpy's argmax of a mask: its first True, else 0."""
    for i in range(top.shape[0]):
        if top[i]:
            return i
    return 0


def pick_of(top, ranks, keyed, row, call, ukeys, b) -> int:
    """One of the True entries of ``top`` (n,), each as likely: the one whose key is the
    largest, entry i taking the ``ranks[i]``-th key — keyed (``key_of(row, call, ·)``,
    as :class:`~module_node.core.draws.Draws` keys call ``call`` of the row) or given
    (``ukeys[·, b]``, a Generator's (n, B) draw)."""
    c, most = first_of(top), -1.0
    for i in range(top.shape[0]):
        u = uniforms(key_of(row, call, np.uint64(ranks[i]))) if keyed else ukeys[ranks[i], b]
        if top[i] and u > most:
            c, most = i, u
    return c


def _paper_rows(rows, s_dir, s_conf, s_tie, s_from, s_seq, p_id, p_seq, p_dir, p_conf, p_tie, s_bear,
                r_dir, r_conf_in, r_bear, o_present, o_id, o_dir, o_conf, o_tie, o_sensed, o_seq, o_bear,
                margin, tie_noise, keyed, seed, stream, ids, rounds, call, noise, ukeys, drawn, moved):
    """§IV-B for the module at position ``pos`` of the batch: row b = ``rows[pos]`` of its
    state (``s_*``, ``p_*`` its pending offer; updated in place), and, at ``pos``, its
    reading (``r_*``), its neighbours' offers (``o_*``, (K, B): face by face) and whether it
    drew (``drawn``, out) and whether its state changed in any field but ``seq`` (``moved``,
    out; NaN equals NaN). Draws: keyed (the row's key from ``seed``, ``stream``, ``ids``,
    ``rounds``, at ``pos``; calls ``call`` and ``call + 1`` of
    :class:`~module_node.core.draws.Draws`) or given (``noise`` (B,), ``ukeys`` (K+2, B)).
    Each state field of row b is written after the last read of it.

    Candidates: 0 = held value, 1 = own reading, 2.. = the neighbours' offers, each with an
    ok, a direction, a confidence (−∞ when not ok), a tie and a bearing; the best by
    (confidence, tie) wins, as in the module docstring, and a NaN among them, as numpy's
    max has it, leaves no best."""
    k = o_present.shape[0]
    n = k + 2
    inf = np.inf
    last = np.iinfo(np.int64).max  # an absent face's id: after every neighbour

    ok = np.zeros(n, np.bool_)
    cdir = np.zeros(n, np.int64)
    cconf = np.zeros(n)
    ctie = np.zeros(n)
    cbear = np.zeros(n)
    own = np.zeros(n, np.bool_)
    top = np.zeros(n, np.bool_)
    ranks = np.zeros(n, np.int64)
    nbs = np.zeros(k)
    offered = np.zeros(k, np.bool_)
    for pos in range(rows.shape[0]):
        b = rows[pos]
        rc = r_conf_in[pos]
        r_ok = valid_reading(r_dir[pos], rc)
        outlier = sensed_outlier(o_present, o_sensed, pos, r_ok, rc, margin, nbs)
        for j in range(k):
            offered[j] = o_present[j, pos] and o_dir[j, pos] != NONE
        count, s = suspect_faces(nbs, offered, r_ok, rc, margin)
        gated = count == 1
        blocked, renew = False, False
        if gated:
            same = (p_id[b] == o_id[s, pos] and p_dir[b] == o_dir[s, pos] and p_conf[b] == o_conf[s, pos]
                    and p_tie[b] == o_tie[s, pos])
            blocked = not (same and o_seq[s, pos] > p_seq[b])
            renew = not same
        # The candidates.
        held_ok = s_dir[b] != NONE and not (outlier and s_from[b])
        ok[0] = held_ok
        ok[1] = r_ok and not outlier and not (held_ok and s_conf[b] >= rc)
        cdir[0], cconf[0], ctie[0], cbear[0], own[0] = s_dir[b], s_conf[b], s_tie[b], s_bear[b], s_from[b]
        cdir[1], cconf[1], ctie[1], cbear[1], own[1] = r_dir[pos], rc if r_ok else 0.0, 0.0, r_bear[pos], True
        for j in range(k):
            ok[2 + j] = o_present[j, pos] and o_dir[j, pos] != NONE and not (blocked and j == s)
            cdir[2 + j], cconf[2 + j], ctie[2 + j] = o_dir[j, pos], o_conf[j, pos], o_tie[j, pos]
            cbear[2 + j], own[2 + j] = o_bear[j, pos], False
        any_ok = False
        for i in range(n):
            if not ok[i]:
                cconf[i] = -inf
            any_ok = any_ok or ok[i]
        # The best by (confidence, tie); a tie with another direction that involves me:
        # perturb my own tie value (only a perturbed tie can change the best).
        best_of(ok, cconf, ctie, top)
        f = first_of(top)
        differ = False
        for i in range(n):
            differ = differ or (top[i] and cdir[i] != cdir[f])
        mine0 = False
        if differ:
            drawn[pos] = True
            if keyed:
                z = gauss_of(key_of(row_key(seed[pos], stream, ids[pos], rounds[pos]), call, np.uint64(0)), 0.0, tie_noise)
            else:
                z = noise[pos]
            mine0 = top[0]
            for i in range(2):
                if top[i]:
                    ctie[i] = ctie[i] + z
            best_of(ok, cconf, ctie, top)
        # Equal best candidates alike in direction, bearing and whether the value is the
        # module's own reading leave the same value: the first is taken, nothing drawn.
        f = first_of(top)
        b0 = cbear[f]
        alike = True
        for i in range(n):
            if top[i] and (cdir[i] != cdir[f] or own[i] != own[f]
                           or (cbear[i] != b0 and not (cbear[i] != cbear[i] and b0 != b0))):
                alike = False
        many = 0
        for i in range(n):
            if alike and i != f:
                top[i] = False
            if top[i]:
                many += 1
        c = f
        if many > 1:
            # One key per candidate, taken in the order of its neighbour's id (absent faces
            # last, by face): the same pick whichever face a neighbour touches.
            for i in range(n):
                ranks[i] = i
                if i >= 2:
                    ranks[i] = 2
                    ki = o_id[i - 2, pos] if o_present[i - 2, pos] else last
                    for j in range(k):
                        kj = o_id[j, pos] if o_present[j, pos] else last
                        if kj < ki or (kj == ki and j < i - 2):
                            ranks[i] += 1
            row = row_key(seed[pos], stream, ids[pos], rounds[pos]) if keyed else np.uint64(0)
            c = pick_of(top, ranks, keyed, row, call + np.uint64(1), ukeys, pos)
            drawn[pos] = True
        if any_ok:
            v_dir, v_conf, v_tie, v_bear = cdir[c], cconf[c], ctie[c], cbear[c]
        else:
            v_dir, v_conf, v_tie, v_bear = NONE, 0.0, ctie[0] if mine0 else s_tie[b], np.nan
        v_from = any_ok and (c == 1 or (c == 0 and s_from[b]))
        if gated and renew:
            v_pid, v_pseq, v_pdir, v_pconf, v_ptie = o_id[s, pos], o_seq[s, pos], o_dir[s, pos], o_conf[s, pos], o_tie[s, pos]
        elif gated:
            v_pid, v_pseq, v_pdir, v_pconf, v_ptie = p_id[b], p_seq[b], p_dir[b], p_conf[b], p_tie[b]
        else:
            v_pid, v_pseq, v_pdir, v_pconf, v_ptie = -1, 0, 0, 0.0, 0.0
        moved[pos] = (v_dir != s_dir[b] or v_from != s_from[b] or v_pid != p_id[b] or v_pseq != p_seq[b]
                      or v_pdir != p_dir[b] or differs(v_conf, s_conf[b]) or differs(v_tie, s_tie[b])
                      or differs(v_bear, s_bear[b]) or differs(v_pconf, p_conf[b]) or differs(v_ptie, p_tie[b]))
        s_dir[b], s_conf[b], s_tie[b], s_bear[b], s_from[b] = v_dir, v_conf, v_tie, v_bear, v_from
        s_seq[b] = s_seq[b] + 1
        p_id[b], p_seq[b], p_dir[b], p_conf[b], p_tie[b] = v_pid, v_pseq, v_pdir, v_pconf, v_ptie


def differs(x, y) -> bool:
    """Two floats differ (a NaN equals a NaN)."""
    return x != y and not (x != x and y != y)


def direction_settled(state: DirectionState, rows: np.ndarray, moved: np.ndarray, drawn: np.ndarray) -> np.ndarray:
    """Rows ``rows`` of ``state`` whose update (which ``moved`` their state, (B,), as
    :func:`direction_update_rows` returns it) was a fixed point of §IV-B: it changed nothing
    but the update count, drew nothing, and waits for no suspect neighbour (the one input
    whose update count matters). Such a row's next update, from the same reading and the same
    offers (their counts aside), is the same computation again, so it changes nothing either:
    the batch engine can count it without running it."""
    return ~np.asarray(moved, bool) & ~np.asarray(drawn, bool) & (state.pending_id[rows] < 0)


__all__ = ["DEFAULT_OUTLIER_MARGIN", "DirectionParams", "Reading", "BatchState", "DirectionState",
           "NeighbourOffers", "initial_direction_state", "own_outlier", "valid_reading", "sensed_outlier",
           "suspect_faces", "best_of", "first_of", "pick_of", "direction_update", "direction_update_rows",
           "field_dtypes", "in_dtypes", "updated_copy", "state_arrays", "direction_settled"]
