"""Real-camera effects, from seeds, on nolo's own videos and on MiniWorld rollouts (true actions kept).

    .venv/bin/python benchmarks/engines/camera_effects.py OUT [--dataset data/apartments --scenes 2] [--steps 300] [--seed-offset 50]

Bases: a MiniWorld ThreeRooms rollout at 224 px (and the same walk rendered with two frames per
step), and the first frames of ``--scenes`` scenes of a collected dataset (their context video
and true actions). Effects, each applied from its own seed:

| effect | what |
|---|---|
| blur | motion blur along the true motion: a horizontal smear of 6 % of the width on turns, a zoom smear on forward steps |
| rolling_shutter | rows exposed one after the other: a turn skews the picture by 6 % of the width top to bottom |
| flicker | exposure gain 0.75-1.25 and offset +-12 grey levels per frame |
| noise | sensor noise: Gaussian (sigma 7) plus signal-dependent shot noise |
| h264_heavy | H.264 at crf 42 |
| jpeg | every frame through JPEG quality 10 (then H.264 crf 18) |
| bob_drift | camera bob (vertical, 2.5 % of the height, in step with forward moves) and a lateral drift of up to 1.5 % of the width per step |
| fps2 | two frames per step (the walk rendered at half steps; MiniWorld bases only) |
| dropped | 4 % of the frames dropped at random: a pair then spans two steps (labelled by the turn in it, if any; not motion-consistent) |

Output as for make_engine_videos.py: ``NAME.mp4``, ``NAME.npz`` (actions, consistent, ...) and
``index.json`` in OUT.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_engine_videos import FORWARD, LEFT, Spec, render, write_index  # noqa: E402

EFFECTS = ("none", "blur", "rolling_shutter", "flicker", "noise", "h264_heavy", "jpeg", "bob_drift", "fps2", "dropped")


def _zoom(img: np.ndarray, z: float) -> np.ndarray:
    h, w = img.shape[:2]
    m = np.array([[z, 0, (1 - z) * (w - 1) / 2], [0, z, (1 - z) * (h - 1) / 2]], np.float32)
    return cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT)


def blur(frames, actions, rng):
    out = [frames[0]]
    for f, a in zip(frames[1:], actions):
        h, w = f.shape[:2]
        if a == FORWARD:
            acc = sum(_zoom(f, z).astype(np.float32) for z in np.linspace(1.0, 1.05, 5)) / 5
        else:
            k = max(3, int(0.06 * w)) | 1
            kern = np.zeros((1, k), np.float32)
            kern[0] = 1.0 / k
            acc = cv2.filter2D(f.astype(np.float32), -1, kern, borderType=cv2.BORDER_REFLECT)
        out.append(np.clip(acc, 0, 255).astype(np.uint8))
    return out


def rolling_shutter(frames, actions, rng):
    out = [frames[0]]
    for f, a in zip(frames[1:], actions):
        if a == FORWARD:
            out.append(f)
            continue
        h, w = f.shape[:2]
        skew = 0.06 * w * (1 if a == LEFT else -1)  # content moving right: the lower rows, exposed later, moved further
        m = np.array([[1, skew / h, -skew / 2], [0, 1, 0]], np.float32)
        out.append(cv2.warpAffine(f, m, (w, h), borderMode=cv2.BORDER_REFLECT))
    return out


def flicker(frames, actions, rng):
    gains, offs = rng.uniform(0.75, 1.25, len(frames)), rng.uniform(-12, 12, len(frames))
    return [np.clip(f.astype(np.float32) * g + o, 0, 255).astype(np.uint8) for f, g, o in zip(frames, gains, offs)]


def noise(frames, actions, rng):
    out = []
    for f in frames:
        x = f.astype(np.float32)
        x = x + rng.normal(0, 7, x.shape) + rng.normal(0, 1, x.shape) * np.sqrt(x) * 0.6
        out.append(np.clip(x, 0, 255).astype(np.uint8))
    return out


def jpeg(frames, actions, rng):
    out = []
    for f in frames:
        ok, buf = cv2.imencode(".jpg", f[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 10])
        out.append(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy())
    return out


def bob_drift(frames, actions, rng):
    h, w = frames[0].shape[:2]
    out, phase, dx = [], 0.0, 0.0
    for t, f in enumerate(frames):
        if t > 0 and actions[t - 1] == FORWARD:
            phase += np.pi / 2 * rng.uniform(0.8, 1.2)
            dx = float(np.clip(dx + rng.uniform(-0.015, 0.015) * w, -0.03 * w, 0.03 * w))
        dy = 0.025 * h * np.sin(phase)
        z = 1.08
        m = np.array([[z, 0, (1 - z) * (w - 1) / 2 + dx], [0, z, (1 - z) * (h - 1) / 2 + dy]], np.float32)
        out.append(cv2.warpAffine(f, m, (w, h), borderMode=cv2.BORDER_REFLECT))
    return out


def dropped(frames, actions, consistent, rng):
    keep = np.ones(len(frames), bool)
    keep[1:-1] = rng.random(len(frames) - 2) >= 0.04
    idx = np.flatnonzero(keep)
    acts, cons = [], []
    for a, b in zip(idx[:-1], idx[1:]):
        span = actions[a:b]
        turns = span[span != FORWARD]
        acts.append(int(turns[0]) if len(turns) else FORWARD)
        cons.append(bool(b - a == 1 and consistent[a]))
    return [frames[i] for i in idx], np.array(acts, np.int64), np.array(cons, bool)


def miniworld_base(steps: int, substeps: int, seed_offset: int = 0):
    spec = Spec(f"miniworld-threerooms-224{'-fps2' if substeps == 2 else ''}", "miniworld", 224, 7 + seed_offset, steps, "ThreeRooms",
                fov=60.0, step=0.25, turn=30.0, substeps=substeps)
    frames, actions, motion, turns, blocked = render(spec)
    from make_engine_videos import consistency

    actions, motion = np.asarray(actions), np.asarray(motion)
    return frames, actions, consistency(actions, motion, np.asarray(turns), spec.step / substeps)


def dataset_bases(root: str, n: int, steps: int, offset: int = 0):
    from nolo.data import Dataset
    from nolo.data.video import read_video

    ds = Dataset(root)
    ids = ds.scene_ids()
    pick = [ids[(int(round(i * (len(ids) - 1) / max(n - 1, 1))) + offset) % len(ids)] for i in range(n)] if n else []
    for sid in pick:
        sc = ds.scene(sid)
        frames = list(read_video(sc.video_path)[: steps + 1])
        yield sid, frames, np.asarray(sc.actions[:steps]), np.ones(len(frames) - 1, bool)


def apply(effect: str, frames, actions, consistent, seed: int):
    rng = np.random.default_rng(seed)
    crf = 18
    if effect == "dropped":
        frames, actions, consistent = dropped(frames, actions, consistent, rng)
    elif effect == "h264_heavy":
        crf = 42
    elif effect in ("blur", "rolling_shutter", "flicker", "noise", "jpeg", "bob_drift"):
        frames = globals()[effect](frames, actions, rng)
    return frames, actions, consistent, crf


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("--dataset", default="data/apartments", help="a collected dataset ('' for none)")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--effects", nargs="*", default=list(EFFECTS))
    ap.add_argument("--seed-offset", type=int, default=0,
                    help="held-out videos: the MiniWorld walk's and every effect's seed + N, the scenes N further on")
    args = ap.parse_args(argv)
    if args.seed_offset < 0:
        ap.error(f"--seed-offset must be >= 0, got {args.seed_offset}")
    from nolo.data.video import write_video

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    off = args.seed_offset
    bases = [("miniworld-threerooms-224", *miniworld_base(args.steps, 1, off))]
    if "fps2" in args.effects:
        fps2 = miniworld_base(args.steps, 2, off)
    if args.dataset and Path(args.dataset).is_dir():
        bases += list(dataset_bases(args.dataset, args.scenes, args.steps, off))
    for k, (base, frames, actions, consistent) in enumerate(bases):
        for j, effect in enumerate(args.effects):
            t0 = time.perf_counter()
            if effect == "fps2":
                if not base.startswith("miniworld"):
                    continue  # a collected video has no frames between its steps
                f2, a2, c2, crf = fps2[0], fps2[1], fps2[2], 18
            else:
                f2, a2, c2, crf = apply(effect, list(frames), actions, consistent, seed=1000 * k + j + 100 * off)
            name = f"{base}--{effect}"
            write_video(out / f"{name}.mp4", f2, crf=crf)
            np.savez(out / f"{name}.npz", actions=np.asarray(a2, np.int64), consistent=np.asarray(c2, bool))
            meta = {"name": name, "engine": "effect", "base": base, "effect": effect, "pairs": len(a2),
                    "consistent": round(float(np.mean(c2)), 4), "size": int(f2[0].shape[1]),
                    "counts": [int((np.asarray(a2) == a).sum()) for a in range(3)],
                    "seconds": round(time.perf_counter() - t0, 1)}
            write_index(out, [meta])
            print(f"{name}: {len(a2)} pairs", flush=True)
    print(json.dumps({"videos": len(json.loads((out / 'index.json').read_text()))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
