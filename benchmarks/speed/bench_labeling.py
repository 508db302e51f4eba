"""Pseudo action labeling against ground truth: accuracy (overall, per scene, confusion) and speed.

    .venv/bin/python benchmarks/speed/bench_labeling.py DATASET_DIR [--backends dis farneback orb] [--sizes 0 128]
    .venv/bin/python benchmarks/speed/bench_labeling.py --miniworld-demo 3          # no dataset needed

Ground truth is read here only, after labeling, to score the labels: the labeler never sees it.
Speed is pairs per second on one core (OpenCV, FFmpeg and torch limited to one thread),
including video decoding, for the dataset's own files. `--sizes` lists input frame sizes:
0 = the video as stored; N = frames resized to N x N first (a lower training resolution).
Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nolo.actions import ACTION_NAMES
from nolo.data.video import read_video, write_video
from nolo.labeling import label_video

SHORT = {0: "F", 1: "L", 2: "R"}


@dataclass
class Scene:
    scene_id: str
    video: Path
    actions: np.ndarray


def dataset_scenes(root: Path, limit: int | None) -> list[Scene]:
    from nolo.data.dataset import Dataset

    ds = Dataset(root)
    out = [Scene(s.scene_id, s.video_path, s.actions) for s in ds.scenes()]
    return out[:limit] if limit else out


def demo_scenes(n: int, size: int, steps: int, folder: Path) -> list[Scene]:
    """Render MiniWorld rollouts with the collector's rule, store them as MP4 (cached by name)."""
    from nolo.labeling.miniworld_walks import DEMO_ENVS, rollout

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(n):
        env = DEMO_ENVS[k % len(DEMO_ENVS)]
        seed = k // len(DEMO_ENVS)
        name = f"{env.lower()}-s{seed}-{size}px-{steps}"
        video, truth = folder / f"{name}.mp4", folder / f"{name}.npy"
        if not (video.is_file() and truth.is_file()):
            r = rollout(env, steps=steps, size=size, seed=seed)
            write_video(video, r.frames)
            np.save(truth, r.actions)
        out.append(Scene(name, video, np.load(truth)))
    return out


def resized_frames(video: Path, size: int) -> np.ndarray:
    frames = read_video(video)
    if size and frames.shape[1:3] != (size, size):
        frames = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])
    return frames


