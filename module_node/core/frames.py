"""Module frames: a module may be attached at any quarter turn.

A module's *turn* r ∈ {0, 1, 2, 3} is how many quarter turns clockwise its own north is
from the world's north (r = 1: its north faces east). It names its faces in its own frame
(1 east, 2 west, 3 north, 4 south of :mod:`module_node.core.compass`), and so its
directions, its light bearing (radians counter-clockwise from its own east) and its links.
Nothing in a module knows r: it knows, per face, which face of the neighbour touches it
(the connector tells it on hardware, the bridge from the geometry in the physics), and
from that pair of faces the *relative turn* q = r_neighbour − r_own (mod 4) that carries
any direction or bearing the neighbour sends into its own frame.

Pure functions on ints and integer arrays; the world is used only by the shape and the
physics, which place the modules.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from module_node.core.compass import EAST, NONE, NORTH, SOUTH, WEST, opposite

#: A quarter turn clockwise of face (or direction) k, indexed by k: north → east → south →
#: west → north; 0 (no direction) stays 0.
_CW = np.array([NONE, SOUTH, NORTH, EAST, WEST])
#: TURNED[r, k]: face k after r quarter turns clockwise.
TURNED = np.stack([np.arange(5), _CW, _CW[_CW], _CW[_CW[_CW]]])
#: TURNS[a, b]: the relative turn q of a neighbour whose face b touches one's own face a
#: (−1 where a or b is 0: no face).
TURNS = np.full((5, 5), -1, dtype=np.int64)
for _a in range(1, 5):
    for _q in range(4):
        TURNS[_a, TURNED[(-_q) % 4, opposite(_a)]] = _q


def turn_face(face, turns):
    """Face (or direction) ``face`` turned ``turns`` quarter turns clockwise (arrays
    broadcast; 0, no direction, stays 0). A module of turn r has its own face f on the
    world's face ``turn_face(f, r)``, and the world's face w on its own ``turn_face(w, -r)``."""
    out = TURNED[np.mod(turns, 4), face]
    return int(out) if np.ndim(out) == 0 else out


def relative_turn(own_face, their_face):
    """q = r_neighbour − r_own (mod 4) of a neighbour whose face ``their_face`` touches
    one's own face ``own_face`` (arrays broadcast; −1 where either is 0 or −1: no face).
    Unturned neighbours touch east to west: q = 0."""
    a, b = np.asarray(own_face), np.asarray(their_face)
    ok = (a > 0) & (b > 0)
    out = np.where(ok, TURNS[np.where(ok, a, 0), np.where(ok, b, 0)], -1)
    return int(out) if out.ndim == 0 else out


def direction_from(direction, q):
    """A direction a neighbour of relative turn ``q`` sends (its own frame) in one's own
    frame (arrays broadcast; 0 stays 0; q = −1, no face, leaves it as sent)."""
    d, q = np.asarray(direction), np.asarray(q)
    out = np.where(q > 0, TURNED[np.mod(q, 4), d], d)
    return int(out) if out.ndim == 0 else out


def face_turns(touching) -> np.ndarray:
    """(..., 4): the relative turn of the neighbour on each of a module's faces 1–4, from
    ``touching`` (..., 4), the neighbour's own face on each (−1 where free: −1)."""
    return relative_turn(np.arange(1, 5), np.asarray(touching, np.int64))


def bearing_from(bearing, q):
    """A bearing (radians counter-clockwise from the sender's east) a neighbour of relative
    turn ``q`` sends, in one's own frame, wrapped to [−π, π) (NaN stays NaN); q = 0 (or
    −1, no face) leaves it exactly as sent."""
    b, q = np.asarray(bearing, float), np.asarray(q)
    turned = np.mod(b - q * (math.pi / 2) + math.pi, 2 * math.pi) - math.pi
    out = np.where(q > 0, turned, b)
    return float(out) if out.ndim == 0 else out


def turn_offers(offers, q):
    """A direction rule's offers (a dataclass of (B, K) fields) with each face's direction
    and bearing carried into the module's own frame from its neighbour's, ``q`` (B, K) the
    relative turn of each face's neighbour (−1 or 0: as sent)."""
    q = np.asarray(q)
    if not (q > 0).any():
        return offers
    return dataclasses.replace(offers, direction=direction_from(offers.direction, q),
                               bearing=bearing_from(offers.bearing, q))


def world_faces(turns) -> np.ndarray:
    """(N, 4): the world's face of each module's own faces 1–4 (slot k−1), for modules of
    turns ``turns`` (N,)."""
    r = np.atleast_1d(np.asarray(turns, np.int64))
    return TURNED[np.mod(r, 4)[:, None], np.arange(1, 5)[None, :]]


def own_slots(turns) -> np.ndarray:
    """(N, 4): for each module, the world slot (face − 1) of its own face slot k; so
    ``world_array[i, own_slots(turns)[i]]`` is a per-face row of module i in its own face
    order."""
    return world_faces(turns) - 1


