"""Module frames (module_node.core.frames): what a module learns from the faces that touch
agrees with the world it cannot see, and the gaits are the same walk in any frame."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from module_node.core import setpoints
from module_node.core.compass import DIRECTIONS, EAST, NORTH, SOUTH, WEST, opposite
from module_node.core.frames import (
    bearing_from, direction_from, own_slots, relative_turn, turn_face, turn_offers, world_faces,
)
from module_node.core.gait import ACTUATORS, heading_setpoints

turns = st.integers(0, 3)
faces = st.sampled_from(DIRECTIONS)
L = 0.06


def test_a_quarter_turn_clockwise_takes_north_to_east():
    assert [turn_face(f, 1) for f in (NORTH, EAST, SOUTH, WEST)] == [EAST, SOUTH, WEST, NORTH]
    assert turn_face(0, 3) == 0
    assert world_faces([0, 1]).tolist() == [[EAST, WEST, NORTH, SOUTH], [SOUTH, NORTH, EAST, WEST]]
    assert relative_turn(EAST, WEST) == 0 and relative_turn(EAST, SOUTH) == 1 and relative_turn(0, WEST) == -1


@given(turns, turns, faces, faces)
def test_the_faces_that_touch_tell_the_relative_turn_and_carry_a_direction_across(mine, theirs, world, d):
    """Two modules of turns ``mine`` and ``theirs`` touch across the world's face ``world``
    of the first: the pair of their own faces gives q = theirs − mine, and a world direction
    ``d`` the neighbour names in its frame arrives as the first names it in its own."""
    a, b = turn_face(world, -mine), turn_face(opposite(world), -theirs)
    q = relative_turn(a, b)
    assert q == (theirs - mine) % 4
    assert direction_from(turn_face(d, -theirs), q) == turn_face(d, -mine)
    assert turn_face(direction_from(turn_face(d, -theirs), q), mine) == d


@given(turns, turns, st.floats(-math.pi, math.pi, exclude_max=True))
def test_a_bearing_carried_across_a_face_is_the_same_world_bearing(mine, theirs, world):
    """A module turned r reads a world bearing β as β + r·π/2 in its own frame."""
    q = (theirs - mine) % 4
    sent = world + theirs * math.pi / 2
    got = bearing_from(sent, q)
    want = world + mine * math.pi / 2
    assert abs(math.remainder(got - want, 2 * math.pi)) < 1e-9
    assert got == sent if q == 0 else -math.pi <= got < math.pi  # unturned: exactly as sent
    assert math.isnan(bearing_from(math.nan, q))


def test_offers_are_turned_face_by_face_and_untouched_where_unturned():
    from module_node.core.direction import NeighbourOffers

    o = NeighbourOffers.empty(1)
    o = dataclasses.replace(o, direction=np.array([[EAST, NORTH, 0, WEST]]), bearing=np.array([[0.0, 1.0, np.nan, 3.0]]))
    t = turn_offers(o, np.array([[1, 0, 2, -1]]))
    assert t.direction.tolist() == [[SOUTH, NORTH, 0, WEST]]
    assert t.bearing[0, 0] == -math.pi / 2 and t.bearing[0, 1] == 1.0 and np.isnan(t.bearing[0, 2]) and t.bearing[0, 3] == 3.0
    assert turn_offers(o, np.zeros((1, 4), int)) is o


def _to_world(own_setpoints: np.ndarray, r: int) -> np.ndarray:
    """A turned module's eight setpoints (its own actuator order) placed on the world's
    actuators: its actuator (link i, end next to j) is the world's (i, j) turned r."""
    out = np.zeros_like(own_setpoints)
    for k, (i, j) in enumerate(ACTUATORS):
        out[..., ACTUATORS.index((turn_face(i, r), turn_face(j, r)))] = own_setpoints[..., k]
    return out


@given(turns, faces, st.floats(0, 2 * math.pi), st.floats(-10, 10))
def test_the_paper_gait_of_a_turned_module_is_the_same_walk(r, d, theta, phi):
    """Walking world direction d, a module turned r walks its own d turned back: its links
    move as an unturned module's would."""
    own = setpoints(theta, phi, turn_face(d, -r), L)
    np.testing.assert_allclose(_to_world(own, r), setpoints(theta, phi, d, L), atol=1e-12)


@given(turns, st.floats(-math.pi, math.pi), st.floats(0, 2 * math.pi), st.floats(-10, 10), st.floats(-10, 10))
def test_the_heading_gait_of_a_turned_module_is_the_same_walk_with_its_fields_in_its_frame(r, h, theta, px, py):
    """Toward world heading h with world fields φx (drives the links across x) and φy: a
    module turned an odd number of quarter turns holds them the other way round (its own x
    is the world's y) and reads h + r·π/2; its links move as an unturned module's would."""
    own_x, own_y = (py, px) if r % 2 else (px, py)
    own = heading_setpoints(theta, own_x, own_y, h + r * math.pi / 2, L)
    np.testing.assert_allclose(_to_world(own, r), heading_setpoints(theta, px, py, h, L), atol=1e-9)


def test_own_slots_read_a_world_row_in_a_modules_own_face_order():
    world_row = np.array([[10, 20, 30, 40]])  # what lies east, west, north, south in the world
    assert world_row[0, own_slots([1])[0]].tolist() == [40, 30, 10, 20]  # its own east is the world's south
