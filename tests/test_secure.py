"""`--secure`, end to end: real processes, real zenoh on loopback, the real router's rules.

Every "nothing arrives" check waits, on a deadline, for a control message that must arrive
after the one that must not (same session, same link: zenoh keeps their order), so a rule
that let too much through would fail the test rather than race it."""
from __future__ import annotations

import signal
import stat
import threading
import uuid
from pathlib import Path

import pytest
import zenoh
from typer.testing import CliRunner

from orchestrator.conformance import check_summary
from module_node.transport import ZenohOptions, open_session
from module_node.wire.keys import Keys
from orchestrator.cli import app
from orchestrator.supervision.host import query_infos
from orchestrator.supervision.secure import ORCHESTRATOR_USER, Credentials, module_user
from orchestrator.supervision.launch import module_processes
from tests.helpers import amorph, read_json, start_amorph, unique_light, wait_for

pytestmark = pytest.mark.e2e
runner = CliRunner()
FAST_FAIL = (("connect/timeout_ms", 1500),)  # refused sessions give up after this
REL = dict(reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK)


def robot_id() -> str:
    return "s" + uuid.uuid4().hex[:10]


class Heard:
    """(key, payload) of every sample a subscriber got; safe to read from the test thread."""

    def __init__(self):
        self._lock = threading.Lock()
        self._items: list[tuple[str, bytes]] = []

    def __call__(self, sample) -> None:
        with self._lock:
            self._items.append((str(sample.key_expr), sample.payload.to_bytes()))

    @property
    def items(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self._items)

    def keys(self) -> set[str]:
        return {k for k, _ in self.items}

    def count(self, key: str, payload: bytes | None = None) -> int:
        return sum(1 for k, p in self.items if k == key and (payload is None or p == payload))


def held_secure_robot(tmp_path, shape: str):
    """`amorph consensus --engine processes --secure --hold`; its run.json and credentials."""
    out = tmp_path / "held"
    p = start_amorph("consensus", "--engine", "processes", "--secure", "--robot", robot_id(),
                     "--shape", shape, "--light", unique_light(shape), "--out", out, "--hold", 120,
                     "--timeout", 120, "--period", 0.02, "--no-live")
    run = wait_for(lambda: read_json(out / "run.json"), 60, "run.json")
    return p, run, Credentials.from_dir(Path(run["credentials"]))


def stop(p) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)


def test_secure_consensus_agrees_as_without(tmp_path):
    light = unique_light("L")
    common = ["consensus", "--engine", "processes", "--shape", "L", "--light", light, "--seed", 3,
              "--period", 0.02, "--timeout", 120, "--no-live"]
    summaries = {}
    for label, extra in (("plain", []), ("secure", ["--secure"])):
        r = runner.invoke(app, [*common, "--robot", robot_id(), "--out", str(tmp_path / label), *extra])
        assert r.exit_code == 0, r.output
        summaries[label] = read_json(tmp_path / label / "summary.json")
    plain, secure = summaries["plain"], summaries["secure"]
    assert secure["status"] == "converged" and secure["agreed"]
    assert secure["agreed_direction"] == plain["agreed_direction"]
    assert secure["phase_error_ratio"] < 0.05 and secure["dropped_messages"] == 0
    report = check_summary(secure)
    assert report.ok, report.problems
    assert "credentials" not in read_json(tmp_path / "plain" / "run.json")  # off by default
    assert not Path(read_json(tmp_path / "secure" / "run.json")["credentials"]).exists()


