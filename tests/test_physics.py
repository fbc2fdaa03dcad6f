"""The simulated body and gait (in-process, PyBullet DIRECT), and `amorph run` end to end."""
from __future__ import annotations

import csv
import json
import math
import os
import signal
import uuid
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest
from typer.testing import CliRunner

from module_node.core import DIRECTIONS, FACE_VECTORS, setpoints
from module_node.sensing import parse_light
from module_node.shapes import resolve_shape
from orchestrator.cli import app
from orchestrator.config import MAIN_JOB, RunConfig
from sim_bridge.params import BodyParams, load_params
from sim_bridge.world import World, connect, disconnect
from orchestrator.supervision.launch import module_processes, pid_alive, processes_of
from tests.helpers import read_json

P = BodyParams()


def crawl(shape_name, direction, phases, cycles=2, params=P):
    """Drive a World in-process with the gait core; (efficiency, drift fraction)."""
    client = connect()
    try:
        w = World(client, resolve_shape(shape_name), params)
        w.step(int(0.5 / params.dt))
        c0 = w.centroid()
        for k in range(int(round(cycles * params.cycle_seconds / params.tick))):
            w.set_setpoints(setpoints(params.omega * k * params.tick, np.asarray(phases, float),
                                      direction, params.max_extension))
            w.step(params.steps_per_tick)
        disp = w.centroid() - c0
    finally:
        disconnect(client)
    u = FACE_VECTORS[direction]
    along = float(disp @ u)
    return along / cycles / params.max_extension, abs(float(disp @ np.array([-u[1], u[0]]))) / abs(along)


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_one_module_crawls_each_way(direction):
    eff, drift = crawl("single", direction, [0.0])
    assert eff >= 0.5 and drift < 0.10, (eff, drift)


def test_coordinated_pair_beats_synchronized():
    coordinated, _ = crawl("pair-along", 1, [0.0, math.pi])
    synchronized, _ = crawl("pair-along", 1, [0.0, 0.0])
    assert coordinated >= 0.5 and coordinated > 3 * max(synchronized, 0.0), (coordinated, synchronized)


@pytest.mark.parametrize("shape_name", ["comb", pytest.param("ladder", marks=pytest.mark.slow)])
def test_synchronized_phases_stall_where_modules_are_joined_by_connectors(shape_name):
    """Fig. 8A on shapes whose columns are odd and symmetric: with rigid ties between modules
    they walked synchronized as one big module; the 2.5 N connectors slip instead. The comb
    (8 modules) by default; the ladder (13) is slow."""
    cells = resolve_shape(shape_name).cells
    coordinated, _ = crawl(shape_name, 1, [math.pi * (c % 2) for _, c in cells], cycles=3)
    synchronized, _ = crawl(shape_name, 1, [0.0] * len(cells), cycles=3)
    assert coordinated >= 0.5 and coordinated > 2 * max(synchronized, 0.0), (coordinated, synchronized)


def test_ties_between_modules_are_connectors_and_corners_are_stiff():
    client = connect()
    try:
        World(client, resolve_shape("pair-along"), P)  # its bodies live in the client
        limits = sorted(pb.getConstraintInfo(cid, physicsClientId=client)[10]
                        for cid in (pb.getConstraintUniqueId(k, physicsClientId=client)
                                    for k in range(pb.getNumConstraints(physicsClientId=client))))
        # 6 nodes, 7 links: 14 link ends, 6 of them carry their node, 8 are tied to it; the
        # shared edge's 2 ends tie module 1's horizontal links to nodes carried by module 0's.
        assert len(limits) == 8
        assert limits.count(P.inter_module_force) == 2 and limits.count(P.corner_force) == 6
    finally:
        disconnect(client)


def test_shared_edge_is_one_link_with_doubled_mass():
    client = connect()
    try:
        w = World(client, resolve_shape("pair-along"), P)
        # 2 modules × 4 links − 1 shared = 7 links; 6 nodes.
        assert len(w.link_keys) == 7 and len(w.node_keys) == 6
        shared = ("v", 1, 0)
        assert len(w.owners[shared]) == 2
        body = w.bodies[shared]
        assert pb.getDynamicsInfo(body, -1, physicsClientId=client)[0] == pytest.approx(2 * P.housing_mass)
        total = sum(pb.getDynamicsInfo(b, li, physicsClientId=client)[0]
                    for b in w.bodies.values() for li in range(-1, 4))
        assert total == pytest.approx(2 * P.module_mass)
    finally:
        disconnect(client)


