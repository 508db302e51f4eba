"""Training of the goal-object head (nolo.model.goal_object) on annotated scenes.

Each update draws goal images of the training scenes and, for each, views of its scene that
show the goal's object (up to half) and views that do not; both outputs (object in view, view
inside the success region: visible and within the success distance) are fitted by binary
cross-entropy. The views are the scene's context video frames and, by default as many again,
views the scene's simulator renders for the purpose (`render_views`): near each goal object,
looking roughly at it, and anywhere. The walk passes an object a few times, at headings and
distances the collector chose; the rendered views cover the approach from every side, which is
where the STOP must tell 0.9 m from 1.2 m. The frames' and goals' frozen features come through
the dataset's feature cache, as the place model's do; the rendered views' are cached beside.
"""

from __future__ import annotations

import torch

from nolo.model.goal_object import ENCODER, GoalObjectHead


def scene_pairs(scene, encoder, image_size: int, cache_root) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One scene's training material: its frames' centred unit features (N, D), its goal images'
    (G, D), centred on the same video mean, and the annotations (G, N, 2): the goal's object in
    the frame, the frame inside the object's success region."""
    return _scene_material(scene, encoder, image_size, cache_root)[:3]


def _scene_material(scene, encoder, image_size: int, cache_root):
    """`scene_pairs` and the video's mean feature they were centred on."""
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
    return unit(feats - mean, dim=1), unit(goal_feats - mean, dim=1), torch.from_numpy(labels), mean


NEAR_DISTANCE = 2.5
"""Metres from an object's surface within which `render_views` places its near views."""


def _scene_spec(scene):
    """What the scene's simulator loads: the embedded simulator's house as meta.json recorded it
    (a hand-made house too), any other backend's scene by its id."""
    from nolo.simulator.backends import get_backend
    from nolo.simulator.scenes import SceneSpec

    recorded = scene.meta.get("scene")
    if scene.backend == "miniworld" and recorded:
        return SceneSpec.from_dict(recorded)
    return get_backend(scene.backend).scene(scene.scene_id)


