"""The batch engine: many robots, every module through the same core functions.

Robots are stacked into one disjoint graph (a :class:`Fleet`), so 5000 trials cost a few
hundred vectorised calls of :func:`~module_node.core.direction.direction_update` and
:func:`~module_node.core.phase.phase_update`. Modes follow DESIGN §3:

* ``sync`` — every module updates from the previous iteration's values;
* ``async`` — an iteration is one update of every module, in a fresh random order per
  robot, each seeing the latest values. Modules of different robots are independent, so
  the k-th module of every robot's order updates in one call.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np

from module_node.core import (
    ESTIMATE_FIELDS, PHASE_RULES, DiameterEstimate, DirectionParams, DirectionState, Reading,
    desired_offsets, module_errors, phase_step,
)
from module_node.core.rules import RULES, DirectionRule
from module_node.core.phase import TARGET_RATIO
from module_node.faults import apply_sensor_fault
from module_node.sensing import sense_grid
from module_node.shapes import Shape
from orchestrator.summary import FaultRecord, Snapshot, Summary, finite_or_none, module_records

MODES = ("sync", "async")
PAPER = RULES["paper"]
Progress = Callable[[int], None]


@dataclass(frozen=True)
class Fleet:
    """Robots as one graph: module m of robot t is global index ``starts[t] + m``."""

    neighbours: np.ndarray  # (M, 4) global ids, −1 for a free face
    robot: np.ndarray  # (M,) robot index of each module
    starts: np.ndarray  # (T,)
    sizes: np.ndarray  # (T,)

    @staticmethod
    def of(shapes: Sequence[Shape]) -> "Fleet":
        sizes = np.array([s.n for s in shapes], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        nb = np.concatenate([np.where(s.neighbours >= 0, s.neighbours + o, -1)
                             for s, o in zip(shapes, starts)])
        robot = np.repeat(np.arange(len(shapes)), sizes)
        return Fleet(nb, robot, starts, sizes)

    @property
    def modules(self) -> int:
        return len(self.robot)

    @property
    def robots(self) -> int:
        return len(self.sizes)

    def per_robot_sum(self, x: np.ndarray) -> np.ndarray:
        return np.add.reduceat(x, self.starts, axis=-1)

    def orders(self, rng: np.random.Generator) -> list[np.ndarray]:
        """A fresh random update order per robot, as steps: step k holds the k-th module of
        every robot that has more than k modules."""
        keys = rng.random(self.modules)
        order = np.lexsort((keys, self.robot))
        pos = np.arange(self.modules) - self.starts[self.robot[order]]
        by_pos = np.argsort(pos, kind="stable")
        counts = np.bincount(pos, minlength=int(self.sizes.max(initial=0)))
        return np.split(order[by_pos], np.cumsum(counts)[:-1])


def neighbour_offers(fleet: Fleet, state, sensed: np.ndarray, idx: np.ndarray,
                     rule: DirectionRule = PAPER, loss: float = 0.0,
                     loss_rng: np.random.Generator | None = None):
    """What modules ``idx`` hold of their neighbours: their current state, each field the
    rule's offers carry. ``sensed`` is every module's valid reading or NaN. Every message
    arrives unless ``loss`` > 0: then each is lost on its own with that probability (drawn
    from ``loss_rng``), and the module hears nothing of that neighbour this update."""
    nb = fleet.neighbours[idx]
    present = nb >= 0
    if loss:
        present = present & (loss_rng.random(nb.shape) >= loss)
    j = np.where(nb >= 0, nb, 0)
    carried = {f: (sensed if f == "sensed" else getattr(state, f))[j] for f in rule.carried}
    return rule.offers(present=present, id=np.where(present, nb, -1), **carried)


def agreement(fleet: Fleet, direction: np.ndarray) -> np.ndarray:
    """Per robot: every module holds the same direction (and not "none")."""
    lo = np.minimum.reduceat(direction, fleet.starts)
    hi = np.maximum.reduceat(direction, fleet.starts)
    return (lo == hi) & (lo != 0)


@dataclass(frozen=True)
class DirectionResult:
    state: DirectionState
    iterations: np.ndarray  # (T,) first iteration with agreement, −1 if never
    agreed: np.ndarray  # (T,) bool


def direction_iteration(fleet: Fleet, state, reading: Reading, mode: str,
                        params: DirectionParams, rng: np.random.Generator, *,
                        live: np.ndarray | None = None, rule: DirectionRule = PAPER,
                        loss: float = 0.0, schedule_rng: np.random.Generator | None = None) -> None:
    """One iteration, in place, of the modules where ``live`` (M,) is True (all if None).

    sync: every live module from the previous iteration's values; async: a fresh random
    order per robot, each module seeing the latest values. ``reading`` may change between
    iterations (a walking robot, a moving light). The orders and the message losses draw
    from ``schedule_rng`` (``rng`` if None), the core from ``rng``.
    """
    sched = rng if schedule_rng is None else schedule_rng
    sensed = np.where(reading.valid(), reading.confidence, np.nan)
    if mode == "sync":
        idx = np.arange(fleet.modules) if live is None else np.flatnonzero(live)
        steps = [idx]
    else:
        steps = fleet.orders(sched)
        if live is not None:
            steps = [i[live[i]] for i in steps]
    for idx in steps:
        if idx.size == 0:
            continue
        # Offers are gathered before the write-back, so sync reads the previous iteration.
        offers = neighbour_offers(fleet, state, sensed, idx, rule, loss, sched)
        sub = rule.update(state.take(idx), Reading(reading.direction[idx], reading.confidence[idx]),
                          offers, params, rng)
        state.put(idx, sub)


def _start(fleet: Fleet, reading: Reading, mode: str, params, rng, rule: DirectionRule):
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return rule.initial(reading, np.arange(fleet.modules), rule.params(params), rng)


def direction_steps(fleet: Fleet, reading: Reading, mode: str, params: DirectionParams,
                    rng: np.random.Generator, rule: DirectionRule = PAPER) -> Iterator:
    """The state before any update, then after each iteration, forever (the caller stops).

    Each yielded state is a snapshot: later iterations do not change it.
    """
    state = _start(fleet, reading, mode, params, rng, rule)
    while True:
        yield state.take(slice(None))
        direction_iteration(fleet, state, reading, mode, rule.params(params), rng, rule=rule)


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
    state = _start(fleet, reading, mode, params, rng, rule)
    params = rule.params(params)
    agreed = agreement(fleet, getattr(state, rule.walks))
    first = np.where(agreed, 0, -1)
    for it in range(1, max_iterations + 1):
        if agreed.all():
            break
        direction_iteration(fleet, state, reading, mode, params, rng,
                            live=~agreed[fleet.robot], rule=rule)
        agreed = agreed | agreement(fleet, getattr(state, rule.walks))
        first = np.where(agreed & (first < 0), it, first)
        if progress:
            progress(it)
    return DirectionResult(state, first, agreed)


@dataclass(frozen=True)
class PhaseResult:
    phase: np.ndarray  # (M,) unwrapped φ when the robot reached t_min (or at the end)
    t_min: np.ndarray  # (T,) first t with ε(t)/ε(0) < 5 %, −1 if never
    eps0: np.ndarray  # (T,)
    eps: np.ndarray  # (T,) ε at the returned phases


class PhaseRun:
    """Phase coordination on a fleet through a message model, one iteration at a time.

    Every module holds, for each face, the last message it received from that neighbour:
    its phase and, under the accelerated rule, its last step, when it set that phase, and
    its diameter-estimate fields. An iteration updates every module once:

    * ``sync`` — every module from the previous iteration's values;
    * ``async`` — a fresh random order per robot, each module from the latest values.

    With ``loss`` > 0 each message is lost on its own with that probability and the module
    keeps what it held (a lost message is not a gone neighbour). Module ids are their index
    in their robot, so module 0 leads the estimate as in a run. Modules can be killed,
    restarted and made faulty (``frozen`` plus ``lie``), for the fault experiments.
    """

    def __init__(self, fleet: Fleet, phase0, direction, alpha, mode: str,
                 rng: np.random.Generator, rule: str = "paper", loss: float = 0.0):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if rule not in PHASE_RULES:
            raise ValueError(f"phase rule must be one of {PHASE_RULES}, got {rule!r}")
        if not 0 <= loss < 1:
            raise ValueError(f"loss must be in [0, 1), got {loss!r}")
        self.fleet, self.mode, self.rng, self.rule, self.loss = fleet, mode, rng, rule, loss
        self.nb = fleet.neighbours
        self.j = np.where(self.nb >= 0, self.nb, 0)
        self.offsets = desired_offsets(direction)
        self.alpha = np.broadcast_to(np.asarray(alpha, float), (fleet.modules,)).copy()
        self.ids = np.arange(fleet.modules) - fleet.starts[fleet.robot]
        self.phi = np.array(phase0, dtype=float)
        self.prev = self.phi.copy()  # φ(−1) = φ(0): no momentum at the start
        accelerated = rule == "accelerated"
        self.estimate = DiameterEstimate.fresh(self.ids) if accelerated else None
        self.fields = ("phase", "step", "at") + ESTIMATE_FIELDS if accelerated else ("phase",)
        self.updated_at = np.zeros(fleet.modules)  # when (iterations) each phase was set
        self.now = 0.0
        self.iteration = 0
        self.alive = np.ones(fleet.modules, bool)
        self.frozen = np.zeros(fleet.modules, bool)  # never updates itself (a faulty module)
        self.lie = None  # fn(run) -> {field: value}: what the frozen modules publish instead
        self.held: dict[str, np.ndarray] = {}  # filled once messages can be lost or lie (iterate)
        self.valid = self.nb >= 0  # something is held of that face
        self._was_direct = True

    def published(self, k: str) -> np.ndarray:
        """What every module last sent of field ``k``."""
        if k == "phase":
            out = self.phi
        elif k == "step":
            out = self.phi - self.prev
        elif k == "at":
            out = self.updated_at
        else:
            out = getattr(self.estimate, k)
        if self.lie is not None and k in (lies := self.lie(self)):
            out = np.where(self.frozen, lies[k], out)
        return out

    @property
    def _direct(self) -> bool:
        """Nothing lost, nobody dead or faulty: every module holds what its neighbours
        published last, so it is read from there (as fast as the plain Alg. 1 loop)."""
        return not self.loss and self.lie is None and self.alive.all() and not self.frozen.any()

    def _deliver(self, rows: np.ndarray) -> None:
        src = self.j[rows]
        ok = (self.nb[rows] >= 0) & self.alive[src]
        if self.loss:
            ok &= self.rng.random(ok.shape) >= self.loss
        for k in self.fields:
            self.held[k][rows] = np.where(ok, self.published(k)[src], self.held[k][rows])
        self.valid[rows] |= ok

    def _update(self, rows: np.ndarray, direct: bool) -> None:
        if direct:
            present = self.nb[rows] >= 0
            held = {k: self.published(k)[self.j[rows]] for k in self.fields}
        else:
            rows = rows[self.alive[rows] & ~self.frozen[rows]]
            if rows.size == 0:
                return
            self._deliver(rows)
            present = self.valid[rows] & self.alive[self.j[rows]]
            held = {k: self.held[k][rows] for k in self.fields}
        memory = self.estimate is not None  # Alg. 1 keeps no past values
        new, sub = phase_step(
            self.rule, self.phi[rows], held["phase"], self.offsets[rows], present, self.alpha[rows],
            phi_prev=self.prev[rows] if memory else None, ids=self.ids[rows] if memory else None,
            estimate=self.estimate.take(rows) if memory else None,
            neighbour_estimate=[held.get(k) for k in ESTIMATE_FIELDS],
            neighbour_step=held.get("step"),
            lag=self.updated_at[rows, None] - held["at"] if memory else None)
        if memory:
            self.estimate.put(rows, sub)
            self.prev[rows] = self.phi[rows]
            self.updated_at[rows] = self.now
        self.phi[rows] = new

    def iterate(self, live: np.ndarray | None = None) -> None:
        """One iteration of the modules where ``live`` (M,) is True (all if None)."""
        self.iteration += 1
        it = self.iteration
        direct = self._direct
        if not direct and self._was_direct:  # what everyone held until now: the last published
            self.held = {k: self.published(k)[self.j] for k in self.fields}
        self._was_direct = direct
        if self.mode == "sync":
            if live is None:  # everyone (a slice: no gathers of the module's own arrays)
                rows = slice(None) if direct else np.arange(self.fleet.modules)
            else:
                rows = np.flatnonzero(live)
            self.now = float(it)
            self._update(rows, direct)
            return
        steps = self.fleet.orders(self.rng)
        for k, rows in enumerate(steps):
            if live is not None:
                rows = rows[live[rows]]
            self.now = it - 1 + (k + 1) / len(steps)
            self._update(rows, direct)

    def kill(self, modules) -> None:
        """``modules`` (global indices) die: no updates, no messages; their neighbours see
        them gone and forget what they held of them."""
        g = np.asarray(modules)
        self.alive[g] = False
        self.valid[np.isin(self.nb, g)] = False

    def restart(self, modules, phase) -> None:
        """``modules`` come back with phase ``phase``, no past value (no momentum), a fresh
        estimate, holding nothing of their neighbours."""
        g = np.asarray(modules)
        self.alive[g] = True
        self.phi[g] = phase
        self.prev[g] = self.phi[g]
        self.updated_at[g] = self.now
        if self.estimate is not None:
            self.estimate.put(g, DiameterEstimate.fresh(self.ids[g]))
        self.valid[g] = False

    def errors(self, without: np.ndarray | None = None) -> np.ndarray:
        """ε per robot over the links between live modules, with the phases they publish
        (``without``: a mask (M,) of modules whose links are left out)."""
        nb = self.nb
        if without is not None or not self.alive.all():
            on = (nb >= 0) & self.alive[:, None] & self.alive[self.j]
            if without is not None:
                on &= ~without[:, None] & ~without[self.j]
            nb = np.where(on, nb, -1)
        return self.fleet.per_robot_sum(module_errors(self.published("phase"), nb, self.offsets))


def run_phase(fleet: Fleet, phase0: np.ndarray, direction: np.ndarray, alpha: np.ndarray,
              mode: str, rng: np.random.Generator, max_iterations: int,
              progress: Progress | None = None, rule: str = "paper",
              loss: float = 0.0) -> PhaseResult:
    """Phase coordination under ``rule`` (Alg. 1: ``paper``) from ``phase0`` with each
    module's own travel direction, until every robot's ε(t)/ε(0) < 5 % or
    ``max_iterations``. ``alpha`` is per module (M,); ``loss`` as in :class:`PhaseRun`.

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

