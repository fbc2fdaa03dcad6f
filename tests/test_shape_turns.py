"""Shapes carry each module's turn: the grid characters, the own-frame neighbour arrays,
the ``+turns:SEED`` suffix and ``amorph shapes`` drawing a turned shape."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from typer.testing import CliRunner

from module_node.core.compass import opposite
from module_node.core.frames import relative_turn, turn_face
from module_node.shapes import Shape, ShapeError, parse_shape, random_shape, resolve_shape
from orchestrator.cli import app


@pytest.mark.parametrize("ch, turn", [("#", 0), ("^", 0), (">", 1), ("v", 2), ("<", 3)])
def test_each_character_gives_a_turn(ch, turn):
    s = parse_shape(f"#{ch}\n#.")
    assert s.turn.tolist() == [0, turn, 0]
    assert s.turn.dtype == np.int64 and not s.turn.flags.writeable
    assert s.turns == ((0, turn, 0) if turn else ())


def test_all_zero_turns_are_the_unturned_shape():
    cells = ((0, 0), (0, 1))
    plain = Shape("p", cells)
    assert Shape("p", cells, (0, 0)) == plain and hash(Shape("p", cells, (0, 0))) == hash(plain)
    assert Shape("p", cells, (0, 0)).turns == () and parse_shape("^^", "p") == parse_shape("##", "p")
    assert Shape("p", cells, (np.int64(1), 0)).turns == (1, 0)  # numpy ints kept as ints
    assert Shape("p", cells, (1, 0)) != plain


@pytest.mark.parametrize("turns", [(0,), (0, 1, 2), (0, 4), (-1, 0), (0.5, 1)])
def test_bad_turns_are_refused(turns):
    with pytest.raises(ValueError):
        Shape("p", ((0, 0), (0, 1)), turns)


@pytest.mark.parametrize("text, line, col, ch", [
    ("##\n#x", 2, 2, "x"),
    ("\n#>\nV#", 3, 1, "V"),
    ("#*", 1, 2, "*"),
])
def test_a_bad_character_names_line_column_and_the_allowed_ones(text, line, col, ch):
    with pytest.raises(ShapeError) as info:
        parse_shape(text, "f.txt")
    e = info.value
    assert (e.line, e.column) == (line, col) and f"f.txt:{line}:{col}:" in str(e)
    assert f"unexpected character {ch!r}" in str(e)
    for allowed in ("'#'", "'^'", "'>'", "'v'", "'<'", "'.'"):
        assert allowed in str(e)


def test_to_text_writes_the_turns():
    s = parse_shape(".^>\n<v.\n#..")
    assert s.to_text() == ".#>\n<v.\n#.."
    assert parse_shape("###").to_text() == "###"


@st.composite
def turned_shapes(draw, most=40):
    shape = random_shape(draw(st.integers(1, most)), np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
    turns = draw(st.lists(st.integers(0, 3), min_size=shape.n, max_size=shape.n))
    return Shape(shape.name, shape.cells, tuple(turns))


@settings(max_examples=60, deadline=None)
@given(turned_shapes())
def test_to_text_round_trips(s):
    again = parse_shape(s.to_text(), s.name)
    assert again == s and again.turn.tolist() == s.turn.tolist()


@settings(max_examples=80, deadline=None)
@given(turned_shapes())
def test_own_neighbours_and_neighbour_faces_agree_with_the_world(s):
    own, theirs, turn, nb = s.own_neighbours, s.neighbour_faces, s.turn, s.neighbours
    assert own.shape == theirs.shape == (s.n, 4)
    assert not own.flags.writeable and not theirs.flags.writeable
    assert sorted(own.ravel().tolist()) == sorted(nb.ravel().tolist())  # each link once each way
    for i in range(s.n):
        assert s.own_faces(i) == {k + 1: (int(j) if j >= 0 else None) for k, j in enumerate(own[i])}
        for k in range(4):
            j = int(own[i, k])
            world = turn_face(k + 1, int(turn[i]))  # the world face of i's own face k + 1
            assert nb[i, world - 1] == j
            if j < 0:
                assert theirs[i, k] == -1
                continue
            f = int(theirs[i, k])
            assert 1 <= f <= 4
            assert turn_face(f, int(turn[j])) == opposite(world)  # j's own face f meets it
            assert own[j, f - 1] == i
            assert relative_turn(k + 1, f) == (turn[j] - turn[i]) % 4


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_an_unturned_shape_reads_the_same_in_its_own_frame(n, seed):
    s = random_shape(n, np.random.default_rng(seed))
    np.testing.assert_array_equal(s.own_neighbours, s.neighbours)
    nb = s.neighbours
    want = np.where(nb >= 0, opposite(np.arange(1, 5))[None, :], -1)
    np.testing.assert_array_equal(s.neighbour_faces, want)
    assert s.faces(0) == s.own_faces(0)


def test_one_quarter_turn_by_hand():
    # Module 0 turned a quarter clockwise: its own north faces east, onto module 1, whose
    # west (unturned) touches it; its own west faces north (free) and its own east south.
    s = parse_shape(">#\n#.")
    assert s.own_neighbours[0].tolist() == [2, -1, 1, -1]
    assert s.neighbour_faces[0].tolist() == [3, -1, 2, -1]
    assert s.neighbour_faces[1].tolist() == [-1, 3, -1, -1]  # its west meets 0's own north
    assert s.own_faces(0) == {1: 2, 2: None, 3: 1, 4: None}


@pytest.mark.parametrize("spec, base", [("fig4+turns:3", "fig4"), ("random-40:1+turns:7", "random-40:1"),
                                        ("docs/shapes/ring.txt+turns:2", "docs/shapes/ring.txt"),
                                        ("square-3+turns:0", "square-3")])
def test_the_turns_suffix(spec, base):
    s, b = resolve_shape(spec), resolve_shape(base)
    assert s.cells == b.cells and not b.turns
    seed = int(spec.rpartition(":")[2])
    assert s.turn.tolist() == np.random.default_rng(seed).integers(0, 4, size=b.n).tolist()
    assert s.name == b.name + spec[len(base):] and s == resolve_shape(spec)  # deterministic
    np.testing.assert_array_equal(s.neighbours, b.neighbours)


def test_the_suffix_replaces_a_files_turns(tmp_path):
    f = tmp_path / "t.txt"
    f.write_text("<<<\n")
    s = resolve_shape(f"{f}+turns:5")
    assert s.name == "t+turns:5"
    assert s.turn.tolist() == np.random.default_rng(5).integers(0, 4, size=3).tolist()
    assert resolve_shape(f"{f}+turns:1") != resolve_shape(f"{f}+turns:2")


@pytest.mark.parametrize("spec, what", [
    ("fig4+turns:x", "whole number"),
    ("fig4+turns:1.5", "whole number"),
    ("fig4+turns:-1", "negative"),
    (f"fig4+turns:{2**63}", "below 2\\*\\*63"),
    ("fig4+turns", "needs a seed"),
    ("fig4+turns:", "needs a seed"),
    ("+turns:3", "follows a shape name"),
    ("fig4+turns:1+turns:2", "once"),
    ("nosuch+turns:3", "no built-in shape"),
])
def test_a_bad_suffix_says_what_is_wrong(spec, what):
    with pytest.raises(ShapeError, match=what):
        resolve_shape(spec)


def test_the_largest_seed():
    assert resolve_shape(f"pair-along+turns:{2**63 - 1}").n == 2


runner = CliRunner()


def test_amorph_shapes_draws_each_modules_own_north():
    s = resolve_shape("fig4+turns:3")
    r = runner.invoke(app, ["shapes", "fig4+turns:3"])
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert lines[0].startswith("fig4+turns:3: 14 modules") and "each module's own north: ^ > v <" in lines[0]
    drawn = [tok for line in lines[1:] for tok in line.split() if tok != "."]
    assert drawn == [f"{i}{'^>v<'[t]}" for i, t in enumerate(s.turn.tolist())]
    plain = runner.invoke(app, ["shapes", "fig4"])
    assert plain.exit_code == 0 and "own north" not in plain.output
    assert plain.output.splitlines()[1:] == ["  .  .  0  1  .  .", "  .  2  3  4  5  .", "  6  7  .  .  8  9",
                                            "  . 10  .  .  . 11", "  . 12 13  .  .  ."]


def test_amorph_shapes_lists_the_suffix_and_refuses_a_bad_seed():
    r = runner.invoke(app, ["shapes"])
    assert r.exit_code == 0 and "SPEC+turns:SEED" in r.output
    r = runner.invoke(app, ["shapes", "fig4+turns:x"])
    assert r.exit_code == 2
    assert "amorph shapes fig4+turns:x: the +turns seed must be a whole number" in r.output