def render_views(scene, sim, encoder, image_size: int, cache_root, near_per_object: int = 40,
                 random_views: int = 240, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Annotated views of a scene that its video does not have, rendered by ``sim`` (a simulator
    of the scene's backend and camera; not touched when the views are cached): for every goal object ``near_per_object`` views from
    random free places within `NEAR_DISTANCE` of it, facing it give or take one radian, and
    ``random_views`` from anywhere at any heading. Returns their frozen features (R, D), not
    centred, and the simulator's labels (R, M, 2) per object id: visible, inside its success
    region. Kept in ``cache_root`` by scene and settings (the draws are seeded)."""
    import hashlib
    import json
    import math
    import os
    from pathlib import Path

    import numpy as np

    from nolo.model.encoders import encode_frames, resize_frames
    from nolo.simulator.protocol import Pose

    key = json.dumps([scene.scene_id, scene.meta.get("simulator"), scene.meta.get("scene"), near_per_object,
                      random_views, seed, ENCODER, image_size], sort_keys=True, default=str)
    path = Path(cache_root) / f"{scene.scene_id}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"
    if path.is_file():
        with np.load(path) as z:
            return torch.from_numpy(z["features"]).float(), torch.from_numpy(z["labels"])
    sim.load_scene(_scene_spec(scene))
    rng = np.random.default_rng([seed, int(hashlib.sha1(scene.scene_id.encode()).hexdigest()[:8], 16)])
    nav = sim.nav
    cells = np.argwhere(nav.navigable)
    xz = np.array([nav.to_world(int(r), int(c)) for r, c in cells])
    poses = []
    for oid in sorted({g.object_id for g in scene.goals}):
        obj = sim.spec.targets[oid]
        near = np.flatnonzero(np.hypot(xz[:, 0] - obj.x, xz[:, 1] - obj.z) - obj.radius <= NEAR_DISTANCE)
        for i in near[rng.integers(len(near), size=near_per_object)] if len(near) else ():
            x, z = xz[i]
            poses.append(Pose(x, z, math.atan2(-(obj.z - z), obj.x - x) + rng.uniform(-1.0, 1.0)))
    for i in rng.integers(len(xz), size=random_views):
        poses.append(Pose(*xz[i], rng.uniform(-math.pi, math.pi)))
    frames, visible, distance = [], [], []
    for pose in poses:
        obs = sim.render_at(pose)
        frames.append(obs.frame)
        visible.append(obs.visible_pixels >= sim.config.min_visible_pixels)
        distance.append(obs.distances)
    frames, visible = np.stack(frames), np.stack(visible)
    inside = visible & (np.stack(distance) <= sim.config.success_distance)
    feats = torch.cat([encode_frames(encoder, resize_frames(frames[i:i + 64], image_size)).float()
                       for i in range(0, len(frames), 64)])
    labels = np.stack([visible, inside], -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
    np.savez(tmp, features=feats.half().numpy(), labels=labels)
    os.replace(tmp, path)
    return feats.half().float(), torch.from_numpy(labels)


def train_goal_object_head(datasets, out, steps: int = 1500, seed: int = 0, split: str | None = "train",
                           image_size: int = 128, batch_goals: int = 16, per_goal: int = 64,
                           near_views: int = 40, random_views: int = 240, rendered_share: float = 0.5,
                           log=print) -> dict:
    """Train a `GoalObjectHead` on the annotated scenes of ``datasets`` (``split`` only; None:
    every scene) and write it to ``out`` (safetensors, atomic). Each batch: ``batch_goals`` goal
    images, for each ``per_goal`` views, ``rendered_share`` of them rendered (`render_views`,
    ``near_views`` per goal object and ``random_views`` per scene; both 0: the video frames
    alone), and of each kind up to half that show its object; binary cross-entropy on both outputs."""
    import json
    import os
    from pathlib import Path

    import numpy as np
    from safetensors.torch import save_file
    from tqdm import tqdm

    from nolo.data.dataset import Dataset
    from nolo.model.encoders import build_goal_encoder
    from nolo.simulator.backends import make_simulator

    out = Path(out)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    scenes = [(root, s) for root in datasets for s in Dataset(root).scenes(split=split)]
    if not scenes:
        raise ValueError(f"no {split or 'annotated'} scenes in {', '.join(map(str, datasets))}")
    scenes = [(root, s) for root, s in scenes if s.goals]  # a scene without goal images has nothing to learn from
    if not scenes:
        raise ValueError(f"no {split or ''} scene of {', '.join(map(str, datasets))} has goal images (collect them with `nolo collect`)")
    if not 0.0 <= rendered_share <= 1.0:
        raise ValueError(f"rendered_share must be in [0, 1], got {rendered_share}")
    if near_views < 0 or random_views < 0:
        raise ValueError(f"near_views and random_views must be >= 0, got {near_views} and {random_views}")
    render = rendered_share > 0 and (near_views > 0 or random_views > 0)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    encoder = build_goal_encoder(ENCODER, None)
    data, sims = [], {}
    unit = torch.nn.functional.normalize
    try:
        for root, scene in tqdm(scenes, desc="goal-object views", leave=False):
            cache = Path(root) / ".nolo_cache"
            frames, goal_feats, labels, mean = _scene_material(scene, encoder, image_size, cache / "features")
            rendered = None
            if render:
                key = (scene.backend, json.dumps(scene.meta.get("simulator"), sort_keys=True))
                if key not in sims:
                    sims[key] = make_simulator(scene.backend, scene.simulator_config)
                feats, rlabels = render_views(scene, sims[key], encoder, image_size, cache / "object_views",
                                              near_views, random_views, seed=0)
                ids = [g.object_id for g in scene.goals]
                rendered = (unit(feats - mean, dim=1), rlabels[:, ids].permute(1, 0, 2))
            data.append((frames, goal_feats, labels, rendered))
    finally:
        for sim in sims.values():
            sim.close()

    def draw(views, labels, g, n):
        """n views for goal g, up to half of them showing its object."""
        shown = labels[g, :, 0].numpy()
        pos, neg = np.flatnonzero(shown), np.flatnonzero(~shown)
        k = min(len(pos), n // 2)
        idx = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, min(len(neg), n - k), replace=False)])
        return views[idx], labels[g, idx].float()

    head = GoalObjectHead(dropout=0.3)
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=1e-2)
    loss = torch.zeros(())
    n_rendered = int(round(per_goal * rendered_share))
    for _ in tqdm(range(steps), desc="goal-object head", leave=False):
        views, goals, targets = [], [], []
        for _ in range(batch_goals):
            frames, goal_feats, labels, rendered = data[rng.integers(len(data))]
            g = int(rng.integers(len(goal_feats)))
            parts = [(frames, labels, per_goal - n_rendered if rendered else per_goal)]
            if rendered:
                parts.append((*rendered, n_rendered))
            for pool, pool_labels, n in parts:
                if n:
                    v, t = draw(pool, pool_labels, g, n)
                    views.append(v)
                    goals.append(goal_feats[g].expand(len(v), -1))
                    targets.append(t)
        logits = head(torch.cat(views), torch.cat(goals))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, torch.cat(targets))
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.eval()
    summary = {"steps": steps, "seed": seed, "scenes": len(scenes), "encoder": ENCODER, "image_size": image_size,
               "near_views": near_views if render else 0, "random_views": random_views if render else 0,
               "rendered_share": rendered_share if render else 0.0, "final_loss": round(float(loss.detach()), 4)}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + f".{os.getpid()}.tmp")
    save_file({k: v.detach().contiguous() for k, v in head.state_dict().items()}, str(tmp),
              metadata={"format": "nolo-goal-object-1", "train": json.dumps(summary)})
    os.replace(tmp, out)
    log(f"goal-object head: {summary} -> {out}")
    return summary