def test_no_session_joins_without_valid_credentials(tmp_path):
    p, run, creds = held_secure_robot(tmp_path, "L")
    try:
        keys, ep = Keys(run["robot"]), (run["endpoint"],)
        assert stat.S_IMODE(creds.dir.stat().st_mode) == 0o700
        assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in creds.dir.iterdir())
        wrong = tmp_path / "wrong.password"
        wrong.write_text("not-the-password\n")
        refused = {
            "no credentials": ZenohOptions(mode="client", connect=ep, extra=FAST_FAIL),
            "wrong password": ZenohOptions(mode="client", connect=ep, user=module_user(1),
                                           password_file=wrong, extra=FAST_FAIL),
            "unknown user": ZenohOptions(mode="client", connect=ep, user="intruder",
                                         password_file=wrong, extra=FAST_FAIL),
            "peer, no credentials": ZenohOptions(mode="peer", connect=ep, extra=FAST_FAIL),
        }
        for label, opts in refused.items():
            with pytest.raises(ConnectionError):
                open_session(opts).close()
                pytest.fail(f"{label}: the session opened")
        # A peer that never gives up opens on its own, but never joins the robot: it hears
        # nothing of what an authenticated observer hears meanwhile.
        lurker_opts = ZenohOptions(mode="peer", connect=ep,
                                   extra=(("connect/exit_on_failure", False), ("connect/timeout_ms", 0)))
        with open_session(lurker_opts) as lurker, \
                open_session(creds.client(ORCHESTRATOR_USER, ep)) as observer:
            lurked, seen = Heard(), Heard()
            subs = [lurker.declare_subscriber(keys.everything(), lurked),
                    observer.declare_subscriber(keys.all_states(), seen)]
            wait_for(lambda: all(seen.count(keys.state(i)) >= 5 for i in range(5)), 30,
                     "the observer to hear every module")
            assert lurked.items == []
            assert list(lurker.info.routers_zid()) == [] and list(lurker.info.peers_zid()) == []
            # Wildcard queries reach every module's queryable through the rules.
            assert set(query_infos(observer, keys)) == set(range(5))
            for s in subs:
                s.undeclare()
        # Children got a password file, never the password.
        passwords = [creds.password_file(u).read_text().strip() for u in creds.users]
        pids = module_processes(run["robot"])
        assert len(pids) == 5
        for pid in pids:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode()
            assert "--password-file" in cmdline and not any(pw in cmdline for pw in passwords)
        r = amorph("status", "--robot", run["robot"], check=False)
        assert r.returncode == 2 and "--secure" in r.stderr
    finally:
        stop(p)
    assert p.returncode in (0, 130)
    assert not creds.dir.exists(), "the run's credentials outlived it"


def test_a_module_cannot_forge_others_keys_nor_hear_beyond_its_neighbours(tmp_path):
    # line-5: 0-1-2-3-4. The intruder logs in with module 2's real credentials.
    p, run, creds = held_secure_robot(tmp_path, "line-5")
    try:
        keys, ep = Keys(run["robot"]), (run["endpoint"],)
        forged = b"forged"
        with open_session(creds.client(ORCHESTRATOR_USER, ep)) as orch, \
                open_session(creds.client(module_user(3), ep)) as nb3, \
                open_session(creds.client(module_user(2), ep)) as intruder:
            at_orch, at_nb3, at_intruder, at_wildcard = Heard(), Heard(), Heard(), Heard()
            # Module 3's credentials may hear 2's and 4's state and 3's inputs: a forgery on
            # any of those would reach this session if the router let it in.
            nb3_keys = (keys.state(2), keys.state(4), *keys.module_inputs(3))
            subs = [orch.declare_subscriber(keys.everything(), at_orch),
                    *(nb3.declare_subscriber(k, at_nb3) for k in nb3_keys),
                    *(intruder.declare_subscriber(keys.state(i), at_intruder) for i in (0, 1, 3, 4)),
                    intruder.declare_subscriber(keys.all_states(), at_wildcard)]
            wait_for(lambda: at_nb3.count(keys.state(4)) and at_nb3.count(keys.sense(3)), 30,
                     "module 3's session to hear module 4's state and its own sensor")

            own = intruder.declare_publisher(keys.state(2), **REL)

            def control(tag: bytes) -> bool:  # on the intruder's own key: this it may put
                return at_orch.count(keys.state(2), tag) > 0 and at_nb3.count(keys.state(2), tag) > 0

            # The intruder's publishers know who listens once its own message goes through.
            wait_for(lambda: own.put(b"control-0") or control(b"control-0"), 30, "the first control")
            targets = [keys.state(4), keys.state(0), keys.act(4), keys.sense(3), keys.sense(2),
                       keys.faces(3), keys.fault(3), keys.clock()]
            pubs = [intruder.declare_publisher(k, **REL) for k in targets]
            for pub in pubs:
                pub.put(forged)
            real_0 = at_orch.count(keys.state(0))
            own.put(b"control-1")
            wait_for(lambda: control(b"control-1"), 30, "the control sent after the forgeries")
            assert [k for k, pl in at_orch.items if pl == forged] == []
            assert [k for k, pl in at_nb3.items if pl == forged] == []
            # Meanwhile the intruder heard its neighbours (1, 3) and nobody else, though it
            # subscribed to 0 and 4 too, and to every state: once module 0 has spoken again.
            wait_for(lambda: at_orch.count(keys.state(0)) >= real_0 + 5, 30, "module 0 to speak again")

            def remote(heard: Heard) -> set[str]:  # not its own puts, which it hears locally
                return {k for k, pl in heard.items if pl != forged and not pl.startswith(b"control")}

            assert remote(at_intruder) == {keys.state(1), keys.state(3)}
            assert remote(at_wildcard) <= {keys.state(1), keys.state(3)}
            for d in [*subs, *pubs, own]:
                d.undeclare()
    finally:
        stop(p)
    assert module_processes(run["robot"]) == []


