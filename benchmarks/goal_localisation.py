"""Can a goal image be found in the context video? A probe of the data, before any policy.

    .venv/bin/python benchmarks/goal_localisation.py DATASET [--family apartments] [--split unseen_room]
        [--descriptor thumbnail efficientnet_lite0] [--image-size 128] [--max-scenes N]

A policy that uses the context video must, one way or another, tell where in the video the
goal object was seen. This script asks how often the plainest version of that works: each
goal image of the split is matched to the context frame with the most similar descriptor (the
topological baseline's goal node, `nolo.evaluation.baselines.FrameDescriptor`), and the frame
is scored with the simulator's per-frame ground truth (`trajectory.npz`):

    in success region   the goal object is visible (>= 0.1 % of the pixels) and within 1 m in
                        the matched frame: standing there would end the episode
    in view             the goal object is visible in the matched frame at any distance
    near                the matched frame's pose is within 1.5 m of the goal image's pose

and, as the ceiling, the share of goals whose object is in its success region in at least one
context frame (no descriptor could do better). Reported per descriptor, as a Markdown table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nolo.data.dataset import Dataset  # noqa: E402
from nolo.evaluation.baselines import FrameDescriptor  # noqa: E402

NEAR = 1.5  # m, "near" for a matched pose


def score_scene(scene, descriptors: dict[str, FrameDescriptor]) -> dict[str, np.ndarray]:
    """Per goal image of one scene: (goals, 3) bools [success region, in view, near] per
    descriptor, and under "ceiling" whether any context frame is in the success region."""
    frames = scene.frames()
    visible, in_region = scene.visible(), scene.success_region()
    goals = scene.goals
    cols = np.array([scene.object_column(g.object_id) for g in goals])
    images = np.stack([scene.goal_image(g) for g in goals])
    out = {"ceiling": in_region[:, cols].any(0)}
    for name, describe in descriptors.items():
        best = (describe(images) @ describe.fit(frames).T).argmax(1)
        near = np.hypot(*(scene.poses[best, :2] - np.array([g.pose[:2] for g in goals])).T) <= NEAR
        out[name] = np.stack([in_region[best, cols], visible[best, cols], near], 1)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--descriptor", nargs="+", default=["thumbnail", "efficientnet_lite0"],
                    help="'thumbnail' and/or encoder names of nolo.model.encoders")
    ap.add_argument("--image-size", type=int, default=128, help="side, pixels, frames are resized to for an encoder (cpu preset: 128)")
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.image_size < 16:
        ap.error(f"--image-size must be >= 16 pixels, got {args.image_size}")
    if args.max_scenes is not None and args.max_scenes < 1:
        ap.error(f"--max-scenes must be >= 1, got {args.max_scenes}")
    try:
        descriptors = {d: FrameDescriptor(d, image_size=args.image_size) for d in args.descriptor}
    except ValueError as exc:
        ap.error(str(exc))
    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    t0 = time.time()
    results: dict[str, list[np.ndarray]] = {}
    for i, scene in enumerate(scenes):
        for k, v in score_scene(scene, descriptors).items():
            results.setdefault(k, []).append(v)
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id} ({time.time() - t0:.0f} s)", file=sys.stderr)
    ceiling = np.concatenate(results.pop("ceiling"))
    print(f"{len(ceiling)} goal images of {len(scenes)} {args.family} {args.split} scenes; "
          f"goal object in its success region in some context frame: {100 * ceiling.mean():.1f} %\n")
    print("| descriptor | matched frame in the success region (%) | goal object in view (%) | within 1.5 m of the goal image (%) |")
    print("|---|---|---|---|")
    for name, rows in results.items():
        r = 100 * np.concatenate(rows).mean(0)
        print(f"| {name} | {r[0]:.1f} | {r[1]:.1f} | {r[2]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
