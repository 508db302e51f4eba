"""Training of the goal-object head (nolo.model.goal_object) on annotated scenes.

Each update draws goal images of the training scenes and, for each, frames of its scene's
context video that show the goal's object (up to half) and frames that do not; both outputs
(object in view, view inside the success region: visible and within the success distance)
are fitted by binary cross-entropy. The frames' and goals' frozen features come through the
dataset's feature cache, as the place model's do.
"""

from __future__ import annotations

import torch

from nolo.model.goal_object import ENCODER, GoalObjectHead


def scene_pairs(scene, encoder, image_size: int, cache_root) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One scene's training material: its frames' centred unit features (N, D), its goal images'
    (G, D), centred on the same video mean, and the annotations (G, N, 2): the goal's object in
    the frame, the frame inside the object's success region."""
    import numpy as np

    from nolo.model.encoders import FeatureCache, encode_frames, resize_frames

    feats = FeatureCache(cache_root).get(scene, ENCODER, image_size, None, encoder=encoder,
                                         log=lambda *_: None).float()
    mean = feats.mean(0)
    goals = scene.goals
    images = np.stack([scene.goal_image(g) for g in goals])
    goal_feats = encode_frames(encoder, resize_frames(images, image_size)).float()
    cols = [scene.object_column(g.object_id) for g in goals]
    labels = np.stack([scene.visible()[:, cols].T, scene.success_region()[:, cols].T], -1)
    unit = torch.nn.functional.normalize
    return unit(feats - mean, dim=1), unit(goal_feats - mean, dim=1), torch.from_numpy(labels)


def train_goal_object_head(datasets, out, steps: int = 1500, seed: int = 0, split: str | None = "train",
                           image_size: int = 128, batch_goals: int = 16, per_goal: int = 64, log=print) -> dict:
    """Train a `GoalObjectHead` on the annotated scenes of ``datasets`` (``split`` only; None:
    every scene) and write it to ``out`` (safetensors, atomic). Each batch: ``batch_goals`` goal
    images, for each up to half of ``per_goal`` frames that show its object and the rest that do
    not; binary cross-entropy on both outputs."""
    import json
    import os
    from pathlib import Path

    import numpy as np
    from safetensors.torch import save_file
    from tqdm import tqdm

    from nolo.data.dataset import Dataset
    from nolo.model.encoders import build_goal_encoder

    out = Path(out)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    scenes = [(root, s) for root in datasets for s in Dataset(root).scenes(split=split)]
    if not scenes:
        raise ValueError(f"no {split or 'annotated'} scenes in {', '.join(map(str, datasets))}")
    scenes = [(root, s) for root, s in scenes if s.goals]  # a scene without goal images has nothing to learn from
    if not scenes:
        raise ValueError(f"no {split or ''} scene of {', '.join(map(str, datasets))} has goal images (collect them with `nolo collect`)")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    encoder = build_goal_encoder(ENCODER, None)
    data = []
    for root, scene in tqdm(scenes, desc="goal-object features", leave=False):
        data.append(scene_pairs(scene, encoder, image_size, Path(root) / ".nolo_cache" / "features"))
    head = GoalObjectHead(dropout=0.3)
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=1e-2)
    loss = torch.zeros(())
    for _ in tqdm(range(steps), desc="goal-object head", leave=False):
        views, goals, targets = [], [], []
        for _ in range(batch_goals):
            frames, goal_feats, labels = data[rng.integers(len(data))]
            g = int(rng.integers(len(goal_feats)))
            shown = labels[g, :, 0].numpy()
            pos, neg = np.flatnonzero(shown), np.flatnonzero(~shown)
            k = min(len(pos), per_goal // 2)
            idx = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, min(len(neg), per_goal - k), replace=False)])
            views.append(frames[idx])
            goals.append(goal_feats[g].expand(len(idx), -1))
            targets.append(labels[g, idx].float())
        logits = head(torch.cat(views), torch.cat(goals))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, torch.cat(targets))
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.eval()
    summary = {"steps": steps, "seed": seed, "scenes": len(scenes), "encoder": ENCODER, "image_size": image_size,
               "final_loss": round(float(loss.detach()), 4)}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + f".{os.getpid()}.tmp")
    save_file({k: v.detach().contiguous() for k, v in head.state_dict().items()}, str(tmp),
              metadata={"format": "nolo-goal-object-1", "train": json.dumps(summary)})
    os.replace(tmp, out)
    log(f"goal-object head: {summary} -> {out}")
    return summary

