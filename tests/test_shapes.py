"""Shape text format, built-ins, faces and graph measures (DESIGN §6)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from module_node.shapes import (
    BUILTIN_TEXT, ShapeError, builtin_catalogue, parse_shape, random_shape, resolve_shape,
    rows_filled,
)


def test_ids_in_reading_order_and_faces():
    s = parse_shape("##\n#.")
    assert s.cells == ((0, 0), (0, 1), (1, 0))
    assert s.faces(0) == {1: 1, 2: None, 3: None, 4: 2}  # east 1, south 2
    assert s.faces(1) == {1: None, 2: 0, 3: None, 4: None}
    assert s.faces(2) == {1: None, 2: None, 3: 0, 4: None}
    np.testing.assert_array_equal(s.positions, [[0, 0], [1, 0], [0, -1]])


@pytest.mark.parametrize("text, line, col, what", [
    ("", None, None, "empty"),
    ("...\n...", None, None, "empty"),
    ("##\n#x", 2, 2, "unexpected character 'x'"),
    ("#.#", 1, 3, "disconnected"),
    ("##\n..\n.#", 3, 2, "disconnected"),
    ("\n\n#\t#", 3, 2, "unexpected character"),
])
def test_bad_shapes_name_line_and_column(text, line, col, what):
    with pytest.raises(ShapeError, match=what) as info:
        parse_shape(text, "f.txt")
    assert (info.value.line, info.value.column) == (line, col)
    if line:
        assert f"f.txt:{line}:{col}:" in str(info.value)


def test_tolerates_blank_edges_trailing_space_and_ragged_rows():
    s = parse_shape("\n\n###   \n#\n\n")
    assert s.n == 4 and s.cells[-1] == (1, 0)


@pytest.mark.parametrize("name", list(BUILTIN_TEXT) + ["square-3", "line-5", "random-30", "random-30:7"])
def test_every_builtin_is_valid_and_connected(name):
    s = resolve_shape(name)
    assert s.n >= 1
    assert (s.distances(0) >= 0).all()
    assert s.name == name


def test_parametric_builtins():
    assert resolve_shape("square-4").n == 16 and resolve_shape("square-4").diameter == 6
    assert resolve_shape("line-7").diameter == 6
    assert resolve_shape("random-30").n == 30
    assert resolve_shape("random-30").cells == resolve_shape("random-30:0").cells
    assert resolve_shape("random-30:1").cells != resolve_shape("random-30:0").cells
    assert resolve_shape("pair-along").faces(0)[1] == 1
    assert resolve_shape("pair-across").faces(0)[4] == 1


@pytest.mark.parametrize("spec", ["square-0", "square-101", "line-3:4", "nosuch", "random-0", "random-10001",
                                  "line-10001"])
def test_bad_names(spec):
    with pytest.raises(ShapeError):
        resolve_shape(spec)


def test_a_robot_of_ten_thousand_modules():
    for spec in ("square-100", "random-10000", "line-10000"):
        s = resolve_shape(spec)
        assert s.n == 10_000 and (s.distances(0) >= 0).all(), spec  # connected


def test_shape_file(tmp_path):
    p = tmp_path / "t.txt"
    p.write_text("###\n.#.\n")
    assert resolve_shape(str(p)).n == 4
    p.write_text("#?#\n")
    with pytest.raises(ShapeError, match=r"t.txt:1:2"):
        resolve_shape(str(p))


def test_catalogue_lists_every_builtin():
    names = [n for n, _ in builtin_catalogue()]
    assert set(BUILTIN_TEXT) <= set(names)


@settings(max_examples=50)
@given(st.integers(1, 60), st.integers(0, 2**32 - 1))
def test_random_shapes_are_connected_and_round_trip(n, seed):
    s = random_shape(n, np.random.default_rng(seed))
    assert s.n == n and (s.distances(0) >= 0).all()
    again = parse_shape(s.to_text())
    assert again.cells == s.cells
    # Eccentricities by all-sources BFS equal those by one BFS per module.
    assert list(s.eccentricities) == [int(s.distances(i).max()) for i in range(n)]
    # Neighbour relation is symmetric and faces are opposite.
    nb = s.neighbours
    opp = [1, 0, 3, 2]
    for i in range(n):
        for k in range(4):
            if nb[i, k] >= 0:
                assert nb[nb[i, k], opp[k]] == i


def test_rows_filled_is_near_square():
    s = rows_filled(10)
    assert s.n == 10 and max(c for _, c in s.cells) == 3


def test_a_shape_of_several_robots_parses_only_with_parts():
    with pytest.raises(ShapeError, match="disconnected"):
        parse_shape("##.#\n##..")
    s = parse_shape("##.#\n##..", parts=True)
    assert s.part_of.tolist() == [0, 0, 1, 0, 0] and s.parts == 2 and parse_shape("##").parts == 1
    with pytest.raises(ShapeError, match="touch at a corner") as exc:
        parse_shape("#..\n.##", "x", parts=True)
    assert (exc.value.line, exc.value.column) == (2, 2)
