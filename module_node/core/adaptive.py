"""Direction consensus for a changing world ("adaptive"), one update of a batch of modules.

The paper's rule (:mod:`module_node.core.direction`) keeps the highest value ever seen, so
it is right only while the field stands still: a stuck sensor that was an outlier at the
start wins once honest readings near a light come close to it, and a light that is passed,
moved or dimmed is never let go. This rule gives the paper's answer in a static field and
forgets what nobody senses any more, from local information only: a module's own reading
and its face-neighbours' latest state messages.

Values carry their source (DSDV-style freshness)
------------------------------------------------
A held value is (direction, confidence, tie) with ``src``, ``stamp``, ``stale`` q, ``age``:

* ``src`` is the module whose sensor read it and ``stamp`` that module's update count when
  it did. Only ``src`` makes its stamps, so stamps of one source compare and nothing is
  compared across modules (no clocks, no agreed round numbers). A module offers its own
  trusted reading every update, stamped with its count, and ignores offers of itself
  (echoes): it is the authority on its own reading. A module hearing a stamp of its own
  that it has not reached (it restarted) counts on from above it.
* Newer news of a source replaces older news of it, even when lower (a dimming light
  lowers its value everywhere); older copies of a source are never candidates.
* q counts the updates since the stamp this module holds last advanced — only updates
  that bring *evidence*: a message not seen before from a neighbour that is not downstream
  for this source (one holding an older stamp of it says nothing). A lost message, or a
  neighbour that has not updated since, is no evidence, so message loss and async order
  do not age a live value; a module that hears nobody for K updates is cut off and lets
  its copy go.

      q ← 0           news (a stamp newer than any this module knows for that source) from
                      a neighbour whose own q_n < ⌈K/2⌉, or the module's own reading;
      q ← q + e       the held copy kept without news (e = 1 with evidence, else 0);
      q ← q_n + 1     any other copy taken from a neighbour (of the very stamp held, of a
                      source not known yet — then 0 if q_n = 0 —, or stale news).

  A copy with q ≥ K (``stale_limit``) expires. While a source keeps sensing its value its
  stamp advances at every module about once an update whatever the distance, so K does not
  depend on the robot's size; it only has to outlast the longest run of evidence without
  news, which comes from neighbours that themselves missed news. Measured over 6·10⁶
  module-updates of 150-module robots, async with 30 % of messages lost: P(q ≥ k) ≈ 0.16,
  8·10⁻³, 3·10⁻⁴, 1.5·10⁻⁵, < 2·10⁻⁷ for k = 2, 4, 6, 8, 10 (four- to fivefold less per
  unit), so K = 12 leaves a spurious expiry about once in 10⁷–10⁸ module-updates.
* Records: a module that stops holding a source remembers (src, newest stamp seen) in a ring
  of R slots; copies of that source up to that stamp are ignored, so echoes of a dropped
  value cannot bring it back.
* Tombstones (DSDV's broken-route advertisement): a module that gives a source up because
  something was better (not because it expired) says so in every message — ``gone_src``,
  ``gone_stamp`` — until it gives up another. A neighbour holding that source at an equal
  or older stamp gives it up too and passes the tombstone on, so a value beaten by newer
  news is let go one hop a round instead of waiting K.
* ``age`` counts hops plus updates held since the source sensed the value; a copy older than
  ``max_age`` is dropped whatever else happens: RIP's count-to-infinity cap (there 16),
  which must exceed the robot's diameter. It bounds forgetting when all else fails.

Forgetting. Let source S stop offering a value at update t₀ (its reading changed, it fell
behind another value, turned suspect or left). While records hold (each module drops at most
R other sources within the window), a copy with q = 0 after t₀ is a walk of news steps from
S that visits no module twice, so news dies out within ε rounds, ε ≤ the eccentricity of S
among the modules that hold it (≤ N − 1). After that, once the last stamp has spread, every
holder's neighbours hold the same stamp or another source, so every fresh message is
evidence, and every copy's q is someone's previous q plus one: in sync the smallest grows by
one a round, and

      T_forget ≤ ε + K + 1 rounds (sync)  ≤  max_age + 1 (always).

Async the K part stretches by the updates that bring no fresh message at all (few: any
neighbour that updated since counts), and under loss by the lost ones. With a tombstone
behind it (S's value beaten by newer news) T_forget ≈ ε.

Static field. Every trusted reading is re-offered with a fresh stamp every update, so
nothing expires, and every module ends on the best (confidence, tie) of the trusted
readings: the paper's answer. A front of new values is news everywhere (q = 0), so there is
no per-hop delay: sync agreement of ``direction`` takes at most the winner's eccentricity
(+1 for each stuck sensor the winning value passes through, whose next neighbour waits on it
by rule 2), like the paper's rule.

Ties. ``tie`` is the *source's* persistent key, N(0, ``tie_noise``²), drawn once, so equal
confidences (common on the 0.05 grid, and everywhere under a far light) are decided the
same way at every update and cannot dither; each tied source is equally likely to win. A
tie expires with the value that carries it. (The paper perturbs on a tie and keeps the
perturbation; a key drawn once is the same order with no extra state.)

Outliers (§IV-B), judged on *sensed* readings like the paper's rule:

* rule 1 with memory: a module whose reading is more than ``outlier_margin`` above every
  heard neighbour's becomes *suspect*, and stays so while its confidence is exactly the one
  that made it suspect (a stuck sensor does not change while the robot moves), so honest
  readings that come close later cannot bring it back. A suspect module offers no value of
  its own and tombstones the one it held. It is trusted again once its confidence changes
  and is not an outlier. (Confidence only: a stuck sensor's direction may follow the real
  brightest face.)
* rule 2 as the paper's: exactly one neighbour reading far above mine — that neighbour's
  offer is adopted once the same value (source, direction, confidence, tie; not the stamp,
  which each update renews) persisted across one of its updates.

Settling (no dithering near a light): three filters, none of which acts in a static field.

* Face hysteresis, in perception (the protocol's, :func:`module_node.sensing.perceive`
  with ``keep``): a module keeps its last brightest face while another face only equals it
  on the grid. With the light off a module's diagonal, or right over it, two faces read
  alike and swap raw order at every small move; without it the robot turned at each swap
  (east, north, east, … by the light) and came closer only slowly.
* Reading hysteresis: a module offers a changed reading at once only if its confidence
  moved by at least ``band`` (two grid steps), otherwise once the new reading has lasted
  ``dwell`` updates, so a reading on a grid boundary that flips with every small move is
  not re-offered at every update. The offered reading stays within ``band`` of the sensed
  one; rules 1 and 2 judge the sensed one. A reading that rises to ``prompt`` or above is
  offered at once (another face at that reading waits). A module of the heading gait walks
  its centre toward the light, so on a diagonal its nearest face comes within 0.4 module of
  it (reads 1.0, where the robot rests) only for a few rounds as it passes, fewer than
  ``dwell``; its protocol sets ``prompt`` to ``arrive_at``. Walking in a kinematic model (no physics),
  heading changes at the light dropped from ~14 to ~2 per 100 rounds at 0.02 module/round
  and to ~3 at 0.005.
* Hold: ``heading``, the direction to walk, follows ``direction`` once that has lasted H
  (``hold``) consecutive updates, so one-update flickers (a late echo, a copy expiring
  under loss) never reach the gait; ``heading`` agrees H − 1 updates after ``direction``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from module_node.core.compass import FACES, NONE
from module_node.core.compiled import run
from module_node.core.draws import Draws, row_key
from module_node.core.direction import (
    GRID_EPS, BatchState, DirectionParams, Reading, best_of, faces_of, field_dtypes, first_of, pick_of, rule_draws,
    sensed_outlier, state_arrays, suspect_faces, updated_copy, valid_reading,
)

#: K: updates without news before a held copy expires (see the module docstring).
DEFAULT_STALE_LIMIT = 12
#: Count-to-infinity cap: above the diameter of any robot we build (≤ 150 modules).
DEFAULT_MAX_AGE = 255
#: H: updates a new direction must last before ``heading`` follows it.
DEFAULT_HOLD = 2
#: R: slots of the ring of dropped sources. A constant, as the faces are: the compiled rule's
#: loops over both have a known length, which the compiler unrolls.
RECORDS = 4
#: Reading hysteresis: a change of at least this much is offered at once (2 grid steps of
#: :data:`module_node.sensing.STEP`; 0 turns hysteresis off) …
DEFAULT_BAND = 0.1
#: … a smaller one once it has lasted this many updates.
DEFAULT_DWELL = 16


@dataclass(frozen=True)
class AdaptiveParams(DirectionParams):
    """The paper's ``outlier_margin`` and ``tie_noise``, plus (see the module docstring)
    ``stale_limit`` K, ``max_age``, ``hold`` H and the reading hysteresis ``band`` (in
    confidence; 0: off), ``dwell`` (updates) and ``prompt`` (a reading that rises to at least
    this is offered at once; None: none is, unless the module protocol of the heading gait
    sets it to its ``arrive_at``)."""

    stale_limit: int = DEFAULT_STALE_LIMIT
    max_age: int = DEFAULT_MAX_AGE
    hold: int = DEFAULT_HOLD
    band: float = DEFAULT_BAND
    dwell: int = DEFAULT_DWELL
    prompt: float | None = None

    def __post_init__(self):
        super().__post_init__()
        for name in ("stale_limit", "max_age", "hold", "dwell"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer ≥ 1, got {v!r}")
        if not (np.isfinite(self.band) and self.band >= 0):
            raise ValueError(f"band must be a number ≥ 0, got {self.band!r}")
        if self.prompt is not None and not (isinstance(self.prompt, (int, float)) and 0 < self.prompt <= 1):
            raise ValueError(f"prompt must be in (0, 1] or None, got {self.prompt!r}")

    @property
    def fresh_limit(self) -> int:
        """q below which a neighbour's copy is fresh enough to be news: ⌈K/2⌉."""
        return (self.stale_limit + 1) // 2


