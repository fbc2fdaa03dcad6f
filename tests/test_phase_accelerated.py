"""The accelerated phase rule (momentum on Alg. 1) and the diameter estimate it learns from.

The rule runs in the batch engine's message model (:class:`PhaseRun`): sync (every module
from the previous round's values), async (a fresh random order each round, latest values),
and either with message loss (a module keeps the last value it received). It passes the
rule what a module would hold: each neighbour's last phase, step and update time.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from module_node.core.phase import (
    DIAMETER_CAP, ESTIMATE_FIELDS, LEADER_TIMEOUT, DiameterEstimate, accelerated_update,
    default_alpha, desired_offsets, estimate_update, momentum, phase_update,
)
from module_node.shapes import Shape, random_shape, rows_filled
from orchestrator.engines.batch import Fleet, PhaseRun

def potential(shape: Shape, d: int) -> np.ndarray:
    """p with p_j − p_i = φ*_ij on every link (travel direction d): Alg. 1's fixed points
    are φ = p + c."""
    x, y = shape.positions.T
    return math.pi * {1: x, 2: -x, 3: y, 4: -y}[d]


def robot(shape, d, rng, mode, loss=0.0, rule="accelerated") -> PhaseRun:
    """One shape's modules from random phases, in the batch engine's message model."""
    return PhaseRun(Fleet.of([shape]), rng.uniform(0, 2 * math.pi, shape.n), np.full(shape.n, d),
                    default_alpha(shape.max_degree), mode, rng, rule, loss)


@st.composite
def shapes(draw, lo=2, hi=30):
    n = draw(st.integers(lo, hi))
    return random_shape(n, np.random.default_rng(draw(st.integers(0, 2**32 - 1))))


seeds = st.integers(0, 2**32 - 1)


# ---- the rule --------------------------------------------------------------------------

@settings(max_examples=60)
@given(shapes(), st.integers(1, 4), seeds, st.floats(0, 300), st.floats(-3, 3))
def test_without_momentum_it_is_alg1(shape, d, seed, dhat, lag):
    """φ_prev = φ and no neighbour step: exactly Alg. 1, whatever D̂ and lag say."""
    rng = np.random.default_rng(seed)
    nb = shape.neighbours
    present = nb >= 0
    phi = rng.uniform(-10, 10, shape.n)
    off = desired_offsets(np.full(shape.n, d))
    a = default_alpha(shape.max_degree)
    nphi = phi[np.where(present, nb, 0)]
    want = phase_update(phi, nphi, off, present, a)
    got = accelerated_update(phi, nphi, off, present, a, phi, np.full(shape.n, dhat),
                             neighbour_step=np.zeros(nb.shape), lag=np.full(nb.shape, lag))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@settings(max_examples=60)
@given(shapes(), st.integers(1, 4), st.floats(-50, 50), st.floats(0, 300))
def test_alg1_fixed_points_are_fixed(shape, d, c, dhat):
    """φ = p + c (rows π apart, side neighbours equal), at rest: nothing moves."""
    phi = potential(shape, d) + c
    nb = shape.neighbours
    present = nb >= 0
    off = desired_offsets(np.full(shape.n, d))
    got = accelerated_update(phi, phi[np.where(present, nb, 0)], off, present,
                             default_alpha(shape.max_degree), phi, np.full(shape.n, dhat),
                             neighbour_step=np.zeros(nb.shape), lag=np.ones(nb.shape))
    np.testing.assert_allclose(got, phi, rtol=0, atol=1e-9)


@settings(max_examples=40)
@given(shapes(4, 30), st.integers(1, 4), seeds, st.integers(0, 60))
def test_sync_sum_is_conserved_with_one_beta_and_no_clamp(shape, d, seed, dhat):
    """With φ(−1) = φ(0), one β for all, the smoothed step (a symmetric average) and
    lossless sync rounds, Σφ stays put (Σ of Alg. 1's steps is 0, Σ of the steps stays 0).
    The clamp is what can move it (not tested: it may)."""
    rng = np.random.default_rng(seed)
    nb = shape.neighbours
    present = nb >= 0
    j = np.where(present, nb, 0)
    off = desired_offsets(np.full(shape.n, d))
    a = default_alpha(shape.max_degree)
    phi = rng.uniform(-20, 20, shape.n)
    prev = phi.copy()
    total = phi.sum()
    for _ in range(40):
        new = accelerated_update(phi, phi[j], off, present, a, prev, np.full(shape.n, dhat),
                                 neighbour_step=(phi - prev)[j], clamp=False)
        prev, phi = phi, new
        assert phi.sum() == pytest.approx(total, abs=1e-8 * max(1.0, abs(total)))


@settings(max_examples=25)
@given(shapes(2, 30), st.integers(1, 4), seeds,
       st.sampled_from([("sync", 0.0), ("async", 0.0), ("async", 0.3)]))
def test_converges_to_alg1s_offsets(shape, d, seed, how):
    """From random phases, on a random shape, every link ends at its offset: ε/ε(0) below
    1e-6 within 60·(D+1) rounds, sync or async, lossless or with 30 % loss."""
    mode, loss = how
    r = robot(shape, d, np.random.default_rng(seed), mode, loss)
    e0 = r.errors()[0]
    for _ in range(60 * (shape.diameter + 1)):
        r.iterate()
        if r.errors()[0] <= 1e-6 * e0:
            break
    assert r.errors()[0] <= 1e-6 * e0
    y = r.phi - potential(shape, d)
    assert np.ptp(y) <= 1e-5 * max(1.0, e0)


@pytest.mark.parametrize("mode,loss", [("sync", 0.0), ("async", 0.0), ("async", 0.3)])
def test_faster_than_alg1_on_a_square(mode, loss):
    """10×10: 5 % of ε(0) in well under half Alg. 1's rounds (4 initialisations)."""
    shape = rows_filled(100)
    t = {}
    for rule in ("paper", "accelerated"):
        ts = []
        for seed in range(4):
            r = robot(shape, 1 + seed % 4, np.random.default_rng(seed), mode, loss, rule)
            e0 = r.errors()[0]
            for k in range(1, 2000):
                r.iterate()
                if r.errors()[0] < 0.05 * e0:
                    break
            ts.append(k)
        t[rule] = np.mean(ts)
    assert t["accelerated"] < 0.35 * t["paper"]


@settings(max_examples=25)
@given(shapes(3, 30), st.integers(1, 4), seeds, st.sampled_from(["sync", "async"]),
       st.floats(1, 100), st.booleans())
def test_a_faulty_neighbour_cannot_push_anyone_beyond_what_it_published(shape, d, seed, mode,
                                                                       amp, loss):
    """A module that never updates and publishes a fresh phase each round in c ± amp, a
    step of up to ±amp and lying estimate fields: every healthy y = φ − p stays within the
    range of the initial y and of every y it published (a maximum principle: its values
    are never amplified)."""
    rng = np.random.default_rng(seed)
    r = robot(shape, d, rng, mode, 0.3 if loss and mode == "async" else 0.0)
    p = potential(shape, d)
    bad = int(rng.integers(shape.n))
    c = r.phi[bad] - p[bad]
    draws = {}

    def lie(run):
        if run.iteration not in draws:
            draws[run.iteration] = {"phase": p[bad] + c + rng.uniform(-amp, amp),
                                    "step": rng.uniform(-amp, amp), "lead": 0, "hop": 0,
                                    "beat": int(rng.integers(0, 10**6)),
                                    "far": int(rng.integers(0, 10**6)),
                                    "dhat": int(rng.integers(0, 10**6))}
        return draws[run.iteration]

    r.frozen[bad] = True
    r.lie = lie
    y = r.phi - p
    lo, hi = y.min(), y.max()
    healthy = np.arange(shape.n) != bad
    for t in range(1, 150):
        r.iterate()
        lo, hi = min(lo, draws[t]["phase"] - p[bad]), max(hi, draws[t]["phase"] - p[bad])
        y = (r.phi - p)[healthy]
        assert y.min() >= lo - 1e-9 and y.max() <= hi + 1e-9
    assert np.all(momentum(r.estimate.diameter) <= momentum(DIAMETER_CAP))


@settings(max_examples=20)
@given(shapes(3, 30), st.integers(1, 4), seeds, st.sampled_from(["sync", "async"]))
def test_everyone_falls_in_step_with_a_stuck_neighbour(shape, d, seed, mode):
    """A module stuck at its phase (never updates, reports no step, its estimate frozen) is
    where everyone ends: within 150·(D+1) rounds every y is within 1e-4 of its y (the
    slowest case seen, a thin shape stuck in the middle, shrinks the error ×0.987 a round,
    Alg. 1 ×0.998)."""
    rng = np.random.default_rng(seed)
    r = robot(shape, d, rng, mode)
    stuck = int(rng.integers(shape.n))
    value = float(r.phi[stuck])
    r.frozen[stuck] = True
    r.lie = lambda run: {"phase": value, "step": 0.0}
    p = potential(shape, d)
    err = np.inf
    for t in range(1, 150 * (shape.diameter + 1)):
        r.iterate()
        if t % 25 == 0:
            err = np.abs((r.phi - p) - (value - p[stuck])).max()
            if err < 1e-4:
                break
    assert err < 1e-4


def test_non_finite_neighbour_values_are_not_heard():
    phi = np.array([1.0])
    off = np.zeros((1, 4))
    present = np.array([[True, True, False, False]])
    got = accelerated_update(phi, np.array([[np.nan, 2.0, 0, 0]]), off, present, 0.2, phi,
                             np.array([10]), neighbour_step=np.array([[0.0, np.inf, 0, 0]]))
    assert got[0] == 1.0  # neither neighbour is heard: nothing moves
    got = accelerated_update(phi, np.array([[np.nan, 2.0, 0, 0]]), off, present, 0.2, phi,
                             np.array([10]), neighbour_step=np.zeros((1, 4)))
    assert got[0] == pytest.approx(1.2)


def test_momentum_is_bounded_whatever_the_estimate():
    b = momentum([0, 1, 8, 38, 1e9, -5, np.nan, np.inf])
    assert b[0] == 0 and b[1] == pytest.approx(0.25) and b[2] == pytest.approx((8 / 9) ** 2)
    assert np.all(b <= momentum(DIAMETER_CAP)) and momentum(DIAMETER_CAP) < 1
    assert b[5] == 0 and b[6] == 0 and b[7] == 0  # a non-finite estimate counts as 0
    assert np.all(np.diff(momentum(np.arange(300))) >= 0)


# ---- the estimate ----------------------------------------------------------------------

def run_estimate(shape, ids, state, rounds, present=None, loss=0.0, rng=None):
    """Sync rounds of the estimate alone; returns the state after each round."""
    nb = shape.neighbours
    j = np.where(nb >= 0, nb, 0)
    present = nb >= 0 if present is None else present
    held = {f: getattr(state, f)[j].copy() for f in ESTIMATE_FIELDS}
    out = []
    for _ in range(rounds):
        ok = present if not loss else present & (rng.random(nb.shape) >= loss)
        for f in ESTIMATE_FIELDS:
            held[f] = np.where(ok, getattr(state, f)[j], held[f])
        state = estimate_update(state, ids, present, *(held[f] for f in ESTIMATE_FIELDS))
        out.append(state)
    return out


def settled(states, lead, value):
    """First round after which every module holds ``lead`` and D̂ = ``value`` for good."""
    bad = [t for t, s in enumerate(states, 1)
           if not ((s.lead == lead).all() and (s.dhat == value).all() and (s.diameter == value).all())]
    return (max(bad) + 1) if bad else 1


@settings(max_examples=60)
@given(shapes(1, 40), seeds)
def test_estimate_is_the_leaders_eccentricity_within_3_ecc_rounds(shape, seed):
    """From fresh states, sync and lossless: by round 3·ecc every module holds the smallest
    id as leader and D̂ = ecc(leader), and D/2 ≤ D̂ ≤ D."""
    ids = np.random.default_rng(seed).permutation(shape.n) + 7
    leader = int(np.argmin(ids))
    ecc = int(shape.distances(leader).max())
    states = run_estimate(shape, ids, DiameterEstimate.fresh(ids), 3 * ecc + 10)
    assert settled(states, ids.min(), ecc) <= max(3 * ecc, 1)
    assert shape.diameter / 2 <= ecc <= shape.diameter


@settings(max_examples=80)
@given(shapes(1, 40), seeds)
def test_estimate_recovers_from_any_state(shape, seed):
    """Corrupt every field of every module (leaders and remembered leaders among the real
    ids, huge beats): the estimate is right again within 4·(D + 1) + 160 rounds (measured
    worst in 1000 hypothesis examples: 4·(D + 1) + 111)."""
    rng = np.random.default_rng(seed)
    n = shape.n
    ids = rng.permutation(n)
    s0 = DiameterEstimate(rng.choice(ids, n), rng.integers(0, 60, n), rng.integers(0, 10**5, n),
                          rng.integers(0, 80, n), rng.integers(0, 100, n), rng.integers(0, 100, n),
                          *(x for _ in range(2) for x in (
                              rng.choice(np.append(ids, -1), n), rng.integers(0, 10**5, n),
                              rng.integers(0, 10**5, n), rng.integers(0, 3, n))))
    ecc = int(shape.distances(int(np.argmin(ids))).max())
    bound = 4 * (shape.diameter + 1) + 160
    assert settled(run_estimate(shape, ids, s0, bound + 40), ids.min(), ecc) <= bound


@settings(max_examples=40)
@given(shapes(3, 40), seeds)
def test_estimate_elects_again_when_the_leader_dies(shape, seed):
    """The leader goes (its neighbours stop hearing it): its followers time out and the next
    smallest id leads, within 12 + 2·D + 3·ecc(new leader) rounds."""
    rng = np.random.default_rng(seed)
    ids = rng.permutation(shape.n)
    dead = int(np.argmin(ids))
    rest = Shape("rest", tuple(c for i, c in enumerate(shape.cells) if i != dead))
    if (rest.distances(0) < 0).any():
        return  # the leader held the shape together
    states = run_estimate(shape, ids, DiameterEstimate.fresh(ids), 3 * shape.diameter + 5)
    keep = np.flatnonzero(np.arange(shape.n) != dead)
    nb = rest.neighbours
    new_ids = ids[keep]
    ecc = int(rest.distances(int(np.argmin(new_ids))).max())
    after = run_estimate(rest, new_ids, states[-1].take(keep), 400)
    assert settled(after, new_ids.min(), ecc) <= LEADER_TIMEOUT + 2 * shape.diameter + 3 * ecc + 2
    assert nb.shape[0] == len(keep)


def test_estimate_under_30_percent_loss_on_squares():
    rng = np.random.default_rng(3)
    for k in (5, 10, 20):
        shape = rows_filled(k * k)
        ids = np.arange(shape.n)
        states = run_estimate(shape, ids, DiameterEstimate.fresh(ids), 20 * k, loss=0.3, rng=rng)
        assert settled(states, 0, shape.diameter) <= 5 * shape.diameter


@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_estimate_when_the_leader_corner_restarts(loss):
    """10×10: the leader's 2×2 corner dies and comes back 20 rounds later with fresh states.
    Within 150 rounds of the restart everyone is back on leader 0 with D̂ = D. Meanwhile a
    phantom (an id that led for a round) may wander once through the robot, raising the
    hop counts of the few modules that carry it: D̂ > D for at most 8 modules at a time
    and 15 rounds in all (measured: 6 and 9 in sync, none with loss); no module exceeds
    twice D."""
    rng = np.random.default_rng(1)
    shape = rows_filled(100)
    nb = shape.neighbours
    j = np.where(nb >= 0, nb, 0)
    ids = np.arange(shape.n)
    corner = np.array([0, 1, 10, 11])
    alive = np.ones(shape.n, bool)
    s = DiameterEstimate.fresh(ids)
    held = {f: getattr(s, f)[j].copy() for f in ESTIMATE_FIELDS}
    seen = []
    for t in range(1, 281):
        if t == 80:
            alive[corner] = False
        if t == 100:
            alive[corner] = True
            s.put(corner, DiameterEstimate.fresh(corner))
            for f in ESTIMATE_FIELDS:
                held[f][corner] = 0
        present = (nb >= 0) & alive[j]
        ok = present & ((rng.random(nb.shape) >= loss) if loss else True)
        for f in ESTIMATE_FIELDS:
            held[f] = np.where(ok, getattr(s, f)[j], held[f])
        rows = np.flatnonzero(alive)
        s.put(rows, estimate_update(s.take(rows), ids[rows], present[rows],
                                    *(held[f][rows] for f in ESTIMATE_FIELDS)))
        seen.append(int((s.diameter[alive] > shape.diameter).sum()))
        assert s.diameter.max() <= 2 * shape.diameter
        if t == 250:
            assert (s.lead == 0).all() and (s.diameter == shape.diameter).all()
    assert max(seen) <= 8 and sum(k > 0 for k in seen) <= 15


def test_a_stuck_leader_is_not_followed_again_and_again():
    """The leader (id 0) freezes: it keeps publishing a fresh state (leader of itself, no
    beat) and never updates. Its followers time out and remember it, and its beat never
    rises, so they never take it again (measured 0 % of module-rounds after round 200;
    96 % without the records)."""
    shape = rows_filled(100)
    nb = shape.neighbours
    j = np.where(nb >= 0, nb, 0)
    ids = np.arange(shape.n)
    s = DiameterEstimate.fresh(ids)
    on = []
    for t in range(1, 801):
        if t == 61:
            s.put(np.array([0]), DiameterEstimate.fresh([0]))
        rows = ids[1:] if t > 60 else ids
        s.put(rows, estimate_update(s.take(rows), ids[rows], (nb >= 0)[rows],
                                    *(getattr(s, f)[j[rows]] for f in ESTIMATE_FIELDS)))
        if t > 200:
            on.append((s.lead[1:] == 0).mean())
    assert np.mean(on) < 0.05


# ---- the module protocol runs the same rule ----------------------------------------------

@pytest.mark.parametrize("rule", ["paper", "accelerated"])
def test_module_protocols_in_sync_rounds_are_the_batch_engines_iterations(rule):
    """fig4's 14 module protocols on the in-memory bus, sync rounds, everyone reading east:
    after every round each phase is the batch engine's (sync, lossless) to 1e-9, so the
    protocol passes the rule exactly what the engine does (neighbour phases, steps,
    estimate fields, lag 0)."""
    from module_node.protocol import ModuleProtocol, ProtocolConfig
    from module_node.shapes import resolve_shape
    from module_node.wire.messages import FacesMsg, SenseMsg
    from orchestrator.engines.bus import Bus

    shape = resolve_shape("fig4")
    phase0 = np.random.default_rng(7).uniform(0, 2 * math.pi, shape.n)
    alpha = default_alpha(shape.max_degree)
    protos = {i: ModuleProtocol(ProtocolConfig(module=i, period=1.0, alpha=alpha, phase_rule=rule,
                                               initial_phase=float(phase0[i])), 0.0)
              for i in range(shape.n)}
    bus = Bus(protos)
    bus.broadcast("faces", [FacesMsg(i, tuple(int(f) for f in shape.neighbours[i])).to_wire()
                            for i in range(shape.n)], 0.0)
    bus.broadcast("sense", [SenseMsg(i, (0.8, 0.2, 0.5, 0.5)).to_wire() for i in range(shape.n)], 0.0)
    engine = PhaseRun(Fleet.of([shape]), phase0, np.full(shape.n, 1), alpha, "sync",
                      np.random.default_rng(0), rule)
    for t in range(1, 61):
        bus.tick(float(t))
        engine.iterate()
        assert [p.seq for p in protos.values()] == [t] * shape.n
        got = np.array([protos[i].phase for i in range(shape.n)])
        np.testing.assert_allclose(got, engine.phi, rtol=0, atol=1e-9)
    if rule == "accelerated":
        assert [int(protos[i].estimate.diameter[0]) for i in range(shape.n)] == \
            engine.estimate.diameter.tolist()


@pytest.mark.parametrize("mode,loss", [("sync", 0.0), ("async", 0.0), ("async", 0.3)])
@pytest.mark.parametrize("victims", [[45], [0, 1, 10, 11]], ids=["middle", "leader-corner"])
def test_back_in_step_after_modules_die_and_restart(mode, loss, victims):
    """Three 10×10 robots in step; ``victims`` die, and 20 rounds later restart with fresh
    phases, no momentum and fresh estimates (the leader's corner: the estimate must elect
    again). Both rules fall back in step (ε below 5 % of ε just after the restart), the
    accelerated one in fewer rounds than Alg. 1 in every robot, and every module ends with
    the same D̂ = D."""
    shape = rows_filled(100)
    fleet = Fleet.of([shape] * 3)
    dead = (fleet.starts[:, None] + np.array(victims)[None]).ravel()
    rounds = {}
    for rule in ("paper", "accelerated"):
        rng = np.random.default_rng(5)
        r = PhaseRun(fleet, rng.uniform(0, 2 * math.pi, fleet.modules),
                     np.repeat([1, 3, 4], shape.n), default_alpha(shape.max_degree), mode, rng, rule, loss)
        e0 = r.errors()
        while (r.errors() >= 0.05 * e0).any():
            r.iterate()
        for _ in range(20):
            r.iterate()
        r.kill(dead)
        for _ in range(20):
            r.iterate()
        r.restart(dead, rng.uniform(0, 2 * math.pi, dead.size))
        e1 = r.errors()
        t = np.full(3, -1)
        for k in range(1, 2000):
            r.iterate()
            t = np.where((t < 0) & (r.errors() < 0.05 * e1), k, t)
            if (t > 0).all():
                break
        rounds[rule] = t
        if rule == "accelerated":
            for _ in range(150):
                r.iterate()
            assert (r.estimate.diameter == shape.diameter).all()
    assert (rounds["accelerated"] > 0).all() and (rounds["accelerated"] < rounds["paper"]).all(), rounds
