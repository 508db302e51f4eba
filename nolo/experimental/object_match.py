"""How big the goal object looks in a view: the middle of the goal image found by normalised
cross-correlation at several sizes (benchmarks/probes/object_size.py).

Measured as a cue for NOLO-H and not kept in it (docs/results.md, 2026-12-23): a frame where the
goal's middle is found at its own size is inside the goal's success region 77-90 % of the time,
but as a STOP cue look-alikes fire it, and steering the approach by where it is found was level
with the place model's action head (54.07 against 52.59 % of the apartments' random starts).
"""

from __future__ import annotations

import numpy as np

OBJECT_SCALES = (1.4, 1.2, 1.0, 0.85, 0.7, 0.55, 0.45, 0.35, 0.28)
"""Sizes, relative to the goal image, at which `object_scale` looks for the goal's middle in a view."""
OBJECT_SIDE = 64  # pixels: the goal image and the view are compared at this width


def object_templates(goal: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """The middle of a goal image (the object it was taken of: the rows 1/6-11/12 and the
    columns 1/6-5/6 of the frame), at OBJECT_SIDE px, resized to each of OBJECT_SCALES that fits."""
    import cv2

    side = OBJECT_SIDE
    g = cv2.resize(np.ascontiguousarray(goal), (side, side), interpolation=cv2.INTER_AREA)
    middle = g[side // 6: side - side // 12, side // 6: side - side // 6]
    out = []
    for s in OBJECT_SCALES:
        w, h = round(middle.shape[1] * s), round(middle.shape[0] * s)
        if 6 <= w <= side and 6 <= h <= side:
            out.append((s, cv2.resize(middle, (w, h), interpolation=cv2.INTER_AREA)))
    return out


def object_matches(templates: list[tuple[float, np.ndarray]], view: np.ndarray) -> list[tuple[float, float, float]]:
    """Per template of `object_templates`: its size, its best normalised cross-correlation
    (-1..1) anywhere in ``view``, and where that match's centre lies across the view (0: the
    left edge, 1: the right)."""
    import cv2

    v = cv2.resize(np.ascontiguousarray(view), (OBJECT_SIDE, OBJECT_SIDE), interpolation=cv2.INTER_AREA)
    out = []
    for s, t in templates:
        _, r, _, loc = cv2.minMaxLoc(cv2.matchTemplate(v, t, cv2.TM_CCOEFF_NORMED))
        out.append((s, float(r), (loc[0] + t.shape[1] / 2) / OBJECT_SIDE))
    return out


def object_scale(templates: list[tuple[float, np.ndarray]], view: np.ndarray) -> tuple[float, float, float]:
    """The `object_matches` entry of the size at which the goal's middle matches ``view`` best."""
    return max(object_matches(templates, view), key=lambda m: m[1], default=(0.0, -1.0, 0.5))
