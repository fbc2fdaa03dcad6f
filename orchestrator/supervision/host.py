"""The orchestrator's side of a run of module processes: the hosting zenoh session, what
it observes, the run's announcement, and its children."""
from __future__ import annotations

import os
import queue
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from module_node.core.frames import own_rows
from module_node.service import drain
from module_node.shapes import Shape
from module_node.transport import ZenohOptions, free_tcp_port, open_session
from module_node.wire.keys import ORCHESTRATOR, Keys, WireKeyError, parse_key
from module_node.wire.messages import FacesMsg, InfoMsg, RunMsg, SenseMsg, StateMsg, WireError
from orchestrator.output import write_json
from orchestrator.supervision.judge import Observation
from orchestrator.supervision.launch import ProcessGroup, log_tail
from orchestrator.supervision.registry import new_robot_id, registry_dir
from orchestrator.supervision.secure import Credentials, create_credentials, possible_neighbours, router_options


class RunFailed(RuntimeError):
    """The run could not go on (a module crashed, or modules never came up)."""


class Host:
    """The orchestrator's side of a run: the hosting zenoh session (router), its liveliness
    token, what it observes (states, liveliness), ``run.json`` and the registry entry, and
    the child processes. Leaving the context stops every child and releases everything.

    ``secure``: the router authenticates every link and enforces the access rules of
    :mod:`orchestrator.supervision.secure`; :attr:`credentials` (in a private temporary directory,
    removed on leaving) are what the children log in with."""

    def __init__(self, robot: str | None, listen: tuple[str, ...], connect: tuple[str, ...],
                 zenoh_config: Path | None, out: Path, shape: Shape, sync: bool,
                 secure: bool = False):
        self.robot = robot or new_robot_id()
        self.keys = Keys(self.robot)
        self.listen = listen or (f"tcp/127.0.0.1:{free_tcp_port()}",)
        self.zopts = ZenohOptions(mode="router", listen=self.listen, connect=connect,
                                  config_file=zenoh_config)
        self.connect_for_children = tuple(e.replace("0.0.0.0", "127.0.0.1") for e in self.listen)
        self.out, self.shape, self.n, self.sync, self.secure = out, shape, shape.n, sync, secure
        self.credentials: Credentials | None = None
        self._private: Path | None = None  # the run's private directory (--secure)
        self.obs = Observation(self.n)
        self.group = ProcessGroup(out / "logs")
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.alive: set = set()
        self._lock = threading.Lock()
        self.registry: Path | None = registry_dir() / f"{self.robot}.json"
        self.started = time.monotonic()
        self._decls: list = []

    def __enter__(self) -> "Host":
        try:
            self.session = open_session(self._router_options())
        except BaseException:
            self._forget_credentials()
            raise
        try:
            k, s = self.keys, self.session
            self._decls = [
                s.liveliness().declare_token(k.alive(ORCHESTRATOR)),
                s.liveliness().declare_subscriber(k.all_alive(), self._on_alive, history=True),
                s.declare_subscriber(k.all_states(),
                                     lambda smp: self.inbox.put((str(smp.key_expr), smp.payload.to_bytes()))),
            ]
            self.group.__enter__()
        except BaseException:
            self.session.close()
            self._forget_credentials()
            raise
        return self

    def __exit__(self, *exc) -> bool:
        try:
            self.group.stop()
            for d in self._decls:
                d.undeclare()
            self.session.close()
        finally:
            if self.registry is not None:
                self.registry.unlink(missing_ok=True)
            self._forget_credentials()
        return False

    def subscribe(self, key: str, callback) -> None:
        """Hear ``key`` on the hosting session until the run ends."""
        self._decls.append(self.session.declare_subscriber(key, callback))

    def _router_options(self) -> ZenohOptions:
        if not self.secure:
            return self.zopts
        self._private = Path(tempfile.mkdtemp(prefix=f"amorph-{self.robot}-"))  # mode 0700
        self.credentials = create_credentials(self._private, range(self.n))
        return router_options(self.zopts, self.credentials, self.keys, possible_neighbours(self.shape))

    def _forget_credentials(self) -> None:
        if self._private is not None:
            shutil.rmtree(self._private, ignore_errors=True)

    def _on_alive(self, sample) -> None:
        try:
            p = parse_key(str(sample.key_expr))
        except ValueError:
            return
        who = p.module if p.module is not None else p.name
        with self._lock:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(who)

    def announce(self, info: dict, run_msg: RunMsg | None = None) -> None:
        """Write ``run.json`` (and the registry entry); answer the ``run`` queryable."""
        info = {"robot": self.robot, "endpoint": self.listen[0], "endpoints": list(self.listen),
                "pid": os.getpid(), **info, "out": str(self.out.resolve())}
        if self.credentials is not None:  # where the run's (private) credentials are
            info.update(secure=True, credentials=str(self.credentials.dir))
        write_json(self.out / "run.json", info)
        try:
            write_json(self.registry, info)
        except OSError:
            self.registry = None
        if run_msg is not None:
            wire, key = run_msg.to_wire(), self.keys.run()
            self._decls.append(self.session.declare_queryable(key, lambda q: q.reply(key, wire)))

    def wait_ready(self, expected: set, timeout: float) -> float:
        """Block until every liveliness name in ``expected`` is seen; seconds taken."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                missing = expected - self.alive
            if not missing:
                return round(time.monotonic() - self.started, 3)
            self.check_children()
            if time.monotonic() > deadline:
                raise RunFailed(f"{sorted(missing, key=str)} did not come up within {timeout:.0f} s")
            time.sleep(0.02)

    def drain(self, timeout: float) -> None:
        """Fold the state messages that came in (waiting up to ``timeout`` for the first)."""
        for key, payload in drain(self.inbox, timeout):
            try:
                msg = StateMsg.from_wire(payload)
                if parse_key(key).module != msg.module:  # a module speaks only for itself
                    raise WireError(f"state of module {msg.module} on {key}")
                self.obs.add(msg, self.sync)
            except (WireError, WireKeyError):
                self.obs.dropped += 1

    def check_children(self) -> None:
        """Raise :class:`RunFailed` if a child exited although nobody asked it to."""
        crashed = self.group.crashed()
        if crashed:
            c = crashed[0]
            raise RunFailed(f"{c.label} (pid {c.proc.pid}) exited with code "
                            f"{c.proc.returncode}; its log {c.log}:\n{log_tail(c.log)}")

    def inputs_publisher(self, readings):
        """See :func:`inputs_publisher`; its publishers live as long as the run."""
        publish, decls = inputs_publisher(self.session, self.keys, self.shape, readings)
        self._decls += decls
        return publish

    def live_modules(self) -> set[int]:
        with self._lock:
            return {m for m in self.alive if isinstance(m, int) and 0 <= m < self.n}

    def apply(self, fault, restart_cmd) -> None:
        """Carry out a process fault on a module started here."""
        sig = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}
        if fault.module not in self.group.children:
            raise RunFailed(f"fault {fault.spec()}: module {fault.module} was not started here")
        if fault.kind == "restart":
            self.group.restart(fault.module, restart_cmd(fault.module))
        else:
            self.group.signal(fault.module, sig[fault.kind], expected_exit=fault.kind == "kill")

    def pids(self) -> list[int | None]:
        return [self.group.children[i].proc.pid if i in self.group.children else None
                for i in range(self.n)]

    def dropped(self, infos: dict | None = None) -> int:
        """Invalid messages dropped here and by every module (asks them unless ``infos``)."""
        infos = query_infos(self.session, self.keys) if infos is None else infos
        return self.obs.dropped + sum(i.dropped for i in infos.values())

def inputs_publisher(session, keys: Keys, shape: Shape, readings):
    """(publish, declarations): ``publish()`` puts every module's faces and sensor
    ``readings`` (N, 4) — what the world tells the modules when there is no physics."""
    rel = zenoh.Reliability.RELIABLE
    pubs = []
    readings = own_rows(readings, shape.turn)  # each module reads its own faces
    for i in range(shape.n):
        pubs.append((session.declare_publisher(keys.sense(i), reliability=rel),
                     SenseMsg(i, tuple(float(x) for x in readings[i])).to_wire()))
        pubs.append((session.declare_publisher(keys.faces(i), reliability=rel),
                     FacesMsg(i, *shape.told(i)).to_wire()))

    def publish() -> None:
        for pub, wire in pubs:
            pub.put(wire)

    return publish, [p for p, _ in pubs]


def _query(session, selector: str, cls, timeout: float) -> dict:
    """Every valid reply of type ``cls`` to a get on ``selector``, by module id (a reply
    counts only for the module whose key it came on)."""
    out = {}
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            msg = cls.from_wire(reply.ok.payload.to_bytes())
            if parse_key(str(reply.ok.key_expr)).module != msg.module:
                continue
        except (WireError, WireKeyError):
            continue
        out[msg.module] = msg
    return out


def query_infos(session, keys: Keys, timeout: float = 3.0) -> dict[int, InfoMsg]:
    return _query(session, keys.all_infos(), InfoMsg, timeout)


def query_states(session, keys: Keys, timeout: float = 3.0) -> dict[int, StateMsg]:
    return _query(session, keys.all_states(), StateMsg, timeout)
