"""The engine-equivalence table (PettingZoo's api_test in spirit): scenarios × engines, one
assertion per cell. The batch engine (:class:`~orchestrator.engines.batch.Rounds`) and N
module protocols over the in-memory bus run the same robot from the same seed; the bus is
driven in the batch engine's own schedule (sync rounds, or Fig. 10's sweep in the same
random order), so after every iteration every module's direction state and phase must be
equal to 1e-9. The module processes' cell is in tests/test_processes.py (sync: the same
iteration counts; async: the same agreed direction and offsets).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from module_node.core import Reading
from module_node.core.draws import lost
from module_node.core.rules import RULES
from module_node.faults import parse_fault
from module_node.protocol import ModuleProtocol, ProtocolConfig, Publish
from module_node.rounds import restart_seed
from module_node.sensing import bearing, face_readings, grid_faces, parse_light, perceive
from module_node.shapes import resolve_shape
from module_node.wire.messages import FacesMsg, SenseMsg, StateMsg
from orchestrator.engines.batch import Fleet, Rounds
from orchestrator.engines.bus import Bus


class LossyBus(Bus):
    """The in-memory bus with the batch engine's link model: a state message is lost on its
    way to a hearer as :func:`~module_node.core.draws.lost` says, and dead modules neither
    hear nor speak."""

    def __init__(self, protocols, seed: int, loss: float):
        self.seed, self.loss, self.sending, self.dead = seed, loss, 0, set()
        super().__init__(protocols)

    def tick(self, now: float) -> None:
        for m in sorted(self.protocols):
            if m not in self.dead:
                self.protocols[m].advance(now)
                self._route(m, now)
        self.settle(now)

    def _route(self, module: int, now: float) -> None:
        proto = self.protocols[module]
        if module in self.dead:
            proto.take()
            return
        kept = []
        for out in proto.take():
            if isinstance(out, Publish) and out.topic == "state":
                seq = StateMsg.from_wire(out.payload).seq
                for hearer in sorted(self.watchers[module]):
                    if hearer in self.dead or lost(self.seed, hearer, module, seq, self.loss, self.sending):
                        continue
                    self._queue.append((hearer, "state", out.payload, module))
            else:
                kept.append(out)
        proto._out = kept  # the rest is routed as the plain bus routes it
        super()._route(module, now)


class BusRobot:
    """One robot's module protocols over :class:`LossyBus`, stepped in the batch engine's
    schedule: ``iterate(positions)`` gives each module its round at the batch engine's time
    for it (sync: all at t)."""

    def __init__(self, shape, light, mode: str, seed: int, loss: float = 0.0, faults=(), **cfg):
        self.shape, self.mode, self.seed = shape, mode, seed
        self.raw = face_readings(light, *grid_faces(shape.positions))
        # Rounds happen when the driver says: a period no timer reaches, no repeat on a timer.
        self.cfg = ProtocolConfig(module=0, mode=mode, seed=seed, period=1.0 if mode == "sync" else 1e9,
                                  republish=1e12, **cfg)
        self.faults = [parse_fault(f) for f in faults]
        self.bus = LossyBus({i: self._protocol(i, 0.0) for i in range(shape.n)}, seed, loss)
        self.bus.broadcast("faces", [self._faces(i) for i in range(shape.n)], 0.0)
        self.bus.broadcast("sense", [self._sense(i) for i in range(shape.n)], 0.0)
        self.it = 0
        self.restarts: dict[int, int] = {}

    def _protocol(self, i: int, now: float, restarts: int = 0) -> ModuleProtocol:
        cfg = self.cfg.for_module(i, self.faults)
        return ModuleProtocol(replace(cfg, seed=restart_seed(self.seed, restarts)), now)

    def _faces(self, i):
        return FacesMsg(i, tuple(int(f) for f in self.shape.neighbours[i])).to_wire()

    def _sense(self, i):
        return SenseMsg(i, tuple(float(x) for x in self.raw[i])).to_wire()

    def iterate(self, when: np.ndarray | None = None) -> None:
        self.it += 1
        self.bus.sending = self.it
        if self.mode == "sync":
            self.bus.tick(float(self.it))
            return
        before = {m: p.seq for m, p in self.bus.protocols.items()}
        for m in np.argsort(when, kind="stable"):
            p = self.bus.protocols[int(m)]
            if int(m) in self.bus.dead:
                continue
            p._next_async = float(when[m])  # its turn in the sweep
            p.advance(float(when[m]))
            p._next_async = math.inf
            self.bus._route(int(m), float(when[m]))
            self.bus.settle(float(when[m]))
        for m, p in self.bus.protocols.items():  # waited all iteration: says it again
            if m not in self.bus.dead and p.seq == before[m] and p.state is not None:
                p._publish(float(self.it))
                self.bus._route(m, float(self.it))
        self.bus.settle(float(self.it))

    def kill(self, m: int) -> None:
        self.bus.dead.add(m)
        for n in self.shape.neighbours[m]:
            if n >= 0 and n not in self.bus.dead:
                self.bus.protocols[int(n)].liveliness(m, False, float(self.it))

    def restart(self, m: int) -> None:
        now = float(self.it)
        self.bus.dead.discard(m)
        self.restarts[m] = self.restarts.get(m, 0) + 1
        self.bus.protocols[m] = self._protocol(m, now, self.restarts[m])
        self.bus.watchers = {k: {h for h in v if h != m} for k, v in self.bus.watchers.items()}
        for n in self.shape.neighbours[m]:
            if n >= 0 and n not in self.bus.dead:
                self.bus.protocols[int(n)].liveliness(m, True, now)
        self.bus.send(m, "faces", self._faces(m), now)
        self.bus.send(m, "sense", self._sense(m), now)
        if self.mode == "async":
            self.bus.protocols[m]._next_async = math.inf

    def column(self, f: str) -> np.ndarray:
        ps = self.bus.protocols
        if f in ("phase", "phase_y"):
            return np.array([getattr(ps[i], f) for i in range(self.shape.n)])
        return np.array([getattr(ps[i].state, f)[0] for i in range(self.shape.n)])


def batch_of(shape, light, mode, seed, loss=0.0, faults=(), direction="paper", phase_rule="paper",
             alpha=0.2, params=None, gait="paper"):
    rule = RULES[direction]
    raw = face_readings(light, *grid_faces(shape.positions))
    d, c = perceive(raw)
    parsed = [parse_fault(f) for f in faults]
    return Rounds(Fleet.of([shape]), Reading.of(d, c, bearing(raw)), mode, rule=rule, params=params,
                  phase_rule=phase_rule, alpha=alpha, seeds=seed, loss=loss,
                  faults={f.module: f for f in parsed}, schedule=np.random.default_rng([seed, 99]), gait=gait)


FIELDS = ("direction", "confidence", "tie", "bearing", "phase", "phase_y")
SCENARIOS = {
    # name: (mode, loss, faults, kill/restart at (iteration, module))
    "sync": ("sync", 0.0, (), None),
    "async": ("async", 0.0, (), None),
    "async-loss30": ("async", 0.3, (), None),
    "sync-kill-restart": ("sync", 0.0, (), (4, 9, 4)),
    "async-kill-restart": ("async", 0.0, (), (4, 9, 4)),
    "stuck-sensor": ("sync", 0.0, ("sensor:3:stuck:1.0:north",), None),
    "nan-sensor": ("async", 0.0, ("sensor:5:nan",), None),
    "noise-sensor": ("sync", 0.0, ("sensor:2:noise:0.05", "sensor:7:noise:0.2"), None),
}
#: Every scenario with the adaptive rule and the accelerated one (the most a message
#: carries); sync and async with each other pair of rules too.
CELLS = ([(s, "adaptive", "accelerated", "paper") for s in SCENARIOS]
         + [(s, d, p, "paper") for s in ("sync", "async") for d, p in
            (("paper", "paper"), ("paper", "accelerated"), ("adaptive", "paper"))]
         # the heading gait: two phase fields, each with both phase rules, and through loss
         # and a restart with the accelerated one
         + [(s, "adaptive", p, "heading") for s in ("sync", "async") for p in ("paper", "accelerated")]
         + [(s, "adaptive", "accelerated", "heading") for s in ("async-loss30", "sync-kill-restart")])


def _batch_column(batch, f):
    return {"phase": batch.phi, "phase_y": batch.phi_y}.get(f, None) if f.startswith("phase") else getattr(batch.state, f)


@pytest.mark.parametrize("scenario,direction,phase_rule,gait", CELLS, ids=["-".join(c) for c in CELLS])
def test_batch_engine_is_the_protocols_rounds(scenario, direction, phase_rule, gait):
    mode, loss, faults, event = SCENARIOS[scenario]
    shape, light, seed = resolve_shape("fig4"), parse_light("5.8,-2"), 11
    batch = batch_of(shape, light, mode, seed, loss, faults, direction, phase_rule, gait=gait)
    bus = BusRobot(shape, light, mode, seed, loss, faults, alpha=0.2, direction=direction,
                   phase_rule=phase_rule, gait=gait)
    for f in FIELDS:
        np.testing.assert_allclose(bus.column(f), _batch_column(batch, f), atol=1e-9)
    if gait == "paper":
        assert not bus.column("phase_y").any()
    for it in range(1, 21):
        if event and it == event[0]:
            batch.kill(event[2]), bus.kill(event[2])
        if event and it == event[1]:
            batch.restart(event[2]), bus.restart(event[2])
        schedule = None
        if mode == "async":  # the batch engine's sweep, drawn from a copy of its schedule
            state = batch.schedule.bit_generator.state
            pos = batch.fleet.positions(batch.schedule)
            batch.schedule.bit_generator.state = state
            schedule = it - 1 + (pos + 1) / shape.n
        batch.iterate()
        bus.iterate(schedule)
        alive = batch.alive
        assert [p.seq for i, p in bus.bus.protocols.items() if alive[i]] == batch.seq[alive].tolist(), it
        for f in FIELDS:
            np.testing.assert_allclose(bus.column(f)[alive], _batch_column(batch, f)[alive], rtol=0, atol=1e-9,
                                       err_msg=f"{scenario}: {f} after iteration {it}")


def test_sweep_groups_give_the_one_by_one_sweep():
    """An async sweep run as groups of non-neighbours (levels) is the sweep taken one module
    at a time: the same order, one module per call."""
    from orchestrator.engines import batch as engine

    shape, light = resolve_shape("square-4"), parse_light("2,7")
    a = batch_of(shape, light, "async", 3, direction="adaptive", phase_rule="accelerated")
    b = batch_of(shape, light, "async", 3, direction="adaptive", phase_rule="accelerated")
    one_by_one = engine.levels
    try:
        engine.levels = lambda fleet, pos, modules=None: [np.array([m]) for m in np.argsort(pos, kind="stable")]
        for _ in range(25):
            b.iterate()
    finally:
        engine.levels = one_by_one
    for _ in range(25):
        a.iterate()
    np.testing.assert_array_equal(a.phi, b.phi)
    np.testing.assert_array_equal(a.state.direction, b.state.direction)


def test_levels_never_put_neighbours_together():
    from orchestrator.engines.batch import levels

    shape = resolve_shape("random-30")
    fleet = Fleet.of([shape, resolve_shape("fig4")])
    pos = fleet.positions(np.random.default_rng(0))
    seen = np.zeros(fleet.modules, bool)
    for group in levels(fleet, pos):
        nb = fleet.neighbours[group]
        assert not np.isin(nb[nb >= 0], group).any()
        # every earlier neighbour has already gone
        earlier = (nb >= 0) & (pos[np.where(nb >= 0, nb, 0)] < pos[group][:, None])
        assert seen[nb[earlier]].all()
        seen[group] = True
    assert seen.all()


def test_a_still_field_skips_only_what_changes_nothing():
    """Fig. 11's robots (every module reads one direction alike) skip the direction update:
    phases and every published direction field are those of the full update."""

    shape = resolve_shape("random-30")
    runs = []
    for still in (None, False):
        rng = np.random.default_rng(4)
        d = np.repeat([2, 3], shape.n)
        r = Rounds(Fleet.of([shape, shape]), Reading.of(d, np.full(d.shape, 0.5)), "async", phase_rule="accelerated",
                   alpha=0.2, phase0=rng.uniform(0, 6, 2 * shape.n), seeds=[5, 6], loss=0.3, schedule=rng,
                   still=still)
        assert r.still == (still is None)
        for _ in range(30):
            r.iterate()
        runs.append(r)
    a, b = runs
    np.testing.assert_array_equal(a.phi, b.phi)
    np.testing.assert_array_equal(a.estimate.diameter, b.estimate.diameter)
    for f in ("direction", "confidence", "tie", "seq"):
        np.testing.assert_array_equal(getattr(a.state, f), getattr(b.state, f))
    for f in a.fields:
        np.testing.assert_array_equal(a.published(f), b.published(f))


def test_levels_of_some_robots_are_those_robots_levels():
    from orchestrator.engines.batch import levels

    fleet = Fleet.of([resolve_shape("fig4"), resolve_shape("random-30"), resolve_shape("L")])
    pos = fleet.positions(np.random.default_rng(1))
    some = np.flatnonzero(fleet.robot != 1)
    whole = levels(fleet, pos)
    part = levels(fleet, pos, some)
    assert [g[np.isin(g, some)].tolist() for g in whole if np.isin(g, some).any()] == [g.tolist() for g in part]


def test_positions_of_some_robots_are_those_robots_positions():
    fleet = Fleet.of([resolve_shape("fig4"), resolve_shape("random-30"), resolve_shape("L")])
    some = np.flatnonzero(fleet.robot != 1)
    whole = fleet.positions(np.random.default_rng(2))
    part = fleet.positions(np.random.default_rng(2), some)
    np.testing.assert_array_equal(part[some], whole[some])
    assert (part[fleet.robot == 1] == -1).all()


#: The direction alone (the modules keep their phases), under the paper's rule: there the
#: batch engine counts a settled module without computing it (Rounds' ``skip``).
DIRECTION_ONLY = ("sync", "async", "async-loss30", "sync-kill-restart", "async-kill-restart", "stuck-sensor",
                  "noise-sensor")


@pytest.mark.parametrize("scenario", DIRECTION_ONLY)
def test_settled_modules_counted_not_computed_are_the_protocols_rounds(scenario):
    mode, loss, faults, event = SCENARIOS[scenario]
    shape, light, seed = resolve_shape("square-4"), parse_light("9,-1"), 5
    raw = face_readings(light, *grid_faces(shape.positions))
    d, c = perceive(raw)
    batch = Rounds(Fleet.of([shape]), Reading.of(d, c, bearing(raw)), mode, phases="synchronized", seeds=seed, loss=loss,
                   faults={f.module: f for f in map(parse_fault, faults)},
                   schedule=np.random.default_rng([seed, 99]))
    assert batch.skip
    bus = BusRobot(shape, light, mode, seed, loss, faults, phases="synchronized")
    counted = 0
    for it in range(1, 21):
        if event and it == event[0]:
            batch.kill(event[2] % shape.n), bus.kill(event[2] % shape.n)
        if event and it == event[1]:
            batch.restart(event[2] % shape.n), bus.restart(event[2] % shape.n)
        schedule = None
        if mode == "async":
            state = batch.schedule.bit_generator.state
            pos = batch.fleet.positions(batch.schedule)
            batch.schedule.bit_generator.state = state
            schedule = it - 1 + (pos + 1) / shape.n
        counted += int((batch.fixed & ~batch.dirty & batch.alive).sum())
        batch.iterate()
        bus.iterate(schedule)
        alive = batch.alive
        assert [p.seq for i, p in bus.bus.protocols.items() if alive[i]] == batch.seq[alive].tolist(), it
        for f in ("direction", "confidence", "tie", "from_sensor", "pending_id", "bearing"):
            np.testing.assert_array_equal(bus.column(f)[alive], getattr(batch.state, f)[alive],
                                          err_msg=f"{scenario}: {f} after iteration {it}")
    assert counted > 0  # the skip was taken


@pytest.mark.parametrize("mode,loss", [("sync", 0.0), ("async", 0.0), ("async", 0.3)])
def test_counting_settled_modules_changes_no_value(mode, loss):
    """Many random robots, with a stuck sensor, a noisy one and a module killed and
    restarted: with the skip and without it, every module's state, count and published
    message are the same after every iteration."""
    from module_node.shapes import random_shape

    rng = np.random.default_rng(7)
    shapes = [random_shape(int(rng.integers(2, 60)), rng) for _ in range(40)]
    fleet = Fleet.of(shapes)
    pos = np.concatenate([s.positions for s in shapes])
    raw = face_readings(parse_light("3,-2"), *grid_faces(pos))
    d, c = perceive(raw)
    faults = {f.module: f for f in map(parse_fault, ("sensor:5:stuck:1.0:north", "sensor:40:noise:0.1",
                                                      "sensor:77:nan"))}
    runs = [Rounds(fleet, Reading.of(d, c, bearing(raw)), mode, phases="synchronized", seeds=np.arange(40), loss=loss,
                   faults=faults, schedule=np.random.default_rng(3), skip=skip) for skip in (True, False)]
    counted = 0
    for it in range(1, 31):
        for r in runs:
            if it == 5:
                r.kill([12, 100])
            if it == 11:
                r.restart([12, 100])
        a, b = runs
        counted += int((a.fixed & ~a.dirty & a.alive).sum())
        for r in runs:
            r.iterate()
        assert a.state.unchanged(b.state, but=()).all(), it
        np.testing.assert_array_equal(a.seq, b.seq)
        for f in a.fields:
            np.testing.assert_array_equal(a.published(f), b.published(f))
    assert counted > 1000
