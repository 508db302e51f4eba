"""How much does a hindsight goal tell about the pseudo action? A probe of the data, not of VN-Bert.

    .venv/bin/python benchmarks/probes/goal_information.py DATASET [--family apartments] [--labels dis]
        [--goal-steps 1-5 1-30] [--train-split train] [--test-split unseen_room] [--semantic]

Training samples pair each observation with a goal frame of the same video 1 .. ``horizon``
(30) steps later, and the target is the pseudo action taken at the observation. This script
asks whether that goal carries any information about the action that the observation alone
does not, before any policy is trained: it fits the same small MLP probe on

    observation                     the observation's frozen encoder features (global pool)
    observation + goal              ... and the goal frame's features
    observation + goal bearing      ... and a spatial cue: cosine similarity of each of the
                                    observation's feature-map columns with each of the goal's
                                    (4 x 4) and with the whole goal (4), so left / right is kept
    observation + shuffled goal     control: the "observation + goal" probe scored with
                                    other samples' goals

on the train split's videos and scores it on the test split's videos, for goals drawn
uniformly 1..K steps ahead for each ``--goal-steps`` range. Accuracy is reported over all
steps, over the steps where the collector turned, and where it moved forward (by the
simulator's true actions; the targets are the pseudo labels).

If a probe with the goal is no better than the observation alone, a policy cannot be expected
to learn to steer by its goal from these samples either: the collector's actions depend on
what it sees, not on where it ends up.

Features: EfficientNet-Lite0 (the ``cpu`` preset's frozen encoder) at 128 px; its 4 x 4 x 1280
feature map is averaged over rows and cached per scene under DATASET/.nolo_cache/columns/.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nolo.actions import NUM_SEMANTIC_ACTIONS, to_semantic
from nolo.data.dataset import Dataset, DatasetError
from nolo.model.encoders import FeatureCache, build_encoder

IMAGE_SIZE = 128
ENCODER = "efficientnet_lite0"
COLUMNS = 4
PROBES = ("observation", "observation + goal", "observation + goal bearing")


class ColumnEncoder(nn.Module):
    """The frame encoder's last feature map averaged over rows: (B, COLUMNS * D), flattened so
    that the project's FeatureCache stores it like any other per-frame feature."""

    def __init__(self):
        super().__init__()
        self.frame_encoder = build_encoder(ENCODER)

    def forward(self, images: Tensor) -> Tensor:
        enc = self.frame_encoder
        fmap = enc.backbone.forward_features((images - enc.mean) / enc.std)  # (B, D, h, w)
        return F.adaptive_avg_pool2d(fmap, (1, COLUMNS)).flatten(1).reshape(len(images), -1, COLUMNS).transpose(1, 2).flatten(1)