def own_rows(rows, turns) -> np.ndarray:
    """(N, 4) rows by the world's face slots (what lies on or is read at each) in each
    module's own face order, for modules of ``turns`` (N,); the rows themselves when every
    module is unturned."""
    rows = np.asarray(rows)
    r = np.atleast_1d(np.asarray(turns, np.int64))
    if not r.any():
        return rows
    return np.take_along_axis(rows, own_slots(r), axis=1)


def faces_told(world_neighbours, turns) -> tuple[np.ndarray, np.ndarray]:
    """What each module learns of its faces, from the world's neighbour table (N, 4; −1
    free) and every module's turn (N,): (the neighbour on each of its own faces, and the
    neighbour's own face that touches it, 1–4), each (N, 4) with −1 where free."""
    nb = own_rows(np.asarray(world_neighbours, np.int64), turns)
    r = np.atleast_1d(np.asarray(turns, np.int64)) % 4
    met = opposite(world_faces(r))  # the world's face of the neighbour that each own face meets
    theirs = np.where(nb >= 0, r[np.maximum(nb, 0)], 0)
    return nb, np.where(nb >= 0, TURNED[(-theirs) % 4, met], -1).astype(np.int64)


def world_actuators(turns) -> np.ndarray:
    """(N, 8): the world's actuator (its index in :data:`~module_node.core.gait.ACTUATORS`)
    that each of a module's own eight actuators is, for modules of ``turns`` (N,): its own
    (link i, end next to j) is the world's (i, j) turned."""
    from module_node.core.gait import ACTUATORS

    index = {a: k for k, a in enumerate(ACTUATORS)}
    table = np.array([[index[(turn_face(i, r), turn_face(j, r))] for i, j in ACTUATORS] for r in range(4)])
    return table[np.atleast_1d(np.asarray(turns, np.int64)) % 4]


# ---- a frame the robot agrees on (the heading gait's two phase fields) --------------------
#: What a module's state message carries of its frame: the smallest module id it has heard
#: of (the *lead*, whose own frame is the robot's) and its own turn from the lead's frame
#: (quarter turns clockwise of its own north from the lead's).
FRAME_FIELDS = ("frame_lead", "frame")
_NO_LEAD = np.iinfo(np.int64).max


def fresh_frame(ids) -> np.ndarray:
    """(B, 2) the frame of modules ``ids`` before they hear anyone: each its own lead, at
    turn 0 from itself."""
    ids = np.atleast_1d(np.asarray(ids, np.int64))
    return np.stack([ids, np.zeros_like(ids)], axis=1)


def frame_update(frame, nb_lead, nb_turn, q, present) -> np.ndarray:
    """One round of the frame flood: a module takes the smallest lead it hears of, if
    smaller than its own, with that neighbour's turn carried across the face (its turn less
    the relative turn ``q``). ``frame`` (B, 2); the others (B, 4). The lead is the smallest
    id that ever reached the module, dead or alive: the frame is a labelling, which no
    module's death makes wrong, so the robot's fields never change frame but when two
    robots latch."""
    frame = np.asarray(frame, np.int64)
    q = np.maximum(np.asarray(q, np.int64), 0)
    cand = np.where(np.asarray(present, bool) & (np.asarray(nb_lead) >= 0), nb_lead, _NO_LEAD).astype(np.int64)
    j = np.argmin(cand, axis=1)
    rows = np.arange(frame.shape[0])
    best = cand[rows, j]
    take = best < frame[:, 0]
    out = frame.copy()
    out[take, 0] = best[take]
    out[take, 1] = (np.asarray(nb_turn, np.int64)[rows, j] - q[rows, j])[take] % 4
    return out


def frames_agree(frame, nb_turn, q, present) -> np.ndarray:
    """(B, 4): the faces whose neighbour's fields are in this module's frame (its turn,
    carried across, is this module's), so that a phase field's offsets hold across them.
    Any lead: modules that are not turned against each other agree before they hear a
    common lead, as an unturned robot's do from the start."""
    q = np.maximum(np.asarray(q, np.int64), 0)
    turn = np.asarray(frame, np.int64)[:, 1:2]
    return np.asarray(present, bool) & ((np.asarray(nb_turn, np.int64) - q) % 4 == turn)


def swapped(fields, swap) -> np.ndarray:
    """(B, 2) fields with the two columns exchanged in the rows where ``swap`` (B,): the
    robot's x and y seen from a frame an odd number of quarter turns round."""
    fields = np.asarray(fields, float)
    swap = np.asarray(swap, bool)[:, None]
    return np.where(swap, fields[:, ::-1], fields)


__all__ = ["TURNED", "TURNS", "turn_face", "relative_turn", "direction_from", "face_turns", "bearing_from",
           "turn_offers", "world_faces", "own_slots", "own_rows", "faces_told", "world_actuators",
           "FRAME_FIELDS", "fresh_frame", "frame_update", "frames_agree", "swapped"]
