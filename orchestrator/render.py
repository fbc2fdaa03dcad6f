"""Pictures of a physics run: a top-down GIF (modules coloured by phase, as in the paper's
Fig. 4, the light drawn where it is in each frame) and a final PNG, from the physics'
``frames.npz``."""
from __future__ import annotations

import colorsys
import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from module_node.core.compass import FACE_VECTORS, NORTH
from module_node.core.frames import turn_face
from module_node.sensing import Light, LightPath
from orchestrator.measure import mean_angle

SIZE = 480
MARGIN = 0.12  # metres of floor shown around the robot's whole path


def phase_colour(phi: float, direction: int) -> tuple[int, int, int]:
    """A cyclic hue for φ mod 2π; grey for a module with no direction yet."""
    if direction == 0:
        return (150, 150, 150)
    r, g, b = colorsys.hsv_to_rgb((phi % (2 * math.pi)) / (2 * math.pi), 0.75, 0.95)
    return int(255 * r), int(255 * g), int(255 * b)


def light_track(frames, light: Light | LightPath) -> np.ndarray:
    """(frames, 2) where the light was at each frame (module units), NaN for a far light.
    Read from the frames when they hold it, else from the light itself."""
    if "light_xy" in frames:
        return np.asarray(frames["light_xy"], float)
    return np.array([(np.nan, np.nan) if light.direction else (light.at(t).x, light.at(t).y)
                     for t in frames["t"]], float)


class _View:
    def __init__(self, node_xy: np.ndarray, light: Light | LightPath, track: np.ndarray, side: float):
        lo = node_xy.reshape(-1, 2).min(axis=0) - MARGIN
        hi = node_xy.reshape(-1, 2).max(axis=0) + MARGIN
        placed = track[np.isfinite(track).all(axis=1)] * side
        if len(placed):
            lo, hi = np.minimum(lo, placed.min(axis=0) - 0.05), np.maximum(hi, placed.max(axis=0) + 0.05)
        span = float(max(hi - lo))
        self.lo, self.scale = lo, (SIZE - 20) / span
        self.light, self.side = light, side

    def px(self, xy) -> list[tuple[float, float]]:
        xy = np.atleast_2d(xy)
        return [(10 + (x - self.lo[0]) * self.scale, SIZE - 10 - (y - self.lo[1]) * self.scale) for x, y in xy]

    def draw_light(self, d: ImageDraw.ImageDraw, where) -> None:
        if self.light.direction:
            u = FACE_VECTORS[self.light.direction]
            c = np.array([SIZE / 2, SIZE / 2]) + np.array([u[0], -u[1]]) * (SIZE / 2 - 18)
            tip = c + np.array([u[0], -u[1]]) * 12
            d.line([tuple(c - np.array([u[0], -u[1]]) * 12), tuple(tip)], fill=(230, 180, 0), width=4)
            d.ellipse([tip[0] - 6, tip[1] - 6, tip[0] + 6, tip[1] + 6], fill=(255, 210, 0))
        else:
            (x, y), = self.px(np.asarray(where) * self.side)
            d.ellipse([x - 9, y - 9, x + 9, y + 9], fill=(255, 210, 0), outline=(200, 140, 0), width=2)


#: A module's face k (slot order E, W, N, S) as the corners (SW, SE, NE, NW) it joins.
FACE_CORNERS = ((1, 2), (0, 3), (3, 2), (0, 1))


def _arrow(view: _View, d: ImageDraw.ImageDraw, at, heading: float, length: float) -> None:
    """The heading gait's heading: an arrow from the robot's centroid ``at`` (metres)."""
    u = np.array([math.cos(heading), math.sin(heading)])
    (x0, y0), (x1, y1) = view.px(np.array([at, at + u * length]))
    d.line([(x0, y0), (x1, y1)], fill=(200, 30, 30), width=3)
    back = np.arctan2(y0 - y1, x0 - x1)
    for side in (-0.5, 0.5):
        d.line([(x1, y1), (x1 + 10 * math.cos(back + side), y1 + 10 * math.sin(back + side))],
               fill=(200, 30, 30), width=3)


def own_north_marks(outlines: np.ndarray, turn) -> np.ndarray:
    """(N, 2, 2): for each module a short needle from near its centre toward the middle of
    its own north face (the world's face ``turn_face(north, turn)``), in the outlines' units."""
    face = np.atleast_1d(turn_face(np.full(len(outlines), NORTH), np.asarray(turn)))
    corners = np.array(FACE_CORNERS)[face - 1]  # (N, 2)
    rows = np.arange(len(outlines))
    mid = (outlines[rows, corners[:, 0]] + outlines[rows, corners[:, 1]]) / 2
    centre = outlines.mean(axis=1)
    return np.stack([centre + 0.15 * (mid - centre), centre + 0.8 * (mid - centre)], axis=1)