def test_shared_end_takes_the_mean_and_a_dead_module_drives_nothing():
    client = connect()
    try:
        w = World(client, resolve_shape("pair-along"), P)
        sp = np.zeros((2, 8))
        sp[0, :] = 0.02
        sp[1, :] = 0.04
        w.set_setpoints(sp)
        shared = w.link_keys.index(("v", 1, 0))
        assert w.targets[shared] == pytest.approx([0.03, 0.03])
        w.set_setpoints(np.full((2, 8), 0.05), active=np.array([True, False]))
        assert w.targets[shared] == pytest.approx([0.05, 0.05])  # only module 0 drives it now
        only_b = w.link_keys.index(("v", 2, 0))  # module 1's east link
        assert w.targets[only_b] == pytest.approx([0.04, 0.04])  # held where it was
    finally:
        disconnect(client)


def test_in_process_runs_are_deterministic():
    def state():
        client = connect()
        try:
            w = World(client, resolve_shape("L"), P)
            for k in range(60):
                w.set_setpoints(setpoints(P.omega * k * P.tick, np.linspace(0, 3, 5), 1, P.max_extension))
                w.step(P.steps_per_tick)
            return w.state_vector()
        finally:
            disconnect(client)

    np.testing.assert_array_equal(state(), state())


def test_faces_follow_the_body():
    client = connect()
    try:
        w = World(client, resolve_shape("single"), P)
        centres, normals = w.faces()
        np.testing.assert_allclose(centres[0], [[0.5, 0], [-0.5, 0], [0, 0.5], [0, -0.5]], atol=1e-6)
        np.testing.assert_allclose(normals[0], FACE_VECTORS[1:], atol=1e-6)
    finally:
        disconnect(client)


def test_params_file(tmp_path):
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"ground_friction": 0.3, "max_extension": 0.05}))
    p = load_params(f)
    assert p.ground_friction == 0.3 and p.cycle_seconds == pytest.approx(4 * 0.05 / 0.023)
    f.write_text(json.dumps({"grond_friction": 0.3}))
    with pytest.raises(ValueError, match="unknown parameter"):
        load_params(f)
    f.write_text(json.dumps({"dt": -1}))
    with pytest.raises(ValueError, match="dt"):
        load_params(f)
    f.write_text(json.dumps({"vmax": True}))  # JSON true is not the number 1
    with pytest.raises(ValueError, match="vmax must be positive and finite, got True"):
        load_params(f)


# ---- amorph run: the bridge and module processes for real ----------------------------------

runner = CliRunner()


def amorph_run(out, *args):
    r = runner.invoke(app, ["run", "--out", str(out), *map(str, args)])
    assert r.exit_code == 0, r.output
    return read_json(out / "summary.json")


@pytest.mark.e2e
def test_run_crawls_toward_the_light_and_draws_it(tmp_path):
    s = amorph_run(tmp_path, "--shape", "L", "--light", "9,-1", "--cycles", 1, "--seed", 2)
    assert s["agreed"] and s["agreed_direction"] == 1 == s["travel_direction"]
    for key in ("cycles", "displacement_m", "speed_pct_body_per_cycle", "lateral_drift_m",
                "efficiency", "sim_seconds", "real_time_factor", "pids", "phase_error_ratio"):
        assert key in s, key
    assert s["displacement_m"] > 0 and s["efficiency"] >= 0.5
    assert s["speed_pct_body_per_cycle"] == pytest.approx(s["efficiency"] * P.max_extension / P.side * 100)
    assert s["late_ticks"] == 0
    rows = list(csv.DictReader(open(tmp_path / "trajectory.csv")))
    assert {r["module"] for r in rows} == {str(i) for i in range(5)}
    assert float(rows[-1]["x"]) > float(rows[0]["x"])
    from PIL import Image

    gif = Image.open(tmp_path / "run.gif")
    assert gif.n_frames > 10
    gif.seek(gif.n_frames - 1)
    colours = {c for _, c in gif.convert("RGB").getcolors(1 << 16)}
    assert len(colours) > 3  # background, outlines, light and module colours
    png = Image.open(tmp_path / "final.png")
    assert png.size[0] > 300
    assert not any(pid_alive(p) for p in s["pids"] if p)
    assert module_processes(s["robot"]) == []


@pytest.mark.e2e
def test_a_relative_out_that_starts_with_a_dash_is_a_folder_to_every_process(tmp_path, monkeypatch):
    """The bridge and the modules get paths as --option=PATH, so "-x" is not an option."""
    monkeypatch.chdir(tmp_path)
    s = amorph_run(Path("-x"), "--shape", "single", "--cycles", 1, "--warmup", 0, "--no-pictures")
    assert s["cycles"] == 1 and (tmp_path / "-x" / "trajectory.csv").is_file()


