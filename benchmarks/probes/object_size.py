"""Does the size at which the goal object shows in a frame tell how near the frame is to it?

    .venv/bin/python benchmarks/probes/object_size.py PLACE_MODEL DATASET [--family apartments]
        [--split unseen_room] [--min-cosine 0.35] [--max-scenes N]

The goal images were taken within 1 m of their object, facing it; a frame from farther shows
the object smaller. `object_scale` (nolo.experimental.object_match; NOLO-H's approach once
steered by it) finds the middle of the goal image in a view by normalised
cross-correlation at sizes 0.28-1.4x and returns the size that matches best. Here every goal
image is matched with every context frame (the navigator's nodes) whose centred-feature cosine
to it reaches `--min-cosine`, and scored with the simulator's truth. Printed:

* per best-matching size: the pairs, the share inside the goal's success region, the median
  distance to the object;
* ROC AUC for "inside the success region" of the cosine, of the best cross-correlation at
  sizes >= 0.85, and of their sum;
* STOP rules (best size >= s and cosine >= c): pairs, precision, recall;
* the goal nodes re-ranked: the navigator's ranking (`locate_goal`) with w x the best
  cross-correlation added for its 64 best nodes, and the best node scored as
  `goal_localisation.py` scores it (in the success region, the object in view).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

RERANK_NODES = 64
RERANK_WEIGHTS = (0.0, 0.1, 0.2, 0.5, 1.0)


def auc(pos: np.ndarray, score: np.ndarray) -> float:
    from scipy.stats import rankdata

    n1, n0 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    return float((rankdata(score)[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--min-cosine", type=float, default=0.35)
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.max_scenes is not None and args.max_scenes < 1:
        ap.error(f"--max-scenes must be >= 1, got {args.max_scenes}")
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from nolo.data.dataset import Dataset
    from nolo.experimental.object_match import OBJECT_SCALES, object_matches, object_templates
    from nolo.navigation import HierarchicalNavigator
    from nolo.navigation.navigator import advance_scores, colour_histograms, colour_match

    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    nav = HierarchicalNavigator(args.place_model, feature_cache=Path(args.dataset) / ".nolo_cache" / "navigator")
    cfg = nav.cfg
    sizes = np.array(OBJECT_SCALES)

    def correlations(templates, view) -> np.ndarray:
        """The best cross-correlation per size of OBJECT_SCALES (-1 where the template did not fit)."""
        out = np.full(len(sizes), -1.0)
        for s, r, _ in object_matches(templates, view):
            out[OBJECT_SCALES.index(s)] = r
        return out

    pairs = []  # cosine, correlation per size, inside, distance
    picks = {w: [] for w in RERANK_WEIGHTS}  # (inside, in view) of the best goal node
    t0 = time.time()
    for i, scene in enumerate(scenes):
        if not scene.goals:
            print(f"[{i + 1}/{len(scenes)}] {scene.scene_id}: no goal images, skipped", file=sys.stderr)
            continue
        frames, labels = scene.frames(), scene.labels("dis")
        m = nav.prepare(frames, labels.actions, labels.static)
        nodes = np.asarray(m["graph"].frames)
        region, dist, visible = scene.success_region(), scene.distances, scene.visible()
        for goal in scene.goals:
            image = scene.goal_image(goal)
            col = scene.object_column(goal.object_id)
            nav.locate_goal(image)
            templates = object_templates(image)
            cos = (m["unit"] @ nav.goal_unit).numpy()
            ncc = {}
            for j in np.flatnonzero(cos >= args.min_cosine):
                ncc[j] = correlations(templates, frames[nodes[j]])
                pairs.append((cos[j], *ncc[j], region[nodes[j], col], dist[nodes[j], col]))
            # the navigator's goal ranking, with the best correlation added for its best nodes
            base = cos + cfg.goal_colour * colour_match(m["colour"], colour_histograms(image[None])[0])
            top = np.argsort(-base)[:RERANK_NODES]
            best_ncc = np.full(len(cos), -1.0)
            best_ncc[top] = [(ncc[j] if j in ncc else correlations(templates, frames[nodes[j]])).max() for j in top]
            for w in RERANK_WEIGHTS:
                s = nav._feature_match(nav.goal_unit, cos=base + w * best_ncc)
                if cfg.goal_advance > 0:
                    s = advance_scores(s, m["forward"], cfg.goal_advance)
                f = nodes[int(np.argmax(s))]
                picks[w].append((region[f, col], visible[f, col]))
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id}: {len(pairs)} pairs ({time.time() - t0:.0f} s)",
              file=sys.stderr, flush=True)
    if not pairs:
        print("no candidate frames")
        return 0
    p = np.array(pairs, dtype=float)
    cos, ncc, inside, dist = p[:, 0], p[:, 1:1 + len(sizes)], p[:, 1 + len(sizes)] > 0, p[:, 2 + len(sizes)]
    best = sizes[ncc.argmax(1)]
    print(f"{len(p)} pairs (goal image, context frame with cosine >= {args.min_cosine}) of {len(scenes)} "
          f"{args.family} {args.split} scenes, {int(inside.sum())} inside the success region\n")
    print("| best-matching size | pairs | inside the success region (%) | median distance (m) |")
    print("|---|---|---|---|")
    for s in sizes:
        k = best == s
        if k.any():
            print(f"| {s:g} | {int(k.sum())} | {100 * inside[k].mean():.1f} | {np.median(dist[k]):.2f} |")
    near = ncc[:, sizes >= 0.85].max(1)
    print("\n| score | ROC AUC, inside the success region |")
    print("|---|---|")
    for name, score in (("cosine", cos), ("best correlation at sizes >= 0.85", near),
                        ("cosine + 0.5 x that", cos + 0.5 * near)):
        print(f"| {name} | {auc(inside, score):.3f} |")
    print("\n| STOP rule | pairs | precision (%) | recall (%) |")
    print("|---|---|---|---|")
    rules = [(f"cosine >= {c}", cos >= c) for c in (0.55, 0.65)]
    rules += [(f"best size >= {s} and cosine >= {c}", (best >= s) & (cos >= c)) for s in (0.85, 1.0) for c in (0.5, 0.6)]
    for name, k in rules:
        prec = 100 * inside[k].mean() if k.any() else float("nan")
        print(f"| {name} | {int(k.sum())} | {prec:.1f} | {100 * (k & inside).sum() / max(int(inside.sum()), 1):.1f} |")
    print("\n| goal ranking | best node in the success region (%) | goal object in view (%) |")
    print("|---|---|---|")
    for w, rows in picks.items():
        r = 100 * np.array(rows, dtype=float).mean(0)
        name = "the navigator's (locate_goal)" if w == 0 else f"+ {w:g} x best correlation, its {RERANK_NODES} best nodes"
        print(f"| {name} | {r[0]:.1f} | {r[1]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
