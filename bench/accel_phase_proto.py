"""Prototype: Alg. 1 (``paper``) against the accelerated phase rule (``accelerated``: Alg. 1's
step plus heavy-ball momentum whose β each module learns from a flooded diameter estimate).

Both rules run on the same initialisations (phases uniform in [0, 2π), a travel direction
uniform in 1-4), through the same message model, and t_min (first round with
ε(t)/ε(0) < 5 %) is compared. Modes:

* ``sync``   — every module updates every round from the previous round's values;
* ``async``  — as the batch engine's async: each round every module updates once, in a fresh
  random order per robot, from the latest values;
* ``loss30`` — sync, but each message is lost with probability 0.3; a module uses the last
  value it received from that neighbour;
* ``stale``  — 4 ticks a round; each module updates on its own timer (period 2–6 ticks) from
  the newest value it has received; each tick, each link delivers the sender's state as it
  was 1–4 ticks before (so values are up to a round old), 30 % of them lost.

Every message carries the phase and, for the accelerated rule, the estimate's four fields.

    OMP_NUM_THREADS=1 nice -n 19 python -m bench.accel_phase_proto [--sizes 25,100,400,900]
        [--modes sync,async,loss30,stale] [--inits 8] [--seed 0] [--faults]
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
MODES = ("sync", "async", "loss30", "stale")
FIELDS = ("phi", "lead", "hop", "beat", "far", "v", "at")
TICKS = {"sync": 1, "async": 1, "loss30": 1, "stale": 4}
LOSS = {"sync": 0.0, "async": 0.0, "loss30": 0.3, "stale": 0.3}


class World:
    """``inits`` copies of one shape (a :class:`Fleet`), each module with its phase, its
    previous phase, its estimate, and what it holds of each neighbour (the last message it
    received on that face)."""

    def __init__(self, shape: Shape, inits: int, seed: int, rule: str, mode: str,
                 accel_kw: dict | None = None, ids: np.ndarray | None = None):
        self.shape, self.rule, self.mode = shape, rule, mode
        self.fleet = Fleet.of([shape] * inits)
        f = self.fleet
        self.M, self.N = f.modules, shape.n
        init_rng = np.random.default_rng([seed, 0])  # the same for both rules
        self.rng = np.random.default_rng([seed, 1])  # schedules and losses
        self.phase_rng = np.random.default_rng([seed, 2])  # fresh phases of restarted modules
        self.nb = f.neighbours
        self.j = np.where(self.nb >= 0, self.nb, 0)
        self.ids = np.tile(np.arange(self.N) if ids is None else ids, inits).astype(np.int64)
        self.direction = np.repeat(init_rng.integers(1, 5, inits), self.N)
        self.offsets = desired_offsets(self.direction)
        self.alpha = default_alpha(shape.max_degree)
        self.phi = init_rng.uniform(0.0, 2 * math.pi, self.M)
        self.prev = self.phi.copy()  # φ(−1) = φ(0)
        self.est = DiameterEstimate.fresh(self.ids)
        self.alive = np.ones(self.M, bool)
        self.kw = dict(accel_kw or {})
        self.fixed_d = self.kw.pop("fixed_d", None)  # exploration: a known D̂ instead of the estimate
        self.x_stale = self.kw.pop("stale", None)
        self.x_err = self.kw.pop("err", False)
        self.x_extra = self.kw.pop("extra", 0)
        self.x_smooth = self.kw.pop("smoothv", False)
        self.x_cap = self.kw.pop("cap", 2.0)
        self.last_upd = np.zeros(self.M, np.int64)
        self.upd_time = np.zeros(self.M)  # when (in rounds) each module's phase was last set
        self.now = 0.0
        self.last_err = np.full(self.M, np.inf)
        self.faulty = None  # (mask, function tick -> published phase) of a faulty module
        self.frozen = np.zeros(self.M, bool)  # modules whose phase never updates (faulty)
        self.hist_len = 4 if mode == "stale" else 1
        self.hist = {k: np.repeat(self._field(k)[None], self.hist_len, axis=0) for k in FIELDS}
        self.held = {k: self._field(k)[self.j] for k in FIELDS}
        self.held_at = np.zeros(self.nb.shape, np.int64)  # send tick of the held message
        self.valid = self.nb >= 0  # something held of that face
        self.tick = 0
        self.next_at = self.rng.integers(0, TICKS[mode], self.M) if mode == "stale" else None

    def _field(self, k):
        if k == "phi":
            return self.published_phi()
        if k == "v":
            return self.phi - self.prev
        if k == "at":
            return self.upd_time
        return getattr(self.est, k)

    def published_phi(self):
        if self.faulty is None:
            return self.phi
        mask, fn = self.faulty
        return np.where(mask, fn(self.tick), self.phi)

    # ---- messages -----------------------------------------------------------------------
    def _deliver(self, rows):
        """Rows ``rows`` receive one message per face: the sender's state ``age`` ticks ago
        (1 tick, i.e. the latest before this tick, except in stale mode), unless lost."""
        nb = self.nb[rows]
        ok = (nb >= 0) & self.alive[self.j[rows]]
        loss = LOSS[self.mode]
        if loss:
            ok &= self.rng.random(nb.shape) >= loss
        if self.hist_len > 1:
            age = self.rng.integers(1, self.hist_len + 1, nb.shape)
            sent = self.tick - age
            ok &= sent > self.held_at[rows]
            slot = sent % self.hist_len
            src = self.j[rows]
            for k in FIELDS:
                h = self.held[k][rows]
                self.held[k][rows] = np.where(ok, self.hist[k][slot, src], h)
        else:
            sent = np.full(nb.shape, self.tick - 1)
            src = self.j[rows]
            for k in FIELDS:
                cur = self._field(k)
                self.held[k][rows] = np.where(ok, cur[src], self.held[k][rows])
        self.held_at[rows] = np.where(ok, sent, self.held_at[rows])
        self.valid[rows] |= ok

    def _publish_history(self):
        if self.hist_len > 1:
            s = self.tick % self.hist_len
            for k in FIELDS:
                self.hist[k][s] = self._field(k)

    # ---- updates ------------------------------------------------------------------------
    def _update(self, rows):
        rows = rows[self.alive[rows] & ~self.frozen[rows]]
        if rows.size == 0:
            return
        present = (self.nb[rows] >= 0) & self.valid[rows] & self.alive[self.j[rows]]
        nphi = self.held["phi"][rows]
        if self.rule == "paper":
            new = phase_update(self.phi[rows], nphi, self.offsets[rows], present, self.alpha)
        else:
            sub = estimate_update(self.est.take(rows), self.ids[rows], present,
                                  *(self.held[k][rows] for k in ("lead", "hop", "beat", "far")))
            self.est.put(rows, sub)
            scale = np.ones(rows.size)
            fresh = present & (self.held_at[rows] >= self.last_upd[rows, None])
            age = np.where(fresh, 0, self.tick - self.last_upd[rows, None])
            if self.x_stale == "frac":
                scale = fresh.sum(1) / np.maximum(present.sum(1), 1)
            elif self.x_stale == "all":
                scale = (fresh == present).all(1).astype(float)
            if self.x_err:
                e = np.abs(np.where(present, nphi - self.offsets[rows] - self.phi[rows, None], 0)).sum(1)
                scale = np.where(e > self.last_err[rows], 0.0, scale)
                self.last_err[rows] = e
            v_own = (self.phi[rows] - self.prev[rows])[:, None]
            shift = 0.0
            if self.x_extra == "own":
                shift = (age > 0) * v_own
            elif self.x_extra == "avg":
                shift = (age > 0) * 0.5 * (v_own + self.held["v"][rows])
            elif self.x_extra == "nb":
                shift = (age > 0) * self.held["v"][rows]
            elif self.x_extra == "align":
                lag = np.clip(self.upd_time[rows, None] - self.held["at"][rows], -self.x_cap, self.x_cap)
                shift = lag * self.held["v"][rows]
            elif self.x_extra == "b":
                from module_node.core.phase import momentum
                nphi = nphi + (age > 0) * momentum(sub.far, self.kw.get("gain", 2.0))[:, None] * self.held["v"][rows]
            elif self.x_extra:
                nphi = nphi + np.minimum(age, self.x_extra) * self.held["v"][rows]
            new = accelerated_update(self.phi[rows], nphi, self.offsets[rows], present,
                                     self.alpha, self.prev[rows],
                                     sub.far if self.fixed_d is None else np.full(rows.size, self.fixed_d),
                                     beta_scale=scale, shift=shift,
                                     neighbour_step=self.held["v"][rows] if self.x_smooth else None,
                                     **self.kw)
            self.last_upd[rows] = self.tick
        self.prev[rows] = self.phi[rows]
        self.phi[rows] = new
        self.upd_time[rows] = self.now

    def round(self):
        """One round: every live module updates once (on average, in stale mode)."""
        if self.mode in ("sync", "loss30"):
            rows = np.arange(self.M)
            self.tick += 1
            self.now = float(self.tick)
            self._deliver(rows)
            self._update(rows)
        elif self.mode == "async":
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
                self._publish_history()

    # ---- faults -------------------------------------------------------------------------
    def kill(self, modules):
        """Module ``modules`` (local ids, in every copy) die: no updates, no messages, and
        their neighbours see them gone (liveliness)."""
        g = (self.fleet.starts[:, None] + np.asarray(modules)[None]).ravel()
        self.alive[g] = False
        self.valid[np.isin(self.nb, g)] = False

    def restart(self, modules):
        """They come back with a fresh random phase, no past value and a fresh estimate."""
        g = (self.fleet.starts[:, None] + np.asarray(modules)[None]).ravel()
        self.alive[g] = True
        self.phi[g] = self.phase_rng.uniform(0.0, 2 * math.pi, g.size)
        self.prev[g] = self.phi[g]
        self.est.put(g, DiameterEstimate.fresh(self.ids[g]))
        self.valid[g] = False
        self.held_at[g] = self.tick

    # ---- measures -----------------------------------------------------------------------
    def eps(self):
        """ε per copy over the links between live modules (a faulty module's links count
        with its published phase)."""
        phi = self.published_phi()
        on = (self.nb >= 0) & self.alive[:, None] & self.alive[self.j]
        diff = phi[self.j] - phi[:, None] - self.offsets
        return self.fleet.per_robot_sum(np.abs(np.where(on, diff, 0.0)).sum(axis=1))


def run_tmin(shape, rule, mode, inits, seed, max_rounds, accel_kw=None, ids=None):
    w = World(shape, inits, seed, rule, mode, accel_kw, ids)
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
    return float(t.mean()) if (t >= 0).all() else None


def scaling_table(sizes, modes, inits, seed, extra_shapes=("fig4",)):
    rows = []
    shapes = [rows_filled(n) for n in sizes] + [resolve_shape(s) for s in extra_shapes]
    for mode in modes:
        for shape in shapes:
            cap = 4 * shape.n + 500
            t0 = time.time()
            res = {}
            for rule in RULES:
                t, _ = run_tmin(shape, rule, mode, inits, seed, cap)
                res[rule] = t
            p, a = mean_or_none(res["paper"]), mean_or_none(res["accelerated"])
            row = {"shape": shape.name, "N": shape.n, "diameter": shape.diameter, "mode": mode,
                   "inits": inits, "paper": p, "accelerated": a,
                   "ratio": (a / p) if (a is not None and p) else None,
                   "unconverged": {k: int((v < 0).sum()) for k, v in res.items()},
                   "accel_max": int(res["accelerated"].max()), "seconds": round(time.time() - t0, 1)}
            rows.append(row)
            print(fmt_row(row), flush=True)
    return rows


def fmt_row(r):
    f = (lambda x: f"{x:9.1f}" if x is not None else "      n/a")
    ratio = f"{r['ratio']:6.3f}" if r["ratio"] is not None else "   n/a"
    return (f"| {r['shape']:9s} | {r['N']:4d} | {r['mode']:6s} | {f(r['paper'])} | "
            f"{f(r['accelerated'])} | {ratio} |")


HEADER = ("| shape     |    N | mode   | t_min Alg.1 | t_min accel |  ratio |\n"
          "|-----------|------|--------|-------------|-------------|--------|")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="25,100,400,900")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--inits", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",") if s]
    modes = [m for m in args.modes.split(",") if m]
    print(HEADER, flush=True)
    rows = scaling_table(sizes, modes, args.inits, args.seed)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
