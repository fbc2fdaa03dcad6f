"""Probes behind docs/benchmarks.md's "what was tried" for a faster physics.

    .venv/bin/python -m bench.physics_probe walk SHAPE [--cycles 1] [--body '{"solver_iterations": 10}']
                                                 [--engine '{"constraintSolverType": 3}'] [--corners point]
    .venv/bin/python -m bench.physics_probe rigid [--k 8] [--steps 180]

``walk``: the World of ``SHAPE`` driven in-process by the gait (columns π apart, walking
east), with body parameters and PyBullet engine parameters overridden; prints the real-time
factor and the centroid's travel per cycle in module sides, so a cheaper setting can be
judged by how the robot walks as well as by its speed. ``--corners point`` replaces every
tie (3 rows each instead of 6, the same force limit): the squares may then shear, so it
bounds what any cheaper tie could save rather than being a body to use.

``rigid``: the bodies and ties of a square-K robot built as plain rigid bodies (PyBullet's
maximal coordinates) with fixed ties, stepped with the same solver settings; then the two
things the body needs from a rigid-body tie, checked on one pair: does it yield above its
``maxForce`` (the connectors do), and does moving its pivot move the body (an actuator)?
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace

import numpy as np
import pybullet as pb

from module_node.core import setpoints
from module_node.shapes import resolve_shape
from sim_bridge.params import BodyParams
from sim_bridge.world import World, connect, disconnect


def point_ties(client: int) -> int:
    """Replace every fixed tie in the world by a point-to-point tie with its force limit."""
    ids = [pb.getConstraintUniqueId(i, physicsClientId=client)
           for i in range(pb.getNumConstraints(physicsClientId=client))]
    for cid in ids:
        info = pb.getConstraintInfo(cid, physicsClientId=client)
        parent, parent_link, child, child_link, force = info[0], info[1], info[2], info[3], info[10]
        pb.removeConstraint(cid, physicsClientId=client)
        new = pb.createConstraint(parent, parent_link, child, child_link, pb.JOINT_POINT2POINT,
                                  [0, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=client)
        pb.changeConstraint(new, maxForce=force, physicsClientId=client)
    return len(ids)


def walk(shape_name: str, cycles: float, body: dict, engine: dict, corners: str = "fixed") -> dict:
    P = replace(BodyParams(), **body)
    shape = resolve_shape(shape_name)
    phases = np.array([math.pi * (c % 2) for _, c in shape.cells])
    client = connect()
    try:
        w = World(client, shape, P)
        if engine:
            pb.setPhysicsEngineParameter(physicsClientId=client, **engine)
        if corners == "point":
            point_ties(client)
        c0 = w.centroid()
        seconds = cycles * P.cycle_seconds
        t0 = time.perf_counter()
        for k in range(int(round(seconds / P.tick))):
            w.set_setpoints(setpoints(P.omega * k * P.tick, phases, 1, P.max_extension))
            w.step(P.steps_per_tick)
        wall = time.perf_counter() - t0
        travel = (w.centroid() - c0)[0] / P.side / cycles
        return {"shape": shape_name, "body": body, "engine": engine, "corners": corners,
                "rtf": round(seconds / wall, 3),
                "modules_per_cycle": round(float(travel), 3)}
    finally:
        disconnect(client)


def rigid(k: int, steps: int) -> dict:
    P = BodyParams()
    c = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -P.gravity, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=P.dt, numSolverIterations=P.solver_iterations,
                                     numNonContactInnerIterations=P.non_contact_inner_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c), physicsClientId=c)
        node = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=P.node_half, physicsClientId=c)
        housing = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=P.housing_half, physicsClientId=c)
        edges = sorted({e for r in range(k) for col in range(k)
                        for e in (("v", col + 1, -r), ("v", col, -r), ("h", col, -r + 1), ("h", col, -r))})
        nodes, z = {}, P.housing_half[2]
        for kind, i, j in edges:
            a = np.array([i, j], float) * P.side
            b = a + (np.array([P.side, 0.0]) if kind == "h" else np.array([0.0, P.side]))
            orn = pb.getQuaternionFromEuler([0, 0, 0 if kind == "h" else math.pi / 2])
            h = pb.createMultiBody(P.housing_mass, housing, basePosition=[*(a + b) / 2, z], baseOrientation=orn,
                                   useMaximalCoordinates=True, physicsClientId=c)
            for end, p in ((0, a), (1, b)):
                key = tuple(np.round(p / P.side).astype(int))
                foot = key not in nodes
                tip = pb.createMultiBody(P.rod_mass + (P.node_mass if foot else 0.0), node if foot else -1,
                                         basePosition=[*p, z], baseOrientation=orn, useMaximalCoordinates=True,
                                         physicsClientId=c)
                sign = -1.0 if end == 0 else 1.0
                cid = pb.createConstraint(h, -1, tip, -1, pb.JOINT_FIXED, [0, 0, 0], [sign * P.side / 2, 0, 0],
                                          [0, 0, 0], physicsClientId=c)
                pb.changeConstraint(cid, maxForce=P.actuator_force, physicsClientId=c)
                if foot:
                    nodes[key] = (tip, orn)
                    continue
                nbody, norn = nodes[key]
                rel = pb.multiplyTransforms([0, 0, 0], pb.invertTransform([0, 0, 0], norn)[1], [0, 0, 0], orn)[1]
                tie = pb.createConstraint(tip, -1, nbody, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 0],
                                          parentFrameOrientation=[0, 0, 0, 1], childFrameOrientation=rel,
                                          physicsClientId=c)
                pb.changeConstraint(tie, maxForce=P.corner_force, physicsClientId=c)
        for body in range(pb.getNumBodies(physicsClientId=c)):
            pb.changeDynamics(body, -1, activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c)
        counts = {"bodies": pb.getNumBodies(physicsClientId=c), "constraints": pb.getNumConstraints(physicsClientId=c)}
        t0 = time.perf_counter()
        for _ in range(steps):
            pb.stepSimulation(physicsClientId=c)
        rtf = steps * P.dt / (time.perf_counter() - t0)
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, 0, physicsClientId=c)
        box = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=P.housing_half, physicsClientId=c)
        anchor = pb.createMultiBody(0, box, basePosition=[0, 0, 1], useMaximalCoordinates=True, physicsClientId=c)
        moved = pb.createMultiBody(0.05, box, basePosition=[0.15, 0, 1], useMaximalCoordinates=True, physicsClientId=c)
        cid = pb.createConstraint(anchor, -1, moved, -1, pb.JOINT_FIXED, [0, 0, 0], [0.15, 0, 0], [0, 0, 0],
                                  physicsClientId=c)
        pb.changeConstraint(cid, [-0.05, 0, 0], maxForce=20.0, physicsClientId=c)  # pivot 5 cm further out
        for _ in range(60):
            pb.applyExternalForce(moved, -1, [100.0, 0, 0], [0, 0, 0], pb.WORLD_FRAME, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
        x = pb.getBasePositionAndOrientation(moved, physicsClientId=c)[0][0]
        return {"k": k, **counts, "rtf": round(rtf, 3),
                "tie_under_100N_with_maxForce_20_x_m": round(x, 4),
                "yields_above_maxForce": x > 0.2, "moved_pivot_moves_body": abs(x - 0.20) < 0.01}
    finally:
        pb.disconnect(physicsClientId=c)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    w = sub.add_parser("walk")
    w.add_argument("shape")
    w.add_argument("--cycles", type=float, default=1.0)
    w.add_argument("--body", type=json.loads, default={})
    w.add_argument("--engine", type=json.loads, default={})
    w.add_argument("--corners", choices=("fixed", "point"), default="fixed")
    r = sub.add_parser("rigid")
    r.add_argument("--k", type=int, default=8)
    r.add_argument("--steps", type=int, default=180)
    a = ap.parse_args()
    print(json.dumps(walk(a.shape, a.cycles, a.body, a.engine, a.corners) if a.what == "walk" else rigid(a.k, a.steps)))


if __name__ == "__main__":
    main()
