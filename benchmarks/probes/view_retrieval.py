"""Can one view say where in the context video it was taken? Single-view retrieval of random
views and of goal images, by frozen encoder features pooled in several ways and at several input sizes.

    .venv/bin/python benchmarks/probes/view_retrieval.py DATASET [--family apartments] [--split unseen_room]
        [--poses 100] [--image-size 128 224] [--pooling mean grid2 max gem3] [--max-scenes N] [--seed 0]
        [--place-model runs/place.safetensors ...]

For each scene of the split, `--poses` navigable poses are drawn (seeded) and rendered; each
view is matched to the context frame with the most similar descriptor (EfficientNet-Lite0's
last feature map, pooled, centred on the video's mean, cosine), and scored against the
simulator's truth:

    right       the matched frame was taken within 1 m and 45 degrees of the view
    reachable   some context frame was (the ceiling: where the walk never passed, no frame can be right)
    top-5       one of the five best frames is right

The goal images of the split are matched the same way and scored as in goal_localisation.py
(the matched frame in the goal's success region, the goal object in view). Poolings: ``mean``
(the global average the navigator uses), ``grid2`` (a 2 x 2 grid of averages, the layout of
the view), ``max`` and ``gem3`` (generalised mean, p = 3). ``--place-model``: one more row per
file, its pixel descriptor (nolo.model.place_model.PixelDescriptor, trained by `nolo
train-place`; frames centred on the video's mean small frame, dot product). What this separates: whether
NOLO-H's localisation is held back by the descriptor (pooling, resolution) or by the walk's
coverage of the house.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

POOLINGS = ("mean", "grid2", "max", "gem3")


def pool(fmap, kind: str):
    import torch.nn.functional as F

    if kind == "mean":
        return fmap.mean((2, 3))
    if kind == "grid2":
        return F.adaptive_avg_pool2d(fmap, 2).flatten(1)
    if kind == "max":
        return fmap.amax((2, 3))
    return fmap.clamp(min=1e-6).pow(3).mean((2, 3)).pow(1 / 3)


def feature_maps(encoder, frames: np.ndarray, size: int, batch: int = 32):
    """EfficientNet-Lite0's last feature map (N, 1280, s, s) of (N, H, W, 3) uint8 frames."""
    import torch

    from nolo.model.encoders import resize_frames

    out = []
    with torch.no_grad():
        for i in range(0, len(frames), batch):
            x = resize_frames(frames[i:i + batch], size).float() / 255.0
            x = ((x - encoder.mean) / encoder.std).contiguous(memory_format=torch.channels_last)
            out.append(encoder.backbone.forward_features(x).float())
    return torch.cat(out)


