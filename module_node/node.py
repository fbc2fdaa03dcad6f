"""The module process: the zenoh driver of one :class:`~module_node.protocol.ModuleProtocol`.

It subscribes to exactly this module's inputs (sense, faces, fault, and in clocked runs
the sim clock) and to the state key and liveliness token of each face-neighbour the
protocol asks for — never a wildcard over other modules — publishes what the protocol
hands it, answers the ``state`` and ``info`` queries, holds the module's liveliness
token, and wakes the protocol when it asks. Every decision is the protocol's.

Zenoh callbacks only put what arrived (and when) on a queue; the control loop owns all
state. Link faults (``--loss``, ``--delay-ms``, ``--reorder``) act here, in the module's
own transport, on the neighbour states it receives.
"""
from __future__ import annotations

import gc
import os
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from module_node.link import FaultyLink, LinkFaults
from module_node.protocol import STREAM_LINK, Ask, ModuleProtocol, ProtocolConfig, Publish, Unwatch, Watch
from module_node.service import drain
from module_node.transport import ZenohOptions, open_session
from module_node.wire.keys import Keys
from module_node.wire.messages import InfoMsg

MAX_IDLE = 0.25  # seconds the loop sleeps at most (it also checks that its parent lives)
QUERY_TIMEOUT = 2.0  # seconds a neighbour just watched has to answer for its last state


@dataclass(frozen=True)
class NodeConfig:
    """A module process: its robot, how it joins zenoh, what the protocol knows, and the
    faults of its own links. ``faces`` None: wait for them over zenoh; ``touching``: by which
    of its own faces each neighbour touches (None: the opposite one, nobody turned)."""

    robot: str
    zenoh: ZenohOptions
    protocol: ProtocolConfig
    faces: tuple[int, int, int, int] | None = None
    touching: tuple[int, int, int, int] | None = None
    link: LinkFaults = field(default_factory=LinkFaults)  # injected on neighbour states received

    @property
    def module(self) -> int:
        return self.protocol.module


