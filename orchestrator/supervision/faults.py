"""Process faults on a run of module processes (``kill``, ``stop``, ``cont``, ``restart``
ID@T): carrying them out, and afterwards who noticed what and how fast."""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

from module_node.faults import ProcessFault
from module_node.rounds import restart_seed
from orchestrator.summary import Detection, FaultRecord
from orchestrator.supervision.host import Host, query_infos
from orchestrator.supervision.judge import Judge
from orchestrator.supervision.launch import ModuleLaunch

# Seconds to let a process fault show before judging again: a kill is seen in milliseconds,
# a hang after the lease (1 s); a restarted or continued module needs to speak again.
SETTLE_AFTER = {"kill": 2.0, "stop": 2.5, "restart": 30.0, "cont": 5.0}
DETECTION_GRACE = 2.0  # seconds after the last fault before the detections are collected


@dataclass(frozen=True)
class Carried:
    """A process fault carried out: ``done_at`` on the run's own clock (wall seconds for
    consensus, sim seconds for physics runs), ``epoch`` on the machine's (as liveliness
    detections are stamped)."""

    fault: ProcessFault
    done_at: float
    epoch: float

    def record(self) -> FaultRecord:
        return FaultRecord(self.fault.spec(), self.fault.at, self.done_at)


def restarter(launch: ModuleLaunch, config):
    """The command that restarts module m: a fresh seed each time, so a new random phase."""
    restarts: dict[int, int] = {}

    def command(m: int) -> list[str]:
        restarts[m] = restarts.get(m, 0) + 1
        template = replace(launch.template, seed=restart_seed(config.seed, restarts[m]))
        return replace(launch, template=template).command(config.shape, m, config.sensor_faults)

    return command


def carry_out(fault: ProcessFault, host: Host, judge: Judge, restart_cmd, log: list[Carried],
              done_at: float) -> None:
    """Log a process fault, carry it out, and have the judge count afresh from here."""
    log.append(Carried(fault, done_at, time.time()))  # stamped before: a detection may beat the return
    host.apply(fault, restart_cmd)
    judge.rearm(host.obs)


def fault_report(host: Host, config, judge: Judge, log: list[Carried]) -> dict:
    """The process report's fault fields: who noticed which neighbour go or come back and
    how long after the fault on it, the updates each re-agreement took, who is alive, and
    the invalid messages dropped here and by every module."""
    infos = _infos_after_faults(host, config, log)
    return {"dropped_messages": host.dropped(infos),
            "detections": _detections(infos, log),
            "reagreement_iterations": judge.reagreement,
            "rephase_iterations": judge.rephase,
            "alive": sorted(host.live_modules())}


def _infos_after_faults(host: Host, config, log: list[Carried]) -> dict:
    """Every module's info, once each live neighbour of a module still down has reported
    losing it (or DETECTION_GRACE after the last fault, whichever is first)."""
    down = {f.module for f in config.process_faults} - host.live_modules()
    waiting_for = {(int(j), m) for m in down for j in config.shape.neighbours[m]
                   if j >= 0 and int(j) in host.live_modules()}
    deadline = (log[-1].epoch if log else 0.0) + DETECTION_GRACE
    while True:
        infos = query_infos(host.session, host.keys)
        noticed = {(i, nid) for i, info in infos.items() for nid, _, back in info.detections if not back}
        if waiting_for <= noticed or time.time() > deadline:
            return infos


def _detections(infos: dict, log: list[Carried]) -> list[Detection]:
    out = []
    for m, info in sorted(infos.items()):
        for nid, when, back in info.detections:
            before = [c for c in log if c.fault.module == nid and c.epoch <= when]
            out.append(Detection(m, nid, "back" if back else "lost",
                                 round(when - before[-1].epoch, 4) if before else None,
                                 before[-1].fault.spec() if before else None))
    return out
