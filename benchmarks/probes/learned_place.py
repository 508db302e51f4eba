"""Can a head trained on the training videos place a random view better than the frozen features?

    .venv/bin/python benchmarks/probes/learned_place.py DATASET --head descriptor|cnn|relative-pose
        [--family apartments] [--split unseen_room] [--poses 100] [--steps 1500] [--seed 0]
        [--map-cache DIR] [--max-scenes N]

NOLO-H places a view by the centred cosine of EfficientNet-Lite0's pooled features (128 px).
Two heads that learn from the training videos' pixels and pseudo labels alone (no simulator
pose, no true action) are trained here and scored against the simulator's truth on random
navigable views of the evaluation scenes (seeded, rendered), as view_retrieval.py scores:

    descriptor      a place descriptor over the frozen 4 x 4 feature map (1x1 convolutions, the
                    layout kept, an MLP, unit length), trained contrastively (InfoNCE, both ways,
                    temperature 0.07): a frame's positive is a frame of the same video whose
                    dead-reckoned pose lies within 2 steps and one turn of it (at most 200 frames
                    apart), every other frame of the batch is a negative (32 frames each of 8
                    videos, so most negatives are of the same house) except those within 4 steps
                    and two turns. Printed: the best frame right (taken within 1 m and 45 deg of
                    the view), of the views some frame could be right for, by the cosine, by the
                    descriptor and by their sum (cosine / 0.05 + similarity / 0.07), and the top 5.
    cnn             the same contrastive training, but of a small CNN on the frames' pixels
                    (64 px, centred on the video's mean frame; four stride-2 3x3 convolutions with
                    batch norm, 32-128 channels, a 256-d unit vector: the place model's PixelDescriptor): no
                    pretrained encoder.
                    Printed as for the descriptor.
    relative-pose   where the view stands relative to a context frame: a pair MLP over both
                    pooled features regresses the view's forward / left offset from the frame
                    (steps, Huber) and classifies the heading change (12 turns), on pairs whose
                    dead-reckoned poses lie within 8 steps (at most 200 frames apart). Each view
                    is placed through its best frame by the cosine: at the frame's true pose, and
                    at that pose moved by the predicted offset. Printed: the position error (median)
                    and the share within 1 m and 45 deg, over all views, the reachable ones and
                    the views off the walk (no frame within 1 m and 45 deg).

Feature maps are kept in ``--map-cache`` (default DATASET/.nolo_cache/feature_maps) by the
content hash of each video, as safetensors (float16, 42 MB a 900-frame video).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from view_retrieval import feature_maps  # noqa: E402 - a sibling probe

TURNS = 12  # heading classes of the relative-pose head (30-degree turns)
PIXELS = 64  # the cnn head's input side


def cached_maps(scene, encoder, cache: Path, frames: np.ndarray | None = None):
    """(N, 1280, 4, 4) float16 feature maps of a scene's frames at 128 px, through the cache."""
    from safetensors.torch import load_file, save_file

    from nolo.fileio import content_digest

    frames = scene.frames() if frames is None else frames
    path = cache / f"{scene.scene_id}-{content_digest(frames)[:16]}-efficientnet_lite0-128.safetensors"
    if path.is_file():
        return load_file(str(path))["maps"]
    maps = feature_maps(encoder, frames, 128).half().contiguous()
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    save_file({"maps": maps}, str(tmp))
    os.replace(tmp, path)
    return maps


def near_pairs(poses: np.ndarray, radius: float, turns: int, max_gap: int = 200) -> np.ndarray:
    """(N, N) bool: dead-reckoned poses within ``radius`` steps and ``turns`` 30-degree turns, at most ``max_gap`` frames apart."""
    from nolo.training.place import near_poses

    return near_poses(poses, radius, turns, 30.0, max_gap)


