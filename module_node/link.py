"""Faults on a module's links, injected in the module's own transport (this kernel has no
netem): each neighbour message it receives is lost with probability ``loss``, held back
``delay`` seconds, and with probability ``reorder`` held until the next one has overtaken it.
Applied on receipt, so every link fails independently and an observer still sees all.
Seeded: the same rng gives the same faults."""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

REORDER_HOLD = 0.05  # seconds a message waits to be overtaken before it goes anyway


@dataclass(frozen=True)
class LinkFaults:
    loss: float = 0.0
    delay: float = 0.0  # seconds
    reorder: float = 0.0

    def __post_init__(self):
        for name in ("loss", "reorder"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v < 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1), got {v!r}")
        if not (math.isfinite(self.delay) and self.delay >= 0.0):
            raise ValueError(f"delay must be ≥ 0 seconds, got {self.delay!r}")

    @property
    def none(self) -> bool:
        return self.loss == 0.0 and self.delay == 0.0 and self.reorder == 0.0


class FaultyLink:
    """Passes items on to ``deliver`` through the faults. Call :meth:`put` with each item and
    :meth:`flush` often (the control loop does) to release what is due."""

    def __init__(self, deliver: Callable[[object], None], faults: LinkFaults, rng: np.random.Generator):
        self._send, self.f, self.rng = deliver, faults, rng
        self._held: list[tuple[float, float, object]] = []
        self._n = 0
        self.lost = 0
        self._overtaken: tuple[float, float, object] | None = None

    def put(self, payload, now: float) -> None:
        if self.f.none:
            self._send(payload)
            return
        if self.rng.random() < self.f.loss:
            self.lost += 1
            return
        self._n += 1
        item = (now + self.f.delay, self._n, payload)
        if self._overtaken is not None:  # the message held for reordering goes after this one
            heapq.heappush(self._held, item)
            late = self._overtaken
            heapq.heappush(self._held, (max(late[0], item[0]), self._n + 0.5, late[2]))
            self._overtaken = None
        elif self.rng.random() < self.f.reorder:
            self._overtaken = item
        else:
            heapq.heappush(self._held, item)
        self.flush(now)

    def flush(self, now: float) -> None:
        if self._overtaken is not None and now >= self._overtaken_until():
            heapq.heappush(self._held, self._overtaken)  # nothing came to overtake it
            self._overtaken = None
        while self._held and self._held[0][0] <= now:
            self._send(heapq.heappop(self._held)[2])

    def _overtaken_until(self) -> float:
        return self._overtaken[0] + max(self.f.delay, REORDER_HOLD)

    def next_due(self) -> float | None:
        due = [self._held[0][0]] if self._held else []
        if self._overtaken is not None:
            due.append(self._overtaken_until())
        return min(due) if due else None