@pytest.mark.parametrize("args, what", [
    (["--friction", "-1"], "--friction: must be a number > 0"),
    (["--params", "nosuch.json"], "--params: nosuch.json: cannot read JSON"),
    (["--shape", "line-3", "--fault", "kill:2@1000"], "--fault kill:2@1000: due at 1000 s, after the run ends"),
    (["--shape", "line-3", "--event", "detach:0-1@1000"], "--event detach:0-1@1000: due at 1000 s"),
    (["--cycles", "0"], "--cycles"),
    (["--phases", "wild"], "wild"),
    (["--shape", "nosuch"], "--shape"),
    (["--light-path", "1,2@3;2,2@1"], "--light-path"),
    (["--physics-cpu", "4096"], "--physics-cpu 4096: this command may use CPUs"),
    (["--physics-cpu", "0", "--engine", "inprocess"], "--physics-cpu needs module processes"),
])
def test_run_bad_input_exits_2(tmp_path, args, what):
    base = ["run", "--out", str(tmp_path / "o")]
    if "--shape" not in args:
        base += ["--shape", "L"]
    r = runner.invoke(app, base + args)
    assert r.exit_code == 2 and what in r.output, r.output


@pytest.mark.e2e
def test_in_process_engine_matches_the_processes(tmp_path):
    """Same seed, sync, lockstep: the one-process engine and the real processes walk the
    same path (they run the same module protocol and physics step, tick for tick). Once,
    with both rules away from the paper's: either rule is the same protocol code in both
    engines, and a setting lost on its way to a module process shows here."""
    from module_node.faults import parse_fault
    from orchestrator.config import ConsensusConfig
    from orchestrator.engines.inprocess import run_in_process

    direction, phase_rule = "adaptive", "accelerated"
    cc = ConsensusConfig(shape=resolve_shape("L"), mode="sync", light=parse_light("9,-1"), seed=3,
                         faults=(parse_fault("sensor:4:stuck:1.0:south"),), direction=direction,
                         phase_rule=phase_rule)
    mine = run_in_process(RunConfig(consensus=cc, cycles=1, warmup=0), tmp_path / "mine").to_dict()
    theirs = amorph_run(tmp_path / "theirs", "--shape", "L", "--light", "9,-1", "--seed", 3, "--cycles", 1,
                        "--warmup", 0, "--fault", "sensor:4:stuck:1.0:south", "--no-pictures",
                        "--direction", direction, "--phase-rule", phase_rule, "--gait", "paper")
    assert mine["phase_rule"] == theirs["phase_rule"] == phase_rule
    assert mine["agreed_direction"] == theirs["agreed_direction"] == 1
    for key in ("displacement_m", "lateral_drift_m", "phase_error_ratio"):
        assert mine[key] == pytest.approx(theirs[key], abs=1e-6), key
    assert mine["direction_iterations"] == theirs["direction_iterations"]
    assert mine["phase_t_min"] == theirs["phase_t_min"]
    np.testing.assert_allclose([m["final"]["phase"] for m in mine["modules"]],
                               [m["final"]["phase"] for m in theirs["modules"]], atol=1e-6)
    track = [np.loadtxt(tmp_path / who / "trajectory.csv", delimiter=",", skiprows=1) for who in ("mine", "theirs")]
    assert track[0].shape == track[1].shape
    np.testing.assert_allclose(track[0], track[1], atol=1e-6, rtol=0)


@pytest.mark.e2e
def test_long_control_steps_reach_the_bridge(tmp_path):
    """Control steps of 12 ticks: every setpoint message holds 96 values, and the bridge
    still decodes each one in time (a refused one shows as a late tick)."""
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"control_ticks": 12}))
    s = amorph_run(tmp_path / "run", "--shape", "single", "--light", "east", "--cycles", 1,
                   "--warmup", 0, "--no-pictures", "--params", f)
    assert s["late_ticks"] == 0 and s["efficiency"] > 0.5, (s["late_ticks"], s["efficiency"])


@pytest.mark.e2e
def test_a_noisy_sensor_run_is_reproducible_from_its_seed(tmp_path):
    """The same seed in lockstep (sync, the default) walks the same trajectory over real
    processes, a noisy sensor included. Noise is drawn once per round from the sensor's own
    stream; it used to draw from the consensus stream on every sense message, whose number
    depends on the wall clock."""
    runs = []
    for k in range(2):
        amorph_run(tmp_path / str(k), "--shape", "square-2", "--fault", "sensor:1:noise:0.05",
                   "--seed", 3, "--cycles", 1, "--warmup", 0, "--mode", "sync", "--no-pictures")
        runs.append(np.loadtxt(tmp_path / str(k) / "trajectory.csv", delimiter=",", skiprows=1))
    assert runs[0].shape == runs[1].shape
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-6, rtol=0)


def test_in_process_engine_takes_no_process_faults(tmp_path):
    from module_node.faults import parse_fault
    from orchestrator.config import ConsensusConfig
    from orchestrator.engines.inprocess import run_in_process

    cc = ConsensusConfig(shape=resolve_shape("pair-along"), faults=(parse_fault("sensor:0:stuck:0.5"),
                                                                   parse_fault("kill:1@2")))
    with pytest.raises(ValueError, match="no processes to fault"):
        run_in_process(RunConfig(consensus=cc, cycles=1, warmup=0))
    r = runner.invoke(app, ["run", "--engine", "inprocess", "--shape", "pair-along", "--fault", "kill:1@2",
                            "--out", str(tmp_path)])
    assert r.exit_code == 2 and "needs module processes" in r.output


