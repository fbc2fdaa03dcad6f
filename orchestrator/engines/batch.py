"""The batch engine: many robots, every module through the module's own round rules.

Robots are stacked into one disjoint graph (a :class:`Fleet`) and run by :class:`Rounds`,
which is :func:`module_node.rounds.round_update` — the very function a module protocol
calls for its round — over arrays, with the protocol's message model: each module holds
the last state message that reached it from each face, a round sends one, a lost message
leaves the older one held. 5000 trials cost a few hundred vectorised calls. Modes follow
DESIGN §3:

* ``sync`` — every module's round r+1 from its neighbours' round-r messages;
* ``async`` — an iteration is one round of every module, in a fresh random order per
  robot, each seeing the latest values (Fig. 10's sweep). Modules that are not neighbours
  do not see each other, so a sweep runs as a few groups of modules (:func:`levels`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np

from module_node.core import (
    ESTIMATE_FIELDS, PHASE_RULES, DiameterEstimate, DirectionParams, Reading, default_alpha,
    module_errors,
)
from module_node.core.compiled import run
from module_node.core.draws import lost
from module_node.core.frames import FRAME_FIELDS, bearing_from, face_turns, fresh_frame, own_rows, turn_face
from module_node.protocol import MODES, STREAM_SCHEDULE
from module_node.core.phase import TARGET_RATIO
from module_node.core.rules import RULES, DirectionRule
from module_node.rounds import (
    GAITS, PHASE_KEYS, PHASE_SCHEMES, arrival_lags, async_ready, faulty_reading, field_count, field_offsets,
    initial_phase, phase_fields,
    initial_state, next_interval, restart_seed, round_update,
)
from module_node.sensing import bearing, face_readings, grid_faces, perceive
from module_node.shapes import Shape
from orchestrator.summary import FaultRecord, Snapshot, Summary, finite_or_none, module_records

PAPER = RULES["paper"]
Progress = Callable[[int], None]


@dataclass(frozen=True)
class Fleet:
    """Robots as one graph: module m of robot t is global index ``starts[t] + m``."""

    neighbours: np.ndarray  # (M, 4) global ids on each module's own faces, −1 for a free face
    robot: np.ndarray  # (M,) robot index of each module
    starts: np.ndarray  # (T,)
    sizes: np.ndarray  # (T,)
    #: (M,) each module's turn (quarter turns clockwise of its own north from the world's),
    #: and (M, 4) the relative turn of each own face's neighbour (−1 free); None: every
    #: module unturned. Only the shape and the measures know the turns; a module's rounds
    #: see the relative ones, as a module learns them from its faces.
    turn: np.ndarray | None = None
    turns: np.ndarray | None = None

    @staticmethod
    def of(shapes: Sequence[Shape]) -> "Fleet":
        sizes = np.array([s.n for s in shapes], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        turned = any(s.turns for s in shapes)
        nb = np.concatenate([np.where(g >= 0, g + o, -1)
                             for g, o in zip((s.own_neighbours if turned else s.neighbours for s in shapes), starts)])
        robot = np.repeat(np.arange(len(shapes)), sizes)
        if not turned:
            return Fleet(nb, robot, starts, sizes)
        turn = np.concatenate([s.turn for s in shapes]).astype(np.int64)
        turns = np.concatenate([face_turns(s.neighbour_faces) for s in shapes])
        return Fleet(nb, robot, starts, sizes, turn, turns)

    def own_reading(self, reading: Reading) -> Reading:
        """A reading of every module in the world's frame (direction, bearing) in each
        module's own frame, as its sensors read it."""
        if self.turn is None:
            return reading
        own_b = bearing_from(reading.bearing, (-self.turn) % 4)  # as a neighbour of the world's frame sends it
        return Reading(turn_face(reading.direction, -self.turn), reading.confidence, own_b)

    def world_direction(self, direction: np.ndarray) -> np.ndarray:
        """Each module's ``direction`` (M,), in its own frame, in the world's."""
        return direction if self.turn is None else turn_face(direction, self.turn)

    @property
    def modules(self) -> int:
        return len(self.robot)

    @property
    def robots(self) -> int:
        return len(self.sizes)

    def per_robot_sum(self, x: np.ndarray) -> np.ndarray:
        return np.add.reduceat(x, self.starts, axis=-1)

    def positions(self, rng: np.random.Generator, modules: np.ndarray | None = None) -> np.ndarray:
        """A fresh random update order per robot: each module's position (M,) in its robot's.
        ``modules`` (whole robots): only theirs are ordered (the others' are −1); the draw
        is the same."""
        keys = rng.random(self.modules)
        pos = np.full(self.modules, -1, np.int64)
        run(_sweep_positions, self.modules, keys, self.starts, self.sizes, _mask(self.modules, modules), pos)
        return pos


def back_slots(neighbours: np.ndarray) -> np.ndarray:
    """(M, 4): for module p's face s with neighbour q, the face of q that touches p (−1 for
    a free face). A message p publishes lands in that slot of q's table."""
    nb = np.ascontiguousarray(neighbours, np.int64)
    out = np.full(nb.shape, -1, np.int64)
    run(_back_slots, nb.shape[0], nb, out)
    return out


def _back_slots(nb, out):
    for p in range(nb.shape[0]):
        for s in range(nb.shape[1]):
            q = nb[p, s]
            if q >= 0:
                for t in range(nb.shape[1]):
                    if nb[q, t] == p:
                        out[p, s] = t
                        break


