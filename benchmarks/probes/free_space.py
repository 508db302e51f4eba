"""How well does the place model's free-space head see a wall ahead? Every frame of a split's
context videos, scored against the walk's refused moves.

    .venv/bin/python benchmarks/probes/free_space.py PLACE_MODEL DATASET [--split unseen_room]
        [--labels ground_truth] [--max-scenes N]

The head (nolo.model.place_model, trained by `nolo train-place --free-steps`) puts each view in
one of FREE_BINS: the next forward move is refused (0), 1-2, 3-5, or 6 and more steps free.
Its training targets come from the pseudo labels of the training videos; here the truth of
every frame whose next move is MoveForward and whose run ends in a refused move
(nolo.training.place.free_steps_ahead) comes from `--labels` (the simulator's true actions
and collisions by default, or a pseudo label set). Printed: the share of frames in each class,
the confusion table, accuracy, ROC AUC of "refused" and of "6 or more", and the rank
correlation of the expected free steps with the truth.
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
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--labels", default="ground_truth", help="label set giving the truth (ground_truth: the simulator's)")
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    try:
        return run(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def run(args) -> int:
    import torch
    from scipy.stats import spearmanr
    from sklearn.metrics import roc_auc_score

    from nolo.data.dataset import Dataset
    from nolo.model.place_model import FREE_BINS, load_place_model
    from nolo.training.place import free_steps_ahead, scene_features

    if args.max_scenes is not None and args.max_scenes < 1:
        raise ValueError("--max-scenes must be >= 1")
    if not Path(args.dataset).is_dir():
        raise ValueError(f"dataset folder not found: {args.dataset}")
    model = load_place_model(args.place_model)
    if model.free_net is None:
        raise ValueError(f"{args.place_model} has no free-space head (train it with `nolo train-place --free-steps 1500`)")
    scenes = Dataset(args.dataset).scenes(split=args.split)[: args.max_scenes]
    if not scenes:
        raise ValueError(f"no scenes of split {args.split!r} in {args.dataset}")
    cache = Path(args.dataset) / ".nolo_cache" / "features"
    truth, probs = [], []
    for scene in scenes:
        labels = scene.labels(args.labels)
        free = free_steps_ahead(labels.actions, labels.static if labels.static is not None else np.zeros(len(labels.actions), bool))
        feats = scene_features(scene, model.cfg, cache, log=lambda *_: None)
        keep = np.flatnonzero(free >= 0)
        with torch.no_grad():
            p = model.free_logits(feats[torch.from_numpy(keep)], feats.mean(0)).softmax(-1).numpy()
        truth.append(free[keep])
        probs.append(p)
    free, p = np.concatenate(truth), np.concatenate(probs)
    if len(free) == 0:
        raise ValueError(f"no frame of the {args.split} videos has a refused forward move ahead of it by {args.labels!r}")
    cls = np.searchsorted(FREE_BINS, free, side="right") - 1
    pred = p.argmax(1)
    names = ["refused", "1-2", "3-5", "6+"]
    print(f"{len(scenes)} {args.split} videos, {len(free)} frames with a known free space ahead (truth: {args.labels})\n")
    print("| truth \\ predicted | " + " | ".join(names) + " | share of frames |")
    print("|---" * (len(names) + 2) + "|")
    for i, name in enumerate(names):
        row = [int(((cls == i) & (pred == j)).sum()) for j in range(len(names))]
        print(f"| {name} | " + " | ".join(map(str, row)) + f" | {100 * (cls == i).mean():.1f} % |")
    expected = p @ np.array([0.0, 1.5, 4.0, 8.0])
    auc_refused = roc_auc_score(cls == 0, p[:, 0]) if 0 < (cls == 0).sum() < len(cls) else float("nan")
    auc_open = roc_auc_score(cls == 3, p[:, 3]) if 0 < (cls == 3).sum() < len(cls) else float("nan")
    print(f"\naccuracy {100 * (pred == cls).mean():.1f} %, ROC AUC refused {auc_refused:.3f}, 6+ {auc_open:.3f}, "
          f"rank correlation of the expected free steps with the truth {spearmanr(expected, free)[0]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
