"""Which heading leads a lost robot back to the walk? View cues against the ground they gain.

    .venv/bin/python benchmarks/probes/heading_cues.py PLACE_MODEL DATASET
        [--split unseen_room] [--starts 6] [--steps 8] [--off-walk 1.5] [--feature-cache DIR] [--json rows.json]

From each of the first `--starts` random-protocol starts of every scene of the split, the 12
headings (30 degrees apart) are rendered and scored by cues a navigator could compute from the
view and its map, then walked `--steps` MoveForwards in the simulator (blocked moves stay put).
A heading's gain is how much nearer the robot came to the walk (the context video's true
camera positions; best over the steps, in metres). Printed per cue: the mean gain of the
heading the cue ranks first, against a random heading (the mean over the 12) and the best of
the 12, over all starts and over those farther than `--off-walk` metres from the walk:

    blend   the navigator's view match (place model x centred-feature match), best node
    place   the place model's P(at most 2 steps apart), best node
    peak    that P's best over its mean across the nodes (a view like one place, not many)
    cos     the cosine of the centred frozen features, best node
    top5    the mean of its 5 best
    cosgap  its best less its median
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

CUES = ("blend", "place", "peak", "cos", "top5", "cosgap")


def to_walk(walk: np.ndarray, x: float, z: float) -> float:
    """Metres from (x, z) to the nearest camera position of the walk."""
    return float(np.hypot(walk[:, 0] - x, walk[:, 1] - z).min())


def cue_gains(rows: list[dict], off_walk: float) -> dict[str, dict[str, float]]:
    """Per subset ("all", "off_walk"): the mean gain of the heading each cue ranks first, of a
    random heading and of the best one, over the starts (rows grouped by "start")."""
    by_start: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_start[r["start"]].append(r)
    out = {}
    for name, keep in (("all", lambda v: True), ("off_walk", lambda v: v[0]["to_walk"] > off_walk)):
        groups = [v for v in by_start.values() if keep(v)]
        if not groups:
            continue
        res = {"starts": float(len(groups)),
               "random": float(np.mean([np.mean([r["gain"] for r in v]) for v in groups])),
               "best": float(np.mean([max(r["gain"] for r in v) for v in groups]))}
        for c in CUES:
            res[c] = float(np.mean([max(v, key=lambda r: r[c])["gain"] for v in groups]))
        out[name] = res
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--starts", type=int, default=6, help="random-protocol starts per scene")
    ap.add_argument("--steps", type=int, default=8, help="MoveForwards walked from each heading")
    ap.add_argument("--off-walk", type=float, default=1.5, help="metres from the walk for the off-walk subset")
    ap.add_argument("--labels", default="dis")
    ap.add_argument("--feature-cache", default=None)
    ap.add_argument("--json", default=None, metavar="FILE", help="one row per start and heading")
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if args.starts < 1 or args.steps < 1:
        ap.error(f"--starts and --steps must be >= 1, got {args.starts} and {args.steps}")
    if args.json is not None and (Path(args.json).exists() or not Path(args.json).resolve().parent.is_dir()):
        ap.error(f"--json {args.json}: exists already, or its folder does not")

    import imageio.v3 as iio
    import torch

    from nolo.data.dataset import Dataset, DatasetError
    from nolo.evaluation.api import select_scenes
    from nolo.navigation import HierarchicalNavigator
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    try:
        ds = Dataset(args.dataset)
        scene_ids = select_scenes(args.dataset, [args.split])
        for scene_id in scene_ids:  # every scene's labels before any work
            ds.scene(scene_id).labels(args.labels)
        nav = HierarchicalNavigator(args.place_model, stop_threshold=1.0, feature_cache=args.feature_cache)
    except (DatasetError, ValueError) as exc:
        ap.error(str(exc))
    sim, rows = None, []
    for scene_id in scene_ids:
        scene = ds.scene(scene_id)
        if sim is None:
            sim = make_simulator(scene.backend, scene.simulator_config)
        sim.load_scene(get_backend(scene.backend).scene(scene_id))
        labels = scene.labels(args.labels)
        episodes = scene.episodes("random")[: args.starts]
        if not episodes:
            continue
        goal = np.asarray(iio.imread(episodes[0].goal_image))[..., :3]
        nav.reset(scene.frames(), goal, labels.actions, context_static=labels.static)
        walk = np.asarray(scene.poses)[:, :2]

        for ep in episodes:
            x, z, h0 = ep.start
            d0 = to_walk(walk, x, z)
            for k in range(12):
                obs = sim.reset(Pose(x, z, h0 + k * math.pi / 6))
                with torch.no_grad():
                    feats = nav._features(obs.frame)
                    unit = nav._centred_unit(feats[0])
                    place = nav.model.pair(nav._embed(feats)[0], nav.map["emb"]).within(2).numpy()
                cos = (nav.map["unit"] @ unit).numpy()
                blend = place * nav._feature_match(unit)  # the navigator's view_match=blend
                nearest = d0
                for _ in range(args.steps):
                    obs = sim.step(0)
                    nearest = min(nearest, to_walk(walk, obs.pose[0], obs.pose[1]))
                rows.append({"start": ep.episode_id, "heading": k, "to_walk": round(d0, 3), "gain": round(d0 - nearest, 3),
                             "blend": float(blend.max()), "place": float(place.max()),
                             "peak": float(place.max() / (place.mean() + 1e-6)), "cos": float(cos.max()),
                             "top5": float(np.sort(cos)[-5:].mean()), "cosgap": float(cos.max() - np.median(cos))})
        print(f"{scene_id}: {len(rows)} views", file=sys.stderr)
    if sim is not None:
        sim.close()
    if args.json is not None:
        Path(args.json).write_text(json.dumps(rows))
    res = cue_gains(rows, args.off_walk)
    print(f"gain toward the walk over {args.steps} steps (m), heading ranked first by each cue")
    print("| starts | n | random | best | " + " | ".join(CUES) + " |")
    print("|---|---|---|---|" + "---|" * len(CUES))
    for name, r in res.items():
        print(f"| {name} | {int(r['starts'])} | {r['random']:.2f} | {r['best']:.2f} | "
              + " | ".join(f"{r[c]:.2f}" for c in CUES) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