def agreement(fleet: Fleet, direction: np.ndarray) -> np.ndarray:
    """Per robot: every module holds the same direction (and not "none"), in the world (a
    turned module names it in its own frame)."""
    direction = fleet.world_direction(direction)
    lo = np.minimum.reduceat(direction, fleet.starts)
    hi = np.maximum.reduceat(direction, fleet.starts)
    return (lo == hi) & (lo != 0)


def levels(fleet: Fleet, pos: np.ndarray, modules: np.ndarray | None = None) -> list[np.ndarray]:
    """An async sweep (module at ``pos`` in its robot's order, each seeing the latest values)
    as groups that update together: a module's group is one more than that of its
    latest-updating earlier neighbour, so no two neighbours share a group and every earlier
    neighbour's new value is already out. The sweep's result does not depend on this
    grouping, since every draw is keyed by module and round. ``modules``: only these (whole
    robots), in groups of global indices."""
    live = _mask(fleet.modules, modules)
    lvl = np.full(fleet.modules, -1, np.int64)
    run(_sweep_levels, fleet.modules, fleet.starts, fleet.sizes, fleet.neighbours, pos, live, lvl)
    order = np.empty(int(live.sum()), np.int64)
    counts = np.zeros(int(lvl.max(initial=0)) + 1, np.int64)
    run(_by_level, fleet.modules, lvl, order, counts)
    return np.split(order, np.cumsum(counts)[:-1])


def _mask(m: int, modules: np.ndarray | None) -> np.ndarray:
    if modules is None:
        return np.ones(m, bool)
    out = np.zeros(m, bool)
    out[modules] = True
    return out


def _sweep_positions(keys, starts, sizes, live, pos):
    """Each live module's position in its robot's sweep: the rank of its key among its
    robot's live modules' (equal keys by index)."""
    for t in range(starts.shape[0]):
        idx = np.empty(sizes[t], np.int64)
        c = 0
        for m in range(starts[t], starts[t] + sizes[t]):
            if live[m]:
                idx[c] = m
                c += 1
        sub = np.empty(c)
        for i in range(c):
            sub[i] = keys[idx[i]]
        order = np.argsort(sub, kind="mergesort")
        for p in range(c):
            pos[idx[order[p]]] = p


def _sweep_levels(starts, sizes, nb, pos, live, lvl):
    """Each live module's group (:func:`levels`), robot by robot in sweep order: one more
    than its latest-updating earlier live neighbour's, 0 with none."""
    for t in range(starts.shape[0]):
        at = np.full(sizes[t], -1, np.int64)
        for m in range(starts[t], starts[t] + sizes[t]):
            if live[m]:
                at[pos[m]] = m
        for p in range(sizes[t]):
            m = at[p]
            if m < 0:
                continue
            g = 0
            for f in range(nb.shape[1]):
                q = nb[m, f]
                if q >= 0 and live[q] and pos[q] < p and lvl[q] + 1 > g:
                    g = lvl[q] + 1
            lvl[m] = g


def _by_level(lvl, order, counts):
    """The modules with a group (``lvl`` ≥ 0) into ``order``, group by group, each by index;
    ``counts`` their number per group."""
    for m in range(lvl.shape[0]):
        if lvl[m] >= 0:
            counts[lvl[m]] += 1
    start = np.zeros(counts.shape[0], np.int64)
    for g in range(1, counts.shape[0]):
        start[g] = start[g - 1] + counts[g - 1]
    for m in range(lvl.shape[0]):
        if lvl[m] >= 0:
            order[start[lvl[m]]] = m
            start[lvl[m]] += 1


def _gather(rows, nb_t, alive, ids, pub_i, pub_f, use, who, sender, held_i, held_f):
    """What modules ``rows`` hold of each face without loss: the last message of each live
    neighbour (``pub_*``, (fields, M + 1)), the empty one (column M) from a free face or a
    dead neighbour; ``use`` (4, B) which faces were heard, ``who`` their ids (−1: none),
    ``sender`` the column read, ``held_*`` (fields, 4, B)."""
    m = pub_i.shape[1] - 1
    for s in range(nb_t.shape[0]):  # field by field, face by face: each a pass along memory
        for pos in range(rows.shape[0]):
            q = nb_t[s, rows[pos]]
            ok = q >= 0 and alive[q]
            use[s, pos] = ok
            who[s, pos] = ids[q] if ok else -1
            sender[s, pos] = q if ok else m
    for f in range(pub_i.shape[0]):
        for s in range(nb_t.shape[0]):
            for pos in range(rows.shape[0]):
                held_i[f, s, pos] = pub_i[f, sender[s, pos]]
    for f in range(pub_f.shape[0]):
        for s in range(nb_t.shape[0]):
            for pos in range(rows.shape[0]):
                held_f[f, s, pos] = pub_f[f, sender[s, pos]]


