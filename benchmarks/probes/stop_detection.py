"""Would a STOP fire in the right places? A view termination head scored on the test goals.

    .venv/bin/python benchmarks/probes/stop_detection.py RUN_DIR DATASET [--family apartments]
        [--split unseen_room] [--max-scenes N]

For a run trained with ``experiment.termination_from=view`` (the head reads only the goal and the
current view), every context frame of every test scene is paired with every goal image of
that scene, the head's stop probability is computed, and it is scored against the
simulator's ground truth: is the frame in the goal object's success region (visible on
>= 0.1 % of the pixels, within 1 m)? Reported: ROC AUC, and for a range of thresholds how often
the head fires, how often a firing is right (precision) and how many in-region frames it
catches (recall). As a learning-free reference, the same for the cosine similarity of the
frame's and the goal's frozen encoder features, centred on the video's mean.

A STOP is useful in closed loop only where its precision is high: an episode passes hundreds
of out-of-region views, and one firing there ends it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.stats import rankdata

from nolo.data.dataset import Dataset
from nolo.model.encoders import build_goal_encoder, encode_frames, resize_frames
from nolo.training.trainer import load_policy


def roc_auc(positive: np.ndarray, score: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties count half)."""
    n1 = int(positive.sum())
    n0 = len(positive) - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def rows(positive: np.ndarray, score: np.ndarray, thresholds) -> list[str]:
    out = []
    for th in thresholds:
        fire = score > th
        precision = 100 * positive[fire].mean() if fire.any() else float("nan")
        out.append(f"| {th:g} | {100 * fire.mean():.2f} | {precision:.1f} | {100 * fire[positive].mean():.1f} |")
    return out


@torch.no_grad()
def score_scenes(model, cfg, scenes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames x goals,) in-region flags, head stop probabilities and centred cosines."""
    m = cfg.model
    visual = build_goal_encoder(m.visual_encoder, m.visual_weights)
    goal_encoder = build_goal_encoder(m.goal_encoder, m.goal_weights)
    same = (m.visual_encoder, m.visual_weights) == (m.goal_encoder, m.goal_weights)
    inside, prob, cosine = [], [], []
    for i, scene in enumerate(scenes):
        frames = scene.frames()
        raw = encode_frames(visual, resize_frames(frames, m.image_size))
        view = model.embed_frames(raw)
        mean = raw.mean(0)
        unit = F.normalize(raw - mean, dim=-1)
        region = scene.success_region()
        images = np.stack([scene.goal_image(g) for g in scene.goals])
        goals = encode_frames(goal_encoder, resize_frames(images, m.image_size))
        goals_visual = goals if same else encode_frames(visual, resize_frames(images, m.image_size))
        for g, feat, feat_v in zip(scene.goals, goals, goals_visual, strict=True):
            inside.append(region[:, scene.object_column(g.object_id)])
            prob.append(model.stop_logits(None, view, feat.expand(len(view), -1)).softmax(-1)[:, 1].numpy())
            cosine.append((unit @ F.normalize(feat_v - mean, dim=0)).numpy())
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id}", file=sys.stderr)
    return np.concatenate(inside), np.concatenate(prob), np.concatenate(cosine)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.max_scenes is not None and args.max_scenes < 1:
        ap.error(f"--max-scenes must be >= 1, got {args.max_scenes}")
    torch.set_num_threads(1)
    try:
        model, cfg = load_policy(args.run_dir)
    except (OSError, ValueError) as exc:
        ap.error(f"cannot load the run: {exc}")
    if cfg.experiment.termination_from != "view":
        ap.error("the run's termination head reads the recurrent state (model.termination_from=state); "
                 "this probe scores a view head (experiment.termination_from=view, formerly model.termination_from=view)")
    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    inside, prob, cosine = score_scenes(model, cfg, scenes)
    print(f"{len(inside)} (context frame, goal image) pairs of {len(scenes)} {args.family} {args.split} scenes; "
          f"{100 * inside.mean():.2f} % in the goal's success region\n")
    header = ["| threshold | fires on (% of pairs) | precision (%) | recall (%) |", "|---|---|---|---|"]
    print(f"**termination head** (`{args.run_dir}`): ROC AUC {roc_auc(inside, prob):.3f}\n")
    print("\n".join(header + rows(inside, prob, (0.1, 0.2, 0.3, 0.4, 0.5))))
    print(f"\n**centred cosine of frozen features** (no learning): ROC AUC {roc_auc(inside, cosine):.3f}\n")
    print("\n".join(header + rows(inside, cosine, (0.4, 0.5, 0.6, 0.7, 0.8))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
