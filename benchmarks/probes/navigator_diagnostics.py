"""Where does NOLO-H lose its episodes? Localisation, goal nodes and STOP against the truth.

    .venv/bin/python benchmarks/probes/navigator_diagnostics.py PLACE_MODEL DATASET [--family apartments]
        [--split unseen_room] [--protocol random] [--episodes 1] [--max-steps 500] [--stop-threshold 0.7]
        [--set goal_match=features view_match=blend ...]

Runs episodes in closed loop (`--success visible`: the paper's rule, an episode ends when the
goal is visible within 1 m or at STOP; `stop`: only at STOP, for the STOP scores) and scores each step with the simulator's truth; nothing here feeds back into
the navigator. The map's frame is placed on the floor plan with the simulator's pose of the
context video's first frame for the map error only; localisation is scored against the
recorded pose of the node the estimate falls on, so it does not count the map's drift twice.

    placed            share of steps with a pose estimate at all
    localised         share of steps whose estimate puts the robot at a node whose frame was truly
                      taken within 1 m and 45 deg of the robot's pose (localisation on the map,
                      whatever the map's drift)
    map error         mean distance of the map's nodes (corrected odometry) from their true poses
    goal node right   the best goal node is in the goal's success region (goal localisation)
    STOP precision    share of the navigator's STOPs taken inside the success region
    STOP recall       share of episodes that entered the success region in which it STOPped there
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np


def _map_frame(origin):
    """World pose (x, z, heading) -> the map's frame: steps from the context video's first frame."""
    x0, z0, h0 = (float(v) for v in origin)
    c0, s0 = math.cos(h0), math.sin(h0)

    def to_map(x, z, h):
        dx, dzn = x - x0, -(z - z0)
        return (c0 * dx + s0 * dzn) / 0.25, (-s0 * dx + c0 * dzn) / 0.25, h - h0

    return to_map


def _pose_right(pose, graph, frame_poses, truth) -> bool:
    """Does a map pose put the robot at a node whose frame was truly taken within 1 m and 45
    degrees of ``truth`` (heading taken relative to the node's)?"""
    node = int(graph.nearest(pose[:2])[0])
    nx, nz, nh = frame_poses[graph.frames[node]]
    heading = nh + (pose[2] - graph.poses[node, 2])
    dh = abs((heading - truth.heading + math.pi) % (2 * math.pi) - math.pi)
    return bool(math.hypot(nx - truth.x, nz - truth.z) <= 1.0 and dh <= math.radians(45))


def _node_near(node_poses, truth) -> bool:
    """Was some node's frame (``node_poses``, (M, 3) true poses) taken within 1 m and 45 degrees
    of ``truth``: could any pose on the map be right here?"""
    p = node_poses
    dh = np.abs((p[:, 2] - truth.heading + math.pi) % (2 * math.pi) - math.pi)
    return bool(((np.hypot(p[:, 0] - truth.x, p[:, 1] - truth.z) <= 1.0) & (dh <= math.radians(45))).any())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--protocol", default="random", choices=["random", "trajectory"])
    ap.add_argument("--episodes", type=int, default=1, help="episodes per scene")
    ap.add_argument("--max-steps", type=int, default=500)
    ap.add_argument("--stop-threshold", type=float, default=0.7)
    ap.add_argument("--success", default="visible", choices=["visible", "stop"],
                    help="visible: an episode ends in the success region (the paper); stop: only at STOP (Habitat)")
    ap.add_argument("--max-scenes", type=int, default=None)
    ap.add_argument("--dump", default=None, metavar="FILE.jsonl",
                    help="write one line per step: the truth (inside the success region, distance, visible pixels) "
                         "beside the navigator's goal signals (p_stop, p_near, goal_cos), "
                         "whether the last move was refused (blocked), the action taken, whether the pose estimate was "
                         "right (localised: null when not placed), whether the particles' best pose was right "
                         "(particles_right, placed or not) and their margin, whether any node could be right there "
                         "(reachable: a context frame truly taken within 1 m and 45 degrees), the view's best match "
                         "(view_match) and the estimate's margin, and the goal detector's "
                         "probability (goal_detect) where `goal_detector` is on")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="navigator options (NavigatorConfig fields), e.g. goal_match=features view_match=blend")
    args = ap.parse_args(argv)
    options = dict(kv.split("=", 1) for kv in args.set if "=" in kv)
    if len(options) != len(args.set):
        ap.error("--set takes KEY=VALUE pairs")
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if args.episodes < 1 or args.max_steps < 1:
        ap.error("--episodes and --max-steps must be >= 1")
    if args.dump is not None:
        dump_path = Path(args.dump)
        if dump_path.exists():
            ap.error(f"--dump {dump_path} already exists: remove it or name another file")
        if not dump_path.parent.is_dir():
            ap.error(f"--dump {dump_path}: folder {dump_path.parent} not found")
    import imageio.v3 as iio

    from nolo.data.dataset import Dataset
    from nolo.navigation import HierarchicalNavigator
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        ap.error(f"no {args.family} {args.split} scenes in {args.dataset}")
    try:
        nav = HierarchicalNavigator(args.place_model, stop_threshold=args.stop_threshold,
                                    feature_cache=Path(args.dataset) / ".nolo_cache" / "navigator", **options)
    except ValueError as exc:
        ap.error(str(exc))
    rows = []
    dump = None
    if args.dump:
        import json

        dump = open(args.dump, "w")  # noqa: SIM115 - closed at the end
    t0 = time.time()
    sim = None
    for scene in scenes:
        if sim is None:
            sim = make_simulator(scene.backend, scene.simulator_config)
        sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
        labels = scene.labels("dis")
        to_map = _map_frame(scene.poses[0])

        region = scene.success_region()
        for ep in scene.episodes(args.protocol)[: args.episodes]:
            goal = np.asarray(iio.imread(ep.goal_image))[..., :3]
            nav.reset(scene.frames(), goal, labels.actions, context_static=labels.static)
            g = nav.map["graph"]
            truth = np.array([to_map(*p) for p in scene.poses[g.frames]])
            map_err = float(np.hypot(*(truth[:, :2] - g.poses[:, :2]).T).mean()) * 0.25
            col = scene.object_column(ep.object_id)
            goal_right = bool(region[g.frames[nav.goal_nodes[0]], col]) if len(nav.goal_nodes) else False
            node_poses = scene.poses[g.frames]  # where each node's frame was truly taken
            obs = sim.reset(Pose(*ep.start))
            placed = localised = steps = 0
            entered = stopped_in = stopped_out = False
            success = False
            for _ in range(args.max_steps):
                a = nav.act(obs.frame)
                steps += 1
                est = nav.trace[-1]["pose"]
                right = None if est is None else _pose_right(est, g, scene.poses, obs.pose)
                placed += est is not None
                localised += bool(right)
                inside = sim.is_success(obs, ep.object_id)
                entered |= inside
                if dump:
                    best, margin = nav.localiser.estimate()  # the particles' best pose, placed or not
                    particles_right = _pose_right(best, g, scene.poses, obs.pose)
                    reachable = _node_near(node_poses, obs.pose)
                    t = nav.trace[-1]
                    dump.write(json.dumps(dict(
                        episode=ep.episode_id, step=steps - 1, inside=bool(inside), mode=t["mode"],
                        distance=round(float(obs.distances[ep.object_id]), 3),
                        visible=int(obs.visible_pixels[ep.object_id]), p_stop=t["p_stop"], p_near=t["p_near"],
                        goal_cos=t["goal_cos"], blocked=bool(t["blocked"]), action=int(a), localised=right,
                        particles_right=particles_right, particles_margin=round(min(float(margin), 99.0), 2),
                        reachable=reachable, view_match=t["view_match"], margin=t["margin"],
                        **{k: t[k] for k in ("goal_detect", "object_region") if k in t})) + "\n")
                if a == 3:
                    stopped_in, stopped_out = inside, not inside
                    success = inside
                    break
                obs = sim.step(a)
                if args.success == "visible" and sim.is_success(obs, ep.object_id):
                    entered, success = True, True
                    break
            rows.append(dict(placed=placed / steps, localised=localised / steps, map_err=map_err, goal_right=goal_right,
                             success=success, stop_in=stopped_in, stop_out=stopped_out, entered=entered))
            print(f"{ep.episode_id}: {'success' if success else 'failure'}, {steps} steps, placed {placed / steps:.2f}, "
                  f"localised {localised / steps:.2f}, goal node right {goal_right} ({time.time() - t0:.0f} s)", file=sys.stderr)
    if dump:
        dump.close()
    r = {k: np.array([row[k] for row in rows], float) for k in rows[0]}
    stops = r["stop_in"].sum() + r["stop_out"].sum()
    print(f"{len(rows)} {args.protocol}-start episodes of {len(scenes)} {args.family} {args.split} scenes, "
          f"success rule {args.success}, STOP at "
          f"{args.stop_threshold}, at most {args.max_steps} steps\n")
    print("| SR (%) | placed (% of steps) | localised within 1 m, 45 deg (% of steps) | map error (m) | goal node right (%) "
          "| STOP precision (%) | STOP recall (%) | false STOPs (% of episodes) |")
    print("|---|---|---|---|---|---|---|---|")
    precision = 100 * r["stop_in"].sum() / stops if stops else float("nan")
    recall = 100 * r["stop_in"].sum() / max(r["entered"].sum(), 1)
    print(f"| {100 * r['success'].mean():.1f} | {100 * r['placed'].mean():.1f} | {100 * r['localised'].mean():.1f} | "
          f"{r['map_err'].mean():.2f} | {100 * r['goal_right'].mean():.1f} | {precision:.1f} | {recall:.1f} | "
          f"{100 * r['stop_out'].mean():.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