def column_features(scenes, cache: FeatureCache) -> list[Tensor]:
    """(N, COLUMNS, D) features of every frame of each scene, encoded once and cached."""
    encoder = ColumnEncoder().eval()
    out = []
    for i, scene in enumerate(scenes):
        try:
            feats = cache.get(scene, f"{ENCODER}_columns", IMAGE_SIZE, None, encoder=encoder)
        except DatasetError as exc:
            sys.exit(f"error: {exc}")
        out.append(feats.reshape(len(feats), COLUMNS, -1))
        print(f"\r  features: {i + 1}/{len(scenes)} scenes", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return out


def hindsight_samples(scenes, columns: list[Tensor], labels: str, k_max: int, semantic: bool, rng):
    """Every step t of every video with a goal k ~ U[1, k_max] steps later (the last frame at most)."""
    obs, goal, target, turned = [], [], [], []
    for scene, cols in zip(scenes, columns, strict=True):
        actions = np.asarray(scene.labels(labels).actions)
        y = to_semantic(actions) if semantic else actions
        n = len(actions)
        t = np.arange(n)
        g = np.minimum(t + rng.integers(1, k_max + 1, size=n), n)
        obs.append(cols[t])
        goal.append(cols[g])
        target.append(torch.as_tensor(y, dtype=torch.int64))
        turned.append(torch.as_tensor(scene.actions[:n] != 0))
    return torch.cat(obs), torch.cat(goal), torch.cat(target), torch.cat(turned)


class Inputs:
    """The probe inputs, standardised with the train split's statistics."""

    def __init__(self, train_obs: Tensor):
        pooled = train_obs.mean(1)
        self.mean, self.std = pooled.mean(0), pooled.std(0) + 1e-6

    def pooled(self, cols: Tensor) -> Tensor:
        return (cols.mean(1) - self.mean) / self.std

    @staticmethod
    def bearing(obs: Tensor, goal: Tensor) -> Tensor:
        unit = lambda x: F.normalize(x - x.mean(-1, keepdim=True), dim=-1)  # noqa: E731
        o, g = unit(obs), unit(goal)
        cross = torch.einsum("bic,bjc->bij", o, g).flatten(1)  # observation column i vs goal column j
        whole = torch.einsum("bic,bc->bi", o, unit(goal.mean(1)))
        return 5.0 * torch.cat([cross, whole], 1)  # cosines are small; scale them towards unit variance

    def make(self, probe: str, obs: Tensor, goal: Tensor) -> Tensor:
        """The input of ``probe`` (one of PROBES) for observation and goal column features."""
        if probe == "observation":
            return self.pooled(obs)
        if probe == "observation + goal":
            return torch.cat([self.pooled(obs), self.pooled(goal)], 1)
        return torch.cat([self.pooled(obs), self.bearing(obs, goal)], 1)


def fit_probe(x_train: Tensor, y_train: Tensor, classes: int, epochs: int, seed: int) -> nn.Module:
    """A 1-hidden-layer MLP trained with cross-entropy, in eval mode."""
    torch.manual_seed(seed)
    probe = nn.Sequential(nn.Linear(x_train.shape[1], 256), nn.ReLU(), nn.Dropout(0.3), nn.Linear(256, classes))
    opt = torch.optim.AdamW(probe.parameters(), lr=1e-3, weight_decay=1e-2)
    for _ in range(epochs):
        probe.train()
        for idx in torch.randperm(len(x_train)).split(256):
            loss = F.cross_entropy(probe(x_train[idx]), y_train[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return probe.eval()


def parse_range(text: str) -> int:
    lo, _, hi = text.partition("-")
    if lo != "1" or not hi.isdigit() or int(hi) < 1:
        raise argparse.ArgumentTypeError(f"goal steps must look like 1-K with K >= 1, got {text!r}")
    return int(hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--labels", default="dis", help="pseudo labels to predict (a labels/NAME.json of every scene)")
    ap.add_argument("--train-split", default="train")
    ap.add_argument("--test-split", default="unseen_room")
    ap.add_argument("--goal-steps", type=parse_range, nargs="+", default=[5, 30], metavar="1-K",
                    help="goal ranges: the goal is 1..K steps after the observation (default: 1-5 1-30)")
    ap.add_argument("--semantic", action="store_true", help="predict the 9 semantic classes instead of forward / left / right")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    for name in ("epochs", "threads"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    try:
        ds = Dataset(args.dataset)
        train_scenes = ds.scenes(family=args.family, split=args.train_split)
        test_scenes = ds.scenes(family=args.family, split=args.test_split)
    except (DatasetError, ValueError) as exc:
        sys.exit(f"error: {exc}")
    for split, scenes in ((args.train_split, train_scenes), (args.test_split, test_scenes)):
        if not scenes:
            sys.exit(f"error: no {args.family} scenes in split {split!r} of {args.dataset}")
        missing = [s.scene_id for s in scenes if not s.has_labels(args.labels)]
        if missing:
            sys.exit(f"error: {len(missing)} scenes have no {args.labels!r} labels (first: {missing[0]}); run nolo label first")
    cache = FeatureCache(Path(args.dataset) / ".nolo_cache" / "columns")
    train_cols, test_cols = column_features(train_scenes, cache), column_features(test_scenes, cache)
    classes = NUM_SEMANTIC_ACTIONS if args.semantic else 3
    start = time.time()
    print(f"# Goal information in hindsight samples: {args.family}, {args.labels} labels, "
          f"{'semantic classes' if args.semantic else 'primitive actions'}")
    print(f"probe trained on {len(train_scenes)} {args.train_split} videos, scored on {len(test_scenes)} {args.test_split} videos\n")
    print("| goal steps ahead | probe input | actions right (%) | on turns (%) | on forward (%) |")
    print("|---|---|---|---|---|")
    for k_max in args.goal_steps:
        rng = np.random.default_rng(args.seed)
        tr_obs, tr_goal, tr_y, _ = hindsight_samples(train_scenes, train_cols, args.labels, k_max, args.semantic, rng)
        te_obs, te_goal, te_y, te_turned = hindsight_samples(test_scenes, test_cols, args.labels, k_max, args.semantic, rng)
        inp = Inputs(tr_obs)
        shuffled = torch.from_numpy(rng.permutation(len(te_goal)))
        for name in PROBES:
            probe = fit_probe(inp.make(name, tr_obs, tr_goal), tr_y, classes, args.epochs, args.seed)
            rows = [(name, inp.make(name, te_obs, te_goal))]
            if name == "observation + goal":  # the same probe, scored with other samples' goals
                rows.append(("observation + shuffled goal", inp.make(name, te_obs, te_goal[shuffled])))
            for label, x_test in rows:
                with torch.no_grad():
                    right = probe(x_test).argmax(1) == te_y
                print(f"| 1-{k_max} | {label} | {100 * right.float().mean():.1f} | {100 * right[te_turned].float().mean():.1f} "
                      f"| {100 * right[~te_turned].float().mean():.1f} |", flush=True)
    print(f"\n{time.time() - start:.0f} s")


if __name__ == "__main__":
    main()
