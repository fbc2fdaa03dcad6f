"""`amorph run` in one process, for experiments with many trials.

The same :class:`~sim_bridge.task.PhysicsTask` the bridge process runs, and one
:class:`~module_node.protocol.ModuleProtocol` per module — each configured exactly as
its module process would be — over an in-memory :class:`~orchestrator.engines.bus.Bus` instead
of zenoh, with the bridge's schedule per control step: every module's readings, the
clock, rounds and setpoints until every module has answered, then the step. So a
synchronous run here walks the same path as ``amorph run --mode sync`` with the same
seed (a test holds them to 1e-6) by construction; only the carrier differs.
Asynchronous runs are not offered here: their timing is the processes' own.
"""
from __future__ import annotations

import time
from pathlib import Path

from module_node.protocol import ModuleProtocol
from module_node.wire.messages import StateMsg
from orchestrator.config import RunConfig
from orchestrator.engines.bus import Bus
from orchestrator.summary import Summary, observed_summary, with_crawl
from orchestrator.supervision.judge import Judge, Observation
from sim_bridge.task import PhysicsTask
from sim_bridge.world import World, connect, disconnect

SETTLE = 0.5  # seconds of physics before tick 0, as the bridge (the robot comes to rest)


def run_in_process(cfg: RunConfig, out: Path | None = None, on_progress=None) -> Summary:
    """Run ``cfg`` here; returns the summary (and, with ``out``, writes what the bridge
    writes there: trajectory.csv, frames.npz, sim.json, and summary.json).
    ``on_progress(status, observation, judge)`` after every control step, as for
    :func:`~orchestrator.engines.physics.run_robot`."""
    cc, P = cfg.consensus, cfg.body
    if cc.mode != "sync":
        raise ValueError("the in-process engine runs synchronous updates only")
    if cc.process_faults:
        raise ValueError(f"the in-process engine has no processes to fault "
                         f"({cc.process_faults[0].spec()}): use amorph run")
    shape, n = cc.shape, cc.shape.n
    template = cfg.module_template()
    obs = Observation(n)
    judge = Judge(cc)
    protocols = {i: ModuleProtocol(template.for_module(i, cc.sensor_faults), 0.0) for i in range(n)}
    for i, proto in protocols.items():
        proto.set_faces(shape.neighbours[i])
    bus = Bus(protocols, observe=lambda wire: obs.add(StateMsg.from_wire(wire), sync=True))
    client = connect(cfg.gui)
    try:
        world = World(client, shape, P)
        world.step(int(round(SETTLE / P.dt)))
        task = PhysicsTask(world, cc.light, P, events=cfg.events)
        wall0 = time.perf_counter()
        ticks, live = cfg.ticks, set(range(n))
        while task.tick < ticks:
            now = task.time
            now_clock, ahead = task.asks(ticks)
            if now_clock is not None:
                bus.broadcast("sense", task.sense(now_clock), now)
                bus.broadcast("clock", now_clock, now)
            acts = dict(bus.acts)  # this step's (pipelined: the modules answer the next one now)
            if ahead is not None:
                bus.broadcast("sense", task.sense(ahead), now)
                bus.broadcast("clock", ahead, now)
            task.step(acts, live, ticks)
            status = task.status(ticks, task.tick >= ticks)
            judge.follow(cfg.events, status)
            judge.update(obs)
            if on_progress:
                on_progress(status, obs, judge)
        extra = {"wall_seconds": time.perf_counter() - wall0}
        sim = task.write(out, **extra) if out is not None else task.results(**extra)
    finally:
        disconnect(client)
    summary = with_crawl(observed_summary(cc, obs, judge, "in-process+physics"), cfg, sim)
    if out is not None:
        summary.write(out / "summary.json")
    return summary
