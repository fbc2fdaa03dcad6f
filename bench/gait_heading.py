"""How well the two-field gait walks toward a heading between the axes, per scheme.

    .venv/bin/python -m bench.gait_heading [--shapes line-1 pair-along …] [--headings 0 22.5 45]
                                           [--schemes split full both shared full-matched]
                                           [--cycles 4] [--repeats 1] [--offsets 1.5708 0]
                                           [--out FILE]

Each shape's World is driven in-process (no module processes, no consensus) from rest with
fixed coordinated phases: φx = π·col (east/west neighbours π apart, north/south ones in
step), φy = −π·row + offset (the other way round). ``offset`` is the one constant the
neighbour rules leave free between the two fields; it sets φy − φx (mod π) in every module,
and it matters: a quarter cycle (the default) walks much better than 0. The gait is
:func:`module_node.core.gait.heading_setpoints`; beside it, in the same run, the paper's
east gait (:func:`module_node.core.gait.setpoints`, phases φx) is the baseline, and the
north gait (phases φy) the speed ``full-matched`` corrects the heading by.

Measured from the centroid at whole cycles, over all cycles and over cycles 2…N (the
steady state), as orchestrator/summary.py's ``crawl_metrics`` measures a crawl but along
the heading h: speed along h and lateral drift (module sides per cycle; drift signed, + to
the left of h), the bearing walked, efficiency (metres along h per cycle over L), and the
robot's turn (degrees, + counter-clockwise). Prints JSON (and writes it to ``--out``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from module_node.core.compass import EAST, NORTH
from module_node.core.gait import HEADING_SCHEMES, heading_setpoints, setpoints
from module_node.shapes import resolve_shape
from sim_bridge.params import BodyParams
from sim_bridge.world import World, connect, disconnect

SHAPES = ("line-1", "pair-along", "square-3", "fig4", "comb")
HEADINGS_DEG = (0.0, 22.5, 45.0)
#: The core's schemes, and ``full`` given the heading corrected by this shape's own speeds
#: along the two axes (:func:`matched_heading`; an oracle no module has yet).
SCHEMES = HEADING_SCHEMES + ("full-matched",)
METRICS = ("along", "lateral", "bearing_deg", "efficiency", "turn_deg")


def coordinated_phases(shape, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(φx, φy) per module, each field at its desired offsets (phase.desired_offsets) for
    its gait, φx for east and φy for north, with φy shifted by ``offset``."""
    rows = np.array([r for r, _ in shape.cells], float)
    cols = np.array([c for _, c in shape.cells], float)
    return math.pi * cols, -math.pi * rows + offset


def drive(shape, gait, cycles: int, P: BodyParams) -> dict:
    """Walk ``shape`` from rest for ``cycles`` cycles, ``gait(theta)`` giving the (N, 8)
    setpoints; return the centroid (m) and the robot's yaw (rad) at every whole cycle."""
    client = connect()
    try:
        w = World(client, shape, P)
        ticks = int(round(cycles * P.cycle_seconds / P.tick))
        t = np.empty(ticks + 1)
        xy = np.empty((ticks + 1, 2))
        yaw = np.empty(ticks + 1)

        def record(i):
            pose = w.module_poses()
            t[i] = w.t
            xy[i] = pose[:, :2].mean(axis=0)
            yaw[i] = math.atan2(np.sin(pose[:, 2]).mean(), np.cos(pose[:, 2]).mean())

        record(0)
        t0 = time.perf_counter()
        for k in range(ticks):
            w.set_setpoints(gait(P.omega * k * P.tick))
            w.step(P.steps_per_tick)
            record(k + 1)
        wall = time.perf_counter() - t0
    finally:
        disconnect(client)
    bounds = np.arange(cycles + 1) * P.cycle_seconds
    yaw = np.unwrap(yaw)
    return {"xy": np.column_stack([np.interp(bounds, t, xy[:, 0]), np.interp(bounds, t, xy[:, 1])]),
            "yaw": np.interp(bounds, t, yaw), "wall_s": wall}


def metrics(xy: np.ndarray, yaw: np.ndarray, first: int, heading: float, P: BodyParams) -> dict:
    """Travel from whole cycle ``first`` to the last, per cycle, along heading h."""
    n = len(xy) - 1 - first
    u = np.array([math.cos(heading), math.sin(heading)])
    v = np.array([-u[1], u[0]])
    disp = xy[-1] - xy[first]
    return {"along": float(disp @ u) / n / P.side,
            "lateral": float(disp @ v) / n / P.side,
            "bearing_deg": math.degrees(math.atan2(disp[1], disp[0])),
            "efficiency": float(disp @ u) / n / P.max_extension,
            "turn_deg": math.degrees(float(yaw[-1] - yaw[first])),
            "per_cycle_along": [float(d @ u) / P.side for d in np.diff(xy[first:], axis=0)]}