def _frame(view: _View, outlines: np.ndarray, phases, dirs, trail, light_xy, label: str,
           faces: np.ndarray | None = None, heading: float | None = None, turn=None) -> Image.Image:
    img = Image.new("RGB", (SIZE, SIZE), (250, 250, 246))
    d = ImageDraw.Draw(img)
    view.draw_light(d, light_xy)
    if len(trail) > 1:
        d.line(view.px(np.asarray(trail)), fill=(120, 120, 200), width=2)
    for quad, phi, di in zip(outlines, phases, dirs):
        d.polygon(view.px(quad), fill=phase_colour(phi, int(di)), outline=(40, 40, 40))
    if faces is not None:  # a closed connector: a dark bar across the middle of the joint
        for m, row in enumerate(faces):
            for k, j in enumerate(row):
                if j > m:
                    a, b = (outlines[m][c] for c in FACE_CORNERS[k])
                    mid, half = (a + b) / 2, (b - a) / 4
                    d.line(view.px(np.array([mid - half, mid + half])), fill=(20, 20, 20), width=4)
    if turn is not None:  # a turned robot: each module's own north, a needle to that face
        for a, b in own_north_marks(outlines, turn):
            (x0, y0), (x1, y1) = view.px(np.array([a, b]))
            d.line([(x0, y0), (x1, y1)], fill=(20, 20, 20), width=2)
            d.ellipse([x1 - 3, y1 - 3, x1 + 3, y1 + 3], fill=(20, 20, 20))
    if heading is not None:
        _arrow(view, d, np.asarray(trail)[-1], heading, 1.5 * view.side)
    d.text((12, 10), label, fill=(20, 20, 20))
    return img


def render_run(frames_path: Path, light: Light | LightPath, gif_path: Path, png_path: Path,
               title: str = "", max_frames: int = 240) -> None:
    """Write the GIF (every recorded frame, thinned to ``max_frames``; under the heading gait
    a red arrow from the centroid along the modules' mean heading; on a robot with turned
    modules a black needle in each module toward its own north) and the final PNG."""
    import imageio.v2 as imageio

    f = np.load(frames_path)
    outlines = f["outlines"]  # (frames, N, 4, 2): each module's corners SW, SE, NE, NW
    t, phase, direction = f["t"], f["phase"], f["direction"]
    side = float(f["side"])
    track = light_track(f, light)
    view = _View(outlines, light, track, side)
    centroid = outlines.mean(axis=(1, 2))
    step = max(1, int(math.ceil(len(t) / max_frames)))
    turn = f["turn"] if "turn" in f and f["turn"].any() else None
    images = []
    for k in list(range(0, len(t), step)) + ([len(t) - 1] if (len(t) - 1) % step else []):
        heading = mean_angle(f["heading"][k]) if "heading" in f else None
        images.append(np.asarray(_frame(view, outlines[k], phase[k], direction[k], centroid[:k + 1],
                                        track[k], f"{title}  t = {t[k]:6.1f} s",
                                        f["faces"][k] if "faces" in f else None, heading, turn)))
    tmp = gif_path.with_name(f".{gif_path.name}.tmp")
    imageio.mimsave(tmp, images, format="GIF", duration=0.08, loop=0)
    tmp.replace(gif_path)
    _final_png(outlines[-1], phase[-1], direction[-1], centroid, track, view, png_path, title, t[-1], turn)


def _final_png(outline, phases, dirs, centroid, track, view: _View, path: Path, title: str, t_end,
               turn=None) -> None:
    from orchestrator.output import pyplot, save_figure

    fig = final_figure(outline, phases, dirs, centroid, track, view, title, t_end, turn)
    save_figure(fig, path)
    pyplot().close(fig)


def final_figure(outline, phases, dirs, centroid, track, view: _View, title: str, t_end, turn=None):
    """The final PNG's figure: the modules at the end coloured by phase (``turn`` given: with
    a needle toward each module's own north), the centroid's path, the light, a colour bar.
    The title is the figure's, above the axes and the colour bar (an axes title is centred
    on the axes alone and runs under the colour bar when the robot is wide), on two lines,
    wrapped to the figure's width if still too long."""
    from matplotlib.patches import Polygon

    from orchestrator.output import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 6), layout="constrained")
    cmap = plt.get_cmap("hsv")
    for quad, phi, di in zip(outline, phases, dirs):
        colour = (0.6, 0.6, 0.6) if di == 0 else cmap((phi % (2 * math.pi)) / (2 * math.pi))
        ax.add_patch(Polygon(quad, closed=True, facecolor=colour, edgecolor="k", lw=0.8, alpha=0.9))
    if turn is not None:
        for a, b in own_north_marks(np.asarray(outline), turn):
            ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="k", lw=1.2)
            ax.plot(b[0], b[1], "o", color="k", ms=2.5)
    ax.plot(centroid[:, 0], centroid[:, 1], "-", color="tab:blue", lw=1.5, label="centroid path")
    if view.light.direction:
        u = FACE_VECTORS[view.light.direction]
        ax.annotate("light", xy=(0.5 + 0.45 * u[0], 0.5 + 0.45 * u[1]), xycoords="axes fraction",
                    ha="center", color="orange", fontsize=12, fontweight="bold")
    else:
        lit = track * view.side
        if np.ptp(lit[:, 0]) > 0 or np.ptp(lit[:, 1]) > 0:
            ax.plot(lit[:, 0], lit[:, 1], ":", color="darkorange", lw=1.2, label="light's path")
        ax.plot(lit[-1, 0], lit[-1, 1], "*", ms=22, color="gold", markeredgecolor="darkorange",
                label="light")
    ax.set_aspect("equal")
    ax.autoscale_view()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    # the figure takes the robot's proportions, so a long robot is not a strip in a square
    fig.set_size_inches(6, float(np.clip(4.6 * (y1 - y0) / max(x1 - x0, 1e-9), 2.2, 4.6)) + 1.4)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.suptitle(f"{title} at t = {t_end:.1f} s\n(colour: phase φ mod 2π)", wrap=True)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 2 * math.pi))
    fig.colorbar(sm, ax=ax, fraction=0.04, label="φ mod 2π")
    return fig