def test_secure_run_crawls(tmp_path):
    out = tmp_path / "run"
    robot = robot_id()
    amorph("run", "--shape", "pair-along", "--cycles", 1, "--warmup", 0, "--no-pictures",
           "--secure", "--robot", robot, "--out", out, timeout=300)
    s = read_json(out / "summary.json")
    assert s["agreed"] and s["travel_direction"] == 1
    assert s["late_ticks"] == 0, "setpoints did not get through to the bridge in time"
    assert s["displacement_m"] > 0
    assert module_processes(robot) == []


@pytest.mark.parametrize("args, what", [
    (["consensus", "--shape", "L", "--secure"], "--engine processes"),
    (["consensus", "--engine", "processes", "--shape", "L", "--secure", "--spawn", "0-2"], "--spawn"),
    (["consensus", "--engine", "processes", "--shape", "L", "--secure", "--connect",
      "tcp/127.0.0.1:7447"], "--connect"),
    (["consensus", "--engine", "processes", "--shape", "L", "--secure", "--zenoh-config",
      "router.json5"], "--zenoh-config"),
    (["launch", "--robot", "r1", "--connect", "tcp/127.0.0.1:7447", "--ids", "0", "--secure"],
     "amorph launch"),
])
def test_secure_where_unsupported_exits_2(tmp_path, args, what):
    r = runner.invoke(app, [*args, *(["--out", str(tmp_path / "o")] if args[0] == "consensus" else [])])
    assert r.exit_code == 2 and "--secure" in r.output and what in r.output, r.output


def test_a_module_may_ask_its_neighbours_for_their_last_two_states_and_nobody_else(tmp_path):
    """line-5: module 2's credentials get module 1's last two rounds (a module that comes to
    touch a new neighbour asks for them) and nothing from module 0, which it does not touch."""
    from module_node.wire.messages import StateMsg

    p, run, creds = held_secure_robot(tmp_path, "line-5")
    try:
        keys, ep = Keys(run["robot"]), (run["endpoint"],)
        with open_session(creds.client(module_user(2), ep)) as me:
            def ask(module: int) -> list[StateMsg]:
                replies = me.get(f"{keys.state(module)}?recent", consolidation=zenoh.ConsolidationMode.NONE,
                                 timeout=5.0)
                return [StateMsg.from_wire(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]

            got = wait_for(lambda: (lambda m: m if len(m) == 2 else None)(ask(1)), 30, "module 1's two rounds")
            assert [m.module for m in got] == [1, 1] and got[1].seq == got[0].seq + 1
            assert ask(0) == []  # not a neighbour: the router lets no query through
    finally:
        stop(p)
    assert module_processes(run["robot"]) == []
