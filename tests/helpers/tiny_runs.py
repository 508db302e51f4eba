"""A tiny procedurally rendered dataset in the layout of nolo/data/dataset.py, for model and
training tests. Import it explicitly: ``from tests.helpers.tiny_runs import make_tiny_dataset``.

Each scene is a random smooth panorama. The camera sees a window of it: a turn shifts the
window by 1/12 of the panorama (30 degrees), a forward step zooms in by 15 %. The collector
walks forward until it has made 3 moves in a row (the fourth is "blocked": the frame does not
change), then turns 1-3 times the same way; so actions can be read from the frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nolo.actions import Action
from nolo.data.dataset import FORMAT_VERSION, Labels, write_labels
from nolo.data.video import write_video
from nolo.fileio import write_json, write_npz

TINY_OVERRIDES = (
    "model.hidden=32 model.n_heads=2 model.n_sa_layers=1 model.n_ca_layers=1 model.action_dim=8 "
    "model.visual_dim=16 model.q_hidden=16 model.adapter_hidden=32 model.context_length=24 "
    "model.context_select=uniform model.image_size=32 model.visual_encoder=random "
    "model.goal_encoder=random model.utility_hidden=16,8 model.dropout=0.0 "
    "train.horizon=8 train.batch_size=4 train.scenes_per_batch=2 train.num_threads=1 "
    "train.progress=false train.warmup_steps=0 train.log_every=1"
)


def _panorama(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A smooth random colour texture that wraps around horizontally."""
    coarse = rng.random((height // 8 + 2, 12 * 2, 3))
    ys = np.linspace(0, coarse.shape[0] - 1.001, height)
    xs = np.linspace(0, coarse.shape[1], width, endpoint=False)
    y0, fy = ys.astype(int), (ys % 1)[:, None, None]
    x0, fx = xs.astype(int), (xs % 1)[None, :, None]
    x1 = (x0 + 1) % coarse.shape[1]
    top = coarse[y0][:, x0] * (1 - fx) + coarse[y0][:, x1] * fx
    bot = coarse[y0 + 1][:, x0] * (1 - fx) + coarse[y0 + 1][:, x1] * fx
    img = top * (1 - fy) + bot * fy
    return (img * 255).astype(np.uint8)


def _view(pan: np.ndarray, heading: int, depth: int, size: int) -> np.ndarray:
    h, w, _ = pan.shape
    shift = w // 12
    window = np.roll(pan, -heading * shift, axis=1)[:, : 2 * shift]
    crop = 1.0 / (1.0 + 0.15 * depth)
    ch, cw = int(h * crop), int(window.shape[1] * crop)
    y0, x0 = (h - ch) // 2, (window.shape[1] - cw) // 2
    window = window[y0 : y0 + ch, x0 : x0 + cw]
    yi = (np.arange(size) * ch / size).astype(int)
    xi = (np.arange(size) * cw / size).astype(int)
    return window[yi][:, xi]


def render_scene(seed: int, num_frames: int, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames (N, size, size, 3), actions (N-1,), collisions (N-1,) of one scripted walk."""
    rng = np.random.default_rng(seed)
    pan = _panorama(rng, 2 * size, 12 * size)
    heading, depth, turn_dir = 0, 0, 1
    frames = [_view(pan, heading, depth, size)]
    actions, collisions = [], []
    pending_turns = 0
    while len(frames) < num_frames:
        if pending_turns:
            a = Action.TURN_LEFT if turn_dir > 0 else Action.TURN_RIGHT
            heading = (heading + turn_dir) % 12
            depth = 0
            pending_turns -= 1
            blocked = False
        else:
            a = Action.MOVE_FORWARD
            blocked = depth >= 3
            if blocked:
                pending_turns = int(rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2]))
                if rng.random() < 0.3:
                    turn_dir = -turn_dir
            else:
                depth += 1
        actions.append(int(a))
        collisions.append(blocked)
        frames.append(_view(pan, heading, depth, size))
    return np.stack(frames), np.asarray(actions, np.int8), np.asarray(collisions, bool)


def make_tiny_dataset(
    root: str | Path, n_scenes: int = 2, num_frames: int = 48, size: int = 32, split: str = "train",
    family: str = "tiny", noisy_label_name: str | None = "dis", seed: int = 0,
) -> Path:
    """Write ``n_scenes`` scenes under ``root``; with ``noisy_label_name`` also a label file whose
    actions are the true ones with 10 % replaced at random."""
    root = Path(root)
    for i in range(n_scenes):
        scene_id = f"{family}-{split}-{i:02d}"
        d = root / scene_id
        d.mkdir(parents=True, exist_ok=True)
        frames, actions, collisions = render_scene(seed * 100 + i, num_frames, size)
        write_video(d / "context.mp4", frames)
        n = len(frames)
        write_npz(
            d / "trajectory.npz",
            actions=actions,
            collisions=collisions,
            poses=np.zeros((n, 3), np.float32),
            visible_pixels=np.zeros((n, 0), np.int32),
            distances=np.zeros((n, 0), np.float32),
        )
        write_json(d / "goals.json", [])
        write_json(d / "episodes.json", {"random": [], "trajectory": []})
        if noisy_label_name:
            rng = np.random.default_rng(1000 + i)
            noisy = actions.astype(np.int64).copy()
            flip = rng.random(len(noisy)) < 0.1
            noisy[flip] = rng.integers(0, 3, flip.sum())
            write_labels(d / "labels" / f"{noisy_label_name}.json",
                         Labels(noisy_label_name, noisy, np.full(len(noisy), 0.9, np.float32), {},
                                static=np.asarray(collisions, bool)))
        write_json(d / "meta.json", {"format_version": FORMAT_VERSION, "scene_id": scene_id, "family": family,
                                     "split": split, "num_frames": n, "objects": []})
    return root


def make_tiny_run(tmp_path_factory, extra: str = "") -> tuple[Path, Path]:
    """A 2-scene tiny dataset and a run trained on it for 2 updates (``extra``: more overrides)."""
    from nolo.training import train

    root = make_tiny_dataset(tmp_path_factory.mktemp("tiny") / "data", n_scenes=2, num_frames=48)
    run_dir = tmp_path_factory.mktemp("run") / "r"
    train("cpu", root, run_dir, f"{TINY_OVERRIDES} train.steps=2 {extra}".strip())
    return root, run_dir
