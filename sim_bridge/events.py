"""Topology events of a run (``amorph run --event``): the physics opens a connector at a
sim time. ``detach:A-B@T`` — modules A and B, adjacent in the shape, come apart at T sim
seconds after tick 0 and do not latch again in the same run.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from module_node.shapes import Shape

KINDS = ("detach",)


class EventSpecError(ValueError):
    """An event spec that cannot be parsed or does not fit the shape; says which part."""


@dataclass(frozen=True)
class TopologyEvent:
    kind: str  # "detach"
    modules: tuple[int, int]  # the smaller id first
    at: float  # sim seconds after tick 0

    def spec(self) -> str:
        a, b = self.modules
        return f"{self.kind}:{a}-{b}@{self.at:g}"


def parse_event(text: str, shape: Shape | None = None) -> TopologyEvent:
    """Parse ``detach:A-B@T``; with ``shape``, A and B must be modules of it that touch."""
    kind, colon, rest = text.strip().partition(":")
    if kind not in KINDS or not colon:
        raise EventSpecError(f"event {text!r}: expected detach:A-B@T (A, B adjacent module ids, "
                             "T sim seconds ≥ 0)")
    pair, at_sign, when = rest.partition("@")
    a, dash, b = pair.partition("-")
    if not (at_sign and dash):
        raise EventSpecError(f"event {text!r}: expected {kind}:A-B@T")
    try:
        ids = (int(a), int(b))
    except ValueError:
        raise EventSpecError(f"event {text!r}: module ids {a!r} and {b!r} must be whole numbers") from None
    try:
        at = float(when)
    except ValueError:
        raise EventSpecError(f"event {text!r}: T {when!r} is not a number") from None
    if not (math.isfinite(at) and at >= 0):
        raise EventSpecError(f"event {text!r}: T must be a number of sim seconds ≥ 0")
    if ids[0] == ids[1]:
        raise EventSpecError(f"event {text!r}: a module cannot detach from itself")
    if shape is not None:
        for m in ids:
            if not 0 <= m < shape.n:
                raise EventSpecError(f"event {text!r}: module {m} is not in 0..{shape.n - 1} "
                                     f"for shape {shape.name}")
        if ids[1] not in shape.neighbours[ids[0]]:
            raise EventSpecError(f"event {text!r}: modules {ids[0]} and {ids[1]} are not adjacent "
                                 f"in shape {shape.name}")
    return TopologyEvent(kind, tuple(sorted(ids)), at)


def check_events(events, shape: Shape) -> tuple[TopologyEvent, ...]:
    """Events in time order; a pair may detach only once."""
    out = tuple(sorted(events, key=lambda e: e.at))
    seen = set()
    for e in out:
        if e.modules in seen:
            raise EventSpecError(f"event {e.spec()!r}: modules {e.modules[0]} and {e.modules[1]} "
                                 "detach only once (a detached pair does not latch again)")
        seen.add(e.modules)
    return out
