"""What the physics' record of a run says, measured: how each latching's new joints came
into step, and each robot's track at the end. Pure functions over the record
(:mod:`sim_bridge.record`), the same whichever engine ran the physics."""
from __future__ import annotations

import numpy as np

from module_node.core import desired_offsets, phase_error
from module_node.core.phase import TARGET_RATIO
from module_node.shapes import components, topology


def _fields(held: dict, k: int, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A latching's modules' phase fields at its ``k``-th step, each as (φ over the robot
    of ``n`` modules, offsets (n, 4)): the paper's gait, φ with each module's offsets from
    its own direction; the heading gait (every module sent φy), φx and φy, each with its
    field's own offsets."""
    from module_node.rounds import FIELD_DIRECTIONS, world_field_offsets

    mods = held["modules"]
    phi, d = np.zeros(n), np.zeros(n, dtype=np.int64)
    phi[mods], d[mods] = held["phase"][k], held["direction"][k]
    phy = held.get("phase_y")
    if phy is None or any(v is None for v in phy[k]):
        return [(phi, desired_offsets(d))]
    phi_y, robot = np.zeros(n), np.zeros(n, dtype=np.int64)
    phi_y[mods] = phy[k]
    if "robot_turn" in held:
        robot[mods] = held["robot_turn"][k]
    return [(f, world_field_offsets("heading", i, d, robot))
            for i, f in enumerate((phi, phi_y)[:len(FIELD_DIRECTIONS)])]


def joint_errors(merge: dict, n: int) -> list[list[float]]:
    """A latching's ε over its new joints at each control step from the one it latched in,
    one value per phase field (the paper's gait: one, each module's offsets from its own
    direction; the heading gait: φx and φy, each its own), from the phases its modules held."""
    joints = topology(np.full((n, 4), -1), (), merge["joints"])
    return [[round(float(phase_error(phi, joints, off)), 6) for phi, off in _fields(merge, k, n)]
            for k in range(len(merge["phase"]))]


def merge_report(merges: list[dict], n: int) -> list[dict]:
    """Per latching (as the record holds it, of a robot of ``n`` modules): when, its
    modules and joints, the control steps (one consensus round each) until ε over the new
    joints fell below 5 % of its value when they latched, in every phase field (None:
    never), the offset error across each joint at the end (wrapped to ±π, radians; the
    worse field's under the heading gait), and ε at every step (``joint_error``, summed
    over the fields; ``joint_error_fields``, each field's)."""
    out = []
    for m in merges:
        e = np.array(joint_errors(m, n)).reshape(len(m["phase"]), -1)
        e0 = e[0]
        with np.errstate(invalid="ignore", divide="ignore"):
            low = np.where(e0 > 0, e / np.where(e0 > 0, e0, 1.0) < TARGET_RATIO, True).all(axis=1)
        hit = next((k for k in range(len(e)) if low[k]), None)
        fields = _fields(m, len(m["phase"]) - 1, n)  # at the end
        wrapped = []
        for a, sa, b, sb in m["joints"]:
            worst = 0.0
            for phi, off in fields:
                d = phi[b] - phi[a] - off[a, sa]
                worst = max(worst, float(abs((d + np.pi) % (2 * np.pi) - np.pi)))
            wrapped.append(round(worst, 6))
        report = {"t": m["t"], "modules": m["modules"], "joints": [[a, b] for a, _, b, _ in m["joints"]],
                  "rounds_to_coordinate": hit, "offset_error_rad": wrapped,
                  "joint_error": [round(float(x), 6) for x in e.sum(axis=1)]}
        if e.shape[1] > 1:
            report["joint_error_fields"] = e.tolist()
        out.append(report)
    return out


def part_tracks(frames: dict, faces) -> list[dict]:
    """The robots at the end (modules joined by closed connectors, ``faces`` the final
    neighbours), each with its centroid (t, x, y) at every recorded frame."""
    nb = np.asarray(faces)
    n = len(nb)
    centres = [q.mean(axis=1) for q in frames["outlines"]]  # each module's centre, per frame
    out = []
    for comp in components(nb, set(range(n))):
        mine = set(comp)
        track = [[round(float(t), 6), float(np.mean([c[m, 0] for m in range(n) if m in mine])),
                  float(np.mean([c[m, 1] for m in range(n) if m in mine]))] for t, c in zip(frames["t"], centres)]
        out.append({"modules": comp, "centroids": [[round(v, 7) for v in c] for c in track]})
    return out


def mean_angle(angles) -> float | None:
    """The circular mean (radians) of ``angles`` (radians; NaN or None: left out), None if
    none is left: the heading gait's mean heading, in the summary and the pictures."""
    a = np.array([np.nan if x is None else x for x in np.ravel(angles)], float)
    a = a[np.isfinite(a)]
    return float(np.angle(np.exp(1j * a).mean())) if len(a) else None


def field_errors(frames: dict) -> dict | None:
    """The heading gait's two phase fields over the run: at every recorded frame, ε of each
    field (its own fixed offsets) over the joints of that frame, and each over its value at
    the first frame; None unless every module sent φy throughout."""
    from module_node.rounds import world_field_offsets

    phy = frames.get("phase_y")
    if phy is None or not len(phy) or not np.isfinite(phy).all():
        return None
    n = phy.shape[1]
    robot = frames.get("robot_turn")
    robot = np.zeros((len(phy), n), np.int64) if robot is None or not len(robot) else np.asarray(robot)
    eps = np.array([[phase_error(phi, nb, world_field_offsets("heading", f, np.zeros(n), r))
                     for f, phi in enumerate((px, py))]
                    for px, py, nb, r in zip(frames["phase"], phy, frames["faces"], robot)])
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(eps[0] > 0, eps / eps[0], 0.0)
    return {"t": [round(float(t), 6) for t in frames["t"]], "epsilon": eps.round(6).tolist(),
            "ratio": ratio.round(6).tolist()}


def measured(account: dict, frames: dict) -> dict:
    """The physics' account (``sim.json``) with its latchings measured (``merges``), the
    robots at the end with their tracks (``parts``) and, under the heading gait, the phase
    fields' errors (``fields``), as the summary takes them."""
    n = len(account["faces"])
    robot = frames.get("robot_turn")
    return {**account, "merges": merge_report(account["merges"], n), "parts": part_tracks(frames, account["faces"]),
            "fields": field_errors(frames),
            "robot_turns": None if robot is None or not len(robot) else np.asarray(robot)[-1].tolist()}
