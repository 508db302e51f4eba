"""Pictures of NOLO-H at work: its map over the floor plan, and one episode as a video.

    .venv/bin/python benchmarks/probes/navigator_episode.py PLACE_MODEL DATASET SCENE_ID --out DIR
        [--episode 0] [--protocol random] [--max-steps 300]

Writes into DIR:

    <episode>_map.png   the floor plan with the graph of the context video (nodes at their
                        drift-corrected poses, visual loop closures in orange), the goal nodes
                        coloured by their confidence, the robot's true path (blue), where the
                        navigator believed it was each step (red dots) and the waypoints it
                        steered for (green)
    <episode>.mp4       the robot's view beside the map, step by step, with the mode it was in

The map's own frame starts at the context video's first frame; only to draw it on the floor
plan is that frame placed with the simulator's pose of the first frame (nothing the
navigator uses).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np


def to_world(poses: np.ndarray, origin) -> np.ndarray:
    """Map poses (steps, radians, x forward of the first frame, y left) to world x, z (metres)."""
    x0, z0, h0 = origin
    c, s = math.cos(h0), math.sin(h0)
    gx, gy = poses[:, 0] * 0.25, poses[:, 1] * 0.25
    return np.stack([x0 + c * gx - s * gy, z0 - (s * gx + c * gy)], 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("scene")
    ap.add_argument("--out", required=True)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--protocol", default="random", choices=["random", "trajectory"])
    ap.add_argument("--max-steps", type=int, default=300)
    args = ap.parse_args(argv)
    import imageio.v3 as iio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nolo.data.dataset import Dataset
    from nolo.navigation import HierarchicalNavigator
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose
    from nolo.simulator.topdown import MapPath, draw_map

    scene = Dataset(args.dataset).scene(args.scene)
    episodes = scene.episodes(args.protocol)
    if not 0 <= args.episode < len(episodes):
        ap.error(f"--episode must be in 0..{len(episodes) - 1}")
    ep = episodes[args.episode]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = get_backend(scene.backend).scene(scene.scene_id)
    sim = make_simulator(scene.backend, scene.simulator_config)
    sim.load_scene(spec)
    labels = scene.labels("dis")
    nav = HierarchicalNavigator(args.place_model, stop_threshold=1.0,
                                feature_cache=Path(args.dataset) / ".nolo_cache" / "navigator")
    goal = np.asarray(iio.imread(ep.goal_image))[..., :3]
    nav.reset(scene.frames(), goal, labels.actions, context_static=labels.static)
    obs = sim.reset(Pose(*ep.start))
    true_path, views = [tuple(obs.pose)], []
    for _ in range(args.max_steps):
        a = nav.act(obs.frame)
        views.append(obs.frame)
        if a == 3:
            break
        obs = sim.step(a)
        true_path.append(tuple(obs.pose))
        if sim.is_success(obs, ep.object_id):
            views.append(obs.frame)
            break
    success = sim.is_success(obs, ep.object_id)
    g = nav.map["graph"]
    origin = scene.poses[0]
    nodes = to_world(g.poses, origin)
    est = [t["pose"] for t in nav.trace]
    est_xy = to_world(np.array([p for p in est if p is not None]).reshape(-1, 3), origin)
    wps = [t.get("waypoint") for t in nav.trace if t.get("waypoint") is not None]

    def draw(ax, upto: int | None = None):
        draw_map(spec, [MapPath(np.array(true_path[: upto]), "robot", "tab:blue", 2.0)], highlight=ep.object_id, ax=ax,
                 show_labels=False, title=f"{scene.scene_id} {ep.episode_id}: {'success' if success else 'failure'}")
        ax.scatter(nodes[:, 0], nodes[:, 1], s=2, c="0.6", zorder=2)
        for i, j in g.visual_closures:
            ax.plot(*nodes[[i, j]].T, c="tab:orange", lw=0.5, zorder=2)
        conf = nav.goal_scores[nav.goal_nodes]
        ax.scatter(nodes[nav.goal_nodes, 0], nodes[nav.goal_nodes, 1], s=40, c=conf, cmap="magma", vmin=0, vmax=1,
                   marker="*", zorder=4)
        if len(est_xy):
            ax.scatter(est_xy[:upto, 0], est_xy[:upto, 1], s=6, c="tab:red", zorder=5)
        if wps:
            w = nodes[np.array(wps[:upto])]
            ax.scatter(w[:, 0], w[:, 1], s=10, c="tab:green", marker="x", zorder=5)

    fig, ax = plt.subplots(figsize=(7, 7))
    draw(ax)
    fig.savefig(out / f"{ep.episode_id}_map.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    frames = []
    for t in range(len(views)):
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 5))
        a1.imshow(views[t])
        a1.set_title(f"step {t}: {nav.trace[min(t, len(nav.trace) - 1)]['mode']}")
        a1.axis("off")
        draw(a2, t + 1)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)
    h, w = (min(f.shape[0] for f in frames) // 2) * 2, (min(f.shape[1] for f in frames) // 2) * 2
    iio.imwrite(out / f"{ep.episode_id}.mp4", np.stack([f[:h, :w] for f in frames]), fps=8, codec="libx264")
    print(f"{ep.episode_id}: {'success' if success else 'failure'} in {len(nav.trace)} steps; "
          f"{out / (ep.episode_id + '_map.png')}, {out / (ep.episode_id + '.mp4')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