@dataclass(frozen=True)
class AdaptiveState(BatchState):
    """Per-module state, arrays of shape (B,) except the records (B, R) and ``heard_*`` (B, K).

    Held value: ``direction``, ``confidence``, ``tie``, ``src`` (−1: none), ``stamp``,
    ``stale``, ``age``. ``seq``: own updates so far (the stamp of the own reading).
    ``key``: own tie key. ``suspect``, ``suspect_conf``: rule 1 memory. ``rep_*``: the
    reading offered (NaN confidence: none), ``last_*`` the previous raw reading, ``dwelt``
    updates a small change has lasted (reading hysteresis). ``rec_src``,
    ``rec_stamp``: dropped sources (−1: empty), ``rec_next`` the slot to overwrite.
    ``gone_src``, ``gone_stamp``: the tombstone sent. ``heard_id``, ``heard_seq`` (B, K):
    who was last heard on each face and at which count; ``silent``: updates with nothing
    heard. ``pending_*``: rule 2.
    ``heading``: the direction to walk; ``run``: updates ``direction`` has lasted.
    ``bearing``: the light's bearing as the held value's source read it (NaN: none told).
    """

    id: np.ndarray
    direction: np.ndarray
    confidence: np.ndarray
    tie: np.ndarray
    src: np.ndarray
    stamp: np.ndarray
    stale: np.ndarray
    age: np.ndarray
    seq: np.ndarray
    key: np.ndarray
    suspect: np.ndarray
    suspect_conf: np.ndarray
    rep_direction: np.ndarray
    rep_confidence: np.ndarray
    last_direction: np.ndarray
    last_confidence: np.ndarray
    dwelt: np.ndarray
    rec_src: np.ndarray
    rec_stamp: np.ndarray
    rec_next: np.ndarray
    gone_src: np.ndarray
    gone_stamp: np.ndarray
    heard_id: np.ndarray
    heard_seq: np.ndarray
    silent: np.ndarray
    pending_id: np.ndarray
    pending_seq: np.ndarray
    pending_src: np.ndarray
    pending_direction: np.ndarray
    pending_confidence: np.ndarray
    pending_tie: np.ndarray
    heading: np.ndarray
    run: np.ndarray
    bearing: np.ndarray


