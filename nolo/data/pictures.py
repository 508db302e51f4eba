"""Pictures of a collected scene: a contact sheet of context frames and goal images, and its map."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nolo.data.dataset import SceneRecord
from nolo.simulator.scenes import scene_from_id
from nolo.simulator.topdown import MapPath, save_map


def contact_sheet(frames: list[np.ndarray], columns: int) -> np.ndarray:
    h, w = frames[0].shape[:2]
    rows = -(-len(frames) // columns)
    sheet = np.full((rows * h, columns * w, 3), 255, dtype=np.uint8)
    for i, f in enumerate(frames):
        r, c = divmod(i, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = f
    return sheet


def write_scene_pictures(scene: SceneRecord, out_dir: str | os.PathLike, n_frames: int = 12) -> list[Path]:
    """Write <scene>_frames.png, <scene>_goals.png and <scene>_map.png into out_dir."""
    import imageio.v3 as iio

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames = scene.frames()
    picks = np.linspace(0, len(frames) - 1, n_frames).astype(int)
    written = []
    p = out_dir / f"{scene.scene_id}_frames.png"
    iio.imwrite(p, contact_sheet([frames[i] for i in picks], columns=6))
    written.append(p)
    goals = scene.goals[:: max(1, len(scene.goals) // 12)][:12]
    if goals:
        p = out_dir / f"{scene.scene_id}_goals.png"
        iio.imwrite(p, contact_sheet([scene.goal_image(g) for g in goals], columns=6))
        written.append(p)
    spec = scene_from_id(scene.scene_id)
    p = out_dir / f"{scene.scene_id}_map.png"
    goal_points = [MapPath(np.array([g.pose]), colour="tab:orange", mark_end=False) for g in scene.goals]
    save_map(
        spec,
        p,
        paths=[MapPath(scene.poses, label="context trajectory", colour="tab:blue", width=1.0), *goal_points],
        title=f"{scene.scene_id}: context trajectory ({scene.num_frames} frames), goal viewpoints (orange)",
    )
    written.append(p)
    return written
