"""An in-memory bus between :class:`~module_node.protocol.ModuleProtocol` objects: the
driver the in-process engine uses instead of zenoh.

It does what the module process's zenoh driver does, in one thread and in a fixed order:
a payload for a module is handed to its protocol, the protocol is advanced, and whatever
it publishes is routed — a state message to the neighbours that watch it (and to an
observer, as the orchestrator watches every state), a setpoint message to the physics.
Every module is alive from the start, so a watched neighbour's liveliness is up at once,
as it is for module processes once the orchestrator has seen every token.
"""
from __future__ import annotations

from collections import deque
from typing import Callable

from module_node.protocol import Ask, ModuleProtocol, Publish, Unwatch, Watch
from module_node.wire.messages import ActMsg


class Bus:
    """Routes what ``protocols`` publish. ``observe(payload)`` sees every state message."""

    def __init__(self, protocols: dict[int, ModuleProtocol],
                 observe: Callable[[bytes], None] | None = None):
        self.protocols = protocols
        self.observe = observe
        self.watchers: dict[int, set[int]] = {m: set() for m in protocols}  # publisher → hearers
        self.acts: dict[int, ActMsg] = {}
        self._queue: deque = deque()
        for m in protocols:
            self._route(m, 0.0)

    def send(self, module: int, topic: str, payload: bytes, now: float) -> None:
        """Deliver ``payload`` on ``module``'s ``topic`` key, then everything that follows."""
        self._queue.append((module, topic, payload, None))
        self.settle(now)

    def broadcast(self, topic: str, payloads, now: float) -> None:
        """One payload per module (in id order), or the same payload to every module."""
        for m in sorted(self.protocols):
            self._queue.append((m, topic, payloads if isinstance(payloads, bytes) else payloads[m], None))
        self.settle(now)

    def tick(self, now: float) -> None:
        """Time is ``now`` for every module (in id order), then deliver what follows: how
        unclocked protocols are driven."""
        for m in sorted(self.protocols):
            self.protocols[m].advance(now)
            self._route(m, now)
        self.settle(now)

    def settle(self, now: float) -> None:
        """Deliver until nothing is left in flight (first in, first out)."""
        while self._queue:
            module, topic, payload, sender = self._queue.popleft()
            proto = self.protocols[module]
            proto.receive(topic, payload, now, sender=sender)
            proto.advance(now)
            self._route(module, now)

    def _route(self, module: int, now: float) -> None:
        proto = self.protocols[module]
        for out in proto.take():
            if isinstance(out, Publish) and out.topic == "state":
                for hearer in sorted(self.watchers[module]):
                    self._queue.append((hearer, "state", out.payload, module))
                if self.observe is not None:
                    self.observe(out.payload)
            elif isinstance(out, Publish):
                self.acts[module] = ActMsg.from_wire(out.payload)
            elif isinstance(out, Watch):
                self.watchers.setdefault(out.module, set()).add(module)
                proto.liveliness(out.module, True, now)
                self._answer(module, out.module)  # as a module process asks when it starts watching
            elif isinstance(out, Ask):
                self._answer(module, out.module)
            elif isinstance(out, Unwatch):
                self.watchers.get(out.module, set()).discard(module)

    def _answer(self, module: int, asked: int) -> None:
        """Hand ``module`` the state messages of ``asked``'s last two rounds."""
        watched = self.protocols.get(asked)
        for wire in [] if watched is None else watched.recent_states:
            self._queue.append((module, "state", wire, asked))