def measure(shape, gait, heading: float, cycles: int, repeats: int, P: BodyParams) -> dict:
    """Median over ``repeats`` runs of every metric, over all cycles and the steady ones."""
    runs = [drive(shape, gait, cycles, P) for _ in range(repeats)]
    out = {"wall_s": round(float(np.median([r["wall_s"] for r in runs])), 2)}
    for key, first in (("all", 0), ("steady", 1)):
        ms = [metrics(r["xy"], r["yaw"], first, heading, P) for r in runs]
        out[key] = {m: round(float(np.median([x[m] for x in ms])), 4) for m in METRICS}
        out[key]["per_cycle_along"] = [round(float(x), 4) for x in np.median(
            [x["per_cycle_along"] for x in ms], axis=0)]
        out[key]["along_spread"] = round(float(np.ptp([x["along"] for x in ms])), 4)
    return out


def progress(r: dict) -> None:
    """One line on stderr per measurement, so a long run shows where it is."""
    a = r["all"]
    print(f"{r['shape']:>10} {r['scheme']:>12} h={r['heading_deg']:5.1f} offset {r['offset']}  "
          f"along {a['along']:.3f}  lateral {a['lateral']:+.3f}  bearing {a['bearing_deg']:6.1f}  "
          f"wall {r['wall_s']} s",
          file=sys.stderr, flush=True)


def matched_heading(h: float, east: float, north: float) -> float:
    """The heading to give ``full`` so that the walk bears h if each gait's stride is its
    stroke times its speed alone (``east``, ``north``): tan h' = tan h · east / north."""
    return math.atan2(math.sin(h) / north, math.cos(h) / east)


def bench(shapes, headings_deg, schemes, cycles: int, repeats: int, offsets) -> dict:
    P = BodyParams()
    L = P.max_extension
    results = []
    for name in shapes:
        shape = resolve_shape(name)
        phi_x, phi_y = coordinated_phases(shape)
        base = {}
        for label, d, phi, hd in (("paper-east", EAST, phi_x, 0.0), ("paper-north", NORTH, phi_y, 90.0)):
            base[label] = measure(shape, lambda th, d=d, phi=phi: setpoints(th, phi, d, L),
                                  math.radians(hd), cycles, repeats, P)
            results.append({"shape": name, "scheme": label, "heading_deg": hd, "offset": None,
                            **base[label]})
            progress(results[-1])
        east, north = base["paper-east"]["all"]["along"], base["paper-north"]["all"]["along"]
        for offset in offsets:
            phi_x, phi_y = coordinated_phases(shape, offset)
            for hd in headings_deg:
                h = math.radians(hd)
                for scheme in schemes:
                    given = matched_heading(h, east, north) if scheme == "full-matched" else h
                    rule = "full" if scheme == "full-matched" else scheme

                    def gait(th, given=given, rule=rule, phi_y=phi_y):
                        return heading_setpoints(th, phi_x, phi_y, given, L, rule)
                    r = measure(shape, gait, h, cycles, repeats, P)
                    for key in ("all", "steady"):
                        r[key]["ratio"] = round(r[key]["along"] / base["paper-east"][key]["along"], 4)
                    results.append({"shape": name, "scheme": scheme, "heading_deg": hd,
                                    "offset": round(offset, 4),
                                    "given_heading_deg": round(math.degrees(given), 3), **r})
                    progress(results[-1])
    return {"cycles": cycles, "repeats": repeats,
            "phases": "phi_x = pi*col, phi_y = -pi*row + offset (so phi_y - phi_x = offset mod pi)",
            "units": "along/lateral: module sides per cycle; efficiency: m per cycle / L; degrees",
            "ratio": "along over the paper east gait's along, same shape, same run",
            "results": results}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", nargs="+", default=list(SHAPES))
    ap.add_argument("--headings", nargs="+", type=float, default=list(HEADINGS_DEG), help="degrees")
    ap.add_argument("--schemes", nargs="+", choices=SCHEMES, default=list(SCHEMES))
    ap.add_argument("--cycles", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--offsets", nargs="+", type=float, default=[math.pi / 2],
                    help="φy − φx at the origin module, radians (one run per offset)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    a = ap.parse_args()
    if a.cycles < 2:
        ap.error("--cycles must be at least 2 (the steady state leaves out the first)")
    out = json.dumps(bench(a.shapes, a.headings, a.schemes, a.cycles, a.repeats, a.offsets), indent=1)
    if a.out:
        a.out.write_text(out + "\n", encoding="utf-8")
    print(out)


if __name__ == "__main__":
    main()
