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
(+1 when rule 2 makes a neighbour of a stuck sensor wait), like the paper's rule.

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

from module_node.core.compass import NONE
from module_node.core.draws import pick
from module_node.core.direction import (
    GRID_EPS, BatchState, DirectionParams, Reading, best_candidates, own_outlier, suspect_reference,
)

#: K: updates without news before a held copy expires (see the module docstring).
DEFAULT_STALE_LIMIT = 12
#: Count-to-infinity cap: above the diameter of any robot we build (≤ 150 modules).
DEFAULT_MAX_AGE = 255
#: H: updates a new direction must last before ``heading`` follows it.
DEFAULT_HOLD = 2
#: R: slots of the ring of dropped sources.
DEFAULT_RECORDS = 4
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
    """Per-module state, arrays of shape (B,) except the records (B, R).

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
    def empty(batch: int, slots: int = 4) -> "AdaptiveOffers":
        def i(fill=0):
            return np.full((batch, slots), fill, np.int64)

        def f(fill=0.0):
            return np.full((batch, slots), fill)

        return AdaptiveOffers(np.zeros((batch, slots), bool), i(-1), i(), f(), f(), i(-1), i(), i(),
                              i(), i(-1), i(-1), f(np.nan), i(), f(np.nan))


def initial_adaptive_state(reading: Reading, ids, params: AdaptiveParams, rng: np.random.Generator,
                           records: int = DEFAULT_RECORDS, slots: int = 4) -> AdaptiveState:
    """State before any update: the module's own reading as its value (stamp 0), or none.

    ``ids`` (B,): the modules' own ids. The rng draws each module's tie key (B normal values
    of standard deviation ``params.tie_noise``). ``records``: R, slots of the ring;
    ``slots``: neighbour slots of the offers (faces).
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
        rec_src=np.full((b, records), -1, np.int64), rec_stamp=np.full((b, records), -1, np.int64),
        rec_next=z.copy(), gone_src=none.copy(), gone_stamp=none.copy(),
        heard_id=np.full((b, slots), -1, np.int64), heard_seq=np.full((b, slots), -1, np.int64), silent=z.copy(),
        pending_id=none.copy(),
        pending_seq=z.copy(), pending_src=none.copy(), pending_direction=z.copy(),
        pending_confidence=np.zeros(b), pending_tie=np.zeros(b), heading=d0.copy(), run=np.ones(b, np.int64),
        bearing=np.where(ok, reading.bearing, np.nan))


def _stamp_of(src, keys_src, keys_stamp, valid):
    """For each ``src`` (B, n): the largest ``keys_stamp`` (B, m) whose ``keys_src`` matches
    where ``valid`` (B, m), −1 if none; and whether any matched."""
    hit = valid[:, None, :] & (src[:, :, None] == keys_src[:, None, :])
    return np.where(hit, keys_stamp[:, None, :], -1).max(axis=2, initial=-1), hit.any(axis=2)