@pytest.mark.e2e
def test_in_process_engine_from_the_cli(tmp_path):
    s = amorph_run(tmp_path, "--engine", "inprocess", "--shape", "pair-along", "--light", "east",
                   "--cycles", 1, "--warmup", 0, "--seed", 2)
    assert s["engine"] == "in-process+physics" and s["agreed_direction"] == 1 and s["efficiency"] > 0.5
    assert (tmp_path / "run.gif").is_file() and (tmp_path / "trajectory.csv").is_file()
    # Another run into the same --out without pictures: the first run's are not left beside it.
    s = amorph_run(tmp_path, "--engine", "inprocess", "--shape", "single", "--light", "west",
                   "--cycles", 1, "--warmup", 0, "--no-pictures")
    assert s["shape"] == "single" and (tmp_path / "trajectory.csv").is_file()
    assert not (tmp_path / "run.gif").exists() and not (tmp_path / "final.png").exists()


@pytest.mark.e2e
def test_a_bad_status_message_is_counted(tmp_path):
    import zenoh

    from module_node.transport import ZenohOptions, open_session
    from module_node.wire.keys import Keys
    from tests.helpers import start_amorph, wait_for

    p = start_amorph("run", "--shape", "square-2", "--cycles", 1, "--warmup", 0, "--no-pictures",
                     "--out", tmp_path)
    try:
        run = wait_for(lambda: read_json(tmp_path / "run.json"), 60, "run.json")
        with open_session(ZenohOptions(mode="client", connect=(run["endpoint"],))) as s:
            pub = s.declare_publisher(Keys(run["robot"]).sim_status(), reliability=zenoh.Reliability.RELIABLE)
            # The orchestrator hears the status key before it starts any process, so junk
            # put once it matches arrives long before the physics can be done.
            wait_for(lambda: pub.matching_status.matching, 30, "the orchestrator to hear the status key")
            for junk in (b"", b"\x93\x01\x02\x03", b"\x81\xa1v\x01"):
                pub.put(junk)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    finally:
        if p.poll() is None:
            p.kill()
    s = read_json(tmp_path / "summary.json")
    assert s["dropped_messages"] == 3 and s["late_ticks"] == 0


@pytest.mark.e2e
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_run_ended_by_a_signal_leaves_no_process(tmp_path, signum):
    """SIGTERM (``kill``, ``timeout``, a batch scheduler) stops every process of the run, as
    Ctrl-C does, and exits 143. SIGKILL cannot be handled: then the modules and the physics
    see that whoever started them is gone, and stop themselves."""
    from module_node.transport import ZenohOptions, open_session
    from module_node.wire.keys import Keys
    from orchestrator.supervision.host import query_states
    from tests.helpers import start_amorph, wait_for

    robot = "k" + uuid.uuid4().hex[:10]
    earlier = {"summary.json": "{}", "trajectory.csv": "t\n", "run.gif": "GIF", "logs/module-0.log": "log",
               "notes.txt": "the user's own"}  # an earlier run's results in the same --out
    for name, text in earlier.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text(text)
    p = start_amorph("run", "--shape", "square-2", "--cycles", 50, "--warmup", 0, "--no-pictures",
                     "--robot", robot, "--out", tmp_path)
    try:
        run = wait_for(lambda: read_json(tmp_path / "run.json"), 60, "run.json")
        with open_session(ZenohOptions(mode="client", connect=(run["endpoint"],))) as s:
            # Walking, not starting: every module has made its control steps with the physics.
            wait_for(lambda: len(states := query_states(s, Keys(robot))) == 4
                     and min(st.seq for st in states.values()) > 10, 120, "every module past 10 steps")
        assert len(module_processes(robot)) == 4 and processes_of(robot, "sim_bridge")
        p.send_signal(signum)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    if signum == signal.SIGTERM:
        assert p.returncode == 143 and "terminated: every process was stopped" in err, err
        kept = tmp_path  # the earlier run is back, whole, and nothing of the stopped one
        assert not (tmp_path / "frames.npz").exists() and not (tmp_path / ".previous-run").exists()
    else:
        assert p.returncode == -signal.SIGKILL
        kept = tmp_path / ".previous-run"  # put back when the next run into this --out starts
    assert (tmp_path / "notes.txt").read_text() == earlier.pop("notes.txt")
    assert {name: (kept / name).read_text() for name in earlier} == earlier
    wait_for(lambda: not module_processes(robot) and not processes_of(robot, "sim_bridge"), 30,
             "no module process and no physics process left")