@dataclass(frozen=True)
class AdaptiveOffers:
    """What a module holds of each neighbour's latest state message, shape (B, K).

    ``present`` is False for an empty face, a neighbour not heard from, or a lost message.
    Then the neighbour's held value (``direction`` … ``age``), its tombstone (``gone_src``,
    ``gone_stamp``), its own ``sensed`` reading (NaN if none), its update count ``seq``, and
    the ``bearing`` that goes with its value.
    """

    present: np.ndarray
    id: np.ndarray
    direction: np.ndarray
    confidence: np.ndarray
    tie: np.ndarray
    src: np.ndarray
    stamp: np.ndarray
    stale: np.ndarray
    age: np.ndarray
    gone_src: np.ndarray
    gone_stamp: np.ndarray
    sensed: np.ndarray
    seq: np.ndarray
    bearing: np.ndarray

    @staticmethod
    def empty(batch: int) -> "AdaptiveOffers":
        def i(fill=0):
            return np.full((batch, FACES), fill, np.int64)

        def f(fill=0.0):
            return np.full((batch, FACES), fill)

        return AdaptiveOffers(np.zeros((batch, FACES), bool), i(-1), i(), f(), f(), i(-1), i(), i(),
                              i(), i(-1), i(-1), f(np.nan), i(), f(np.nan))


