"""What would NOLO-H reach if it always knew where it is on its map? Closed loop, the pose from the truth.

    .venv/bin/python benchmarks/probes/oracle_localisation.py PLACE_MODEL DATASET
        [--split unseen_room] [--protocol random] [--max-episodes 3] [--pose truth] [--goal truth]
        [--max-steps 500] [--seed 0] [--feature-cache DIR] [--set plan_around=false ...] [--json out.jsonl [--trace]]

Runs NOLO-H's episodes (the same as `nolo eval --split S --protocol P --max-episodes N`, the
paper's success rule) with its pose estimate replaced, every step, by the simulator's pose
carried into the map's frame through the context node whose frame was truly taken nearest
(position, and heading at 0.3 m a radian; kept while its position stays within 0.5 m of the
nearest's, so that the pose does not jump between drifted passes as the robot moves or turns): exact where the walk
went, off by the map's local drift elsewhere. Everything else (the map, goal nodes, planning, the controller, STOP) is the
navigator's own, so the gap to `--pose own` is what localisation costs, and what is left
below 100 % is what the rest costs.

    --pose truth       the truth on every step
    --pose truth-near  the truth only where a context frame was taken within 1 m and 45 deg
                       (a perfect place recogniser); elsewhere not placed (it explores)
    --pose own         the navigator's own localisation (as `nolo eval`)

    --goal truth       the goal nodes from the truth too: the nodes whose frame was taken inside
                       the goal's success region (most of the object in view first), else the 12
                       nearest that show it; what goal localisation costs

Prints SR, the share of each navigator mode over the steps and how many escapes began while the
progress check's window still held the last escape (`chained_escapes`); `--json` keeps one record per
episode, and with `--trace` its steps too (what the escapes came after, where the robot stood).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

HEADING_METRES = 0.3
"""Metres a radian of heading difference counts as when the nearest node is chosen."""


HOLD_METRES = 0.5
"""The node the true pose was carried through last step is kept while it is at most this much
farther (position plus heading) than the nearest: where two passes of the walk, drifted apart
in the map, are equally near, the nearest flips as the robot turns, and each flip would move
the pose on the map by the drift between them."""


def nearest_node(truth, node_truth: np.ndarray, previous: int | None = None) -> int:
    """The node truly nearest the pose (x, z, heading) by position and heading, or ``previous``
    while its position is at most `HOLD_METRES` farther than the nearest node's. Only the
    positions decide whether the node is kept: turning on the spot never changes it (the
    pose's heading is carried through the node's own heading either way)."""
    x, z, h = truth
    metres = np.hypot(node_truth[:, 0] - x, node_truth[:, 1] - z)
    cost = metres + HEADING_METRES * np.abs(np.angle(np.exp(1j * (node_truth[:, 2] - h))))
    k = int(np.argmin(cost))
    if previous is not None and metres[previous] <= metres.min() + HOLD_METRES:
        return int(previous)
    return k


def map_pose(truth, node_truth: np.ndarray, node_map: np.ndarray, step: float, near_only: bool,
             node: int | None = None):
    """The true pose (x, z, heading) in the map's frame through ``node`` (by default the node
    truly nearest it), or None when ``near_only`` and that node is not within 1 m and 45 degrees."""
    x, z, h = truth
    k = nearest_node(truth, node_truth) if node is None else int(node)
    dist = math.hypot(node_truth[k, 0] - x, node_truth[k, 1] - z)
    dang = abs(math.remainder(float(node_truth[k, 2] - h), 2 * math.pi))
    if near_only and not (dist <= 1.0 and dang <= math.radians(45)):
        return None
    xk, zk, hk = node_truth[k]
    dx, dy = x - xk, -(z - zk)  # world (x, z) with heading measured from +x toward -z
    forward = (math.cos(hk) * dx + math.sin(hk) * dy) / step
    left = (-math.sin(hk) * dx + math.cos(hk) * dy) / step
    mx, my, mh = node_map[k]
    return (mx + forward * math.cos(mh) - left * math.sin(mh), my + forward * math.sin(mh) + left * math.cos(mh),
            mh + (h - hk))


def true_goal_nodes(nav, scene, object_id: int, most: int = 12) -> None:
    """Replace the navigator's goal nodes by the truth's: the nodes whose frames were taken in the
    object's success region (more of the object in view first), or where none was, the ``most``
    nearest that show it (none: the goal is not in the video). Planned over as the navigator's own."""
    col = scene.object_column(object_id)
    frames = nav.map["graph"].frames
    region = scene.success_region()[frames, col]
    shown = scene.visible()[frames, col]
    pixels = scene.visible_pixels[frames, col].astype(np.float64)
    dist = scene.distances[frames, col]
    if region.any():
        cand = np.flatnonzero(region)
        cand = cand[np.argsort(-pixels[cand])][:most]
    else:
        cand = np.flatnonzero(shown)
        cand = cand[np.argsort(dist[cand])][:most]
    scores = np.full(len(frames), 1e-9)
    scores[cand] = 1.0
    nav.goal_nodes, nav.goal_scores = cand.astype(np.int64), scores
    nav.goal_confidence = np.ones(len(cand))
    nav.goal_in_video = len(cand) > 0
    nav.given_up = set()
    nav._replan()