def build_heads():
    import torch.nn.functional as F
    from torch import nn

    class Descriptor(nn.Module):
        """A unit-length place descriptor of a (1280, 4, 4) feature map centred on its video's mean map."""

        def __init__(self, dim: int = 1280, mid: int = 64, out: int = 256):
            super().__init__()
            self.reduce = nn.Sequential(nn.Conv2d(dim, 256, 1), nn.GELU(), nn.Conv2d(256, mid, 1))
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(mid * 16, 512), nn.GELU(), nn.Linear(512, out))

        def forward(self, maps, mean):
            return F.normalize(self.head(self.reduce(maps.float() - mean.float())), dim=-1)

    class RelativePose(nn.Module):
        """View a's forward / left offset (steps) and heading change (turn classes) from frame b."""

        def __init__(self, dim: int = 1280, hidden: int = 512):
            super().__init__()
            self.proj = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden))
            self.pair = nn.Sequential(nn.Linear(4 * hidden, hidden), nn.GELU(), nn.Dropout(0.1),
                                      nn.Linear(hidden, hidden), nn.GELU())
            self.offset, self.heading = nn.Linear(hidden, 2), nn.Linear(hidden, TURNS)

        def forward(self, fa, fb):
            import torch

            a, b = self.proj(fa), self.proj(fb)
            h = self.pair(torch.cat([a, b, a * b, a - b], -1))
            return self.offset(h), self.heading(h)

    return Descriptor, RelativePose