def initial_adaptive_state(reading: Reading, ids, params: AdaptiveParams, rng: np.random.Generator) -> AdaptiveState:
    """State before any update: the module's own reading as its value (stamp 0), or none.

    ``ids`` (B,): the modules' own ids. The rng draws each module's tie key (B normal values
    of standard deviation ``params.tie_noise``). The ring has :data:`RECORDS` slots, the
    table of who was heard one per face (:data:`~module_node.core.compass.FACES`).
    """
    ok = reading.valid()
    b = ok.shape[0]
    ids = np.broadcast_to(np.asarray(ids, np.int64), (b,)).copy()
    key = rng.normal(0.0, params.tie_noise, size=b)
    z = np.zeros(b, np.int64)
    none = np.full(b, -1, np.int64)
    d0 = np.where(ok, reading.direction, NONE).astype(np.int64)
    return AdaptiveState(
        id=ids, direction=d0, confidence=np.where(ok, reading.confidence, 0.0),
        tie=np.where(ok, key, 0.0), src=np.where(ok, ids, -1), stamp=z.copy(), stale=z.copy(),
        age=z.copy(), seq=z.copy(), key=key, suspect=np.zeros(b, bool), suspect_conf=np.full(b, np.nan),
        rep_direction=d0.copy(), rep_confidence=np.where(ok, reading.confidence, np.nan),
        last_direction=d0.copy(), last_confidence=np.where(ok, reading.confidence, np.nan), dwelt=z.copy(),
        rec_src=np.full((b, RECORDS), -1, np.int64), rec_stamp=np.full((b, RECORDS), -1, np.int64),
        rec_next=z.copy(), gone_src=none.copy(), gone_stamp=none.copy(),
        heard_id=np.full((b, FACES), -1, np.int64), heard_seq=np.full((b, FACES), -1, np.int64), silent=z.copy(),
        pending_id=none.copy(),
        pending_seq=z.copy(), pending_src=none.copy(), pending_direction=z.copy(),
        pending_confidence=np.zeros(b), pending_tie=np.zeros(b), heading=d0.copy(), run=np.ones(b, np.int64),
        bearing=np.where(ok, reading.bearing, np.nan))


#: Each state field's dtype, as the initial state has it (what the rule is compiled for).
_DTYPES = field_dtypes(initial_adaptive_state(Reading.of([1], [0.5]), [0], AdaptiveParams(), np.random.default_rng(0)))


_RECORDS_AT = list(_DTYPES).index("rec_src")