class Rounds:
    """The module's rounds (:mod:`module_node.rounds`) over a fleet's arrays: the batch
    engine. What each module holds of a neighbour is the last state message that reached
    it, as in the module protocol: a message goes out when its sender completes a round
    (or starts) and lands in the matching face slot of each live neighbour's table, unless
    it is lost on the way (``loss``, drawn per message by :func:`~module_node.core.draws.lost`).

    * ``sync`` — every live module's round r+1 from its neighbours' round-r messages (the
      protocol's barrier). Loss is refused: there the barrier waits for a message to be
      sent again, and which round's message a repeat carries depends on timing, not rules.
    * ``async`` — an iteration is one round of every live module in a fresh random order
      per robot (Fig. 10's sweep), each from the latest messages it holds; a module with a
      present neighbour not heard yet waits for the next iteration, as the protocol's first
      async round does. Module k of a robot at position p of an n-module sweep in iteration
      t is at time t − 1 + (p + 1)/n, in which the accelerated rule's lags are measured.

    Module ids are their index in their robot, and each robot has its own seed (``seeds``),
    so one robot's draws are those of the protocol's modules under that seed. Every value
    a module draws is keyed by (seed, module, round): the schedule (``schedule``, an rng
    for the sweep orders only) never shifts a result. ``faults``: {global module: SensorFault}.
    Modules can die, restart (from their start draws, no momentum, a fresh estimate,
    taking the round their neighbours are at) and be made faulty (``frozen`` plus ``lie``,
    what a frozen module publishes each iteration instead).

    ``skip`` (by default wherever it is exact): a module whose last update was a fixed
    point of its rule (``rule.settled``) and whose inputs have not changed since — no
    neighbour's message it holds says anything new but its count, its sensor is sound — is
    counted and not computed, when only the direction runs (the phase update moves every
    round). The paper's rule settles behind its front, so a robot's rounds cost its front.
    """

    def __init__(self, fleet: Fleet, reading: Reading, mode: str, *, rule: DirectionRule = PAPER,
                 params: DirectionParams | None = None, phase_rule: str = "paper", alpha=None,
                 phases: str = "coordinated", phase0=None, seeds=0, loss: float = 0.0, faults=None,
                 schedule: np.random.Generator | None = None, still: bool | None = None,
                 skip: bool | None = None, gait: str = "paper"):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if phase_rule not in PHASE_RULES:
            raise ValueError(f"phase rule must be one of {PHASE_RULES}, got {phase_rule!r}")
        if phases not in PHASE_SCHEMES:
            raise ValueError(f"phases must be one of {PHASE_SCHEMES}, got {phases!r}")
        if not 0 <= loss < 1:
            raise ValueError(f"loss must be in [0, 1), got {loss!r}")
        if loss and mode == "sync":
            raise ValueError("message loss applies to async rounds: a sync module waits at its barrier "
                             "until a lost message is sent again")
        if gait not in GAITS:
            raise ValueError(f"gait must be one of {GAITS}, got {gait!r}")
        self.fleet, self.mode, self.rule, self.phase_rule, self.loss = fleet, mode, rule, phase_rule, loss
        self.gait = gait
        self.params = rule.params(params if params is not None else DirectionParams())
        m = fleet.modules
        self.nb = fleet.neighbours
        self.j = np.where(self.nb >= 0, self.nb, 0)
        # The same face by face, (4, M): a round gathers its (B, 4) arrays through these, so
        # they come out column by column (Fortran order), which a direction rule written per
        # module reads face by face without a copy, and in which the phase rules' numpy
        # reductions over the four faces run along contiguous memory.
        self.nb_t, self.j_t = np.ascontiguousarray(self.nb.T), np.ascontiguousarray(self.j.T)
        self.back = back_slots(self.nb)
        self.ids = np.arange(m) - fleet.starts[fleet.robot]
        self.robot_seed = np.broadcast_to(np.asarray(seeds, np.int64), (fleet.robots,))[fleet.robot]
        self.seed = self.robot_seed.copy()  # each module's own: a restart moves it on
        self.restarts = np.zeros(m, np.int64)
        self.schedule = schedule if schedule is not None else np.random.default_rng(0)
        self.reading = reading  # every module's true reading; faults apply on top, each round
        self.faults = dict(faults or {})
        self._faulty = np.zeros(m, bool)
        self._faulty[list(self.faults)] = True
        self.phases = phases
        self.coordinated = phases == "coordinated"
        self.alpha = np.broadcast_to(np.asarray(default_alpha(4) if alpha is None else alpha, float), (m,)).copy()
        self.sensed = np.where(reading.valid(), np.asarray(reading.confidence, float), np.nan)  # as sent
        self.start_reading = self._perceive(np.arange(m), np.zeros(m, np.int64))
        # The paper's rule on robots whose every module reads one direction at one confidence
        # (Fig. 11's phase runs): the direction update changes nothing a neighbour reads.
        r0 = self.start_reading
        lo_c, hi_c = (np.minimum.reduceat(r0.confidence, fleet.starts), np.maximum.reduceat(r0.confidence, fleet.starts))
        lo_d, hi_d = (np.minimum.reduceat(r0.direction, fleet.starts), np.maximum.reduceat(r0.direction, fleet.starts))
        can = (rule.name == "paper" and not self.faults and bool(r0.valid().all())
               and bool(((lo_c == hi_c) & (lo_d == hi_d)).all()))
        if still and not can:
            raise ValueError("still: only for the paper's rule where every module of a robot reads alike")
        self.still = can if still is None else still
        can_skip = rule.settled is not None and not self.coordinated and not self.still
        if skip and not can_skip:
            raise ValueError("skip: only where the direction alone runs, under a rule that settles")
        self.skip = can_skip if skip is None else bool(skip)
        self.dirty = np.ones(m, bool)  # an input changed since the module's last computed update
        self.fixed = np.zeros(m, bool)  # its last computed update was a fixed point
        self.state = initial_state(rule, self.start_reading, self.ids, self.params, self.seed)
        phi = (np.array(phase0, dtype=float) if phase0 is not None
               else initial_phase(self.seed, self.ids, phases, fields=field_count(gait)))
        # φ (the heading gait's φx) and the heading gait's φy, each (M,)
        self.phi, self.phi_y = (phi, np.zeros(m)) if phi.ndim == 1 else (phi[:, 0].copy(), phi[:, 1].copy())
        self.prev, self.prev_y = self.phi.copy(), self.phi_y.copy()  # no momentum at the start
        self.estimate = DiameterEstimate.fresh(self.ids) if phase_rule == "accelerated" else None
        self.frame = fresh_frame(self.ids) if field_count(gait) > 1 else None  # the heading gait's robot frame
        self.seq = np.zeros(m, np.int64)
        self.updated_at = np.zeros(m)
        self.interval = np.full(m, np.nan)
        self.iteration = 0
        self.alive = np.ones(m, bool)
        self.frozen = np.zeros(m, bool)  # never updates itself (a faulty module)
        self.lie = None  # fn(run) -> {field: value}: what the frozen modules publish instead
        empty = rule.offers.empty(1)
        self._empty = {f: getattr(empty, f)[0, 0] for f in rule.carried}
        self._empty.update({f: -1 if f == "lead" else 0 for f in ESTIMATE_FIELDS}, phase=0.0, step=0.0,
                           phase_y=0.0, step_y=0.0, frame_lead=-1, frame=0)
        # In a still field nobody reads the direction fields: only the phase travels.
        carried = ("seq",) if self.still else rule.carried
        fields = carried + (phase_fields(phase_rule, gait) if self.coordinated else ())
        # What a module holds of its neighbours, packed by kind so that a round's gather and
        # a message's scatter are one indexing each: (M, 4, fields) of int64 and of float64.
        self.int_fields = tuple(f for f in dict.fromkeys(fields) if np.asarray(self._empty[f]).dtype.kind in "iub")
        self.float_fields = tuple(f for f in dict.fromkeys(fields) if f not in self.int_fields)
        self.fields = self.int_fields + self.float_fields
        self._empty_i = np.array([self._empty[f] for f in self.int_fields], np.int64)
        self._empty_f = np.array([self._empty[f] for f in self.float_fields], float)
        # The last message each module sent, field by field: (fields, M + 1), whose last
        # column is the empty message (what a module holds of a free face or a dead
        # neighbour), so a round's gather needs no masking. Without loss it is what every
        # live neighbour holds of it, so a round reads it from here; with loss each module
        # keeps a table of the last message that reached it from each face.
        self.pub_i = np.zeros((len(self.int_fields), m + 1), np.int64)
        self.pub_f = np.zeros((len(self.float_fields), m + 1))
        self.pub_i[:, m], self.pub_f[:, m] = self._empty_i, self._empty_f
        self.sent_at = np.zeros(m)
        if loss:
            self.held_i = np.broadcast_to(self._empty_i, (m, 4, len(self.int_fields))).copy()
            self.held_f = np.broadcast_to(self._empty_f, (m, 4, len(self.float_fields))).copy()
        self._seq_at = self.int_fields.index("seq")
        self._said_i = [k for k in range(len(self.int_fields)) if k != self._seq_at]  # all but the count
        self.heard = np.zeros((m, 4), bool)  # with loss: something is held of that face
        self.at = np.zeros((m, 4))  # with loss: when each held message arrived
        self._held_mem = None  # see _scratch
        self._publish(np.arange(m), np.zeros(m))

    # ---- what a module reads and sends ------------------------------------------------
    def _perceive(self, rows: np.ndarray, rounds: np.ndarray) -> Reading:
        d = self.reading.direction[rows]
        c = self.reading.confidence[rows].astype(float)
        b = self.reading.bearing[rows]
        bad = np.flatnonzero(self._faulty[rows])
        for k in bad:
            g = rows[k]
            d[k], c[k], b[k] = faulty_reading(int(d[k]), float(c[k]), self.faults[int(g)], int(self.seed[g]),
                                              int(self.ids[g]), int(rounds[k]), float(b[k]))
        out = Reading(d, c, b)
        if bad.size:  # a sound sensor's reading never changes: only a faulty one's is sent anew
            ok = out.valid()[bad]
            self.sensed[rows[bad]] = np.where(ok, out.confidence[bad], np.nan)
        return out

    def published(self, f: str, rows=slice(None)) -> np.ndarray:
        """What modules ``rows`` send of field ``f`` in their state message."""
        if f == "sensed":
            out = self.sensed[rows]
        elif f == "seq":
            out = self.seq[rows]
        elif f == "phase":
            out = self.phi[rows]
        elif f == "step":
            out = self.phi[rows] - self.prev[rows]
        elif f == "phase_y":
            out = self.phi_y[rows]
        elif f == "step_y":
            out = self.phi_y[rows] - self.prev_y[rows]
        elif f in ESTIMATE_FIELDS:
            out = getattr(self.estimate, f)[rows]
        elif f in FRAME_FIELDS:
            out = self.frame[rows, FRAME_FIELDS.index(f)]
        else:
            out = getattr(self.state, f)[rows]
        if self.lie is not None and f in (lies := self.lie(self)):
            out = np.where(self.frozen[rows], lies[f], out)
        return out

    def _publish(self, rows: np.ndarray, now: np.ndarray, quiet: bool = False) -> None:
        """Modules ``rows`` send their state; it lands with every live neighbour it is not
        lost to. ``quiet``: only their count is new (they were counted, not computed)."""
        if rows.size == 0:
            return
        if quiet:
            self.pub_i[self._seq_at, rows] = self.seq[rows]
        else:
            new_i = self._pack(self.int_fields, rows, np.int64)
            new_f = self._pack(self.float_fields, rows, float)
            if self.skip and not self.loss:  # what every live neighbour now holds of them
                said = self._said(self.pub_i[:, rows], self.pub_f[:, rows], new_i, new_f)
                self._stir(self.nb_t[:, rows[said]])
            self.pub_i[:, rows], self.pub_f[:, rows] = new_i, new_f
        self.sent_at[rows] = now
        if not self.loss:
            return
        q, t = self.nb[rows], self.back[rows]
        ok = (q >= 0) & self.alive[self.j[rows]]
        ok &= ~lost(self.robot_seed[rows, None], self.ids[self.j[rows]], self.ids[rows, None],
                    self.seq[rows, None], self.loss, self.iteration)
        src, slot = np.nonzero(ok)
        q, t, sender = q[src, slot], t[src, slot], rows[src]
        repeat = self.heard[q, t] & (self.held_i[q, t, self._seq_at] == self.seq[sender])  # keeps its first arrival
        sent_i, sent_f = self.pub_i[:, sender], self.pub_f[:, sender]
        if self.skip:
            said = ~self.heard[q, t] | self._said(self.held_i[q, t].T, self.held_f[q, t].T, sent_i, sent_f)
            self._stir(q[said])
        self.held_i[q, t] = sent_i.T
        self.held_f[q, t] = sent_f.T
        self.heard[q, t] = True
        self.at[q, t] = np.where(repeat, self.at[q, t], self.sent_at[sender])

    def _said(self, old_i, old_f, new_i, new_f) -> np.ndarray:
        """Which messages (fields, n) say something new beside the count (NaN equals NaN)."""
        f = (old_f != new_f) & ~(np.isnan(old_f) & np.isnan(new_f))
        return (old_i[self._said_i] != new_i[self._said_i]).any(axis=0) | f.any(axis=0)

    def _stir(self, modules) -> None:
        """``modules`` (−1: none) hold something new: their next update is computed."""
        modules = np.asarray(modules).ravel()
        self.dirty[modules[modules >= 0]] = True

    def _pack(self, fields, rows, dtype) -> np.ndarray:
        out = np.empty((len(fields), len(rows)), dtype)
        for k, f in enumerate(fields):
            out[k] = self.published(f, rows)
        return out

    def _scratch(self, b: int):
        """Arrays for what ``b`` modules hold of their faces this round (see :func:`_gather`),
        each contiguous, in memory kept from round to round: allocating megabytes afresh each
        round costs more than the gather itself (each round's pages are faulted in anew)."""
        fi, ff = len(self.int_fields), len(self.float_fields)
        if self._held_mem is None:
            m = self.fleet.modules
            self._held_mem = (np.empty(4 * m, bool), np.empty((2 + fi) * 4 * m, np.int64), np.empty(ff * 4 * m))
        flags, ints, floats = self._held_mem
        n = 4 * b
        return (flags[:n].reshape(4, b), ints[:n].reshape(4, b), ints[n:2 * n].reshape(4, b),
                ints[2 * n:(2 + fi) * n].reshape(fi, 4, b), floats[:ff * n].reshape(ff, 4, b))

    # ---- one round of some modules ----------------------------------------------------
    def _round(self, rows: np.ndarray, now: np.ndarray) -> None:
        everyone = self.alive.all() and not self.frozen.any()  # nobody dead or faulty
        now = np.broadcast_to(now, rows.shape)
        if not everyone:
            keep = self.alive[rows] & ~self.frozen[rows]
            rows, now = rows[keep], now[keep]
        if self.skip:
            # Settled, with nothing new held and a sound sensor: only counted. (Such a
            # module has heard every neighbour: it was computed since, and nobody left.)
            idle = self.fixed[rows] & ~self.dirty[rows] & ~self._faulty[rows]
            if idle.any():
                quiet = rows[idle]
                self.seq[quiet] += 1
                self.state.seq[quiet] = self.seq[quiet]
                self.updated_at[quiet] = now[idle]
                self._publish(quiet, now[idle], quiet=True)
                rows, now = rows[~idle], now[~idle]
        if self.loss:
            jr = self.j_t.take(rows, axis=1).T
            present = (self.nb_t.take(rows, axis=1) >= 0).T
            if not everyone:
                present &= self.alive[jr.T].T
            if self.mode == "async":
                ready = async_ready(present, self.heard[rows])
                rows, now, present, jr = rows[ready], now[ready], present[ready], jr[ready]
            if rows.size == 0:
                return
            use = present & self.heard[rows]
            hi = np.moveaxis(np.where(use[..., None], self.held_i[rows], self._empty_i), -1, 0)
            hf = np.moveaxis(np.where(use[..., None], self.held_f[rows], self._empty_f), -1, 0)
            who = np.where(use, self.ids[jr.T].T, -1)
            at = self.at[rows]
        else:  # every live neighbour's last message is in (the empty one from a free face)
            if rows.size == 0:
                return
            use_t, who_t, sender, hi_t, hf_t = self._scratch(rows.size)
            run(_gather, self.fleet.modules, rows, self.nb_t, self.alive, self.ids, self.pub_i, self.pub_f,
                use_t, who_t, sender, hi_t, hf_t)
            use, who, hi, hf = use_t.T, who_t.T, [x.T for x in hi_t], [x.T for x in hf_t]
            at = self.sent_at[self.j_t.take(rows, axis=1)].T if self.estimate is not None else None
        held = {f: hi[k] for k, f in enumerate(self.int_fields)}
        held.update({f: hf[k] for k, f in enumerate(self.float_fields)})
        if self.still:
            offers = _Present(use)
        else:
            offers = self.rule.offers(present=use, id=who, **{f: held[f] for f in self.rule.carried})
        lag = None
        if self.estimate is not None and self.mode == "async":
            lag = np.where(use, arrival_lags(self.updated_at[rows], at, self.interval[rows]), 0.0)
        elif self.estimate is not None:
            lag = np.zeros(use.shape)
        rounds = self.seq[rows] + 1
        settled = [] if self.skip else None
        two = self.gait != "paper"
        phi = np.stack([self.phi[rows], self.phi_y[rows]], 1) if two else self.phi[rows]
        was = np.stack([self.prev[rows], self.prev_y[rows]], 1) if two else self.prev[rows]
        _, phi, prev, est, frame = round_update(
            self.rule, self.params, self.phase_rule, self.alpha[rows], self.coordinated,
            None if self.still else self.state,
            None if self.still else self._perceive(rows, rounds), offers, held, phi, was,
            None if self.estimate is None else self.estimate.take(rows), self.ids[rows], rounds,
            self.seed[rows], lag, still=self.still, walking=self.walking[rows] if self.still else None,
            settled=settled, turns=None if self.fleet.turns is None else self.fleet.turns[rows],
            frame=None if self.frame is None else self.frame[rows], rows=rows)
        if frame is not None:
            self.frame[rows] = frame
        if self.skip:
            self.fixed[rows], self.dirty[rows] = settled[0], False
        if self.still:
            self.state.seq[rows] += 1
        if two:
            self.phi[rows], self.phi_y[rows], self.prev[rows], self.prev_y[rows] = phi[:, 0], phi[:, 1], prev[:, 0], prev[:, 1]
        else:
            self.phi[rows], self.prev[rows] = phi, prev
        if est is not None:
            self.estimate.put(rows, est)
            # the accelerated rule's async lags are measured in the module's own interval
            self.interval[rows] = next_interval(self.interval[rows], now - self.updated_at[rows])
        self.seq[rows] = rounds
        self.updated_at[rows] = now
        self._publish(rows, now)

    def iterate(self, live: np.ndarray | None = None) -> None:
        """One iteration of the modules where ``live`` (M,) is True (all if None)."""
        self.iteration += 1
        it = self.iteration
        if self.frozen.any():  # a faulty module says something new every iteration
            bad = np.flatnonzero(self.frozen & self.alive)
            self.seq[bad] += 1
            self._publish(bad, np.full(bad.size, it - 1.0))
        if self.mode == "sync":
            rows = np.arange(self.fleet.modules) if live is None else np.flatnonzero(live)
            self._round(rows, np.full(rows.size, float(it)))
            return
        running = None if live is None else np.flatnonzero(live)
        pos = self.fleet.positions(self.schedule, running)
        when = it - 1 + (pos + 1) / self.fleet.sizes[self.fleet.robot]
        before = self.seq.copy()
        for rows in levels(self.fleet, pos, running):
            self._round(rows, when[rows])
        # A module that waited the whole iteration (a neighbour not heard yet) sends its
        # state again, as the protocol's repeat does while it has sent nothing new: else
        # two neighbours that lost each other's first message would wait for ever.
        waited = (self.seq == before) & self.alive & ~self.frozen
        if live is not None:
            waited &= live
        self._publish(np.flatnonzero(waited), np.full(int(waited.sum()), float(it)))

    # ---- faults -------------------------------------------------------------------------
    def kill(self, modules) -> None:
        """``modules`` (global indices) die: no rounds, no messages; their neighbours see
        them gone and forget what they held of them."""
        g = np.atleast_1d(np.asarray(modules))
        self.alive[g] = False
        self._stir(self.nb[g])
        if self.loss:
            self.heard[np.isin(self.nb, g)] = False

    def restart(self, modules, phase=None) -> None:
        """``modules`` start again as a new module process does: the start's draws under the
        next seed (:func:`~module_node.rounds.restart_seed`) or ``phase``, no momentum, a fresh estimate and interval, the round their live
        neighbours are at, and what those neighbours answer when asked for their state."""
        g = np.atleast_1d(np.asarray(modules))
        self.alive[g] = True
        self.restarts[g] += 1
        self.fixed[g] = False
        self._stir(g), self._stir(self.nb[g])
        self.seed[g] = restart_seed(self.robot_seed[g], self.restarts[g])
        zero = np.zeros(g.size, np.int64)
        self.state.put(g, initial_state(self.rule, self._perceive(g, zero), self.ids[g], self.params,
                                        self.seed[g]))
        phi = (initial_phase(self.seed[g], self.ids[g], self.phases, fields=field_count(self.gait)) if phase is None
               else np.asarray(phase, float))
        if phi.ndim == 2:
            self.phi[g], self.phi_y[g] = phi[:, 0], phi[:, 1]
        else:
            self.phi[g] = phi
        self.prev[g], self.prev_y[g] = self.phi[g], self.phi_y[g]
        if self.estimate is not None:
            self.estimate.put(g, DiameterEstimate.fresh(self.ids[g]))
        if self.frame is not None:
            self.frame[g] = fresh_frame(self.ids[g])
        live_nb = (self.nb[g] >= 0) & self.alive[self.j[g]]
        self.seq[g] = np.where(live_nb, self.seq[self.j[g]], 0).max(axis=1, initial=0)
        self.state.seq[g] = self.seq[g]  # a module that joins a running robot takes its round
        now = float(self.iteration)
        self.updated_at[g], self.interval[g] = now, np.nan
        if self.loss:
            self.heard[g] = False
            src, slot = np.nonzero(live_nb)  # the neighbours' answers: their last state
            them = self.j[g][src, slot]
            self.held_i[g[src], slot] = self.pub_i[:, them].T
            self.held_f[g[src], slot] = self.pub_f[:, them].T
            self.heard[g[src], slot] = True
            self.at[g[src], slot] = now  # they arrive as it starts
        self._publish(g, np.full(g.size, now))

    # ---- measures -----------------------------------------------------------------------
    @property
    def walking(self) -> np.ndarray:
        """The direction each module walks in (the adaptive rule settles it: ``heading``)."""
        return getattr(self.state, self.rule.walks)

    def errors(self, without: np.ndarray | None = None, phi0: np.ndarray | None = None, field: int = 0) -> np.ndarray:
        """ε per robot over the links between live modules, with the phases they publish
        (or ``phi0``) and the offsets of the direction each walks (``without``: a mask (M,)
        of modules whose links are left out). Under the heading gait, ε of ``field`` (0: φx,
        1: φy) with that field's fixed offsets."""
        nb = self.nb
        if without is not None or not self.alive.all():
            on = (nb >= 0) & self.alive[:, None] & self.alive[self.j]
            if without is not None:
                on &= ~without[:, None] & ~without[self.j]
            nb = np.where(on, nb, -1)
        phi = self.published(PHASE_KEYS[field]) if phi0 is None else phi0
        frame = 0 if self.frame is None else self.frame[:, 1]
        return self.fleet.per_robot_sum(module_errors(phi, nb, field_offsets(self.gait, field, self.walking, frame)))


