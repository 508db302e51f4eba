"""Does aligning a view's pixels with a context frame place it better than frozen features alone?

    .venv/bin/python benchmarks/probes/view_alignment.py DATASET [--family apartments] [--split unseen_room]
        [--poses 60] [--top 8] [--flow] [--seed 0] [--max-scenes N]

For each scene, `--poses` navigable poses are drawn (seeded) and rendered. Each view is matched to
the context frames by the centred cosine of its frozen EfficientNet-Lite0 features (128 px, what
NOLO-H's localisation compares), and the `--top` best frames are checked again by aligning the
pictures (once NavigatorConfig.view_align, measured level in closed loop and taken out): the labeler's scorer (nolo.labeling.rule.DenseScorer, 48 px
grey) warps the view onto the frame under the navigator's motions (the same place, a step or two
ahead or behind, a half or whole turn aside; `--flow`: with DIS flow after the warp), and the best
motion's residual is the frame's misfit. A frame is right when it was taken within 1 m and 45
degrees of the view. Printed, over the views some frame could be right for: top-1 by the cosine,
re-ranked by the residual alone among the top K, and by cosine - lambda x residual.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

TURN_SHIFT = 0.266  # of the image width: how far one 30 degree turn moves the picture at the houses' 90 degree lens
ALIGN_HYPOTHESES = [("zoom", 1.0), ("zoom", 1.3), ("zoom", 1 / 1.3), ("zoom", 1.7), ("zoom", 1 / 1.7),
                    ("shift", TURN_SHIFT), ("shift", -TURN_SHIFT), ("shift", TURN_SHIFT / 2), ("shift", -TURN_SHIFT / 2)]
"""The motions from a frame to the view: the same place, one or two steps ahead or behind (zooms
1.3 and 1.7, as the labeler's forward hypotheses), a whole or half turn either way (the image
shift of the collector's 30 degree turn at its 90 degree lens, 0.266 W)."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--poses", type=int, default=60, help="random views per scene")
    ap.add_argument("--top", type=int, default=8, help="frames checked by alignment per view")
    ap.add_argument("--flow", action="store_true", help="score each motion with DIS flow after the warp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.poses < 1 or args.top < 1:
        ap.error("--poses and --top must be >= 1")
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from nolo.data.dataset import Dataset
    from nolo.labeling.flow import get_backend as flow_backend
    from nolo.labeling.rule import DenseScorer
    from nolo.model.encoders import build_goal_encoder, encode_frames, resize_frames
    from nolo.navigation.navigator import _small_grey
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    encoder = build_goal_encoder("efficientnet_lite0")
    scorer = DenseScorer(flow_backend("dis"))
    rng = np.random.default_rng(args.seed)
    right_top, residual, cosine, reach = [], [], [], []
    sim, t0 = None, time.time()
    for i, scene in enumerate(scenes):
        if sim is None:
            sim = make_simulator(scene.backend, scene.simulator_config)
        sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
        poses = np.array([tuple(sim.nav.sample_pose(rng)) for _ in range(args.poses)])
        views = np.stack([sim.reset(Pose(*p)).frame for p in poses])
        frames, fp = scene.frames(), scene.poses
        dist = np.hypot(poses[:, None, 0] - fp[None, :, 0], poses[:, None, 1] - fp[None, :, 1])
        dh = np.abs(np.angle(np.exp(1j * (poses[:, None, 2] - fp[None, :, 2]))))
        right = (dist <= 1.0) & (dh <= math.radians(45))
        with torch.no_grad():
            ctx = encode_frames(encoder, resize_frames(frames, 128))
            obs = encode_frames(encoder, resize_frames(views, 128))
        mean = ctx.mean(0)
        cos = (torch.nn.functional.normalize(obs - mean, dim=1) @ torch.nn.functional.normalize(ctx - mean, dim=1).T).numpy()
        small = {}
        for v in range(len(poses)):
            top = np.argsort(-cos[v])[: args.top]
            a = _small_grey(views[v])
            res = np.full(len(top), np.inf)
            for r, j in enumerate(top):
                if j not in small:
                    small[j] = _small_grey(frames[j])
                e = scorer.errors(scorer.prepare(a, small[j]), ALIGN_HYPOTHESES, refine=args.flow)
                if np.isfinite(e).any():
                    res[r] = float(np.nanmin(e))
            right_top.append(right[v, top])
            residual.append(res)
            cosine.append(cos[v, top])
            reach.append(right[v].any())
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    sim.close()
    right_top, residual, cosine, reach = map(np.asarray, (right_top, residual, cosine, reach))
    rt, rs, cs = right_top[reach], residual[reach], cosine[reach]
    rows = np.arange(len(rt))
    print(f"{len(reach)} random views of {len(scenes)} {args.family} {args.split} scenes (seed {args.seed}); a context "
          f"frame within 1 m and 45 deg exists for {reach.sum()} ({100 * reach.mean():.1f} %). Alignment "
          f"{'with' if args.flow else 'without'} flow, top {args.top}.\n")
    print("| ranking | best frame right, of the reachable (%) |")
    print("|---|---|")
    print(f"| centred-feature cosine | {100 * rt[:, 0].mean():.1f} |")
    print(f"| alignment residual among the top {args.top} | {100 * rt[rows, np.argmin(rs, 1)].mean():.1f} |")
    for lam in (0.05, 0.1, 0.2, 0.4, 0.8):
        print(f"| cosine - {lam} x residual | {100 * rt[rows, np.argmax(cs - lam * rs, 1)].mean():.1f} |")
    print(f"| some frame of the top {args.top} right (ceiling) | {100 * rt.any(1).mean():.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
