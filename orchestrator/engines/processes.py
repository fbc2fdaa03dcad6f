"""`amorph consensus --engine processes`: N module processes over zenoh, observed.

The orchestrator hosts the zenoh session (router mode, loopback, a free port) that every
module connects to, starts the module processes, waits for every liveliness token, then
publishes each module's faces and sensor readings and watches the states. It decides
nothing for a module: it only stops the run once it sees everyone agree and the phase
error ε below 5 % of its start (or at the timeout).
"""
from __future__ import annotations

import time
from pathlib import Path

from module_node.core.phase import TARGET_RATIO
from module_node.sensing import face_readings, grid_faces
from module_node.wire.config import run_settings
from module_node.wire.messages import RunMsg
from orchestrator.config import ConsensusConfig, ProcessOptions
from orchestrator.summary import ProcessReport, Summary, observed_summary
from orchestrator.supervision.faults import SETTLE_AFTER, Carried, carry_out, fault_report, restarter
from orchestrator.supervision.host import Host
from orchestrator.supervision.judge import Judge
from orchestrator.supervision.launch import ModuleLaunch, wait_for_modules


def run_processes(config: ConsensusConfig, opts: ProcessOptions, out: Path,
                  on_tick=None) -> Summary:
    """Run the robot as processes; returns the summary (also written to out/summary.json).

    ``on_tick(observation, judge, status)`` is called a few times a second (live view).
    Raises :class:`RunFailed` when a module crashes or the modules never come up; every
    child is stopped before this returns or raises.
    """
    shape = config.shape
    judge = Judge(config, opts.until)
    log: list[Carried] = []
    with Host(opts.robot, opts.listen, opts.connect, opts.zenoh_config, out, shape,
              config.mode == "sync", opts.secure) as host:
        launch = ModuleLaunch(robot=host.robot, connect=host.connect_for_children,
                              template=config.module_template(opts.period), prefix=opts.prefix,
                              link=opts.link, credentials=host.credentials)
        external = {"external": launch.external_args(shape, opts.external, config.sensor_faults)} \
            if opts.external else {}
        host.announce({"shape": shape.name, "modules": shape.n, "mode": config.mode, **external},
                      RunMsg(shape.to_text(), shape.name, run_settings(launch.template, config.sensor_faults),
                             launch.lease_ms))
        for i in opts.local_ids(shape.n):
            host.group.start(i, launch.command(shape, i, config.sensor_faults))
        pids = host.pids()
        # Ready = every module's liveliness token seen, within a deadline (external ones after).
        ready = wait_for_modules(host, set(range(shape.n)) - opts.external,
                                 opts.ready_deadline(shape.n), opts.external, opts.external_wait)
        publish_inputs = host.inputs_publisher(face_readings(config.light, *grid_faces(shape.positions)))
        publish_inputs()
        obs = host.obs
        last_inputs = t0 = time.monotonic()
        deadline = t0 + opts.timeout
        done_at = None
        status = "running"
        pending = list(config.process_faults)
        settle = None
        restart_cmd = restarter(launch, config)

        while True:
            now = time.monotonic()
            while pending and now - t0 >= pending[0].at:
                f = pending.pop(0)
                carry_out(f, host, judge, restart_cmd, log, round(time.monotonic() - t0, 4))
                host.sync = config.mode == "sync"  # rounds matter again
                done_at, status = None, f"after {f.spec()}"
                settle = (f, time.monotonic() + SETTLE_AFTER[f.kind], obs.latest.get(f.module))
            judge.live = host.live_modules() or judge.live
            if now - last_inputs >= opts.sense_interval:
                publish_inputs()  # faces too: a restarted module knows nothing yet
                last_inputs = now
            if settle is not None:  # judge again only once the fault has shown
                f, until, before = settle
                if f.kind in ("kill", "stop"):
                    shown = f.module not in judge.live
                else:  # restarted or continued: alive, and speaking again
                    shown = f.module in judge.live and obs.latest.get(f.module) is not before
                if time.monotonic() < until and not shown:
                    host.drain(0.05)
                    host.check_children()
                    continue
                settle = None
            host.drain(0.05)
            if done_at is None and judge.update(obs):
                done_at = time.monotonic()
                status = "converged" + (f", holding {opts.hold:g} s" if opts.hold else "")
                if not pending:
                    host.sync = False  # rounds are judged: keep only the latest states from now on
            elif done_at is not None:
                judge.ratio = judge.current_ratio(obs)  # the hold goes on: keep ε current
            host.check_children()
            if on_tick:
                on_tick(obs, judge, status)
            now = time.monotonic()
            if done_at is not None and now - done_at >= opts.hold and not pending:
                # Stop on a consistent picture: the latest phases (those reported as final)
                # must themselves be within 5 %; in sync mode they can straddle two rounds.
                r = judge.ratio if done_at == now else judge.current_ratio(obs)
                if opts.until == "direction" or (r is not None and r < TARGET_RATIO) \
                        or now - done_at >= opts.hold + 2.0:
                    break
            if done_at is None and now > deadline:
                status = "timed out"
                break
        report = ProcessReport(robot=host.robot, endpoint=host.listen[0], pids=pids, ready_seconds=ready,
                               wall_seconds=round((done_at or time.monotonic()) - t0, 3),
                               status="converged" if done_at else "timeout",
                               **fault_report(host, config, judge, log))
    summary = observed_summary(config, obs, judge, "processes", report, [c.record() for c in log])
    summary.write(out / "summary.json")
    return summary