class _Present:
    """Offers that say only who was heard (a still field's direction update reads no more)."""

    __slots__ = ("present",)

    def __init__(self, present):
        self.present = present


def _fleet_seeds(rng: np.random.Generator, robots: int) -> np.ndarray:
    """A seed for each robot of a fleet, drawn from ``rng``."""
    return rng.integers(0, 2**63 - 1, size=robots, dtype=np.int64)


@dataclass(frozen=True)
class DirectionResult:
    state: object
    iterations: np.ndarray  # (T,) first iteration with agreement, −1 if never
    agreed: np.ndarray  # (T,) bool


def direction_rounds(fleet: Fleet, reading: Reading, mode: str, params: DirectionParams,
                     rng: np.random.Generator, rule: DirectionRule = PAPER, **kw) -> Rounds:
    """Modules that agree on a direction and keep their phases (no phase update): robot t's
    seed and the sweep orders both come from ``rng``."""
    return Rounds(fleet, reading, mode, rule=rule, params=params, phases="synchronized",
                  seeds=_fleet_seeds(rng, fleet.robots), schedule=rng, **kw)


def direction_steps(fleet: Fleet, reading: Reading, mode: str, params: DirectionParams,
                    rng: np.random.Generator, rule: DirectionRule = PAPER) -> Iterator:
    """The state before any update, then after each iteration, forever (the caller stops).

    Each yielded state is a snapshot: later iterations do not change it.
    """
    run = direction_rounds(fleet, reading, mode, params, rng, rule)
    while True:
        yield run.state.take(slice(None))
        run.iterate()