def sensor_readings(config, rng: np.random.Generator) -> Reading:
    """Every module's sensed reading of ``config.light``, its sensor faults applied (the
    last fault given for a module wins)."""
    d, c = sense_grid(config.light, config.shape.positions)
    c = c.astype(float)
    for m, f in sorted({f.module: f for f in config.sensor_faults}.items()):
        d[m], c[m] = apply_sensor_fault(int(d[m]), float(c[m]), f, rng)
    return Reading.of(d, c)


def run_batch(config) -> Summary:
    """Direction consensus, then phase coordination from random phases, on one robot
    (``config`` a ConsensusConfig)."""
    shape = config.shape
    rng_fault, rng_dir, rng_phase = np.random.default_rng(config.seed).spawn(3)
    reading = sensor_readings(config, rng_fault)
    fleet = Fleet.of([shape])
    rule = RULES[config.direction]
    dres = run_direction(fleet, reading, config.mode, config.params, rng_dir,
                         config.max_direction_iterations, rule=rule)
    phase0 = rng_phase.uniform(0.0, 2.0 * np.pi, shape.n)
    pres = run_phase(fleet, phase0, getattr(dres.state, rule.walks), np.full(shape.n, config.effective_alpha),
                     config.mode, rng_phase, config.max_phase_iterations, rule=config.phase_rule)
    agreed = bool(dres.agreed[0])
    valid = reading.valid()
    initial = [Snapshot(int(reading.direction[i]) if valid[i] else None,
                        finite_or_none(reading.confidence[i]) if valid[i] else None, float(phase0[i]))
               for i in range(shape.n)]
    final = [Snapshot(int(dres.state.direction[i]) or None, float(dres.state.confidence[i]),
                      float(pres.phase[i])) for i in range(shape.n)]
    return Summary(
        engine="batch", mode=config.mode, shape=shape.name, seed=config.seed,
        alpha=config.effective_alpha, light=config.light.describe(),
        outlier_margin=config.params.outlier_margin,
        faults=[FaultRecord(f.spec()) for f in config.faults],
        modules=module_records(shape, config.faulty_modules, initial, final), agreed=agreed,
        agreed_direction=int(dres.state.direction[0]) if agreed else None,
        direction_iterations=int(dres.iterations[0]) if agreed else None,
        phase_t_min=int(pres.t_min[0]) if pres.t_min[0] >= 0 else None,
        phase_error_ratio=float(pres.eps[0] / pres.eps0[0]) if pres.eps0[0] > 0 else 0.0,
        phase_rule=config.phase_rule, direction_rule=config.direction)