def adaptive_update(state: AdaptiveState, reading: Reading, offers: AdaptiveOffers,
                    params: AdaptiveParams, rng: np.random.Generator) -> AdaptiveState:
    """One update of every module in the batch; returns the new state (``state`` is left as
    it is): :func:`adaptive_update_rows` on a copy."""
    return updated_copy(_adaptive_update, _DTYPES, state, reading, offers, params, rng)


def adaptive_update_rows(state: AdaptiveState, rows: np.ndarray, reading: Reading, offers: AdaptiveOffers,
                         params: AdaptiveParams, rng: np.random.Generator) -> None:
    """One update of modules ``rows`` of ``state``, in place (as
    :func:`~module_node.core.direction.direction_update_rows`); ``reading``, ``offers`` and
    the draws are the rows', in their order.

    ``rng`` picks among candidates equal in every respect: keyed
    :class:`~module_node.core.draws.Draws` draw only for rows that have such a tie; a
    Generator is drawn from the same amount on every call (B·(slots + 2) uniform values),
    so a run is reproducible from its seed whatever the data. The rule itself is
    :func:`_adaptive_rows`, one module at a time (:mod:`module_node.core.compiled`).
    """
    return _adaptive_update(state_arrays(state, _DTYPES), rows, reading, offers, params, rng)


def _adaptive_update(arrays, rows, reading, offers, params, rng) -> None:
    """:func:`adaptive_update_rows` on the state's field ``arrays``, in order, each contiguous
    in its dtype (as :func:`~module_node.core.direction.state_arrays` gives them)."""
    b, k = offers.present.shape
    if k != FACES or arrays[_RECORDS_AT].shape[1:] != (RECORDS,):
        raise ValueError(f"the adaptive rule reads {FACES} faces and keeps {RECORDS} records, "
                         f"got offers of {k} faces and records {arrays[_RECORDS_AT].shape[1:]}")
    draws, _, ukeys = rule_draws(rng, b, k + 2)  # the pick among equals
    drawn = np.zeros(b, bool)
    run(_adaptive_rows, b, np.ascontiguousarray(rows, np.int64), *arrays,
        np.asarray(reading.direction, np.int64), np.asarray(reading.confidence, float),
        np.asarray(reading.bearing, float), *faces_of(offers, AdaptiveOffers),
        int(params.stale_limit), int(params.max_age), float(params.outlier_margin), int(params.fresh_limit),
        int(params.hold), float(params.band), int(params.dwell),
        np.inf if params.prompt is None else float(params.prompt),
        *draws, ukeys, drawn)
    if isinstance(rng, Draws):
        rng.drawn |= drawn
    return None  # which rows moved: only a rule that settles says