def run_direction(fleet: Fleet, reading: Reading, mode: str, params: DirectionParams,
                  rng: np.random.Generator, max_iterations: int,
                  progress: Progress | None = None, rule: DirectionRule = PAPER) -> DirectionResult:
    """Direction consensus until every robot agrees or ``max_iterations``.

    A robot stops updating once it agrees, so its state is that of its agreement
    iteration. With the paper's rule agreement is final anyway: once every module holds one
    direction, no other direction is left to offer (each module's reading entered at the
    start). The adaptive rule's agreement holds in a still field too (its values are
    re-offered every update, so none expires). Agreement is on the direction the modules
    walk: the adaptive rule's ``heading``, which follows its held ``direction`` after a hold.
    """
    run = direction_rounds(fleet, reading, mode, params, rng, rule)
    agreed = agreement(fleet, run.walking)
    first = np.where(agreed, 0, -1)
    for it in range(1, max_iterations + 1):
        if agreed.all():
            break
        run.iterate(~agreed[fleet.robot])
        agreed = agreed | agreement(fleet, run.walking)
        first = np.where(agreed & (first < 0), it, first)
        if progress:
            progress(it)
    return DirectionResult(run.state, first, agreed)


@dataclass(frozen=True)
class PhaseResult:
    phase: np.ndarray  # (M,) unwrapped φ when the robot reached t_min (or at the end)
    t_min: np.ndarray  # (T,) first t with ε(t)/ε(0) < 5 %, −1 if never
    eps0: np.ndarray  # (T,)
    eps: np.ndarray  # (T,) ε at the returned phases


