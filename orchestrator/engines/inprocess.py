"""`amorph run` in one process, for experiments with many trials.

The same :class:`~sim_bridge.task.PhysicsTask` the bridge process runs, and one
:class:`~module_node.protocol.ModuleProtocol` per module — each configured exactly as
its module process would be — over an in-memory :class:`~orchestrator.engines.bus.Bus` instead
of zenoh, through the same control-step loop (:meth:`~sim_bridge.task.PhysicsTask.run`):
every module's readings, the clock, rounds and setpoints until every module has answered,
then the step. So a synchronous run here walks the same path as ``amorph run --mode sync``
with the same seed (a test holds them to 1e-6) by construction; only the carrier differs.
Asynchronous runs are not offered here: their timing is the processes' own.
"""
from __future__ import annotations

from pathlib import Path

from module_node.protocol import ModuleProtocol
from module_node.wire.messages import StateMsg
from orchestrator.config import RunConfig
from orchestrator.engines.bus import Bus
from orchestrator.measure import measured
from orchestrator.summary import Summary, observed_summary, with_crawl
from orchestrator.supervision.judge import Judge, Observation
from sim_bridge.record import write_record
from sim_bridge.task import LoopSettings, PhysicsTask
from sim_bridge.world import World, connect, disconnect


class BusCarrier:
    """The loop's carrier over ``bus``: every module is live, and a message told is
    answered before :meth:`tell` returns, so nothing is ever waited for."""

    def __init__(self, bus: Bus, task: PhysicsTask, after_step):
        self.bus, self.task, self.after_step = bus, task, after_step
        self.acts = bus.acts
        self._live = set(bus.protocols)

    def live(self) -> set[int]:
        return self._live

    def tell(self, senses: list[bytes], clock: bytes, first: bool) -> None:
        now = self.task.time
        self.bus.broadcast("sense", senses, now)
        self.bus.broadcast("clock", clock, now)

    def wait(self, timeout: float) -> bool:
        return False

    def stepped(self) -> None:
        self.after_step()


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
        faces, touching = shape.told(i)
        proto.set_faces(faces, touching=touching)
    bus = Bus(protocols, observe=lambda wire: obs.add(StateMsg.from_wire(wire), sync=True))
    client = connect(cfg.gui)
    try:
        task = PhysicsTask(World(client, shape, P), cc.light, P, LoopSettings(deadline=cfg.deadline), cfg.events)
        ticks = cfg.ticks

        def after_step():
            status = task.status(ticks, task.tick >= ticks)
            judge.follow(cfg.events, status)
            judge.update(obs)
            if on_progress:
                on_progress(status, obs, judge)

        timing = task.run(BusCarrier(bus, task, after_step), ticks)
        account, frames = task.account(wall_seconds=timing["wall_seconds"]), task.frames()
        if out is not None:
            write_record(out, account, frames, task.rows)
        sim = measured(account, frames)
    finally:
        disconnect(client)
    summary = with_crawl(observed_summary(cc, obs, judge, "in-process+physics"), cfg, sim)
    if out is not None:
        summary.write(out / "summary.json")
    return summary