def centred_unit(x, mean):
    x = x - mean
    return x / x.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--poses", type=int, default=100, help="random views per scene")
    ap.add_argument("--image-size", type=int, nargs="+", default=[128], help="encoder input sides, pixels")
    ap.add_argument("--pooling", nargs="+", default=list(POOLINGS), choices=POOLINGS)
    ap.add_argument("--max-scenes", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--place-model", nargs="*", default=[], help="place model files whose pixel descriptors are scored too")
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.poses < 1 or min(args.image_size) < 32 or (args.max_scenes is not None and args.max_scenes < 1):
        ap.error("--poses and --max-scenes must be >= 1, --image-size >= 32")
    for p in args.place_model:
        if not Path(p).is_file():
            ap.error(f"place model not found: {p}")
    import torch

    torch.set_num_threads(1)
    from nolo.data.dataset import Dataset
    from nolo.model.encoders import build_goal_encoder
    from nolo.model.place_model import load_place_model, pixel_frames
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    places = {}
    for p in args.place_model:
        try:
            places[p] = load_place_model(p)
        except ValueError as exc:
            ap.error(str(exc))
        if places[p].pixels is None:
            ap.error(f"{p} has no pixel descriptor (train it with `nolo train-place --pixel-steps 800`)")
    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    encoder = build_goal_encoder("efficientnet_lite0")
    rng = np.random.default_rng(args.seed)
    views, goals, reach, ceiling = {}, {}, [], []
    sim, t0 = None, time.time()
    for i, scene in enumerate(scenes):
        if sim is None:
            sim = make_simulator(scene.backend, scene.simulator_config)
        sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
        poses = np.array([tuple(sim.nav.sample_pose(rng)) for _ in range(args.poses)])
        rendered = np.stack([sim.reset(Pose(*p)).frame for p in poses])
        frames, fp = scene.frames(), scene.poses
        dist = np.hypot(poses[:, None, 0] - fp[None, :, 0], poses[:, None, 1] - fp[None, :, 1])
        dh = np.abs(np.angle(np.exp(1j * (poses[:, None, 2] - fp[None, :, 2]))))
        right = (dist <= 1.0) & (dh <= math.radians(45))
        reach.append(right.any(1))
        visible, in_region = scene.visible(), scene.success_region()
        cols = np.array([scene.object_column(g.object_id) for g in scene.goals])
        images = np.stack([scene.goal_image(g) for g in scene.goals])
        ceiling.append(in_region[:, cols].any(0))
        rows = np.arange(len(poses))
        for size in args.image_size:
            ctx, obs, gl = (feature_maps(encoder, x, size) for x in (frames, rendered, images))
            for kind in args.pooling:
                name = f"{kind} @ {size} px"
                c = pool(ctx, kind)
                mean = c.mean(0)
                c = centred_unit(c, mean)
                order = np.argsort(-(centred_unit(pool(obs, kind), mean) @ c.T).numpy(), 1)[:, :5]
                views.setdefault(name, []).append(np.stack([right[rows, order[:, 0]], right[rows[:, None], order].any(1),
                                                            dist[rows, order[:, 0]]], 1))
                best = (centred_unit(pool(gl, kind), mean) @ c.T).numpy().argmax(1)
                goals.setdefault(name, []).append(np.stack([in_region[best, cols], visible[best, cols]], 1))
        for path, model in places.items():
            name = f"pixel descriptor of {Path(path).name} @ {model.cfg.pixel_size} px"
            small = pixel_frames(frames, model.cfg.pixel_size)
            mean = small.float().mean(0)
            c = model.describe(small, mean)
            order = np.argsort(-(model.describe(pixel_frames(rendered, model.cfg.pixel_size), mean) @ c.T).numpy(), 1)[:, :5]
            views.setdefault(name, []).append(np.stack([right[rows, order[:, 0]], right[rows[:, None], order].any(1),
                                                        dist[rows, order[:, 0]]], 1))
            best = (model.describe(pixel_frames(images, model.cfg.pixel_size), mean) @ c.T).numpy().argmax(1)
            goals.setdefault(name, []).append(np.stack([in_region[best, cols], visible[best, cols]], 1))
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    sim.close()
    reach, ceiling = np.concatenate(reach), np.concatenate(ceiling)
    print(f"{len(reach)} random views of {len(scenes)} {args.family} {args.split} scenes (seed {args.seed}); "
          f"a context frame within 1 m and 45 deg exists for {100 * reach.mean():.1f} % of them. "
          f"{len(ceiling)} goal images; the goal's success region is in some context frame for {100 * ceiling.mean():.1f} %\n")
    print("| descriptor | views: best frame right (%) | of the reachable (%) | top-5 right, of the reachable (%) | "
          "median error of the best frame (m) | goals: best frame in the success region (%) | goal object in view (%) |")
    print("|---|---|---|---|---|---|---|")
    for name, v in views.items():
        v, g = np.concatenate(v), 100 * np.concatenate(goals[name]).mean(0)
        print(f"| {name} | {100 * v[:, 0].mean():.1f} | {100 * v[reach, 0].mean():.1f} | {100 * v[reach, 1].mean():.1f} | "
              f"{np.median(v[:, 2]):.2f} | {g[0]:.1f} | {g[1]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
