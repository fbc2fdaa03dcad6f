"""`amorph run` in one process, for experiments with many trials.

The same World, the same core functions, the same order of events per control step as the
bridge and the module processes in lockstep (sensors read, a consensus round per module,
then setpoints for each of the step's ticks, then the physics), and each module with its
own rng seeded as its process seeds it. So a synchronous run here gives the same
trajectory as ``amorph run --mode sync`` with the same seed (a test holds them to 1e-6);
only the scheduling differs, never the logic.
Asynchronous runs are not offered here: their timing is the processes' own.
"""
from __future__ import annotations

import math
import time

import numpy as np

from module_node.core import (
    NeighbourOffers, Reading, desired_offsets, direction_update, initial_direction_state,
    phase_update, step_setpoints,
)
from module_node.faults import apply_sensor_fault
from module_node.sensing import face_readings, perceive
from orchestrator.run import RunConfig, crawl_metrics
from sim_bridge.world import World, connect, disconnect


def _offers(shape, states, sensed):
    """NeighbourOffers of every module from the others' states (a batch of N)."""
    nb = shape.neighbours
    present = nb >= 0
    j = np.where(present, nb, 0)
    d = np.array([s.direction[0] for s in states])
    c = np.array([s.confidence[0] for s in states])
    t = np.array([s.tie[0] for s in states])
    q = np.array([s.seq[0] for s in states])
    return NeighbourOffers(present, np.where(present, nb, -1), d[j], c[j], t[j], sensed[j], q[j])


def run_in_process(cfg: RunConfig, settle: float = 0.5) -> dict:
    cc, P = cfg.consensus, cfg.body
    if cc.mode != "sync":
        raise ValueError("the in-process engine runs synchronous updates only")
    shape, n = cc.shape, cc.shape.n
    rngs = [np.random.default_rng([cc.seed, i]) for i in range(n)]
    faults = {f.module: f for f in cc.faults if f.kind != "clear"}
    client = connect(cfg.gui)
    try:
        world = World(client, shape, P)
        world.step(int(round(settle / P.dt)))
        t0 = world.t

        def read() -> Reading:
            raw = np.clip(face_readings(cc.light, *world.faces()), 0.0, 1.0)
            d, c = perceive(raw)
            out = [apply_sensor_fault(int(d[i]), float(c[i]), faults.get(i), rngs[i]) for i in range(n)]
            return Reading.of([o[0] for o in out], [o[1] for o in out])

        reading = read()
        states = [initial_direction_state(Reading(reading.direction[[i]], reading.confidence[[i]]))
                  for i in range(n)]
        phase = np.array([0.0 if cfg.phases == "synchronized" else rngs[i].uniform(0.0, 2.0 * math.pi)
                          for i in range(n)])
        nb = shape.neighbours
        present = nb >= 0
        j = np.where(present, nb, 0)
        centroids = [(0.0, *world.centroid())]
        wall0 = time.perf_counter()
        for k in range(0, cfg.ticks, P.control_ticks):  # control steps, as the bridge makes them
            reading = read()
            if k >= 1:  # a round per control step, as the clocked modules make it
                valid = reading.valid()
                sensed = np.array([s if v else np.nan for s, v in zip(reading.confidence, valid)])
                offers = _offers(shape, states, sensed)
                new = []
                for i in range(n):
                    sub = NeighbourOffers(*(getattr(offers, f)[[i]] for f in offers.__dataclass_fields__))
                    new.append(direction_update(states[i], Reading(reading.direction[[i]], reading.confidence[[i]]),
                                                sub, cc.params, rngs[i]))
                states = new
            d = np.array([s.direction[0] for s in states])
            if k >= 1 and cfg.phases == "coordinated":
                phase = phase_update(phase, phase[j], desired_offsets(d), present, cc.effective_alpha)
            n_k = min(P.control_ticks, cfg.ticks - k)
            t_k = round(world.t - t0, 9)
            sp = np.stack([step_setpoints(t_k, P.tick, n_k, phase[i], d[i], P.cycle_seconds, P.max_extension)
                           for i in range(n)])
            for i in range(n_k):
                world.set_setpoints(sp[:, i])
                world.step(P.steps_per_tick)
                centroids.append((world.t - t0, *world.centroid()))
        wall = time.perf_counter() - wall0
        final_dirs = {int(s.direction[0]) for s in states}
    finally:
        disconnect(client)
    agreed = len(final_dirs) == 1 and 0 not in final_dirs
    direction = next(iter(final_dirs)) if agreed else None
    metrics = crawl_metrics(centroids, direction, cfg.cycles, cfg.warmup, P)
    return {"engine": "in-process+physics", "shape": shape.name, "mode": cc.mode, "seed": cc.seed,
            "phases": cfg.phases, "friction": P.ground_friction, "cycles": cfg.cycles,
            "warmup_cycles": cfg.warmup, "agreed": agreed, "agreed_direction": direction,
            "travel_direction": direction, **metrics, "sim_seconds": world.t - t0,
            "real_time_factor": (world.t - t0) / wall if wall > 0 else None,
            "final_phases": [float(x) for x in phase]}