@pytest.mark.e2e
def test_a_light_west_of_the_origin_and_a_light_that_moves(tmp_path):
    """A light at negative x reaches the bridge (its --light once looked like an option to
    it); a moving one is where its path says in every recorded frame."""
    s = amorph_run(tmp_path / "w", "--shape", "single", "--light", "-3,0", "--cycles", 1, "--warmup", 0,
                   "--no-pictures")
    assert s["light"] == "-3,0" and s["agreed_direction"] == 2 and s["displacement_m"] > 0
    s = amorph_run(tmp_path / "p", "--shape", "single", "--light-path", "3,0@0;-3,0@5", "--cycles", 1,
                   "--warmup", 0)
    assert s["light"] == "3,0@0;-3,0@5"
    f = np.load(tmp_path / "p" / "frames.npz")
    want = np.column_stack([np.interp(f["t"], [0, 5], [3, -3]), np.zeros(len(f["t"]))])
    np.testing.assert_allclose(f["light_xy"], want, atol=1e-9)


def test_pipelined_control_steps_ask_one_step_ahead():
    """Lockstep: each step's clock, answered before it is simulated. Pipelined: step 0's
    clock and then the next step's before each step is simulated (sensors read now), so the
    modules answer step k+1 while the physics runs step k; nothing after the last step."""
    from dataclasses import replace

    from module_node.wire.messages import ClockMsg
    from sim_bridge.task import PhysicsTask

    P = replace(BodyParams(), pipelined=True)
    client = connect()
    try:
        task = PhysicsTask(World(client, resolve_shape("single"), P), parse_light("east"), P)
        total = 10  # ticks: steps of 4, 4 and 2
        seen = []
        while task.tick < total:
            now, ahead = task.asks(total)
            seen.append(tuple(None if m is None else (ClockMsg.from_wire(m).tick, ClockMsg.from_wire(m).ticks)
                              for m in (now, ahead)))
            task.step({}, set(), total)
        assert seen == [((0, 4), (4, 4)), (None, (8, 2)), (None, None)]
        assert ClockMsg.from_wire(PhysicsTask(World(client, resolve_shape("single"), P), parse_light("east"),
                                              P).ahead(total)).time == pytest.approx(4 * P.tick)
        lock = PhysicsTask(World(client, resolve_shape("single"), BodyParams()), parse_light("east"), BodyParams())
        assert lock.asks(total)[1] is None and ClockMsg.from_wire(lock.asks(total)[0]).tick == 0
    finally:
        disconnect(client)


class _Silent:
    """A carrier over which module 0 is live and never answers; ``more``: whether it says
    more may still come (a wire) or that all was delivered as it was told (the bus)."""

    def __init__(self, more: bool):
        self.acts, self.more, self.told, self.waits = {}, more, [], 0

    def live(self):
        return {0}

    def tell(self, senses, clock, first):
        from module_node.wire.messages import ClockMsg
        self.told.append((ClockMsg.from_wire(clock).tick, first))

    def wait(self, timeout):
        self.waits += 1
        return self.more

    def stepped(self):
        pass


def test_the_loop_waits_for_a_silent_module_until_the_deadline_and_not_where_nothing_more_can_come():
    """The one control-step loop: each step's clock goes out (the first marked first); a
    live module that never answers makes every step late, after polling until the deadline
    over a wire, at once over a carrier that has delivered everything; a frame is recorded
    every ``record_every`` ticks and at the end."""
    from sim_bridge.task import LoopSettings, PhysicsTask

    client = connect()
    try:
        for more in (True, False):
            carrier = _Silent(more)
            task = PhysicsTask(World(client, resolve_shape("single"), P), parse_light("east"), P,
                               LoopSettings(settle=0.0, deadline=0.05, record_every=3))
            waited = task.run(carrier, 8)["wait_seconds"]
            assert carrier.told == [(0, True), (4, False)] and task.late == 2 and task.tick == 8
            if more:  # each step gave up only once its deadline had passed
                assert waited >= 2 * 0.05, waited
            else:  # asked once per step, never waited
                assert carrier.waits == 2, carrier.waits
            assert task.frames()["t"] == pytest.approx([0, 3 * P.tick, 6 * P.tick, 8 * P.tick])
    finally:
        disconnect(client)


@pytest.mark.parametrize("bad, what", [({"settle": -1.0}, "settle"), ({"deadline": 0.0}, "deadline"),
                                       ({"record_every": 0}, "record_every"), ({"record_every": 2.5}, "record_every")])
def test_loop_settings_refuse_what_cannot_run(bad, what):
    from sim_bridge.task import LoopSettings

    with pytest.raises(ValueError, match=what):
        LoopSettings(**bad)