def PhaseRun(fleet: Fleet, phase0, direction, alpha, mode: str, rng: np.random.Generator,
             rule: str = "paper", loss: float = 0.0) -> Rounds:
    """Phase coordination from ``phase0`` with each module's travel ``direction`` (M,) given:
    every module reads that direction alike, so the direction rule holds it throughout.
    Robot seeds (losses) and sweep orders come from ``rng``."""
    direction = np.asarray(direction, np.int64)
    reading = Reading.of(direction, np.full(direction.shape, 0.5))
    return Rounds(fleet, reading, mode, phase_rule=rule, alpha=alpha, phase0=phase0,
                  seeds=_fleet_seeds(rng, fleet.robots), loss=loss, schedule=rng)


def run_phase(fleet: Fleet, phase0: np.ndarray, direction: np.ndarray, alpha: np.ndarray,
              mode: str, rng: np.random.Generator, max_iterations: int,
              progress: Progress | None = None, rule: str = "paper",
              loss: float = 0.0) -> PhaseResult:
    """Phase coordination under ``rule`` (Alg. 1: ``paper``) from ``phase0`` with each
    module's own travel direction, until every robot's ε(t)/ε(0) < 5 % or
    ``max_iterations``. ``alpha`` is per module (M,); ``loss`` as in :class:`Rounds`.

    A robot's phases are frozen once it reaches t_min, so each returns its state at t_min.
    """
    run = PhaseRun(fleet, phase0, direction, alpha, mode, rng, rule, loss)
    eps0 = run.errors()
    done = eps0 <= 0
    tmin = np.where(done, 0, -1)
    for it in range(1, max_iterations + 1):
        if done.all():
            break
        run.iterate(~done[fleet.robot] if done.any() else None)
        hit = ~done & (run.errors() < TARGET_RATIO * eps0)
        tmin = np.where(hit, it, tmin)
        done |= hit
        if progress:
            progress(it)
    return PhaseResult(run.phi.copy(), tmin, eps0, run.errors())


