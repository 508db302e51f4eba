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

Also over the split, per variant: how many of the visual loop closures the map kept join
frames truly more than 1 m apart (look-alike places, not revisits), and how many of the
graph's edges between nodes at least `graph.loop_min_gap` apart along the walk do (shortcuts
the planner takes through walls).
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
    joins = {k: np.zeros(4, dtype=np.int64) for k in variants}  # wrong closures, closures, wrong far edges, far edges
    print("| scene | " + " | ".join(f"{k} (m)" for k in variants) + " |")
    print("|---|" + "---|" * len(variants))
    for scene in scenes:
        labels = scene.labels(args.labels)
        row = []
        for name, nav in variants.items():
            graph = nav.prepare(scene.frames(), labels.actions, labels.static)["graph"]
            world = to_world(graph.poses, tuple(scene.poses[0]))
            truth = scene.poses[graph.frames, :2]
            err = float(np.hypot(*(world - truth).T).mean())
            joins[name] += wrong_joins(graph, truth)
            errors[name].append(err)
            row.append(f"{err:.2f}")
        print(f"| {scene.scene_id} | " + " | ".join(row) + " |", flush=True)
    print()
    for name, errs in errors.items():
        print(f"{name}: mean node error {np.mean(errs):.2f} m, median {np.median(errs):.2f} m, "
              f"{sum(e >= 2.0 for e in errs)} of {len(errs)} maps off by 2 m or more")
        wc, c, we, e = joins[name]
        print(f"{name}: {wc} of {c} visual loop closures ({100 * wc / max(1, c):.1f} %) and {we} of {e} edges between "
              f"nodes far apart on the walk ({100 * we / max(1, e):.1f} %) join places truly more than {WRONG_METRES} m apart")
    return 0


WRONG_METRES = 1.0
"""A join of two nodes whose frames were truly farther apart than this is wrong."""


def wrong_joins(graph, truth: np.ndarray) -> np.ndarray:
    """[wrong visual closures, visual closures, wrong far edges, far edges] of a graph whose
    nodes' true positions (metres) are ``truth``: an edge is far when its nodes are at least
    `graph.cfg.loop_min_gap` apart along the walk."""
    vc = graph.visual_closures
    wrong_vc = int((np.hypot(*(truth[vc[:, 0]] - truth[vc[:, 1]]).T) > WRONG_METRES).sum()) if len(vc) else 0
    adj = graph.adjacency.tocoo()
    upper = adj.row < adj.col
    i, j = adj.row[upper], adj.col[upper]
    far = (j - i) >= graph.cfg.loop_min_gap
    wrong_far = int((np.hypot(*(truth[i[far]] - truth[j[far]]).T) > WRONG_METRES).sum())
    return np.array([wrong_vc, len(vc), wrong_far, int(far.sum())], dtype=np.int64)


if __name__ == "__main__":
    raise SystemExit(main())