def test_a_latching_is_measured_from_the_phases_its_modules_held():
    """Module 0's east face latches to module 1's west face, both walking east: ε over the
    joint is |φ1 − φ0 − π| + |φ0 − φ1 + π|, 2π at first and 0.1 a step later (< 5 %), and
    the offset left across the joint at the end is 0.05."""
    from orchestrator.measure import merge_report

    merge = {"t": 4.0, "joints": [[0, 0, 1, 1]], "modules": [0, 1], "phase": [[0.0, 0.0], [0.0, math.pi - 0.05]],
             "direction": [[1, 1], [1, 1]]}
    (m,) = merge_report([merge], 3)
    assert m["joint_error"] == [round(2 * math.pi, 6), 0.1] and m["rounds_to_coordinate"] == 1
    assert m["offset_error_rad"] == [0.05] and m["joints"] == [[0, 1]] and m["modules"] == [0, 1]


def test_a_latching_under_the_heading_gait_is_measured_in_both_fields():
    """The same joint under the heading gait: φx wants π across it (east–west neighbours
    front and back), φy wants 0 (side by side). φx goes 2π → 0.1 and φy 2 → 0.04: both
    below 5 % of their start a step later, ε summed and per field, and the joint's worse
    field's offset left at the end (0.05). With φy still 1 apart it never counts."""
    from orchestrator.measure import merge_report

    merge = {"t": 4.0, "joints": [[0, 0, 1, 1]], "modules": [0, 1], "phase": [[0.0, 0.0], [0.0, math.pi - 0.05]],
             "phase_y": [[0.0, 1.0], [0.0, 0.02]], "direction": [[1, 1], [1, 1]]}
    (m,) = merge_report([merge], 2)
    assert m["joint_error_fields"] == [[round(2 * math.pi, 6), 2.0], [0.1, 0.04]]
    assert m["joint_error"] == [round(2 * math.pi + 2.0, 6), 0.14] and m["rounds_to_coordinate"] == 1
    assert m["offset_error_rad"] == [0.05]
    (m,) = merge_report([{**merge, "phase_y": [[0.0, 1.0], [0.0, 1.0]]}], 2)
    assert m["rounds_to_coordinate"] is None and m["offset_error_rad"] == [1.0]


@pytest.mark.e2e
def test_pipelined_in_process_engine_matches_the_processes(tmp_path):
    """Pipelined control steps, a light that jumps behind the robot at 2 s: the one-process
    engine and the real processes walk the same path (1e-6), and it is not lockstep's path
    (the modules sense one control step earlier than they act). The processes run with the
    physics on a CPU of its own (--physics-cpu): it ran there alone, the modules on the
    others, and this process may use every CPU again afterwards."""
    from dataclasses import replace

    from module_node.sensing import parse_light_path
    from orchestrator.config import ConsensusConfig
    from orchestrator.engines.inprocess import run_in_process

    path = "6,-1@0;6,-1@2;-6,-1@2.1"
    params = tmp_path / "pipe.json"
    params.write_text('{"pipelined": true}')
    cc = ConsensusConfig(shape=resolve_shape("L"), mode="sync", light=parse_light_path(path), seed=3, **MAIN_JOB)
    for who, body in (("mine", replace(BodyParams(), pipelined=True)), ("lockstep", BodyParams())):
        run_in_process(RunConfig(consensus=cc, cycles=1, warmup=0, body=body), tmp_path / who)
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[-1]
    theirs = amorph_run(tmp_path / "theirs", "--shape", "L", "--light-path", path, "--seed", 3, "--cycles", 1,
                        "--warmup", 0, "--no-pictures", "--params", params, "--physics-cpu", cpu)
    assert theirs["cpus"] == {"physics": [cpu], "modules": allowed[:-1]}
    assert sorted(os.sched_getaffinity(0)) == allowed
    mine = read_json(tmp_path / "mine" / "summary.json")
    assert mine["body"]["pipelined"] is True and theirs["body"]["pipelined"] is True
    assert mine["direction_history"] == theirs["direction_history"]
    assert {h["direction"] for h in mine["direction_history"]} >= {1, 2}  # it turned round
    for key in ("displacement_m", "lateral_drift_m", "phase_error_ratio"):
        assert mine[key] == pytest.approx(theirs[key], abs=1e-6), key
    track = {who: np.loadtxt(tmp_path / who / "trajectory.csv", delimiter=",", skiprows=1)
             for who in ("mine", "theirs", "lockstep")}
    np.testing.assert_allclose(track["mine"], track["theirs"], atol=1e-6, rtol=0)
    assert np.abs(track["mine"] - track["lockstep"]).max() > 1e-4


