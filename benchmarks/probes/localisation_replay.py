"""How well does NOLO-H place the robot on its map? Recorded episodes replayed, scored against the truth.

    .venv/bin/python benchmarks/probes/localisation_replay.py PLACE_MODEL DATASET RESULTS.jsonl
        [--episodes 15] [--max-steps 300] [--set localiser.memory=0.8 ...]

Closed-loop localisation scores depend on where the navigator took itself, so two localisers
compared in closed loop see different views. This probe replays the paths of finished episodes
(a `results.jsonl` of `nolo eval`, any method): the simulator re-renders each step's view from
the episode's start with the recorded moves, the navigator is told which action was executed
(`executed`), and its pose estimate is scored against the simulator's pose. Every variant thus
localises the same views.

    placed       share of steps with a pose estimate
    localised    share of steps whose estimate falls on a node whose frame was truly taken within
                 1 m and 45 deg of the robot (as navigator_diagnostics.py)
    reachable    share of steps where such a node exists at all (the ceiling of `localised`)
    particles    the best particle alone, placed or not: the same score (the filter without the
                 navigator's tracking)
    near         the best particle's node within 1 m of the robot, any heading
    view         share of steps whose view alone matches best (`view_match`, before the particles)
                 a node whose frame was truly taken within 1 m and 45 deg of the robot
    metric       share of steps whose pose estimate lies within 1 m and 45 deg of the true pose
                 carried into the map's frame (as oracle_localisation.py does): right off the
                 walk too, where `localised` cannot be
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from nolo.navigation.odometry import wrap

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_localisation import map_pose  # noqa: E402 - a sibling probe


def _actions(path: np.ndarray) -> list[int]:
    """The moves between recorded poses: a heading change is a turn, anything else a forward move
    (a blocked one leaves the pose unchanged, as the simulator does)."""
    out = []
    for a, b in zip(path[:-1], path[1:], strict=True):
        dh = float(wrap(b[2] - a[2]))
        out.append(0 if abs(dh) < 1e-3 else (1 if dh > 0 else 2))
    return out


def _score(graph, node_truth: np.ndarray, est, pose) -> tuple[bool, bool]:
    """(the estimate's node was truly taken within 1 m and 45 deg of ``pose``, within 1 m)."""
    node = int(graph.nearest(est[:2])[0])
    nx, nz, nh = node_truth[node]
    heading = nh + (est[2] - graph.poses[node, 2])  # the estimate's heading relative to the node's
    dh = abs(float(wrap(heading - pose.heading)))
    close = math.hypot(nx - pose.x, nz - pose.z) <= 1.0
    return close and dh <= math.radians(45), close


def _metric(est, truth, step: float) -> bool:
    """The estimate (map frame) within 1 m and 45 deg of the truth carried into the map's frame."""
    close = math.hypot(est[0] - truth[0], est[1] - truth[1]) * step <= 1.0
    return bool(close and abs(float(wrap(est[2] - truth[2]))) <= math.radians(45))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("results", help="results.jsonl of a `nolo eval` run whose paths are replayed")
    ap.add_argument("--episodes", type=int, default=15, help="episodes replayed (spread over the file)")
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--dump", default=None, metavar="FILE.jsonl",
                    help="one line per step: reachable, the best particle right (by node, and metrically), the margin, "
                         "the view's best node match")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="navigator options")
    args = ap.parse_args(argv)
    options = dict(kv.split("=", 1) for kv in args.set if "=" in kv)
    if len(options) != len(args.set):
        ap.error("--set takes KEY=VALUE pairs")
    for p, what in ((args.place_model, "place model"), (args.results, "results file")):
        if not Path(p).is_file():
            ap.error(f"{what} not found: {p}")
    if args.episodes < 1 or args.max_steps < 1:
        ap.error("--episodes and --max-steps must be >= 1")
    if args.dump is not None and (Path(args.dump).exists() or not Path(args.dump).parent.is_dir()):
        ap.error(f"--dump {args.dump}: exists already, or its folder does not")
    try:
        rows = [json.loads(line) for line in open(args.results) if line.strip()]
    except json.JSONDecodeError as exc:
        ap.error(f"{args.results} is not a results.jsonl (one JSON record per line): {exc}")
    rows = [r for r in rows if isinstance(r, dict) and r.get("path")]
    if not rows:
        ap.error(f"{args.results} has no episode with a recorded path")
    rows = [rows[i] for i in np.unique(np.linspace(0, len(rows) - 1, min(args.episodes, len(rows))).round().astype(int))]

    import imageio.v3 as iio

    from nolo.data.dataset import Dataset, DatasetError
    from nolo.navigation import HierarchicalNavigator
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    scenes = {s.scene_id: s for s in Dataset(args.dataset).scenes()}
    episodes = {}
    for r in rows:  # every replayed episode is found before any work or any file
        scene = scenes.get(r.get("scene_id"))
        if scene is None:
            ap.error(f"scene {r.get('scene_id')} of {args.results} is not in {args.dataset}")
        try:
            ep = next((e for e in scene.episodes(r.get("protocol")) if e.episode_id == r.get("episode_id")), None)
        except DatasetError as exc:
            ap.error(f"episode {r.get('episode_id')} of {args.results}: {exc}")
        if ep is None:
            ap.error(f"episode {r.get('episode_id')} of {args.results} is not in {args.dataset}")
        episodes[r["episode_id"]] = (scene, ep)
    try:
        nav = HierarchicalNavigator(args.place_model, feature_cache=Path(args.dataset) / ".nolo_cache" / "navigator",
                                    **options)
    except ValueError as exc:
        ap.error(str(exc))
    sims: dict = {}
    totals = {k: 0 for k in ("steps", "placed", "localised", "reachable", "particles", "near", "view", "metric")}
    t0 = time.time()
    dump = open(args.dump, "w") if args.dump else None  # noqa: SIM115 - closed at the end
    for r in rows:
        scene, ep = episodes[r["episode_id"]]
        sim = sims.get(scene.backend) or sims.setdefault(scene.backend, make_simulator(scene.backend, scene.simulator_config))
        sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
        labels = scene.labels("dis")
        nav.reset(scene.frames(), np.asarray(iio.imread(ep.goal_image))[..., :3], labels.actions,
                  context_static=labels.static)
        g = nav.map["graph"]
        node_truth = np.asarray(scene.poses)[g.frames]  # (x, z, heading) where each node's frame was taken
        path = np.asarray(r["path"], float)[: args.max_steps + 1]
        step = float(scene.simulator_config.forward_step)
        obs = sim.reset(Pose(*path[0]))
        counts = dict.fromkeys(totals, 0)

        for a in _actions(path):
            nav.act(obs.frame)
            nav.executed(a)
            p = obs.pose
            dist = np.hypot(node_truth[:, 0] - p.x, node_truth[:, 1] - p.z)
            dhs = np.abs(wrap(node_truth[:, 2] - p.heading))
            counts["steps"] += 1
            truth = map_pose(tuple(p), node_truth, g.poses, step, False)
            if nav.pose is not None:
                counts["placed"] += 1
                counts["localised"] += _score(g, node_truth, nav.pose, p)[0]
                counts["metric"] += _metric(nav.pose, truth, step)
            best = nav.localiser.estimate()[0]
            right, near = _score(g, node_truth, best, p)
            reachable = bool(((dist <= 1.0) & (dhs <= math.radians(45))).any())
            if dump:
                t = nav.trace[-1]
                dump.write(json.dumps(dict(episode=r["episode_id"], reachable=reachable, right=bool(right), near=bool(near),
                                           placed=nav.pose is not None, metric=_metric(best, truth, step),
                                           margin=t["margin"], view_match=t["view_match"],
                                           mode=t["mode"])) + "\n")
            counts["reachable"] += reachable
            k = int(np.argmax(nav.last_match))
            counts["view"] += bool(dist[k] <= 1.0 and dhs[k] <= math.radians(45))
            counts["particles"] += right
            counts["near"] += near
            obs = sim.step(a)
        for k in totals:
            totals[k] += counts[k]
        n = max(counts["steps"], 1)
        print(f"{r['episode_id']}: {counts['steps']} steps, localised {counts['localised'] / n:.2f}, "
              f"particles {counts['particles'] / n:.2f}, metric {counts['metric'] / n:.2f}, reachable {counts['reachable'] / n:.2f} "
              f"({time.time() - t0:.0f} s)", file=sys.stderr)
    if dump:
        dump.close()
    n = max(totals["steps"], 1)
    print(f"{len(rows)} episodes of {args.results} replayed ({totals['steps']} steps), options {options or 'default'}\n")
    print("| placed (%) | localised (%) | reachable (%) | best particle right (%) | best particle within 1 m (%) | "
          "view alone right (%) | metric (%) |")
    print("|---|---|---|---|---|---|---|")
    print(" | ".join(["", *(f"{100 * totals[k] / n:.1f}" for k in ("placed", "localised", "reachable", "particles", "near", "view",
                                                                   "metric")), ""]).strip())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