def small_frames(frames: np.ndarray):
    """(N, 3, 64, 64) uint8 tensor of (N, H, W, 3) frames, as the place model's pixel descriptor reads them."""
    from nolo.model.place_model import pixel_frames

    return pixel_frames(frames, PIXELS)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--head", required=True, choices=("descriptor", "cnn", "relative-pose"))
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room", help="scenes the random views are drawn in")
    ap.add_argument("--poses", type=int, default=100, help="random views per scene")
    ap.add_argument("--steps", type=int, default=1500, help="optimiser updates")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--map-cache", default=None)
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.map_cache and Path(args.map_cache).exists() and not Path(args.map_cache).is_dir():
        ap.error(f"--map-cache must be a folder, {args.map_cache} is a file")
    if args.poses < 1 or args.steps < 1 or (args.max_scenes is not None and args.max_scenes < 1):
        ap.error("--poses, --steps and --max-scenes must be >= 1")
    import torch
    import torch.nn.functional as F

    from nolo.data.dataset import Dataset
    from nolo.model.encoders import build_goal_encoder
    from nolo.navigation.odometry import dead_reckon, relative, wrap
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    ds = Dataset(args.dataset)
    train = [s for s in ds.scenes(family=args.family, split="train") if s.has_labels("dis")]
    scenes = ds.scenes(family=args.family, split=args.split)[: args.max_scenes]
    if len(train) < 2:
        ap.error(f"need at least 2 {args.family} train scenes with dis labels in {args.dataset} (run `nolo label` first)")
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    cache = Path(args.map_cache) if args.map_cache else Path(args.dataset) / ".nolo_cache" / "feature_maps"
    encoder = build_goal_encoder("efficientnet_lite0")
    t0 = time.time()
    maps, poses = [], []
    for s in train:  # the cnn head reads the frames themselves, the others the frozen encoder's maps
        maps.append(small_frames(s.frames()) if args.head == "cnn" else cached_maps(s, encoder, cache))
        labels = s.labels("dis")
        poses.append(dead_reckon(labels.actions, labels.static, 30.0))  # pseudo-odometry: no simulator pose
    print(f"{len(train)} training videos ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    Descriptor, RelativePose = build_heads()
    contrastive = args.head in ("descriptor", "cnn")

    # ------------------------------------------------------------------ training
    if contrastive:
        if args.head == "descriptor":
            model = Descriptor()
        else:  # the place model's own pixel descriptor, as `nolo train-place --pixel-steps` trains it
            from nolo.model.place_model import PixelDescriptor, PlaceModelConfig

            model = PixelDescriptor(PlaceModelConfig(pixel_size=PIXELS))
        means = [m.float().mean(0) for m in maps]
        positives = [near_pairs(p, 2.0, 1) for p in poses]
        for p in positives:
            np.fill_diagonal(p, False)
        ignored = [near_pairs(p, 4.0, 2) for p in poses]
        anchors = [np.flatnonzero(p.any(1)) for p in positives]
    else:
        model = RelativePose()
        pooled = torch.cat([m.float().mean((2, 3)) - m.float().mean((0, 2, 3)) for m in maps])
        flat = np.concatenate(poses)
        start = np.concatenate([[0], np.cumsum([len(p) for p in poses])[:-1]])
        partners = [np.flatnonzero(row) + o for p, o in zip(poses, start, strict=True) for row in near_pairs(p, 8.0, 6)]
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    model.train()
    for step in range(args.steps):
        for g in opt.param_groups:
            g["lr"] = 1e-3 * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / args.steps)))
        if contrastive:
            vids = rng.choice(len(maps), size=min(8, len(maps)), replace=False)
            rows_a, rows_p, centre, video, ia, ip = [], [], [], [], [], []
            for v in vids:
                a = rng.choice(anchors[v], size=min(32, len(anchors[v])), replace=False)
                p = np.array([rng.choice(np.flatnonzero(positives[v][i])) for i in a])
                rows_a.append(maps[v][a])
                rows_p.append(maps[v][p])
                centre.append(means[v][None].expand(len(a), -1, -1, -1))
                video += [v] * len(a)
                ia += list(a)
                ip += list(p)
            centre, video, ia, ip = torch.cat(centre), np.array(video), np.array(ia), np.array(ip)
            za, zp = model(torch.cat(rows_a), centre), model(torch.cat(rows_p), centre)
            logits = za @ zp.T / 0.07
            skip = np.zeros((len(za), len(za)), dtype=bool)  # near the anchor, but not its positive: neither
            for v in vids:
                r = np.flatnonzero(video == v)
                skip[np.ix_(r, r)] = ignored[v][np.ix_(ia[r], ip[r])]
            np.fill_diagonal(skip, False)
            logits = logits.masked_fill(torch.from_numpy(skip), -1e4)
            target = torch.arange(len(za))
            loss = 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))  # InfoNCE, both ways
        else:
            a = rng.integers(len(flat), size=256)
            b = np.array([rng.choice(partners[i]) for i in a])
            fwd, left, dh = relative(flat[b], flat[a])  # view a seen from frame b
            cls = np.mod(np.rint(dh / math.radians(30)).astype(np.int64), TURNS)
            offset, heading = model(pooled[a], pooled[b])
            loss = (F.smooth_l1_loss(offset, torch.tensor(np.stack([fwd, left], 1), dtype=torch.float32))
                    + F.cross_entropy(heading, torch.from_numpy(cls)))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 250 == 0 or step == args.steps - 1:
            print(f"step {step}: loss {float(loss.detach()):.3f} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    model.eval()

    # ------------------------------------------------------------------ scoring on random views
    sim = None
    found: dict[str, list] = {}
    placed, reach = [], []
    for i, scene in enumerate(scenes):
        if sim is None:
            sim = make_simulator(scene.backend, scene.simulator_config)
        sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
        vp = np.array([tuple(sim.nav.sample_pose(rng)) for _ in range(args.poses)])
        views = np.stack([sim.reset(Pose(*p)).frame for p in vp])
        fp = scene.poses
        dist = np.hypot(vp[:, None, 0] - fp[None, :, 0], vp[:, None, 1] - fp[None, :, 1])
        dh = np.abs(wrap(vp[:, None, 2] - fp[None, :, 2]))
        right = (dist <= 1.0) & (dh <= math.radians(45))
        reach.append(right.any(1))
        rows = np.arange(len(vp))
        with torch.no_grad():
            ctx, obs = cached_maps(scene, encoder, cache).float(), feature_maps(encoder, views, 128)
            cg, og = ctx.mean((2, 3)), obs.mean((2, 3))
            gm = cg.mean(0)
            cos = (F.normalize(og - gm, dim=1) @ F.normalize(cg - gm, dim=1).T).numpy()
            rank = {"centred-feature cosine": cos}
            if contrastive:
                if args.head == "cnn":
                    ctx, obs = small_frames(scene.frames()), small_frames(views)
                mean = ctx.float().mean(0)
                dc = torch.cat([model(ctx[k: k + 256], mean) for k in range(0, len(ctx), 256)])
                sim_d = (model(obs, mean) @ dc.T).numpy()
                name = "learned descriptor" if args.head == "descriptor" else "CNN trained on the videos"
                rank[name] = sim_d
                rank[f"cosine / 0.05 + {name} / 0.07"] = cos / 0.05 + sim_d / 0.07
                for name, score in rank.items():
                    order = np.argsort(-score, 1)[:, :5]
                    found.setdefault(name, []).append(np.stack([right[rows, order[:, 0]], right[rows[:, None], order].any(1)], 1))
            else:
                best = cos.argmax(1)
                offset, heading = model(og - gm, cg[best] - gm)
                turns = (heading.argmax(-1).numpy() + TURNS // 2) % TURNS - TURNS // 2
                step = float(scene.simulator_config.forward_step)
                node = np.stack([fp[best, 0] / step, -fp[best, 1] / step, fp[best, 2]], 1)  # steps, heading from +x toward -z
                truth = np.stack([vp[:, 0] / step, -vp[:, 1] / step, vp[:, 2]], 1)
                c, s = np.cos(node[:, 2]), np.sin(node[:, 2])
                fx, fy = offset[:, 0].numpy(), offset[:, 1].numpy()
                moved = np.stack([node[:, 0] + c * fx - s * fy, node[:, 1] + s * fx + c * fy,
                                  node[:, 2] + turns * math.radians(30)], 1)
                err = [(np.hypot(*(p[:, :2] - truth[:, :2]).T) * step, np.abs(wrap(p[:, 2] - truth[:, 2]))) for p in (node, moved)]
                placed.append(np.stack([err[0][0], err[0][1], err[1][0], err[1][1]], 1))
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    sim.close()
    reach = np.concatenate(reach)
    print(f"{len(reach)} random views of {len(scenes)} {args.family} {args.split} scenes (seed {args.seed}); a context frame "
          f"within 1 m and 45 deg exists for {reach.sum()} ({100 * reach.mean():.1f} %). Head: {args.head}, "
          f"{args.steps} updates on {len(train)} training videos.\n")
    if contrastive:
        print("| ranking | best frame right, of the reachable (%) | top-5 right, of the reachable (%) |")
        print("|---|---|---|")
        for name, rows_ in found.items():
            r = np.concatenate(rows_)[reach]
            print(f"| {name} | {100 * r[:, 0].mean():.1f} | {100 * r[:, 1].mean():.1f} |")
        return 0
    e = np.concatenate(placed)
    ok = [(e[:, 0] <= 1) & (e[:, 1] <= math.radians(45)), (e[:, 2] <= 1) & (e[:, 3] <= math.radians(45))]
    print("| views | count | median error at the frame (m) | moved by the predicted offset (m) | "
          "within 1 m and 45 deg at the frame (%) | moved (%) |")
    print("|---|---|---|---|---|---|")
    for name, m in (("all", np.ones(len(e), bool)), ("reachable", reach), ("off the walk", ~reach)):
        print(f"| {name} | {m.sum()} | {np.median(e[m, 0]):.2f} | {np.median(e[m, 2]):.2f} | "
              f"{100 * ok[0][m].mean():.1f} | {100 * ok[1][m].mean():.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