def test_detach_splits_the_shared_link_and_nodes_and_keeps_everything_where_it_was():
    """line-6, 2-3 detached mid-gait: one link more (the shared one split in two, each of
    its own module's mass), two nodes more, the same total mass, every body where it was,
    and faces that no longer name each other; an uncut world is built as before."""
    client = connect()
    try:
        shape = resolve_shape("line-6")
        w = World(client, shape, P)
        phases = np.array([math.pi * (c % 2) for _, c in shape.cells])
        for k in range(20):
            w.set_setpoints(setpoints(P.omega * k * P.tick, phases, 1, P.max_extension))
            w.step(P.steps_per_tick)
        links, nodes = len(w.link_keys), len(w.node_keys)
        assert (w.neighbours() == shape.neighbours).all()
        poses = {k: pb.getBasePositionAndOrientation(b, physicsClientId=client) for k, b in w.bodies.items()}
        w.detach(2, 3)
        assert (len(w.link_keys), len(w.node_keys)) == (links + 1, nodes + 2)
        total = sum(pb.getDynamicsInfo(b, li, physicsClientId=client)[0] for b in w.bodies.values()
                    for li in range(-1, 4))
        assert total == pytest.approx(shape.n * P.module_mass)
        for key, body in w.bodies.items():
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=client)
            np.testing.assert_allclose(pos, poses[key if key in poses else key[:3]][0], atol=1e-9)
        nb = w.neighbours()
        assert 3 not in nb[2] and 2 not in nb[3] and 1 in nb[2] and 4 in nb[3]
        with pytest.raises(ValueError, match="not attached"):
            w.detach(2, 3)
        w.step(P.steps_per_tick)  # it goes on
    finally:
        disconnect(client)


@pytest.mark.parametrize("args, what", [
    (["--event", "detach:0-2@5"], "not adjacent"),
    (["--event", "detach:0-1@-1"], "≥ 0"),
    (["--event", "detach:0-9@5"], "not in 0..5"),
    (["--event", "detach:0-1@5", "--event", "detach:1-0@7"], "only once"),
    (["--event", "merge:0-1@5"], "expected detach"),
])
def test_bad_events_exit_2_before_anything_runs(tmp_path, args, what):
    r = runner.invoke(app, ["run", "--shape", "line-6", "--out", str(tmp_path / "x"), *args])
    assert r.exit_code == 2 and what in r.output, r.output
    assert not (tmp_path / "x").exists()


@pytest.mark.e2e
def test_a_line_cut_in_two_walks_on_as_two_coordinated_robots(tmp_path):
    """The issue's run: line-6 toward an east light, 2-3 detached at 15 s. Both parts walk on
    east at one module's speed, each with its phases coordinated; the summary has the
    detach and the final faces; the in-process engine walks the same path (1e-6)."""
    from orchestrator.config import consensus_config, run_config
    from orchestrator.engines.inprocess import run_in_process

    args = ["--shape", "line-6", "--light", "east", "--event", "detach:2-3@15", "--cycles", 3]
    s = amorph_run(tmp_path / "proc", *args, "--no-pictures")
    assert s["topology_events"] == [{"t": 15.0, "kind": "detach", "modules": [2, 3]}]
    faces = {m["id"]: m["faces"] for m in s["modules"]}
    assert faces[2]["1"] is None and faces[3]["2"] is None and faces[2]["2"] == 1 and faces[3]["1"] == 4
    assert [p["modules"] for p in s["parts"]] == [[0, 1, 2], [3, 4, 5]]
    for p in s["parts"]:
        assert p["direction"] == 1 and p["phase_error_ratio"] < 0.05
        assert p["speed_pct_body_per_cycle"] > 30  # coordinated robots walk ~37 % a cycle, random ~5
    rc = run_config(consensus_config("line-6", light="east", **MAIN_JOB), cycles=3,
                    events=["detach:2-3@15"])
    mine = run_in_process(rc, tmp_path / "mine").to_dict()
    assert mine["parts"] == s["parts"] and mine["topology_events"] == s["topology_events"]
    track = [np.loadtxt(tmp_path / who / "trajectory.csv", delimiter=",", skiprows=1) for who in ("mine", "proc")]
    np.testing.assert_allclose(track[0], track[1], atol=1e-6, rtol=0)


def _shift_part(w: World, part: int, dx: float) -> list[int]:
    """Move every body of one part of ``w`` by ``dx`` metres along x; its body ids."""
    moved = []
    for key, body in w.bodies.items():
        if w.part_of[w.owners[key][0][0]] == part:
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=w.c)
            pb.resetBasePositionAndOrientation(body, [pos[0] + dx, pos[1], pos[2]], orn, physicsClientId=w.c)
            moved.append(body)
    return moved


def _contacts(w: World, a: list[int], b: list[int]) -> int:
    return sum(len(pb.getContactPoints(x, y, physicsClientId=w.c)) for x in a for y in b)


