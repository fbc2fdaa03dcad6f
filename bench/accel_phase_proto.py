"""Prototype: Alg. 1 (``paper``) against the accelerated phase rule (``accelerated``,
:func:`module_node.core.phase.accelerated_update` with the diameter estimate of
:func:`module_node.core.phase.estimate_update`), through one message model.

Both rules run on the same initialisations (phases uniform in [0, 2π), a travel direction
uniform in 1-4, per initialisation) and the mean t_min (first round with ε(t)/ε(0) < 5 %)
is compared. Modes:

* ``sync``   — every module updates every round from the previous round's values;
* ``async``  — as the batch engine's async: each round every module updates once, in a fresh
  random order per robot, from the latest values;
* ``loss30`` — sync, but each message is lost with probability 0.3; a module uses the last
  value it received from that neighbour;
* ``async30`` — async, and each message is lost with probability 0.3;
* ``stale``  — 4 ticks a round; each module updates on its own timer (2–6 ticks, 4 on
  average) from the newest value it holds; each tick each link delivers the sender's state
  as it was 1–4 ticks before, and 30 % of those deliveries are lost.

A message carries the phase, the sender's last step φ − φ_prev and when it was set (its
update time, which a real receiver would stamp on arrival with its own clock), and the
estimate's four fields (leader, hop, beat, far). The accelerated rule moves a held value
by (own last update time − the value's update time) of the sender's steps (``lag``).

    OMP_NUM_THREADS=1 nice -n 19 python -m bench.accel_phase_proto [--sizes 25,100,400,900]
        [--modes sync,async,loss30,async30,stale] [--inits 8] [--seed 0] [--ablations] [--faults]
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from module_node.core.phase import (
    TARGET_RATIO, DiameterEstimate, accelerated_update, default_alpha, desired_offsets,
    estimate_update, phase_update,
)
from module_node.shapes import Shape, resolve_shape, rows_filled
from orchestrator.engines.batch import Fleet

RULES = ("paper", "accelerated")
MODES = ("sync", "async", "loss30", "async30", "stale")
EST = ("lead", "hop", "beat", "far", "dhat")
FIELDS = ("phi", "step", "at") + EST
TICKS = {"sync": 1, "async": 1, "loss30": 1, "stale": 4, "async30": 1}
LOSS = {"sync": 0.0, "async": 0.0, "loss30": 0.3, "stale": 0.3, "async30": 0.3}

#: Ablations of the accelerated rule: what each switches off or fixes.
VARIANTS = {
    "accelerated": {},
    "no-align": {"align": False},
    "no-smooth": {"smoothing": 0.0},
    "no-clamp": {"clamp": False},
    "true-D": {"true_d": True},
    "random-ids": {"random_ids": True},
    "gain-2": {"gain": 2.0},
    "step-clip": {"step_clip": True},
}


class World:
    """``inits`` copies of one shape (a :class:`Fleet`): each module's phase, previous phase,
    estimate, update time, and what it holds of each face (the last message received)."""

    def __init__(self, shape: Shape, inits: int, seed: int, rule: str, mode: str,
                 variant: dict | None = None):
        v = dict(variant or {})
        self.shape, self.rule, self.mode = shape, rule, mode
        self.fleet = f = Fleet.of([shape] * inits)
        self.M, self.N = f.modules, shape.n
        init_rng = np.random.default_rng([seed, 0])  # phases and directions: both rules alike
        self.rng = np.random.default_rng([seed, 1])  # schedules and losses
        self.fault_rng = np.random.default_rng([seed, 2])  # restarts and faulty modules
        self.nb = f.neighbours
        self.j = np.where(self.nb >= 0, self.nb, 0)
        ids = np.arange(self.N)
        if v.pop("random_ids", False):
            ids = np.random.default_rng([seed, 3]).permutation(self.N) + 1000
        self.ids = np.tile(ids, inits).astype(np.int64)
        self.direction = np.repeat(init_rng.integers(1, 5, inits), self.N)
        self.offsets = desired_offsets(self.direction)
        self.alpha = default_alpha(shape.max_degree)
        self.phi = init_rng.uniform(0.0, 2 * math.pi, self.M)
        self.prev = self.phi.copy()  # φ(−1) = φ(0): no momentum at the start
        self.est = DiameterEstimate.fresh(self.ids)
        self.true_d = shape.diameter if v.pop("true_d", False) else None
        self.align = v.pop("align", True)
        self.kw = v  # gain, smoothing, clamp
        self.alive = np.ones(self.M, bool)
        self.frozen = np.zeros(self.M, bool)  # faulty: never updates itself
        self.faulty = None  # (mask, fn(world) -> dict of published fields) of faulty modules
        self.upd_time = np.zeros(self.M)  # when (rounds) each module's phase was set
        self.now = 0.0
        self.tick = 0
        self.hist_len = 4 if mode == "stale" else 1
        self.hist = {k: np.repeat(self.published(k)[None], self.hist_len, axis=0) for k in FIELDS}
        self.held = {k: self.published(k)[self.j] for k in FIELDS}
        self.held_at = np.zeros(self.nb.shape, np.int64)  # send tick of the held message
        self.valid = self.nb >= 0  # something is held of that face
        self.next_at = self.rng.integers(0, 4, self.M) if mode == "stale" else None

    # ---- what a module publishes -------------------------------------------------------
    def published(self, k):
        if k == "phi":
            out = self.phi
        elif k == "step":
            out = self.phi - self.prev
        elif k == "at":
            out = self.upd_time
        else:
            out = getattr(self.est, k)
        if self.faulty is not None:
            mask, fn = self.faulty
            lie = fn(self).get(k)
            if lie is not None:
                out = np.where(mask, lie, out)
        return out

    # ---- messages ----------------------------------------------------------------------
    def _deliver(self, rows):
        """Rows ``rows`` receive at most one message per face: the sender's state as of the
        end of the previous tick (or 1–4 ticks before, in stale mode), unless it is lost."""
        nb = self.nb[rows]
        src = self.j[rows]
        ok = (nb >= 0) & self.alive[src]
        if LOSS[self.mode]:
            ok &= self.rng.random(nb.shape) >= LOSS[self.mode]
        if self.hist_len > 1:
            sent = self.tick - self.rng.integers(1, self.hist_len + 1, nb.shape)
            ok &= sent > self.held_at[rows]  # keep the newest: an older one is ignored
            slot = sent % self.hist_len
            for k in FIELDS:
                self.held[k][rows] = np.where(ok, self.hist[k][slot, src], self.held[k][rows])
        else:
            sent = np.full(nb.shape, self.tick - 1)
            for k in FIELDS:
                self.held[k][rows] = np.where(ok, self.published(k)[src], self.held[k][rows])
        self.held_at[rows] = np.where(ok, sent, self.held_at[rows])
        self.valid[rows] |= ok

    def _record(self):
        if self.hist_len > 1:
            for k in FIELDS:
                self.hist[k][self.tick % self.hist_len] = self.published(k)

    # ---- updates -----------------------------------------------------------------------
    def _update(self, rows):
        rows = rows[self.alive[rows] & ~self.frozen[rows]]
        if rows.size == 0:
            return
        present = (self.nb[rows] >= 0) & self.valid[rows] & self.alive[self.j[rows]]
        held = {k: self.held[k][rows] for k in FIELDS}
        if self.rule == "paper":
            new = phase_update(self.phi[rows], held["phi"], self.offsets[rows], present, self.alpha)
        else:
            sub = estimate_update(self.est.take(rows), self.ids[rows], present,
                                  *(held[k] for k in EST))
            self.est.put(rows, sub)
            d = sub.diameter if self.true_d is None else np.full(rows.size, self.true_d)
            lag = (self.upd_time[rows, None] - held["at"]) if self.align else None
            new = accelerated_update(self.phi[rows], held["phi"], self.offsets[rows], present,
                                     self.alpha, self.prev[rows], d,
                                     neighbour_step=held["step"], lag=lag, **self.kw)
        self.prev[rows] = self.phi[rows]
        self.phi[rows] = new
        self.upd_time[rows] = self.now

    def round(self):
        """One round: every live module updates once (once on average, in stale mode)."""
        if self.mode in ("sync", "loss30"):
            self.tick += 1
            self.now = float(self.tick)
            rows = np.arange(self.M)
            self._deliver(rows)
            self._update(rows)
        elif self.mode in ("async", "async30"):
            self.tick += 1
            steps = self.fleet.orders(self.rng)
            for k, rows in enumerate(steps):
                self.now = self.tick - 1 + (k + 1) / len(steps)
                self._deliver(rows)
                self._update(rows)
        else:
            for _ in range(TICKS["stale"]):
                self.tick += 1
                self.now = self.tick / TICKS["stale"]
                self._deliver(np.arange(self.M))
                due = np.flatnonzero(self.next_at <= self.tick)
                self._update(due)
                self.next_at[due] = self.tick + self.rng.integers(2, 7, due.size)
                self._record()

    # ---- faults ------------------------------------------------------------------------
    def globals_of(self, modules):
        return (self.fleet.starts[:, None] + np.asarray(modules)[None]).ravel()

    def kill(self, modules):
        """``modules`` (local indices, in every copy) die: no updates, no messages; their
        neighbours see them gone (liveliness) and forget what they held of them."""
        g = self.globals_of(modules)
        self.alive[g] = False
        self.valid[np.isin(self.nb, g)] = False

    def restart(self, modules):
        """They come back with a fresh random phase, no past value, a fresh estimate, and
        holding nothing of their neighbours."""
        g = self.globals_of(modules)
        self.alive[g] = True
        self.phi[g] = self.fault_rng.uniform(0.0, 2 * math.pi, g.size)
        self.prev[g] = self.phi[g]
        self.upd_time[g] = self.now
        self.est.put(g, DiameterEstimate.fresh(self.ids[g]))
        self.valid[g] = False
        self.held_at[g] = self.tick

    # ---- measures ----------------------------------------------------------------------
    def eps(self, without=None):
        """ε per copy over the links between live modules, with the phases they publish
        (``without``: a mask of modules whose links are left out)."""
        phi = self.published("phi")
        on = (self.nb >= 0) & self.alive[:, None] & self.alive[self.j]
        if without is not None:
            on &= ~without[:, None] & ~without[self.j]
        diff = phi[self.j] - phi[:, None] - self.offsets
        return self.fleet.per_robot_sum(np.abs(np.where(on, diff, 0.0)).sum(axis=1))

    def potential(self):
        """p with p_j − p_i = φ*_ij on every link: y = φ − p is what Alg. 1 averages."""
        x, y = self.shape.positions.T
        along = {1: x, 2: -x, 3: y, 4: -y}
        return math.pi * np.concatenate([along[int(d)] for d in self.direction[self.fleet.starts]])


def run_tmin(shape, rule, mode, inits, seed, max_rounds, variant=None):
    w = World(shape, inits, seed, rule, mode, variant)
    e0 = w.eps()
    tmin = np.where(e0 <= 0, 0, -1)
    for r in range(1, max_rounds + 1):
        w.round()
        hit = (tmin < 0) & (w.eps() < TARGET_RATIO * e0)
        tmin[hit] = r
        if (tmin >= 0).all():
            break
    return tmin, w


def mean_or_none(t):
    t = np.asarray(t)
    return float(t.mean()) if t.size and (t >= 0).all() else None


def shapes_for(sizes, extra=("fig4",)):
    return [rows_filled(n) for n in sizes] + [resolve_shape(s) for s in extra]


def cap_for(shape):
    return 4 * shape.n + 500


def scaling_table(shapes, modes, inits, seed, variants=("accelerated",), out=print):
    rows = []
    for mode in modes:
        for shape in shapes:
            t0 = time.time()
            paper, _ = run_tmin(shape, "paper", mode, inits, seed, cap_for(shape))
            for name in variants:
                acc, _ = run_tmin(shape, "accelerated", mode, inits, seed, cap_for(shape),
                                  VARIANTS[name])
                p, a = mean_or_none(paper), mean_or_none(acc)
                row = {"shape": shape.name, "N": shape.n, "diameter": shape.diameter,
                       "mode": mode, "variant": name, "inits": inits, "paper": p,
                       "accelerated": a, "ratio": (a / p) if (a is not None and p) else None,
                       "paper_unconverged": int((paper < 0).sum()),
                       "accel_unconverged": int((acc < 0).sum()),
                       "accel_max": int(acc.max()), "paper_max": int(paper.max()),
                       "seconds": round(time.time() - t0, 1)}
                rows.append(row)
                out(fmt_row(row))
    return rows


def fmt_row(r):
    def f(x, unconv):
        return f"{x:11.1f}" if x is not None else f"{'(' + str(unconv) + ' unconv.)':>11s}"
    ratio = f"{r['ratio']:6.3f}" if r["ratio"] is not None else "   n/a"
    return (f"| {r['shape']:8s} | {r['N']:4d} | {r['mode']:6s} | {f(r['paper'], r['paper_unconverged'])} | "
            f"{f(r['accelerated'], r['accel_unconverged'])} | {ratio} |"
            + (f" {r['variant']}" if r["variant"] != "accelerated" else ""))


HEADER = ("| shape    |    N | mode   | t_min Alg.1 | t_min accel |  ratio |\n"
          "|----------|------|--------|-------------|-------------|--------|")


# ---- fault scenarios ---------------------------------------------------------------------

def restart_scenario(shape, rule, mode, inits, seed, victims, down=20):
    """Converge, kill ``victims``, wait ``down`` rounds, restart them with fresh phases:
    rounds from the restart until ε < 5 % of ε just after it (−1 if not within cap), and
    whether every live module ends with the same D̂."""
    w = World(shape, inits, seed, rule, mode)
    e0 = w.eps()
    for r in range(cap_for(shape)):
        w.round()
        if (w.eps() < TARGET_RATIO * e0).all():
            break
    for _ in range(20):
        w.round()
    w.kill(victims)
    for _ in range(down):
        w.round()
    w.restart(victims)
    e1 = w.eps()
    t = np.full(inits, -1)
    for r in range(1, cap_for(shape) + 1):
        w.round()
        t = np.where((t < 0) & (w.eps() < TARGET_RATIO * e1), r, t)
        if (t >= 0).all():
            break
    far = w.est.diameter.reshape(inits, -1)
    return t, bool((far == far[:, :1]).all()), int(far.max())


def faulty_scenario(shape, rule, mode, inits, seed, kind, module, rounds=300, amp=50.0):
    """A faulty module that never updates and publishes: ``stuck`` its initial phase;
    ``wild`` a fresh phase uniform in c ± amp every round (c its initial y), a step of up
    to ±amp and estimate fields that lie (leader 0, far up to 10⁶); ``runaway`` c + t/2.
    Returns, over the run, the largest excursion of a healthy module's y = φ − p beyond the
    range [min, max] of the initial y and of every y the faulty module published so far,
    and the final ε/ε(0) over the links between healthy modules (stuck: they should
    converge to it; wild, runaway: they cannot, and this says how far off they stay)."""
    w = World(shape, inits, seed, rule, mode)
    g = w.globals_of([module])
    mask = np.zeros(w.M, bool)
    mask[g] = True
    w.frozen[g] = True
    p = w.potential()
    c = (w.phi - p)[g]
    c_all = np.zeros(w.M)
    c_all[g] = c
    fr = w.fault_rng

    cache = {}

    def lies(world):
        """What the faulty modules publish this tick (one message per tick, however often
        it is read)."""
        if cache.get("tick") == world.tick:
            return cache["out"]
        t = world.now
        if kind == "stuck":
            out = {"phi": p + c_all, "step": np.zeros(world.M)}
        elif kind == "runaway":
            out = {"phi": p + c_all + 0.5 * t, "step": np.full(world.M, 0.5)}
        else:
            out = {"phi": p + c_all + fr.uniform(-amp, amp, world.M),
                   "step": fr.uniform(-amp, amp, world.M), "lead": np.zeros(world.M, np.int64),
                   "hop": np.zeros(world.M, np.int64), "beat": fr.integers(0, 10**6, world.M),
                   "far": fr.integers(0, 10**6, world.M), "dhat": fr.integers(0, 10**6, world.M)}
        cache.update(tick=world.tick, out=out)
        return out

    w.faulty = (mask, lies)
    healthy = ~mask
    y0 = (w.phi - p).reshape(inits, -1)
    lo, hi = y0.min(axis=1), y0.max(axis=1)
    e0 = w.eps(mask)
    worst = 0.0
    for r in range(rounds):
        w.round()
        yf = (lies(w)["phi"] - p)[g]
        lo, hi = np.minimum(lo, yf), np.maximum(hi, yf)
        y = (w.phi - p).reshape(inits, -1)
        h = healthy.reshape(inits, -1)
        over = np.maximum(np.where(h, y, -np.inf).max(axis=1) - hi, lo - np.where(h, y, np.inf).min(axis=1))
        worst = max(worst, float(over.max()))
    return worst, float((w.eps(mask) / e0).max())


def fault_tables(inits, seed, out=print):
    res = {"restart": [], "faulty": []}
    sq = rows_filled(100)
    out("\nKill and restart on square-10 (rows-100): rounds from the restart until ε < 5 % of ε"
        " just after it (mean over inits); all D̂ equal at the end; D̂")
    out("| victims | mode | Alg.1 | accelerated | D̂ equal | D̂ |")
    out("|---|---|---|---|---|---|")
    for victims, label in (([45], "module 45 (middle)"), ([0], "module 0 (the leader)"),
                           ([0, 1, 10, 11], "modules 0,1,10,11 (leader corner)")):
        for mode in ("sync", "async", "loss30"):
            tp, _, _ = restart_scenario(sq, "paper", mode, inits, seed, victims)
            ta, same, dmax = restart_scenario(sq, "accelerated", mode, inits, seed, victims)
            res["restart"].append({"victims": victims, "mode": mode, "paper": tp.tolist(),
                                   "accelerated": ta.tolist(), "far_equal": same, "far": dmax})
            out(f"| {label} | {mode} | {mean_or_none(tp)} | {mean_or_none(ta)} | {same} | {dmax} |")
    out("\nA faulty module 45 on rows-100 (never updates; see faulty_scenario): largest excursion"
        " (rad) of a healthy y beyond the range of initial and published values; final ε/ε(0)"
        " over the links between healthy modules, after 300 rounds")
    out("| fault | mode | Alg.1 excursion | accel excursion | Alg.1 ε ratio | accel ε ratio |")
    out("|---|---|---|---|---|---|")
    for kind in ("stuck", "wild", "runaway"):
        for mode in ("sync", "async", "loss30"):
            wp, ep = faulty_scenario(sq, "paper", mode, inits, seed, kind, 45)
            wa, ea = faulty_scenario(sq, "accelerated", mode, inits, seed, kind, 45)
            res["faulty"].append({"kind": kind, "mode": mode, "paper": [wp, ep], "accelerated": [wa, ea]})
            out(f"| {kind} | {mode} | {wp:.3g} | {wa:.3g} | {ep:.3g} | {ea:.3g} |")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="25,100,400,900")
    ap.add_argument("--extra", default="fig4", help="named shapes to add (comma-separated)")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--inits", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ablations", action="store_true", help="also run every variant")
    ap.add_argument("--faults", action="store_true", help="also run the fault scenarios")
    ap.add_argument("--no-table", action="store_true")
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args()

    def out(line):
        print(line, flush=True)

    result = {"seed": args.seed, "inits": args.inits}
    shapes = shapes_for([int(s) for s in args.sizes.split(",") if s],
                        [s for s in args.extra.split(",") if s])
    modes = [m for m in args.modes.split(",") if m]
    if not args.no_table:
        out(HEADER)
        variants = tuple(VARIANTS) if args.ablations else ("accelerated",)
        result["table"] = scaling_table(shapes, modes, args.inits, args.seed, variants, out)
    if args.faults:
        result["faults"] = fault_tables(args.inits, args.seed, out)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)


if __name__ == "__main__":
    main()
