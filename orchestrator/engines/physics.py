"""`amorph run`: the bridge process and N module processes; they agree on a direction from
the light, coordinate phases, and crawl.

Everything runs on the bridge's clock in lockstep: a module makes one consensus round per
control step of ``control_ticks`` ticks (so with ``--mode sync`` a run is reproducible from
its seed) and sends its setpoints for each tick of the step; the robot walks from the
first tick on, with whatever direction and phase each module holds (the paper's Fig. 4:
agree, walk uncoordinated, fall into step). Speed is measured over the ``cycles`` gait
cycles that follow ``warmup`` cycles.
"""
from __future__ import annotations

import queue
import sys
import time
from pathlib import Path

from module_node.transport import put_reliably
from module_node.wire.keys import BRIDGE
from module_node.wire.messages import SimControlMsg, SimStatusMsg, WireError
from orchestrator.config import ProcessOptions, RunConfig
from orchestrator.measure import measured
from orchestrator.summary import ProcessReport, Summary, observed_summary, with_crawl
from orchestrator.supervision.faults import Carried, carry_out, fault_report, restarter
from orchestrator.supervision.host import Host, RunFailed
from orchestrator.supervision.judge import Judge
from orchestrator.supervision.launch import ModuleLaunch, cpus_of, physics_on_own_cpu, wait_for_modules
from orchestrator.supervision.secure import BRIDGE_USER
from sim_bridge.record import read_record


def run_robot(cfg: RunConfig, opts: ProcessOptions, out: Path, on_progress=None) -> Summary:
    """Run the physics with module processes; returns the summary (also written).

    ``on_progress(status, observation, judge)`` is called as the physics reports (once per
    control step). Process faults (``kill``/``stop``/``cont``/``restart:ID@T``) fall due
    at T seconds of *sim* time; a dead or hung module's body stays in the physics as
    passive weight, and a restarted one is told its faces again."""
    cc = cfg.consensus
    shape = cc.shape
    out.mkdir(parents=True, exist_ok=True)
    (out / "shape.txt").write_text(shape.to_text() + "\n")
    judge = Judge(cc)
    ticks = cfg.ticks
    with physics_on_own_cpu(opts.physics_cpu) as place, \
            Host(opts.robot, opts.listen, opts.connect, opts.zenoh_config, out, shape,
                 cc.mode == "sync", opts.secure) as host:
        launch = ModuleLaunch(robot=host.robot, connect=host.connect_for_children,
                              template=cfg.module_template(), credentials=host.credentials)
        external = {"external": launch.external_args(shape, opts.external, cc.sensor_faults)} \
            if opts.external else {}
        host.announce({"shape": shape.name, "modules": shape.n, "mode": cc.mode, "physics": True, **external})
        status_q: queue.SimpleQueue = queue.SimpleQueue()
        host.subscribe(host.keys.sim_status(), lambda s: status_q.put(s.payload.to_bytes()))
        bridge = host.group.start(BRIDGE, _bridge_command(cfg, host, out))
        place(bridge.proc.pid)
        for i in opts.local_ids(shape.n):
            host.group.start(i, launch.command(shape, i, cc.sensor_faults))
        pids = host.pids()
        cpus = None if opts.physics_cpu is None else {
            "physics": cpus_of([bridge.proc.pid]), "modules": cpus_of(p for p in pids if p is not None)}
        ready = wait_for_modules(host, (set(range(shape.n)) - opts.external) | {BRIDGE},
                                 opts.ready_deadline(shape.n, physics=True), opts.external, opts.external_wait)
        put_reliably(host.session, host.keys.sim_control(), SimControlMsg(ticks).to_wire())
        t0 = time.monotonic()
        last = None
        pending = list(cc.process_faults)  # in the order they fall due
        restart_cmd = restarter(launch, cc)
        log: list[Carried] = []
        while True:
            host.drain(0.05)
            judge.live = host.live_modules() or judge.live
            judge.update(host.obs)
            while not status_q.empty():
                try:
                    last = SimStatusMsg.from_wire(status_q.get_nowait())
                    judge.follow(cfg.events, last)  # the topology changes only with the physics
                except WireError:
                    host.obs.dropped += 1
            while pending and last is not None and last.time >= pending[0].at and not last.done:
                # process faults fall due on the sim clock
                carry_out(pending.pop(0), host, judge, restart_cmd, log, round(last.time, 4))
            host.check_children()
            if on_progress and last is not None:
                on_progress(last, host.obs, judge)
            if last is not None and last.done and (out / "sim.json").is_file():
                break
            if time.monotonic() - t0 > opts.timeout:
                raise RunFailed(f"the physics did not finish {ticks} ticks within {opts.timeout:g} s "
                                f"(at tick {last.tick if last else 0})")
        report = ProcessReport(robot=host.robot, endpoint=host.listen[0], pids=pids, ready_seconds=ready,
                               wall_seconds=round(time.monotonic() - t0, 3), status="done", cpus=cpus,
                               **fault_report(host, cc, judge, log))
    sim = measured(*read_record(out))
    summary = with_crawl(observed_summary(cc, host.obs, judge, "processes+physics", report,
                                          [c.record() for c in log]), cfg, sim)
    summary.write(out / "summary.json")
    return summary


def _bridge_command(cfg: RunConfig, host: Host, out: Path) -> list[str]:
    # Paths as --option=PATH: a relative --out such as "-x" is not taken for an option.
    cmd = [sys.executable, "-m", "sim_bridge", "--robot", host.robot, f"--shape={out / 'shape.txt'}",
           f"--light={cfg.consensus.light.spec()}",
           "--friction", repr(cfg.body.ground_friction), f"--out={out}", "--deadline", repr(cfg.deadline)]
    for e in host.connect_for_children:
        cmd += ["--connect", e]
    if host.credentials is not None:
        cmd += host.credentials.args(BRIDGE_USER)
    if cfg.params_file is not None:
        cmd.append(f"--params={cfg.params_file}")
    if cfg.gui:
        cmd.append("--gui")
    for e in cfg.events:
        cmd.append(f"--event={e.spec()}")
    if cfg.consensus.shape.parts > 1:
        cmd.append("--parts")
    return cmd