def test_parts_collide_until_they_latch_and_latch_only_face_to_face_within_the_distance():
    """Two single modules one cell apart: nothing latches; brought to 3.5 cm node to node
    (boxes 5 mm apart) module 0's east face and 1's west face latch; pressed into each
    other the parts collide, and once latched they no longer do; a latch is one connector
    per node pair and both faces name the other."""
    from module_node.shapes import parse_shape

    client = connect()
    try:
        w = World(client, parse_shape("#.#", "two", parts=True), P)
        assert w.parts == 2 and (w.neighbours() == -1).all()
        assert w.latchable() == []
        others = [b for b in w.bodies.values()]
        b_bodies = _shift_part(w, 1, -(P.side - 0.035))
        a_bodies = [b for b in others if b not in b_bodies]
        assert w.latchable() == [(0, 0, 1, 1)]
        _shift_part(w, 1, -0.03)  # nodes 5 mm apart, boxes overlapping
        pb.performCollisionDetection(physicsClientId=client)
        assert _contacts(w, a_bodies, b_bodies) > 0
        ties = pb.getNumConstraints(physicsClientId=client)
        w.attach(0, 0, 1, 1)
        assert pb.getNumConstraints(physicsClientId=client) == ties + 2
        assert w.neighbours()[0].tolist() == [1, -1, -1, -1] and w.neighbours()[1].tolist() == [-1, 0, -1, -1]
        assert w.latchable() == []  # both faces are taken
        pb.performCollisionDetection(physicsClientId=client)
        assert _contacts(w, a_bodies, b_bodies) == 0
        with pytest.raises(ValueError, match="cannot latch"):
            w.attach(0, 0, 1, 1)
        w.step(P.steps_per_tick)
        xy = w.node_xy()
        q = w.module_outlines(xy)
        assert np.linalg.norm(q[0, 1] - q[1, 0]) < 0.005  # the connector pulls the nodes together
    finally:
        disconnect(client)


def test_a_robot_and_its_own_detached_half_never_latch():
    """A detached pair stays apart: halves of one part never latch, and do not collide."""
    client = connect()
    try:
        w = World(client, resolve_shape("pair-along"), P)
        w.detach(0, 1)
        assert w.parts == 1 and w.latchable() == []
    finally:
        disconnect(client)


@pytest.mark.e2e
def test_a_robot_behind_catches_up_latches_and_they_walk_on_as_one(tmp_path):
    """Two modules one cell apart on the way to a light: the front one rests near it, the
    one behind catches up and latches east to west; the light jumps away and the pair walks
    after it coordinated across the joint. Over module processes, as the issue's scenario,
    and the in-process engine walks the same path (1e-6)."""
    from module_node.shapes import parse_shape
    from orchestrator.config import consensus_config, run_config
    from orchestrator.engines.inprocess import run_in_process

    (tmp_path / "two.txt").write_text("#.#\n")
    path = "3.0,0.0@0;3.0,0.0@50;9.0,0.0@50.2"
    s = amorph_run(tmp_path / "proc", "--shape", str(tmp_path / "two.txt"), "--parts", "--light-path", path,
                   "--cycles", 7, "--warmup", 0, "--no-pictures")
    attach = [e for e in s["topology_events"] if e["kind"] == "attach"]
    assert [(e["modules"], e["faces"]) for e in attach] == [([0, 1], ["east", "west"])]
    assert attach[0]["t"] < 50  # before the light moved: the one behind caught up
    faces = {m["id"]: m["faces"] for m in s["modules"]}
    assert faces[0]["1"] == 1 and faces[1]["2"] == 0
    assert [p["modules"] for p in s["parts"]] == [[0, 1]] and s["parts"][0]["direction"] == 1
    (merge,) = s["merges"]
    assert merge["rounds_to_coordinate"] is not None and max(merge["offset_error_rad"]) < 0.3
    rc = run_config(consensus_config(parse_shape("#.#", "two", parts=True), light="east", **MAIN_JOB),
                    cycles=7, warmup=0, light_path=path)
    mine = run_in_process(rc, tmp_path / "mine").to_dict()
    assert mine["topology_events"] == s["topology_events"] and mine["merges"] == s["merges"]
    track = [np.loadtxt(tmp_path / who / "trajectory.csv", delimiter=",", skiprows=1) for who in ("mine", "proc")]
    np.testing.assert_allclose(track[0], track[1], atol=1e-6, rtol=0)


@pytest.mark.parametrize("text, args, what", [
    ("#.#\n", [], "disconnected"),
    ("#.\n.#\n", ["--parts"], "touch at a corner"),
    (".".join("#" * 31) + "\n", ["--parts"], "at most 30"),
])
def test_shapes_of_several_robots_need_parts_and_a_free_cell_between(tmp_path, text, what, args):
    (tmp_path / "s.txt").write_text(text)
    r = runner.invoke(app, ["run", "--shape", str(tmp_path / "s.txt"), *args, "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and what in r.output, r.output
    assert not (tmp_path / "x").exists()