# ---- one robot, as `amorph consensus --engine batch` runs it ----------------------------

def true_readings(config) -> Reading:
    """Every module's reading of ``config.light`` before any sensor fault, by its own faces
    (a turned module reads its own east first, and names the light's bearing and brightest
    face in its own frame)."""
    shape = config.shape
    raw = face_readings(config.light, *grid_faces(shape.positions))
    raw = own_rows(raw, shape.turn)
    d, c = perceive(raw)
    return Reading.of(d, c.astype(float), bearing(raw))


def _ratio(run: Rounds, field: int, phi0: np.ndarray) -> float:
    """ε/ε(0) of one phase field of a one-robot run (0 if ε(0) is 0)."""
    e0 = float(run.errors(phi0=phi0, field=field)[0])
    return float(run.errors(field=field)[0]) / e0 if e0 > 0 else 0.0


def run_batch(config) -> Summary:
    """One robot's rounds (``config`` a ConsensusConfig), as its module processes run them:
    direction consensus and phase coordination together in every round, from the start's
    draws, until every module walks one way and ε/ε(0) < 5 % (ε(0) from the start's phases,
    both with the offsets of the direction agreed), or the iteration caps run out. The
    iterations are counted as the processes' judge counts rounds."""
    shape = config.shape
    fleet = Fleet.of([shape])
    rule = RULES[config.direction]
    faults = {f.module: f for f in config.sensor_faults}  # the last fault given for a module wins
    run = Rounds(fleet, true_readings(config), config.mode, rule=rule, params=config.params,
                 phase_rule=config.phase_rule, alpha=config.effective_alpha, seeds=config.seed,
                 faults=faults, schedule=np.random.default_rng([config.seed, STREAM_SCHEDULE]), gait=config.gait)
    start = run.start_reading
    phi0 = run.phi.copy()
    starts = [phi0, run.phi_y.copy()][:field_count(config.gait)]
    agreed_at = t_min = None
    ratio = None
    for it in range(config.max_direction_iterations + config.max_phase_iterations + 1):
        if it:
            run.iterate()
        if not agreement(fleet, run.walking)[0]:
            agreed_at = None  # agreement must hold to count
            continue
        agreed_at = it if agreed_at is None else agreed_at
        ratio = max(_ratio(run, f, p0) for f, p0 in enumerate(starts))  # the field furthest from in step
        if ratio < TARGET_RATIO:
            t_min = it
            break
    agreed = agreed_at is not None
    valid = start.valid()
    two = len(starts) > 1
    start_dir, final_dir = fleet.world_direction(start.direction), fleet.world_direction(run.state.direction)
    initial = [Snapshot(int(start_dir[i]) if valid[i] else None,
                        finite_or_none(start.confidence[i]) if valid[i] else None, float(phi0[i]),
                        phase_y=float(starts[1][i]) if two else None)
               for i in range(shape.n)]
    final = [Snapshot(int(final_dir[i]) or None, float(run.state.confidence[i]), float(run.phi[i]),
                      phase_y=float(run.phi_y[i]) if two else None)
             for i in range(shape.n)]
    return Summary(
        engine="batch", mode=config.mode, shape=shape.name, seed=config.seed,
        alpha=config.effective_alpha, light=config.light.describe(),
        outlier_margin=config.params.outlier_margin,
        faults=[FaultRecord(f.spec()) for f in config.faults],
        modules=module_records(shape, config.faulty_modules, initial, final), agreed=agreed,
        agreed_direction=int(fleet.world_direction(run.walking)[0]) if agreed else None,
        direction_iterations=agreed_at if agreed else None,
        phase_t_min=t_min,
        phase_error_ratio=ratio if ratio is not None else 1.0,
        phase_rule=config.phase_rule, direction_rule=config.direction)