def adaptive_update(state: AdaptiveState, reading: Reading, offers: AdaptiveOffers,
                    params: AdaptiveParams, rng: np.random.Generator) -> AdaptiveState:
    """One update of every module in the batch; returns the new state.

    ``rng`` picks among candidates equal in every respect: keyed
    :class:`~module_node.core.draws.Draws` draw only for rows that have such a tie; a
    Generator is drawn from the same amount on every call (B·(slots + 2) uniform values),
    so a run is reproducible from its seed whatever the data.
    """
    b, k = offers.present.shape
    stale_limit, max_age, margin = params.stale_limit, params.max_age, params.outlier_margin
    rows = np.arange(b)
    me = state.id

    r_ok = reading.valid()
    r_conf = np.where(r_ok, reading.confidence, np.nan)
    present = offers.present
    nb_sensed = np.where(present & np.isfinite(offers.sensed), offers.sensed, np.nan)

    # Rule 1 with memory: suspect while the confidence that made it suspect persists.
    outlier = own_outlier(r_conf, nb_sensed, margin)
    with np.errstate(invalid="ignore"):
        still = state.suspect & r_ok & (r_conf == state.suspect_conf)
    suspect = outlier | still
    suspect_conf = np.where(outlier, r_conf, np.where(suspect, state.suspect_conf, np.nan))

    # Reading hysteresis (settle): offer a new reading at once if it moved by ≥ band, else
    # once it has lasted ``dwell`` updates; so a reading hovering on a grid boundary, or a
    # brightest face that spins while the light is under the module, is not re-offered at
    # every update. A suspect's offered reading follows the raw one, so that the stuck
    # value is not what it offers when it is trusted again.
    rep_ok = np.isfinite(state.rep_confidence)
    with np.errstate(invalid="ignore"):
        moved = r_ok & rep_ok & ((reading.direction != state.rep_direction) | (r_conf != state.rep_confidence))
        steady = (reading.direction == state.last_direction) & (r_conf == state.last_confidence)
        big = np.abs(r_conf - state.rep_confidence) >= params.band - GRID_EPS
        # A rise to ``prompt`` or above (where the robot rests) is offered at once.
        top = (r_conf >= (np.inf if params.prompt is None else params.prompt) - GRID_EPS) & (
            state.rep_confidence < r_conf - GRID_EPS)
    dwelt = np.where(moved, np.where(steady, state.dwelt + 1, 1), 0)
    take = r_ok & (~rep_ok | ~moved | big | top | (dwelt >= params.dwell) | suspect)
    rep_dir = np.where(take, reading.direction, np.where(r_ok, state.rep_direction, NONE)).astype(np.int64)
    rep_conf = np.where(take, r_conf, np.where(r_ok, state.rep_confidence, np.nan))
    dwelt = np.where(take, 0, dwelt)

    # Echoes of my own readings are never candidates; one I have not reached means I
    # restarted, so count on from above it.
    echo = present & (offers.src == me[:, None])
    seq = np.maximum(state.seq + 1, np.where(echo, offers.stamp, -1).max(axis=1, initial=-1) + 1)

    # Rule 2 (paper): exactly one neighbour reading far above mine (or, with no reading of
    # my own, far above every other neighbour's) is suspect; its offer must persist.
    offered = present & (offers.direction != NONE) & (offers.src >= 0) & ~echo
    ref = suspect_reference(r_ok, r_conf, nb_sensed)
    with np.errstate(invalid="ignore"):
        sus_nb = offered & np.isfinite(nb_sensed) & np.isfinite(ref) & (nb_sensed > ref + margin)
    gated = sus_nb.sum(axis=1) == 1
    s = np.argmax(sus_nb, axis=1)
    s_id, s_seq, s_src = offers.id[rows, s], offers.seq[rows, s], offers.src[rows, s]
    s_dir, s_conf, s_tie = offers.direction[rows, s], offers.confidence[rows, s], offers.tie[rows, s]
    same = ((state.pending_id == s_id) & (state.pending_src == s_src) & (state.pending_direction == s_dir)
            & (state.pending_confidence == s_conf) & (state.pending_tie == s_tie))
    persisted = same & (s_seq > state.pending_seq)
    blocked = gated & ~persisted
    renew = gated & ~same
    # The wait survives a lost message: it ends only when the waited-for neighbour is heard
    # and is no longer the one suspect (the paper's core, which forgets it whenever the
    # suspect is not heard, starves modules behind it under loss).
    keep = gated | ~(present & (offers.id == state.pending_id[:, None])).any(axis=1)
    fresh = gated & renew
    listened = present & ~(blocked[:, None] & (np.arange(k)[None, :] == s[:, None]))
    usable = offered & listened

    # What I know of each source: the stamp I hold, the one I recorded, tombstones heard.
    tomb_ok = listened & (offers.gone_src >= 0) & (offers.gone_src != me[:, None])
    held_has = (state.src >= 0) & (state.direction != NONE)
    rec_stamp, recorded = _stamp_of(offers.src, state.rec_src, state.rec_stamp, state.rec_src >= 0)
    tomb_stamp, tombed = _stamp_of(offers.src, offers.gone_src, offers.gone_stamp, tomb_ok)
    as_held = held_has[:, None] & (offers.src == state.src[:, None])
    known = np.maximum(np.where(as_held, state.stamp[:, None], -1), np.maximum(rec_stamp, tomb_stamp))
    is_known = as_held | recorded | tombed
    news = offers.stamp > known
    # News resets q only from a fresh copy (q_n < ⌈K/2⌉): a stamp new to me but long stale
    # where it comes from (I gave the source up before it reached me) must not start anew.
    off_q = np.where(is_known, np.where(news & (offers.stale < params.fresh_limit), 0, offers.stale + 1),
                     np.where(offers.stale == 0, 0, offers.stale + 1))
    off_age = offers.age + 1
    # A source I know is a candidate only with news of it — an old copy of a value I hold,
    # gave up or let expire must not come back — or as a copy of the very stamp I hold (a
    # neighbour that saw it arrive later vouches for it across a lost message).
    same_copy = (as_held & (offers.stamp == state.stamp[:, None])
                 & (offers.stamp > np.maximum(rec_stamp, tomb_stamp)))
    off_ok = (usable & (~is_known | news | same_copy) & (offers.stale < stale_limit)
              & (off_q < stale_limit) & (off_age <= max_age))

    # The held copy ages by one for each update that brings evidence and no news: a message
    # I had not seen yet from a neighbour that is not downstream of me for this source (one
    # holding an older stamp of it says nothing). A lost message, or a neighbour that has
    # not updated since, is no evidence, so loss does not make live values expire; a module
    # that hears nobody at all for K updates is cut off and lets its copy go.
    new_msg = present & ((offers.id != state.heard_id) | (offers.seq != state.heard_seq))
    downstream = as_held & (offers.stamp < state.stamp[:, None])
    evidence = (new_msg & ~downstream).any(axis=1)
    silent = np.where(present.any(axis=1), 0, state.silent + 1)
    h_q, h_age = state.stale + evidence, state.age + 1
    held_tomb, _ = _stamp_of(state.src[:, None], offers.gone_src, offers.gone_stamp, tomb_ok)
    held_tomb = held_tomb[:, 0]
    expired = (h_q >= stale_limit) | (silent >= stale_limit) | (h_age > max_age)
    # My own value is my reading alone: a held copy of me is never kept.
    held_ok = held_has & (state.src != me) & ~expired & (state.stamp > held_tomb)
    own_ok = r_ok & ~suspect

    # Candidates: 0 = held value, 1 = own reading, 2.. = neighbours' offers.
    c_ok = np.concatenate([held_ok[:, None], own_ok[:, None], off_ok], axis=1)
    c_src = np.concatenate([state.src[:, None], me[:, None], offers.src], axis=1)
    c_stamp = np.concatenate([state.stamp[:, None], seq[:, None], offers.stamp], axis=1)
    c_q = np.concatenate([h_q[:, None], np.zeros((b, 1), np.int64), off_q], axis=1)
    c_age = np.concatenate([h_age[:, None], np.zeros((b, 1), np.int64), off_age], axis=1)
    c_dir = np.concatenate([state.direction[:, None], rep_dir[:, None], offers.direction], axis=1)
    c_conf = np.concatenate([state.confidence[:, None], np.nan_to_num(rep_conf)[:, None], offers.confidence],
                            axis=1)
    c_tie = np.concatenate([state.tie[:, None], state.key[:, None], offers.tie], axis=1)
    # The own reading's bearing is the latest: it is stamped anew every update.
    c_bear = np.concatenate([state.bearing[:, None], reading.bearing[:, None], offers.bearing], axis=1)

    # Newest news of each source only: order its copies by (stamp ↓, q ↑, age ↑, slot ↑).
    n = c_ok.shape[1]
    si, sj = c_stamp[:, :, None], c_stamp[:, None, :]
    qi, qj = c_q[:, :, None], c_q[:, None, :]
    ai, aj = c_age[:, :, None], c_age[:, None, :]
    earlier = (np.arange(n)[None, :] < np.arange(n)[:, None])[None]
    fresher = (sj > si) | ((sj == si) & ((qj < qi) | ((qj == qi) & ((aj < ai) | ((aj == ai) & earlier)))))
    beaten = ((c_src[:, :, None] == c_src[:, None, :]) & c_ok[:, None, :] & fresher).any(axis=2)
    c_ok = c_ok & ~beaten

    top = best_candidates(c_ok, np.where(c_ok, c_conf, -np.inf), c_tie)
    c = pick(rng, top)
    any_ok = c_ok.any(axis=1)
    new_src = np.where(any_ok, c_src[rows, c], -1)
    new_dir = np.where(any_ok, c_dir[rows, c], NONE).astype(np.int64)

    # The source I stop holding: record it (the newest stamp seen) and, unless it merely
    # expired, tombstone it.
    prev = state.src
    lost = held_has & (new_src != prev)
    seen = usable & (offers.src == prev[:, None])
    prev_stamp = np.maximum.reduce([state.stamp, held_tomb,
                                    np.where(seen, offers.stamp, -1).max(axis=1, initial=-1)])
    other = lost & (prev != me)
    rec_src, rec_stamp_new, rec_next = state.rec_src.copy(), state.rec_stamp.copy(), state.rec_next.copy()
    r = rec_src.shape[1]
    if r:
        hit = (rec_src >= 0) & (rec_src == prev[:, None])
        again = hit.any(axis=1)
        slot = np.where(again, np.argmax(hit, axis=1), rec_next)
        w = np.flatnonzero(other)
        rec_src[w, slot[w]] = prev[w]
        rec_stamp_new[w, slot[w]] = np.maximum(prev_stamp[w], np.where(again[w], rec_stamp_new[w, slot[w]], -1))
        rec_next = np.where(other & ~again, (rec_next + 1) % r, rec_next)
    tomb = lost & ((prev == me) | ~expired)
    gone_src = np.where(tomb, prev, state.gone_src)
    gone_stamp = np.where(tomb, np.where(prev == me, state.stamp, prev_stamp), state.gone_stamp)

    run = np.where(new_dir == state.direction, state.run + 1, 1)
    heading = np.where(run >= params.hold, new_dir, state.heading)

    def chosen(a, fill):
        return np.where(any_ok, a[rows, c], fill)

    return AdaptiveState(
        id=me.copy(), direction=new_dir, confidence=chosen(c_conf, 0.0), tie=chosen(c_tie, 0.0),
        src=new_src, stamp=chosen(c_stamp, 0), stale=chosen(c_q, 0), age=chosen(c_age, 0), seq=seq,
        key=state.key.copy(), suspect=suspect, suspect_conf=suspect_conf, rep_direction=rep_dir,
        rep_confidence=rep_conf, last_direction=np.where(r_ok, reading.direction, NONE).astype(np.int64),
        last_confidence=r_conf, dwelt=dwelt, rec_src=rec_src,
        rec_stamp=rec_stamp_new, rec_next=rec_next, gone_src=gone_src, gone_stamp=gone_stamp,
        heard_id=np.where(present, offers.id, state.heard_id),
        heard_seq=np.where(present, offers.seq, state.heard_seq), silent=silent,
        pending_id=np.where(fresh, s_id, np.where(keep, state.pending_id, -1)),
        pending_seq=np.where(fresh, s_seq, np.where(keep, state.pending_seq, 0)),
        pending_src=np.where(fresh, s_src, np.where(keep, state.pending_src, -1)),
        pending_direction=np.where(fresh, s_dir, np.where(keep, state.pending_direction, 0)),
        pending_confidence=np.where(fresh, s_conf, np.where(keep, state.pending_confidence, 0.0)),
        pending_tie=np.where(fresh, s_tie, np.where(keep, state.pending_tie, 0.0)),
        heading=heading, run=run, bearing=chosen(c_bear, np.nan),
    )


__all__ = ["DEFAULT_STALE_LIMIT", "DEFAULT_MAX_AGE", "DEFAULT_HOLD", "DEFAULT_RECORDS",
           "AdaptiveParams", "AdaptiveState", "AdaptiveOffers", "initial_adaptive_state",
           "adaptive_update"]
