"""The final picture of a run: its title fits, whatever the robot's proportions."""
import math

import numpy as np
import pytest
from matplotlib.text import Text

from module_node.sensing import parse_light
from module_node.shapes import parse_shape, resolve_shape
from orchestrator.output import pyplot
from orchestrator.render import _View, final_figure

SIDE = 0.16


def figure_of(shape, light: str, title: str):
    """The final figure of ``shape`` standing where it was built, walked a little."""
    quads = np.array([[(c * SIDE, -r * SIDE), ((c + 1) * SIDE, -r * SIDE), ((c + 1) * SIDE, (1 - r) * SIDE),
                       (c * SIDE, (1 - r) * SIDE)] for r, c in shape.cells], float)
    lit = parse_light(light)
    track = np.full((3, 2), np.nan) if lit.direction else np.array([[lit.x, lit.y]] * 3, float)
    centroid = quads.mean(axis=(0, 1)) + np.linspace(0, 0.1, 3)[:, None]
    view = _View(quads[None], lit, track, SIDE)
    phases = np.linspace(0, 2 * math.pi, shape.n)
    return final_figure(quads, phases, np.ones(shape.n, int), centroid, track, view, title, 41.6)


@pytest.mark.parametrize("shape, light", [
    (resolve_shape("line-12"), "east"),  # wide: the title ran under the colour bar
    (parse_shape("\n".join("#" * 8), "column-8"), "north"),  # tall
    (resolve_shape("single"), "3,1"),  # tiny, with a point light
    (parse_shape("##\n#.", "a-shape-file-with-a-rather-long-name-from-somewhere.txt"), "east"),  # wrapped
])
def test_the_title_is_whole_inside_the_figure_and_under_nothing(shape, light):
    title = f"{shape.name} (coordinated)"
    fig = figure_of(shape, light, title)
    try:
        fig.canvas.draw()  # Agg: lays the figure out as it is saved
        renderer = fig.canvas.get_renderer()
        [text] = [t for t in fig.findobj(Text) if t.get_text().startswith(title)]
        assert text.get_text().endswith("(colour: phase φ mod 2π)")
        box = text.get_window_extent(renderer)
        whole = fig.bbox
        assert whole.x0 <= box.x0 and box.x1 <= whole.x1 and whole.y0 <= box.y0 and box.y1 <= whole.y1, \
            (box, whole)
        for ax in fig.axes:  # the robot's axes and the colour bar's
            assert not box.overlaps(ax.get_window_extent(renderer)), (ax, box)
    finally:
        pyplot().close(fig)


def test_a_turned_modules_needle_points_to_its_own_north():
    """The GIF and the final PNG mark each module of a turned robot with a needle toward its
    own north face: the world's north unturned, east a quarter turn clockwise, and so on."""
    from orchestrator.render import own_north_marks

    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)  # SW, SE, NE, NW
    marks = own_north_marks(np.stack([square] * 4), [0, 1, 2, 3])
    tips = marks[:, 1] - 0.5
    np.testing.assert_allclose(tips / np.linalg.norm(tips, axis=1)[:, None], [[0, 1], [1, 0], [0, -1], [-1, 0]])