def count_escapes(modes: list[str], window: int) -> tuple[int, int]:
    """Escapes in an episode's per-step modes, and how many of them began at most ``window``
    steps after the last escape's last step: the progress check's window still held that
    escape's walk and the way back, so the stall it saw may be that round trip."""
    escapes = chained = 0
    last = None
    for i, m in enumerate(modes):
        if m != "escape":
            continue
        if last is None or last < i - 1:
            escapes += 1
            chained += last is not None and i - last <= window
        last = i
    return escapes, chained


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--protocol", default="random", choices=("random", "trajectory"))
    ap.add_argument("--max-episodes", type=int, default=3, help="per scene, spread as `nolo eval` spreads them")
    ap.add_argument("--pose", default="truth", choices=("truth", "truth-near", "own"))
    ap.add_argument("--goal", default="own", choices=("own", "truth"),
                    help="truth: the goal nodes are the nodes whose frames were taken in the goal's success region")
    ap.add_argument("--max-steps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--labels", default="dis", help="label set of the context videos")
    ap.add_argument("--feature-cache", default=None, help="the navigator's feature cache folder")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="navigator options")
    ap.add_argument("--json", default=None, metavar="FILE", help="one record per episode (JSON lines)")
    ap.add_argument("--trace", action="store_true",
                    help="with --json: each record also keeps its steps (mode, action, refused move, true pose, "
                         "the map node followed and the waypoint) and the goal nodes")
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if args.max_episodes < 1 or args.max_steps < 1:
        ap.error("--max-episodes and --max-steps must be >= 1")
    if args.json is not None and (Path(args.json).exists() or not Path(args.json).resolve().parent.is_dir()):
        ap.error(f"--json {args.json}: exists already, or its folder does not")
    if args.trace and args.json is None:
        ap.error("--trace needs --json FILE")
    overrides = {}
    for kv in args.set:
        k, eq, v = kv.partition("=")
        if not eq:
            ap.error(f"--set takes KEY=VALUE, got {kv!r}")
        overrides[k] = {"true": True, "false": False}.get(v.lower(), v)

    import imageio.v3 as iio

    from nolo.data.dataset import Dataset, DatasetError
    from nolo.evaluation.api import select_scenes
    from nolo.evaluation.episode import episode_seed
    from nolo.evaluation.scheduling import spread_subset
    from nolo.navigation import HierarchicalNavigator
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    try:
        ds = Dataset(args.dataset)
        scene_ids = select_scenes(args.dataset, [args.split])
        for scene_id in scene_ids:  # every scene's labels before any work or any file
            ds.scene(scene_id).labels(args.labels)
    except (DatasetError, ValueError) as exc:
        ap.error(str(exc))

    class TruthPlaced(HierarchicalNavigator):
        """NOLO-H whose pose estimate is overwritten after its own localisation each step."""

        truth = None  # (x, z, heading) of the simulator, set before every act()
        node_truth = None
        node = None  # the node the true pose is carried through (`nearest_node`)

        def _track(self, best, margin):
            super()._track(best, margin)
            if args.pose != "own":
                self.node = nearest_node(self.truth, self.node_truth, self.node)
                self.pose = map_pose(self.truth, self.node_truth, self.map["graph"].poses, self.sim_step,
                                     args.pose == "truth-near", node=self.node)

    try:
        nav = TruthPlaced(args.place_model, seed=args.seed, stop_threshold=1.0, feature_cache=args.feature_cache, **overrides)
    except (ValueError, TypeError) as exc:
        ap.error(str(exc))
    sim = None
    records, modes_all = [], {}
    out = None if args.json is None else open(args.json, "w")
    for scene_id in scene_ids:
        scene = ds.scene(scene_id)
        if sim is None:
            sim = make_simulator(scene.backend, scene.simulator_config)
        sim.load_scene(get_backend(scene.backend).scene(scene_id))
        nav.sim_step = float(scene.simulator_config.forward_step)
        labels = scene.labels(args.labels)
        frames = scene.frames()
        walk = np.asarray(scene.poses)
        for ep in spread_subset(scene.episodes(args.protocol), args.max_episodes):
            goal = np.asarray(iio.imread(ep.goal_image))[..., :3]
            nav.reset(frames, goal, labels.actions, seed=episode_seed(ep.episode_id, args.seed), context_static=labels.static)
            nav.node_truth = np.asarray(scene.poses)[nav.map["graph"].frames]
            nav.node = None
            if args.goal == "truth":
                true_goal_nodes(nav, scene, ep.object_id)
            obs = sim.reset(Pose(*ep.start))
            success, steps, trace, mode_list = False, 0, [], []
            while steps < args.max_steps:
                steps += 1
                nav.truth = tuple(obs.pose)
                a = nav.act(obs.frame)
                m = nav.trace[-1]["mode"]
                mode_list.append(m)
                if args.trace:
                    t = nav.trace[-1]
                    trace.append({"mode": m, "action": int(a), "blocked": bool(t["blocked"]),
                                  "truth": [round(float(v), 3) for v in obs.pose],
                                  "node": t.get("map_node"), "waypoint": t.get("waypoint")})
                if a == 3:
                    break
                obs = sim.step(a)
                if sim.is_success(obs, ep.object_id):
                    success = True
                    break
            modes = dict(Counter(mode_list))
            escapes, chained = count_escapes(mode_list, nav.cfg.stall_window)
            rec = {"episode_id": ep.episode_id, "success": success, "steps": steps, "modes": modes,
                   "escapes": escapes, "chained_escapes": chained,
                   # how far the start was from the walk: the map knows nothing off it
                   "start_to_walk_m": round(float(np.hypot(*(walk[:, :2] - np.asarray(ep.start[:2])).T).min()), 2)}
            if args.trace:
                rec.update(goal_nodes=[int(n) for n in nav.goal_nodes], trace=trace)
            records.append(rec)
            for k, v in modes.items():
                modes_all[k] = modes_all.get(k, 0) + v
            if out is not None:
                out.write(json.dumps(rec) + "\n")
                out.flush()
            print(f"{ep.episode_id}: {'success' if success else 'failure'} in {steps} steps", file=sys.stderr)
    if sim is not None:
        sim.close()
    n = len(records)
    sr = 100 * sum(r["success"] for r in records) / max(1, n)
    total = sum(modes_all.values())
    print(f"{n} episodes ({args.split}, {args.protocol}), pose: {args.pose}, goal: {args.goal}, options: {overrides or 'defaults'}")
    print(f"SR {sr:.2f} %")
    print("| mode | share of steps (%) |\n|---|---|")
    for k, v in sorted(modes_all.items(), key=lambda kv: -kv[1]):
        print(f"| {k} | {100 * v / total:.1f} |")
    escapes, chained = sum(r["escapes"] for r in records), sum(r["chained_escapes"] for r in records)
    print(f"escapes: {escapes}, of which {chained} began within the progress check's window "
          f"({nav.cfg.stall_window} steps) of the last one's end: that window held the escape's walk and the way back")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