class ModuleNode:
    """One module over zenoh. Construct with a config and an open session (the handle is
    given); :meth:`declare`, then :meth:`run` until ``stop`` is set, then :meth:`close`."""

    def __init__(self, config: NodeConfig, session: zenoh.Session, clock=time.monotonic):
        self.cfg = config
        self.session = session
        self.clock = clock
        self.keys = Keys(config.robot)
        self.me = config.module
        self.proto = ModuleProtocol(config.protocol, clock())
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.received: dict[str, int] = {}
        self._inputs: dict[str, object] = {}  # key -> subscriber of this module's own inputs
        self._watched: dict[int, list] = {}  # neighbour -> its state subscriber and liveliness one
        self._decls: list = []  # queryables and the token
        self.pubs: dict[str, object] = {}
        # Link faults draw from their own stream, so they do not shift the consensus draws.
        self.link = FaultyLink(self._deliver, config.link,
                               np.random.default_rng([config.protocol.seed, self.me, STREAM_LINK]))

    # ---- set-up -----------------------------------------------------------------------
    def declare(self) -> None:
        """Declare the publishers, this module's input subscriptions, queryables and token."""
        k, s = self.keys, self.session
        self.pubs = {topic: s.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                                congestion_control=zenoh.CongestionControl.BLOCK)
                     for topic, key in (("state", k.state(self.me)), ("act", k.act(self.me)))}
        inputs = [("sense", k.sense(self.me)), ("faces", k.faces(self.me)), ("fault", k.fault(self.me))]
        if self.cfg.protocol.clocked:
            inputs.append(("clock", k.clock()))
        for topic, key in inputs:
            self._inputs[key] = self._subscribe(key, topic)
        self._decls += [s.declare_queryable(k.state(self.me), self._enqueue("query-state")),
                        s.declare_queryable(k.info(self.me), self._enqueue("query-info"))]
        if self.cfg.faces is not None:
            self.proto.set_faces(self.cfg.faces, touching=self.cfg.touching)
            self._perform()
        self._decls.append(s.liveliness().declare_token(k.alive(self.me)))

    def _enqueue(self, kind: str, nid: int | None = None):
        inbox = self.inbox

        def callback(item):
            inbox.put((kind, nid, item, time.time()))

        return callback

    def _subscribe(self, key: str, topic: str, nid: int | None = None):
        inbox, clock = self.inbox, self.clock

        def on_sample(sample):
            # Stamped on arrival with the protocol's clock: the loop may take it later (the
            # accelerated phase rule times neighbours' values by when they arrived).
            inbox.put((topic, nid, (key, sample.payload.to_bytes()), clock()))

        return self.session.declare_subscriber(key, on_sample)

    @property
    def subscriptions(self) -> tuple[str, ...]:
        watched = [key for nid in self._watched for key in (self.keys.state(nid), self.keys.alive(nid))]
        return tuple(list(self._inputs) + watched)

    def _watch(self, nid: int) -> None:
        def on_alive(sample):
            self.inbox.put(("alive", nid, sample.kind == zenoh.SampleKind.PUT, time.time()))

        self._watched[nid] = [
            self._subscribe(self.keys.state(nid), "state", nid),
            self.session.liveliness().declare_subscriber(self.keys.alive(nid), on_alive, history=True)]
        self._ask_state(nid)

    def _ask_state(self, nid: int) -> None:
        """Ask a neighbour for the states it last sent (its last two rounds'): one just watched
        (a latched connector) sent its current round before anyone watched it, and a clocked
        module waiting at its barrier asks for the round it waits for (:class:`Ask`)."""
        inbox, clock, key = self.inbox, self.clock, self.keys.state(nid)

        def on_reply(reply):
            if reply.ok is not None:
                inbox.put(("state", nid, (key, reply.ok.payload.to_bytes()), clock()))

        self.session.get(f"{key}?recent", on_reply, consolidation=zenoh.ConsolidationMode.NONE,
                         timeout=QUERY_TIMEOUT)

    def _unwatch(self, nid: int) -> None:
        for decl in self._watched.pop(nid, []):
            decl.undeclare()

    # ---- inputs and outputs -----------------------------------------------------------
    def _handle(self, item) -> None:
        kind, nid, payload, stamp = item
        if kind == "alive":
            self.proto.liveliness(nid, payload, stamp)
        elif kind == "query-state":
            # ``?recent``: a neighbour that has just come to touch a face asks for the last two,
            # so it has the round it waits for even if this module has since made the next
            asked = self.proto.recent_states if payload.parameters.get("recent") is not None else (
                [] if self.proto.latest_state is None else [self.proto.latest_state])
            for wire in asked:
                payload.reply(self.keys.state(self.me), wire)
        elif kind == "query-info":
            payload.reply(self.keys.info(self.me), self.info().to_wire())
        elif kind == "state":  # neighbours' messages come over the (possibly faulty) link
            self.link.put(item, item[3])
        else:
            self._deliver(item)

    def _deliver(self, item) -> None:
        kind, nid, (key, payload), arrived = item
        self.received[key] = self.received.get(key, 0) + 1
        # A faulty link's delay counts as travel time; a message it reordered keeps its own.
        self.proto.receive(kind, payload, arrived + self.link.f.delay, sender=nid)

    def _perform(self) -> None:
        for out in self.proto.take():
            if isinstance(out, Publish):
                self.pubs[out.topic].put(out.payload)
            elif isinstance(out, Watch):
                self._watch(out.module)
            elif isinstance(out, Unwatch):
                self._unwatch(out.module)
            elif isinstance(out, Ask):
                self._ask_state(out.module)

    def info(self) -> InfoMsg:
        p = self.proto
        return InfoMsg(self.me, int(p.seq), self.subscriptions, dict(self.received), int(p.dropped),
                       int(p.missed), os.getpid(), tuple(p.detections))

    # ---- the loop ---------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            now = self.clock()
            wake = self.proto.wakeup()
            due = [t for t in (wake.at, self.link.next_due()) if t is not None]
            wait = min(MAX_IDLE, max(0.0, min(due, default=now + MAX_IDLE) - now))
            if not wake.on_message and wait > 0:
                # Nothing a message says changes what happens before the next update is
                # due: sleep until then and take the messages in one go (one wake-up per
                # update instead of one per message; arrivals are stamped by the callbacks).
                stop.wait(wait)
                wait = 0.0
            for item in drain(self.inbox, wait):
                self._handle(item)
            now = self.clock()
            self.link.flush(now)
            self.proto.advance(now)
            self._perform()

    def close(self) -> None:
        """Undeclare everything this module declared (the session is closed by its owner)."""
        for nid in list(self._watched):
            self._unwatch(nid)
        for decl in [*self._inputs.values(), *self._decls, *self.pubs.values()]:
            decl.undeclare()
        self._inputs.clear()
        self._decls.clear()
        self.pubs.clear()


def run_node(config: NodeConfig, stop: threading.Event) -> None:
    """Open the session, declare, run until ``stop``, and release everything."""
    with open_session(config.zenoh) as session:
        node = ModuleNode(config, session)
        node.declare()
        # What exists now (numpy, zenoh, the protocol) lives as long as the process: leave it
        # out of every garbage collection. A full one walks ~23,000 objects (10 ms, more than
        # a control step's work); frozen, the module uses ~10 % less CPU at 16 modules.
        gc.collect()
        gc.freeze()
        try:
            node.run(stop)
        finally:
            node.close()