def _adaptive_rows(
        rows, s_id, s_dir, s_conf, s_tie, s_src, s_stamp, s_stale, s_age, s_seq, s_key, s_suspect, s_suspect_conf,
        s_rep_dir, s_rep_conf, s_last_dir, s_last_conf, s_dwelt, s_rec_src, s_rec_stamp, s_rec_next,
        s_gone_src, s_gone_stamp, s_heard_id, s_heard_seq, s_silent, p_id, p_seq, p_src, p_dir, p_conf,
        p_tie, s_heading, s_run, s_bear,
        r_dir, r_conf_in, r_bear,
        o_present, o_id, o_dir, o_conf, o_tie, o_src, o_stamp, o_stale, o_age, o_gone_src, o_gone_stamp,
        o_sensed, o_seq, o_bear,
        stale_limit, max_age, margin, fresh_limit, hold, band, dwell, prompt,
        keyed, seed, stream, ids, rounds, call, ukeys, drawn):
    """The rule of the module docstring for the module at position ``pos`` of the batch:
    row b = ``rows[pos]`` of its state (``s_*``, ``p_*`` its pending offer; updated in
    place, each field after the last read of it), and, at ``pos``, its reading (``r_*``),
    its neighbours' offers (``o_*``, (K, B): face by face) and whether it drew (``drawn``,
    out). Draws as :func:`module_node.core.direction._paper_rows`' (one call: the pick
    among candidates equal in every respect, by face)."""
    k = FACES
    n = k + 2
    r = RECORDS
    nbs = np.zeros(k)
    offered = np.zeros(k, np.bool_)
    usable = np.zeros(k, np.bool_)
    listened = np.zeros(k, np.bool_)
    tomb_ok = np.zeros(k, np.bool_)
    c_ok = np.zeros(n, np.bool_)
    newest = np.zeros(n, np.int64)
    top = np.zeros(n, np.bool_)
    c_src = np.zeros(n, np.int64)
    c_stamp = np.zeros(n, np.int64)
    c_q = np.zeros(n, np.int64)
    c_age = np.zeros(n, np.int64)
    c_dir = np.zeros(n, np.int64)
    c_conf = np.zeros(n)
    c_tie = np.zeros(n)
    c_bear = np.zeros(n)
    c_cmp = np.zeros(n)
    by_slot = np.arange(n)
    for pos in range(rows.shape[0]):
        b = rows[pos]
        me = s_id[b]
        rc = r_conf_in[pos]
        r_ok = valid_reading(r_dir[pos], rc)
        if not r_ok:
            rc = np.nan
        # Rule 1 with memory: suspect while the confidence that made it suspect persists.
        outlier = sensed_outlier(o_present, o_sensed, pos, r_ok, rc, margin, nbs)
        suspect = outlier or (s_suspect[b] and r_ok and rc == s_suspect_conf[b])
        s_suspect[b] = suspect
        s_suspect_conf[b] = rc if outlier else (s_suspect_conf[b] if suspect else np.nan)
        # Reading hysteresis.
        rep_conf0 = s_rep_conf[b]
        rep_ok = rep_conf0 == rep_conf0 and abs(rep_conf0) != np.inf
        moved = r_ok and rep_ok and (r_dir[pos] != s_rep_dir[b] or rc != rep_conf0)
        steady = r_dir[pos] == s_last_dir[b] and rc == s_last_conf[b]
        big = abs(rc - rep_conf0) >= band - GRID_EPS
        rise = rc >= prompt - GRID_EPS and rep_conf0 < rc - GRID_EPS
        dwelt = (s_dwelt[b] + 1 if steady else 1) if moved else 0
        take = r_ok and (not rep_ok or not moved or big or rise or dwelt >= dwell or suspect)
        rep_dir = r_dir[pos] if take else (s_rep_dir[b] if r_ok else NONE)
        rep_conf = rc if take else (rep_conf0 if r_ok else np.nan)
        s_rep_dir[b], s_rep_conf[b], s_dwelt[b] = rep_dir, rep_conf, 0 if take else dwelt
        s_last_dir[b], s_last_conf[b] = r_dir[pos] if r_ok else NONE, rc
        # Echoes of my own readings are never candidates; one I have not reached means I
        # restarted, so count on from above it.
        echo_top = -1
        for j in range(k):
            if o_present[j, pos] and o_src[j, pos] == me:
                echo_top = max(echo_top, o_stamp[j, pos])
        seq = max(s_seq[b] + 1, echo_top + 1)
        # Rule 2 (paper): one neighbour reading far above mine; its offer must persist.
        for j in range(k):
            offered[j] = (o_present[j, pos] and o_dir[j, pos] != NONE and o_src[j, pos] >= 0
                          and o_src[j, pos] != me)
        count, s = suspect_faces(nbs, offered, r_ok, rc, margin)
        gated = count == 1
        blocked, fresh = False, False
        if gated:
            same = (p_id[b] == o_id[s, pos] and p_src[b] == o_src[s, pos] and p_dir[b] == o_dir[s, pos]
                    and p_conf[b] == o_conf[s, pos] and p_tie[b] == o_tie[s, pos])
            blocked = not (same and o_seq[s, pos] > p_seq[b])
            fresh = not same
        # The wait survives a lost message: it ends only when the waited-for neighbour is
        # heard and is no longer the one suspect.
        keep = gated
        if not gated:
            keep = True
            for j in range(k):
                if o_present[j, pos] and o_id[j, pos] == p_id[b]:
                    keep = False
        for j in range(k):
            listened[j] = o_present[j, pos] and not (blocked and j == s)
            usable[j] = offered[j] and listened[j]
            tomb_ok[j] = listened[j] and o_gone_src[j, pos] >= 0 and o_gone_src[j, pos] != me
        # What I know of each source: the stamp I hold, the one I recorded, tombstones heard.
        held_has = s_src[b] >= 0 and s_dir[b] != NONE
        held_tomb = -1
        for i in range(k):
            if tomb_ok[i] and o_gone_src[i, pos] == s_src[b]:
                held_tomb = max(held_tomb, o_gone_stamp[i, pos])
        for j in range(k):
            src = o_src[j, pos]
            rec_stamp, recorded = -1, False
            for q in range(r):
                if s_rec_src[b, q] >= 0 and s_rec_src[b, q] == src:
                    rec_stamp, recorded = max(rec_stamp, s_rec_stamp[b, q]), True
            tomb_stamp, tombed = -1, False
            for i in range(k):
                if tomb_ok[i] and o_gone_src[i, pos] == src:
                    tomb_stamp, tombed = max(tomb_stamp, o_gone_stamp[i, pos]), True
            as_held = held_has and src == s_src[b]
            known = max(s_stamp[b] if as_held else -1, max(rec_stamp, tomb_stamp))
            is_known = as_held or recorded or tombed
            news = o_stamp[j, pos] > known
            # News resets q only from a fresh copy (q_n < ⌈K/2⌉).
            if is_known:
                q_off = 0 if (news and o_stale[j, pos] < fresh_limit) else o_stale[j, pos] + 1
            else:
                q_off = 0 if o_stale[j, pos] == 0 else o_stale[j, pos] + 1
            same_copy = (as_held and o_stamp[j, pos] == s_stamp[b]
                         and o_stamp[j, pos] > max(rec_stamp, tomb_stamp))
            c_ok[2 + j] = (usable[j] and (not is_known or news or same_copy) and o_stale[j, pos] < stale_limit
                           and q_off < stale_limit and o_age[j, pos] + 1 <= max_age)
            c_src[2 + j], c_stamp[2 + j], c_q[2 + j], c_age[2 + j] = src, o_stamp[j, pos], q_off, o_age[j, pos] + 1
            c_dir[2 + j], c_conf[2 + j], c_tie[2 + j], c_bear[2 + j] = o_dir[j, pos], o_conf[j, pos], o_tie[j, pos], o_bear[j, pos]
        # The held copy ages by one for each update that brings evidence and no news.
        evidence, heard = False, False
        for j in range(k):
            if o_present[j, pos]:
                heard = True
                new_msg = o_id[j, pos] != s_heard_id[b, j] or o_seq[j, pos] != s_heard_seq[b, j]
                downstream = held_has and o_src[j, pos] == s_src[b] and o_stamp[j, pos] < s_stamp[b]
                evidence = evidence or (new_msg and not downstream)
                s_heard_id[b, j], s_heard_seq[b, j] = o_id[j, pos], o_seq[j, pos]
        silent = 0 if heard else s_silent[b] + 1
        s_silent[b] = silent
        h_q, h_age = s_stale[b] + (1 if evidence else 0), s_age[b] + 1
        expired = h_q >= stale_limit or silent >= stale_limit or h_age > max_age
        # Candidates: 0 = held value, 1 = own reading, 2.. = neighbours' offers.
        c_ok[0] = held_has and s_src[b] != me and not expired and s_stamp[b] > held_tomb
        c_ok[1] = r_ok and not suspect
        c_src[0], c_stamp[0], c_q[0], c_age[0] = s_src[b], s_stamp[b], h_q, h_age
        c_dir[0], c_conf[0], c_tie[0], c_bear[0] = s_dir[b], s_conf[b], s_tie[b], s_bear[b]
        c_src[1], c_stamp[1], c_q[1], c_age[1] = me, seq, 0, 0
        c_dir[1], c_conf[1], c_tie[1], c_bear[1] = rep_dir, rep_conf if rep_conf == rep_conf else 0.0, s_key[b], r_bear[pos]
        # Newest news of each source only: order its copies by (stamp ↓, q ↑, age ↑, slot ↑).
        # (a strict order, so each source's newest copy is one candidate, found in one pass)
        sources = 0
        for i in range(n):
            if c_ok[i]:
                at = -1
                for u in range(sources):
                    if at < 0 and c_src[newest[u]] == c_src[i]:
                        at = u
                if at < 0:
                    newest[sources] = i
                    sources += 1
                else:
                    j = newest[at]  # j < i: i is newer only if strictly so before the slot
                    if c_stamp[i] > c_stamp[j] or (c_stamp[i] == c_stamp[j] and (
                            c_q[i] < c_q[j] or (c_q[i] == c_q[j] and c_age[i] < c_age[j]))):
                        newest[at] = i
            c_ok[i] = False
        for u in range(sources):
            c_ok[newest[u]] = True
        any_ok = sources > 0
        for i in range(n):
            c_cmp[i] = c_conf[i] if c_ok[i] else -np.inf
        best_of(c_ok, c_cmp, c_tie, top)
        c = first_of(top)
        many = 0
        for i in range(n):
            if top[i]:
                many += 1
        if many > 1:
            row = row_key(seed[pos], stream, ids[pos], rounds[pos]) if keyed else np.uint64(0)
            c = pick_of(top, by_slot, keyed, row, call, ukeys, pos)
            drawn[pos] = True
        new_src = c_src[c] if any_ok else -1
        new_dir = c_dir[c] if any_ok else NONE
        # The source I stop holding: record it (the newest stamp seen) and, unless it merely
        # expired, tombstone it.
        prev = s_src[b]
        lost = held_has and new_src != prev
        prev_stamp = max(s_stamp[b], held_tomb)
        for j in range(k):
            if usable[j] and o_src[j, pos] == prev:
                prev_stamp = max(prev_stamp, o_stamp[j, pos])
        if r and lost and prev != me:
            slot = -1
            for q in range(r):
                if slot < 0 and s_rec_src[b, q] >= 0 and s_rec_src[b, q] == prev:
                    slot = q
            again = slot >= 0
            if not again:
                slot = s_rec_next[b]
                s_rec_next[b] = (s_rec_next[b] + 1) % r
            s_rec_src[b, slot] = prev
            s_rec_stamp[b, slot] = max(prev_stamp, s_rec_stamp[b, slot] if again else -1)
        tomb = lost and (prev == me or not expired)
        s_gone_src[b] = prev if tomb else s_gone_src[b]
        s_gone_stamp[b] = (s_stamp[b] if prev == me else prev_stamp) if tomb else s_gone_stamp[b]
        run_ = s_run[b] + 1 if new_dir == s_dir[b] else 1
        s_run[b] = run_
        s_heading[b] = new_dir if run_ >= hold else s_heading[b]
        s_dir[b], s_src[b], s_seq[b] = new_dir, new_src, seq
        if any_ok:
            s_conf[b], s_tie[b], s_stamp[b] = c_conf[c], c_tie[c], c_stamp[c]
            s_stale[b], s_age[b], s_bear[b] = c_q[c], c_age[c], c_bear[c]
        else:
            s_conf[b], s_tie[b], s_stamp[b], s_stale[b], s_age[b], s_bear[b] = 0.0, 0.0, 0, 0, 0, np.nan
        if fresh:
            p_id[b], p_seq[b], p_src[b] = o_id[s, pos], o_seq[s, pos], o_src[s, pos]
            p_dir[b], p_conf[b], p_tie[b] = o_dir[s, pos], o_conf[s, pos], o_tie[s, pos]
        elif not keep:
            p_id[b], p_seq[b], p_src[b], p_dir[b], p_conf[b], p_tie[b] = -1, 0, -1, 0, 0.0, 0.0


__all__ = ["DEFAULT_STALE_LIMIT", "DEFAULT_MAX_AGE", "DEFAULT_HOLD", "RECORDS",
           "AdaptiveParams", "AdaptiveState", "AdaptiveOffers", "initial_adaptive_state",
           "adaptive_update", "adaptive_update_rows"]
