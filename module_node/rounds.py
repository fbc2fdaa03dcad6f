"""What a module does in one round, for a batch of modules: the rules that the module
protocol (a batch of one) and the batch engine (a batch of thousands) both run.

A round takes what the module holds of each face's neighbour — their latest state
messages, as (B, 4) arrays by field — and its own reading, and gives the new direction
state and phase: one direction update (§IV-B, or the adaptive rule), then one phase update
(Alg. 1 or the accelerated rule) toward the offsets of the direction it now walks. Every
random value comes from :class:`~module_node.core.draws.Draws` keyed by the module and the
round, so it is the same number however many modules update at once, and in what order.

What stays with each driver is only *when* a round happens and *which* messages it holds:
the protocol's neighbour table and timers, or the batch engine's arrays and schedules. The
rules for those are stated here as well, once: a module in an async round needs every
present neighbour heard once (:func:`async_ready`); a lag is measured in the module's own
update intervals from when a value arrived (:func:`arrival_lags`, :func:`next_interval`).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from module_node.core import ESTIMATE_FIELDS, DiameterEstimate, Reading, desired_offsets, estimate_update, field_step, quarter_lock
from module_node.core.compass import EAST, NORTH
from module_node.core.draws import STREAM_PHASE, STREAM_ROUND, STREAM_SENSOR, STREAM_START, Draws
from module_node.core.rules import DirectionRule
from module_node.core.frames import (
    FRAME_FIELDS, frame_update, frames_agree, swapped, turn_face, turn_offers,
)
from module_node.faults import apply_sensor_fault, fault_bearing

#: How a module picks its phase: Alg. 1 from a random start; all φ = 0 and never updated;
#: a fixed random φ, never updated (the paper's comparisons, Fig. 7A/8A).
PHASE_SCHEMES = ("coordinated", "synchronized", "random")
#: How a module walks: ``paper`` — one phase, whose offsets follow the direction walked
#: (Eqs. 4–5), so a turn starts the phases over; ``heading`` — two phase fields with fixed
#: offsets, φx driving the north and south links (the east/west gait: π across east/west
#: neighbours, 0 across north/south ones) and φy the east and west links (the north/south
#: gait, the other way round), both coordinated every round, so the robot walks toward any
#: heading and turns at no cost (:func:`module_node.core.gait.heading_setpoints`).
GAITS = ("paper", "heading")
#: The heading gait's fields: the travel whose offsets each wants, and the state message
#: fields of its phase and its last step (the accelerated rule's).
FIELD_DIRECTIONS = (EAST, NORTH)
PHASE_KEYS = ("phase", "phase_y")
STEP_KEYS = ("step", "step_y")

def phase_fields(phase_rule: str, gait: str = "paper") -> tuple[str, ...]:
    """The phase fields a state message carries under ``phase_rule`` and ``gait``."""
    if gait not in GAITS:
        raise ValueError(f"gait must be one of {GAITS}, got {gait!r}")
    n = 1 if gait == "paper" else len(FIELD_DIRECTIONS)
    out = PHASE_KEYS[:n] + (STEP_KEYS[:n] if phase_rule == "accelerated" else ())
    out += ESTIMATE_FIELDS if phase_rule == "accelerated" else ()
    return out + (FRAME_FIELDS if n > 1 else ())  # the heading gait's fields are the robot's frame's


def field_count(gait: str) -> int:
    """How many phase fields a module of ``gait`` keeps."""
    return 1 if gait == "paper" else len(FIELD_DIRECTIONS)


def field_offsets(gait: str, field: int, walking, frame=0) -> np.ndarray:
    """The desired offsets (B, 4) of phase field ``field`` for modules walking ``walking``
    (B,), on each module's own faces: the paper's gait, those of the direction walked; the
    heading gait, the field's own travel in the robot's frame, seen from modules turned
    ``frame`` (B,) quarter turns from it (:mod:`module_node.core.frames`; 0: the robot's)."""
    walking = np.atleast_1d(np.asarray(walking, np.int64))
    if gait == "paper":
        return desired_offsets(walking)
    travel = turn_face(np.full(walking.shape, FIELD_DIRECTIONS[field]), -np.broadcast_to(frame, walking.shape))
    return desired_offsets(travel)


def world_field_offsets(gait: str, field: int, walking, robot_turn=0) -> np.ndarray:
    """:func:`field_offsets` on the world's faces, as an observer (the judge, the record's
    measures) sees them: ``walking`` in the world's frame, and under the heading gait each
    module's robot frame turned ``robot_turn`` (B,) quarter turns from the world's (its own
    turn less its turn from the robot's frame)."""
    return field_offsets(gait, field, walking, -np.asarray(robot_turn, np.int64) % 4)
#: Seeds are whole numbers 0 ≤ seed < SEED_LIMIT: a signed 64-bit int, which msgpack's and
#: JSON's readers, numpy and typer all hold (2^64 would not fit a signed int64).
SEED_LIMIT = 2**63
#: A restarted module starts from a seed this far on per restart, so it draws a new phase
#: (and new tie keys): it is a new module process on the same id.
RESTART_SEED_STEP = 7919
#: The mean time between a module's own updates (async lags) follows each new gap by this
#: share: interval ← (1 − s)·interval + s·gap.
INTERVAL_SMOOTHING = 0.25


def restart_seed(seed, restarts):
    """The seed of a module restarted ``restarts`` times in a run of seed ``seed`` (arrays
    broadcast)."""
    s = np.asarray(seed).astype(np.uint64) + np.uint64(RESTART_SEED_STEP) * np.asarray(restarts).astype(np.uint64)
    out = (s % np.uint64(SEED_LIMIT)).astype(np.int64)
    return int(out) if out.ndim == 0 else out


def initial_phase(seed: int, ids, scheme: str, given: float | None = None, fields: int = 1) -> np.ndarray:
    """Each module's phase before any round, (B,) for one field and (B, fields) for more:
    ``given``, 0 (synchronized), or a uniform draw in [0, 2π) of its own (a second field's
    draw beside the first's, which stays what it is with one field)."""
    ids = np.atleast_1d(np.asarray(ids, np.int64))
    shape = ids.shape if fields == 1 else (ids.shape[0], fields)
    if given is not None:
        return np.full(shape, float(given))
    if scheme == "synchronized":
        return np.zeros(shape)
    return Draws(seed, STREAM_PHASE, ids, 0).uniform(0.0, 2.0 * math.pi, size=shape)


def initial_state(rule: DirectionRule, reading: Reading, ids, params, seed: int):
    """The direction rule's state before any round, from each module's reading."""
    return rule.initial(reading, np.atleast_1d(ids), params, Draws(seed, STREAM_START, ids, 0))


def faulty_reading(direction: int, confidence: float, fault, seed: int, module: int,
                   round_: int, bearing: float = math.nan) -> tuple[int, float, float]:
    """What a module's sensor with ``fault`` reports in round ``round_`` (0: the start):
    direction, confidence and the light's bearing."""
    if fault is None:
        return direction, confidence, bearing
    d, c = apply_sensor_fault(direction, confidence, fault, Draws(seed, STREAM_SENSOR, [module], [round_]))
    return d, c, fault_bearing(bearing, fault)


def round_update(rule: DirectionRule, params, phase_rule: str, alpha, coordinated, state,
                 reading: Reading, offers, held: dict, phase, phase_prev,
                 estimate: DiameterEstimate | None, ids, rounds, seed: int, lag=None, still: bool = False,
                 walking=None, settled: list | None = None, turns=None, frame=None, rows=None):
    """One round of modules ``ids`` (B,), computing their round ``rounds`` (B,).

    ``offers``: the direction rule's offers of each face's neighbour (its dataclass, (B, 4)
    fields, ``present`` marking the faces heard); ``held``: the phase fields of
    :func:`phase_fields` as (B, 4) arrays; ``phase``, ``phase_prev``: (B,) under the paper's
    gait, (B, 2) — φx, φy — under the heading gait; ``coordinated`` (B,) bool or a bool:
    whether the phase is updated at all (the scheme). ``lag`` (B, 4), the accelerated rule's.
    ``still``: the caller knows the direction update leaves every value a neighbour reads
    as it is (the paper's rule where every module of the robot reads one direction at one
    confidence: all hold it, no tie, no outlier), so only its update count moves (``state``
    may then be None: the caller counts, and gives the direction each module walks as
    ``walking``), and ``offers`` need hold only ``present``.
    ``settled``: a list to which the rows whose direction update was a fixed point
    (``rule.settled``; None for a rule without) are appended.
    ``turns`` (B, 4): the relative turn of each face's neighbour
    (:func:`module_node.core.frames.relative_turn`; −1 or 0: none, as None is for all),
    by which the directions and bearings it offers are carried into the module's own frame.
    ``frame`` (B, 2), the heading gait's (:func:`module_node.core.frames.fresh_frame`; None
    under the paper's gait): the robot's frame as each module holds it, flooded each round
    (``held`` then has its neighbours' :data:`~module_node.core.frames.FRAME_FIELDS`); the
    two fields are the robot's x and y, exchanged where a module's turn from the robot's
    frame changes by an odd number of quarter turns, and a field is coordinated only across
    faces whose neighbour holds the same frame.
    ``rows`` (B,): the batch engine's form, where ``state`` holds every module and the
    direction update writes rows ``rows`` of it in place (``rule.update_rows``); the state
    returned is then ``state`` itself.
    Returns (state, phase, phase_prev, estimate, frame), the inputs untouched (but ``state``
    with ``rows``).
    """
    if still:
        state = None if state is None else dataclasses.replace(state, seq=state.seq + 1)
    else:
        draws = Draws(seed, STREAM_ROUND, ids, rounds)
        if turns is not None:
            offers = turn_offers(offers, turns)
        if rows is None:
            state = rule.update(state, reading, offers, params, draws)
            if settled is not None:
                raise ValueError("settled: only with rows (the batch engine's form)")
        else:
            moved = rule.update_rows(state, rows, reading, offers, params, draws)
            if settled is not None:
                settled.append(None if rule.settled is None else rule.settled(state, rows, moved, draws.drawn))
    coordinated = np.broadcast_to(np.asarray(coordinated, bool), np.shape(phase)[:1])
    if not coordinated.any():
        return state, phase, phase_prev, estimate, frame
    present = offers.present
    if np.ndim(phase) == 1:  # the paper's gait: offsets of the direction walked
        if walking is None:
            walking = getattr(state, rule.walks) if rows is None else getattr(state, rule.walks)[rows]
        offsets = [desired_offsets(walking)]
        phi, prev = np.asarray(phase, float)[:, None], np.asarray(phase_prev, float)[:, None]
    else:  # the heading gait: each field's own in the robot's frame, whichever way it walks
        phi, prev = np.asarray(phase, float), np.asarray(phase_prev, float)
        k = np.zeros(phi.shape[0], np.int64)
        if frame is not None:
            q = np.zeros(present.shape, np.int64) if turns is None else np.asarray(turns, np.int64)
            old, frame = frame, frame_update(frame, held["frame_lead"], held["frame"], q, present)
            swap = (frame[:, 1] - np.asarray(old)[:, 1]) % 2 == 1  # the robot's x is now my other axis
            phi, prev = swapped(phi, swap), swapped(prev, swap)
            phase, phase_prev = phi, prev
            present = frames_agree(frame, held["frame"], q, present)
            k = frame[:, 1]
        offsets = [field_offsets("heading", f, k, k) for f in range(len(FIELD_DIRECTIONS))]
    est = estimate
    if phase_rule == "accelerated":  # one estimate a round, whatever the fields
        est = estimate_update(estimate, np.atleast_1d(ids), offers.present, *[held.get(f) for f in ESTIMATE_FIELDS])
    new = np.stack([field_step(phase_rule, phi[:, f], held[PHASE_KEYS[f]], offsets[f], present, alpha,
                               phi_prev=prev[:, f], diameter=None if est is None else est.diameter,
                               neighbour_step=held.get(STEP_KEYS[f]), lag=lag)
                    for f in range(phi.shape[1])], axis=1).reshape(np.shape(phase))
    if np.ndim(phase) == 2:
        new = quarter_lock(new)  # φy a quarter cycle after φx: the diagonal gait's best (gait.py)
    if coordinated.all():
        return state, new, np.array(phase, float), est, frame
    wide = coordinated.reshape((-1,) + (1,) * (np.ndim(phase) - 1))
    new = np.where(wide, new, phase)
    prev = np.where(wide, phase, phase_prev)
    if est is not None and estimate is not None:
        est = _where(coordinated, est, estimate)
    return state, new, prev, est, frame


def _where(mask, a: DiameterEstimate, b: DiameterEstimate) -> DiameterEstimate:
    out = b.take(slice(None))
    out.put(np.flatnonzero(mask), a.take(np.flatnonzero(mask)))
    return out


def async_ready(present, heard) -> np.ndarray:
    """An async round is due only once every present neighbour has been heard once: a module
    that judged its own reading before knowing its neighbours' could not tell that it is an
    outlier (§IV-B rule 1). ``present``, ``heard`` (B, 4) bool; returns (B,)."""
    return ~(np.asarray(present) & ~np.asarray(heard)).any(axis=-1)


def next_interval(interval, gap):
    """A module's mean time between its own rounds after one more ``gap`` (NaN: none yet)."""
    interval = np.asarray(interval, float)
    return np.where(np.isnan(interval), gap, (1.0 - INTERVAL_SMOOTHING) * interval + INTERVAL_SMOOTHING * gap)


def arrival_lags(updated_at, arrived_at, interval):
    """Async: by how many of its own mean update intervals each held value (arrived at
    ``arrived_at`` (B, 4)) is older than the module's phase (set at ``updated_at`` (B,));
    0 until an interval is known."""
    interval = np.asarray(interval, float)[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        lag = (np.asarray(updated_at, float)[..., None] - arrived_at) / interval
    return np.where(np.isfinite(lag) & (interval > 0), lag, 0.0)


__all__ = ["SEED_LIMIT", "RESTART_SEED_STEP", "restart_seed", "PHASE_SCHEMES", "GAITS",
           "FIELD_DIRECTIONS", "PHASE_KEYS", "STEP_KEYS", "phase_fields", "field_count", "field_offsets", "world_field_offsets",
           "INTERVAL_SMOOTHING", "initial_phase", "initial_state",
           "faulty_reading", "round_update", "async_ready", "next_interval", "arrival_lags"]
