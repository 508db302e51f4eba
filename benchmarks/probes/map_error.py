"""How far is NOLO-H's map of each context video from where the camera really was?

    .venv/bin/python benchmarks/probes/map_error.py PLACE_MODEL DATASET [--split unseen_room]
        [--variant default= --variant odometry=correct_drift=false ...]

For every scene of the split, the navigator prepares its map of the context video (from the
scene's DIS labels) once per variant (a name and NavigatorConfig options, ``k=v,k=v``); the
map's node poses (in steps, in the frame of the video's first view) are placed with the
simulator's pose of the first frame and compared with the true poses of the same frames.
Prints the mean node error (m) per scene and variant, and over the split: the mean, the
median and how many maps are off by 2 m or more. Only the first frame's true pose is used to
place a map; nothing else of the truth reaches the navigator.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--labels", default="dis")
    ap.add_argument("--variant", action="append", default=None, metavar="NAME=K=V,K=V",
                    help="a map variant: a name and NavigatorConfig options (default: default= and odometry=correct_drift=false)")
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).parent))
    from navigator_episode import to_world

    from nolo.data.dataset import Dataset
    from nolo.evaluation.methods import _value
    from nolo.navigation import HierarchicalNavigator

    variants = {}
    for item in args.variant or ["default=", "odometry=correct_drift=false"]:
        name, _, opts = item.partition("=")
        pairs = [kv.split("=", 1) for kv in opts.split(",") if kv]
        if any(len(p) != 2 for p in pairs):
            ap.error(f"--variant {item!r}: options must be K=V pairs separated by commas")
        options = {k: _value(v) for k, v in pairs}
        if not name:
            ap.error(f"--variant {item!r} has no name")
        try:
            variants[name] = HierarchicalNavigator(args.place_model, feature_cache=Path(args.dataset) / ".nolo_cache" / "navigator",
                                                   **options)
        except (TypeError, ValueError) as exc:
            ap.error(f"--variant {item!r}: {exc}")
    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    errors: dict[str, list[float]] = {k: [] for k in variants}
    print("| scene | " + " | ".join(f"{k} (m)" for k in variants) + " |")
    print("|---|" + "---|" * len(variants))
    for scene in scenes:
        labels = scene.labels(args.labels)
        row = []
        for name, nav in variants.items():
            graph = nav.prepare(scene.frames(), labels.actions, labels.static)["graph"]
            world = to_world(graph.poses, tuple(scene.poses[0]))
            err = float(np.hypot(*(world - scene.poses[graph.frames, :2]).T).mean())
            errors[name].append(err)
            row.append(f"{err:.2f}")
        print(f"| {scene.scene_id} | " + " | ".join(row) + " |", flush=True)
    print()
    for name, errs in errors.items():
        print(f"{name}: mean node error {np.mean(errs):.2f} m, median {np.median(errs):.2f} m, "
              f"{sum(e >= 2.0 for e in errs)} of {len(errs)} maps off by 2 m or more")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