def confusion(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    m = np.zeros((3, 3), dtype=np.int64)
    np.add.at(m, (gt, pred), 1)
    return m


def invisible_turns(video: Path, gt: np.ndarray) -> int:
    """Turns whose two frames are (nearly) identical: no pixel-based labeler can see them."""
    from nolo.labeling.api import STATIC_WIDTH, load_frames
    from nolo.labeling.rule import STATIC_MAD

    (small,), _, _ = load_frames(video, [STATIC_WIDTH])
    return int(sum(1 for t in np.flatnonzero(gt != 0) if cv2.absdiff(small[t], small[t + 1]).mean() < STATIC_MAD))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", nargs="?", type=Path, help="A collected dataset folder.")
    p.add_argument("--backends", nargs="+", default=["dis", "farneback", "orb"])
    p.add_argument("--sizes", nargs="+", type=int, default=[0, 128], help="0 = as stored; N = resize to N x N first")
    p.add_argument("--width", type=int, default=None, help="Labeler working width (default: the backend's)")
    p.add_argument("--limit", type=int, default=None, help="Only the first N scenes")
    p.add_argument("--miniworld-demo", type=int, default=0, metavar="N",
                   help="Also (or instead) label N MiniWorld rule-based rollouts rendered here")
    p.add_argument("--demo-size", type=int, default=224)
    p.add_argument("--demo-steps", type=int, default=900)
    p.add_argument("--demo-dir", type=Path, default=Path(tempfile.gettempdir()) / "nolo-labeling-demo")
    p.add_argument("--per-scene", action="store_true", help="Print every scene's accuracy")
    args = p.parse_args(argv)

    cv2.setNumThreads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass

    scenes: list[Scene] = []
    if args.dataset is not None:
        scenes += dataset_scenes(args.dataset, args.limit)
    if args.miniworld_demo:
        scenes += demo_scenes(args.miniworld_demo, args.demo_size, args.demo_steps, args.demo_dir)
    if not scenes:
        p.error("give a DATASET folder and/or --miniworld-demo N")

    src = str(args.dataset) if args.dataset else ""
    if args.miniworld_demo:
        src += f"{' + ' if src else ''}{args.miniworld_demo} MiniWorld demo rollouts ({args.demo_size} px)"
    print(f"# Pseudo action labeling benchmark\n\n{len(scenes)} scenes: {src}; {sum(len(s.actions) for s in scenes)} pairs\n")
    hidden = [invisible_turns(s.video, s.actions) for s in scenes]
    n_turns = sum(int((s.actions != 0).sum()) for s in scenes)
    print(f"Turns with identical frames (invisible to any pixel-based labeler): {sum(hidden)} of {n_turns}\n")

    rows, confs, per_scene = [], {}, {}
    for backend in args.backends:
        for size in args.sizes:
            preds, truths, accs = [], [], []
            pairs, seconds, cpu = 0, 0.0, 0.0
            for s in scenes:
                source = s.video if size == 0 else resized_frames(s.video, size)
                # Resizing is benchmark set-up, not labeling. CPU time (one thread) is the fair
                # single-core measure on a shared machine; wall time is printed beside it.
                t0, c0 = time.perf_counter(), time.process_time()
                labels = label_video(source, backend, width=args.width, decode_threads=1)
                seconds += time.perf_counter() - t0
                cpu += time.process_time() - c0
                pairs += len(labels.actions)
                if len(labels.actions) != len(s.actions):
                    print(f"{s.scene_id}: {len(labels.actions)} labels for {len(s.actions)} actions", file=sys.stderr)
                    return 1
                preds.append(labels.actions)
                truths.append(s.actions)
                accs.append(float(np.mean(labels.actions == s.actions)))
                per_scene[(backend, size, s.scene_id)] = accs[-1]
            gt, pr = np.concatenate(truths), np.concatenate(preds)
            key = (backend, size)
            confs[key] = confusion(gt, pr)
            worst = int(np.argmin(accs))
            rows.append((backend, "stored" if size == 0 else f"{size} px", np.mean(gt == pr), min(accs),
                         scenes[worst].scene_id, pairs / cpu, pairs / seconds,
                         "incl. decoding" if size == 0 else "frames in memory"))

    print("| backend | input | accuracy | worst scene | worst scene id | pairs per CPU-s (1 thread) | pairs/s wall | timing |")
    print("|---|---|---|---|---|---|---|---|")
    for b, size, acc, worst, wid, pps, wall, note in rows:
        print(f"| {b} | {size} | {100 * acc:.2f} % | {100 * worst:.2f} % | {wid} | {pps:.0f} | {wall:.0f} | {note} |")
    print("\nConfusion matrices (rows: true action, columns: label):\n")
    for (b, size), m in confs.items():
        print(f"**{b}, {'stored' if size == 0 else f'{size} px'}**\n")
        print("| true \\ label | " + " | ".join(ACTION_NAMES[k] for k in range(3)) + " |")
        print("|---|---|---|---|")
        for k in range(3):
            print(f"| {ACTION_NAMES[k]} | " + " | ".join(str(int(v)) for v in m[k]) + " |")
        print()
    if args.per_scene:
        keys = [(b, s) for b in args.backends for s in args.sizes]
        print("| scene | invisible turns | " + " | ".join(f"{b} {'stored' if s == 0 else s}" for b, s in keys) + " |")
        print("|---|---|" + "---|" * len(keys))
        for sc, h in zip(scenes, hidden):
            print(f"| {sc.scene_id} | {h} | " + " | ".join(f"{100 * per_scene[(b, s, sc.scene_id)]:.2f}" for b, s in keys) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
