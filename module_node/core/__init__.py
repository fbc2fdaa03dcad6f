"""Pure cores: no I/O, no clock, no global randomness (an rng is passed in).

Every function works on a batch of modules (leading axis B); a single module is a batch
of one. The batch engine, the module process and the tests call these same functions.
"""
from module_node.core.compass import (
    EAST, WEST, NORTH, SOUTH, NONE, DIRECTIONS, FACE_VECTORS, opposite, gamma, parse_direction,
    direction_name,
)
from module_node.core.gait import ACTUATORS, actuation, setpoints, step_setpoints
from module_node.core.direction import (
    DirectionParams, DirectionState, NeighbourOffers, Reading, initial_direction_state,
    direction_update, own_outlier,
)
from module_node.core.phase import (
    AlphaError, check_alpha, default_alpha, desired_offsets, module_errors, phase_update,
    phase_error, t_min, PHASE_RULES, ESTIMATE_FIELDS, DiameterEstimate, accelerated_update,
    estimate_update, field_step, phase_step, QUARTER_GAIN, quarter_offset, quarter_lock,
)

__all__ = [
    "EAST", "WEST", "NORTH", "SOUTH", "NONE", "DIRECTIONS", "FACE_VECTORS", "opposite", "gamma",
    "parse_direction", "direction_name",
    "ACTUATORS", "actuation", "setpoints", "step_setpoints",
    "DirectionParams", "DirectionState", "NeighbourOffers", "Reading", "initial_direction_state",
    "direction_update", "own_outlier",
    "AlphaError", "check_alpha", "default_alpha", "desired_offsets", "module_errors", "phase_update",
    "phase_error", "t_min", "PHASE_RULES", "ESTIMATE_FIELDS", "DiameterEstimate",
    "accelerated_update", "estimate_update", "field_step", "phase_step",
    "QUARTER_GAIN", "quarter_offset", "quarter_lock",
]
