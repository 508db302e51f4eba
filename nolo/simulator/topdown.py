"""Top-down maps of a scene: floor plan, objects, and any number of paths on it."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from nolo.simulator.navigation import painting_segment, wall_segments
from nolo.simulator.scenes import SceneSpec

CATEGORY_COLOURS = {
    "duckie": "#f2c500", "cone": "#f07f1d", "barrel": "#7a4b22", "medkit": "#d62728", "potion": "#9467bd",
    "plant": "#2ca02c", "chair": "#444444", "red_ball": "#ff3030", "blue_ball": "#1f5fff", "toy_house": "#c47a3a",
    "green_box": "#22c022", "purple_box": "#8c2bd6", "painting": "#8b0000",
}


@dataclass
class MapPath:
    """A path to draw: (N, 2) or (N, 3) poses; the first is marked as the start."""

    points: np.ndarray
    label: str = ""
    colour: str = "tab:blue"
    width: float = 1.5
    mark_start: bool = True
    mark_end: bool = True


def draw_map(
    spec: SceneSpec,
    paths: list[MapPath] = (),
    highlight: int | None = None,
    ax=None,
    title: str | None = None,
    show_labels: bool = True,
):
    """Draw the floor plan on a matplotlib axis (made when `ax` is None) and return the axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    if ax is None:
        min_x, max_x, min_z, max_z = spec.bounds
        aspect = (max_z - min_z + 1) / (max_x - min_x + 1)
        _, ax = plt.subplots(figsize=(8, max(3.0, 8 * aspect)), dpi=110)
    for r in spec.rooms:
        ax.add_patch(Rectangle((r.min_x, r.min_z), r.max_x - r.min_x, r.max_z - r.min_z, facecolor="#f4f1ea", edgecolor="none"))
    for (ax0, az0), (bx0, bz0) in wall_segments(spec):
        ax.plot([ax0, bx0], [az0, bz0], color="#222222", lw=2.2, solid_capstyle="butt", zorder=2)
    for obj in spec.objects:
        colour = CATEGORY_COLOURS.get(obj.category, "#9a9a9a")
        emphasise = highlight is not None and obj.id == highlight
        if obj.kind == "frame":
            (x0, z0), (x1, z1) = painting_segment(obj)
            ax.plot([x0, x1], [z0, z1], color=colour, lw=5 if emphasise else 4, zorder=3)
        else:
            ax.add_patch(
                Circle((obj.x, obj.z), obj.radius, facecolor=colour if obj.is_target else "#b8b0a0",
                       edgecolor="black" if emphasise else "none", lw=2, zorder=3)
            )
        if show_labels and obj.is_target:
            ax.annotate(obj.category, (obj.x, obj.z), fontsize=6.5, ha="center", va="bottom",
                        xytext=(0, 5), textcoords="offset points", zorder=5)
        if emphasise:
            ring = Circle((obj.x, obj.z), obj.radius + 1.0, fill=False, ls="--", color="black", lw=1, zorder=3)
            ax.add_patch(ring)
    for p in paths:
        pts = np.asarray(p.points, dtype=float)
        if len(pts) == 0:
            continue
        ax.plot(pts[:, 0], pts[:, 1], color=p.colour, lw=p.width, label=p.label or None, zorder=4, alpha=0.9)
        if p.mark_start:
            ax.plot(pts[0, 0], pts[0, 1], "o", color=p.colour, ms=7, mec="black", zorder=6)
            if pts.shape[1] > 2:
                h = pts[0, 2]
                ax.arrow(pts[0, 0], pts[0, 1], 0.35 * math.cos(h), -0.35 * math.sin(h), color=p.colour, width=0.03, zorder=6)
        if p.mark_end:
            ax.plot(pts[-1, 0], pts[-1, 1], "s", color=p.colour, ms=6, mec="black", zorder=6)
    min_x, max_x, min_z, max_z = spec.bounds
    ax.set_xlim(min_x - 0.5, max_x + 0.5)
    ax.set_ylim(max_z + 0.5, min_z - 0.5)  # z grows southwards: draw it downwards like a map
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(title if title is not None else spec.scene_id)
    if any(p.label for p in paths):
        ax.legend(loc="upper right", fontsize=7)
    return ax


@dataclass
class MapImage:
    """A floor plan drawn once to pixels, and where floor points land on them: a video draws
    each frame's path on a copy instead of drawing the whole figure again."""

    rgb: np.ndarray
    """(H, W, 3) uint8, H and W even (H.264 frames)."""
    affine: np.ndarray
    """(2, 3): (column, row) = affine @ (x, z, 1)."""

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) float (column, row) of (N, 2+) floor points x, z in metres."""
        pts = np.asarray(points, dtype=float)[:, :2]
        return pts @ self.affine[:, :2].T + self.affine[:, 2]


def map_image(spec: SceneSpec, paths: list[MapPath] = (), height: int = 360, dpi: int = 100, **kwargs) -> MapImage:
    """Draw the map `height` pixels tall (as wide as the floor plan's shape asks, within 0.75 to
    2 heights) and read from the drawn axes where the floor's points are on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    min_x, max_x, min_z, max_z = spec.bounds
    tall = height / dpi
    wide = min(max(tall * (max_x - min_x + 1) / (max_z - min_z + 1), 0.75 * tall), 2 * tall)
    fig, ax = plt.subplots(figsize=(wide, tall), dpi=dpi)
    try:
        draw_map(spec, paths, ax=ax, **kwargs)
        fig.tight_layout()
        fig.canvas.draw()  # settles the layout and the equal aspect: the transform below is final
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        # display coordinates count pixels up from the bottom; image rows count down from the top
        origin, unit_x, unit_z = ax.transData.transform([(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)])
    finally:
        plt.close(fig)
    flip = np.array([1.0, -1.0])
    affine = np.column_stack([(unit_x - origin) * flip, (unit_z - origin) * flip,
                              (origin * flip) + (0.0, rgb.shape[0])])
    even = rgb[: rgb.shape[0] // 2 * 2, : rgb.shape[1] // 2 * 2]
    return MapImage(np.ascontiguousarray(even), affine)


def save_map(spec: SceneSpec, path: str | os.PathLike, paths: list[MapPath] = (), **kwargs) -> None:
    """Draw the map and write it as a PNG."""
    import matplotlib.pyplot as plt

    ax = draw_map(spec, paths, **kwargs)
    fig = ax.figure
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
