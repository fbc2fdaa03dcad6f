"""The two direction rules behind one face, so that the module protocol and the batch
engine pick a rule by name and then call it the same way.

* ``paper`` — §IV-B's max-consensus (:mod:`module_node.core.direction`);
* ``adaptive`` — for a changing world (:mod:`module_node.core.adaptive`).

A rule has an initial state (from each module's reading, its id, the params and the rng),
an update (state, reading, offers, params, rng → state) and the same in place on some rows
of a state that holds every module (state, rows, reading, offers, params, rng), the offers it reads of each
neighbour (a dataclass whose fields after ``present`` and ``id`` are what a neighbour's
state carries under the same names), the state field that the gait follows, and whether perception keeps the last brightest face
on a tie.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from module_node.core.adaptive import (
    AdaptiveOffers, AdaptiveParams, adaptive_update, adaptive_update_rows, initial_adaptive_state,
)
from module_node.core.direction import (
    DirectionParams, NeighbourOffers, direction_settled, direction_update, direction_update_rows,
    initial_direction_state,
)


@dataclass(frozen=True)
class DirectionRule:
    name: str
    initial: Callable
    update: Callable
    update_rows: Callable
    offers: type
    walks: str  # the state field the gait follows
    #: Perception keeps the last brightest face while another only equals it on the grid
    #: (:func:`module_node.sensing.perceive`'s ``keep``): a settling filter of the adaptive rule.
    face_hysteresis: bool = False
    #: (state, rows, moved, drawn) → rows whose update was a fixed point that lasts while
    #: their inputs do (:func:`module_node.core.direction.direction_settled`); None where
    #: updates always move something (the adaptive rule's stamps advance every update).
    settled: Callable | None = None

    @property
    def carried(self) -> tuple[str, ...]:
        """The fields of a neighbour's state that the offers hold, beside presence and id."""
        return tuple(f for f in self.offers.__dataclass_fields__ if f not in ("present", "id"))

    def params(self, params: DirectionParams) -> DirectionParams:
        """``params`` as this rule wants them: the adaptive rule's own at their defaults
        beside the paper's two, when only those were given."""
        if self.name == "adaptive" and not isinstance(params, AdaptiveParams):
            return AdaptiveParams(outlier_margin=params.outlier_margin, tie_noise=params.tie_noise)
        return params


RULES = {
    "paper": DirectionRule("paper", lambda reading, ids, params, rng: initial_direction_state(reading),
                           direction_update, direction_update_rows, NeighbourOffers, "direction",
                           settled=direction_settled),
    "adaptive": DirectionRule("adaptive", initial_adaptive_state, adaptive_update, adaptive_update_rows,
                              AdaptiveOffers, "heading", face_hysteresis=True),
}
DIRECTION_RULES = tuple(RULES)
