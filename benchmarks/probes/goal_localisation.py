"""Can a goal image be found in the context video? A probe of the data and of the place model.

    .venv/bin/python benchmarks/probes/goal_localisation.py DATASET [--family apartments] [--split unseen_room]
        [--descriptor thumbnail efficientnet_lite0] [--place-model runs/place.safetensors ...]
        [--goal-match place features blend] [--set goal_advance=2 ...] [--image-size 128] [--max-scenes N]

A navigator that uses the context video must tell where in the video the goal object was
seen. Each goal image of the split is matched to one context frame and the frame is scored
with the simulator's per-frame ground truth (`trajectory.npz`):

    in success region   the goal object is visible (>= 0.1 % of the pixels) and within 1 m in
                        the matched frame: standing there would end the episode
    in view             the goal object is visible in the matched frame at any distance
    near                the matched frame's pose is within 1.5 m of the goal image's pose

and, as the ceiling, the share of goals whose object is in its success region in at least one
context frame. Matchers: a descriptor (`nolo.evaluation.baselines.FrameDescriptor`: the most
similar frame), or a place model (`--place-model`, nolo.model.place_model: the frame whose
view the model puts fewest steps from the goal view, the navigator's best goal node).

For a place model it also scores "goal not in this video": each scene's goals are scored
against the video of the next scene of the split in another house as well (their objects
are not in it), and
the navigator's rule (the place model's best score below `--absent`, whatever `--goal-match`, NavigatorConfig.goal_absent by default)
is scored as a detector of foreign goals: precision, recall, and how often it wrongly
rejects a goal of the scene's own video.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from nolo.data.dataset import Dataset
from nolo.evaluation.baselines import FrameDescriptor

NEAR = 1.5  # m, "near" for a matched pose


class PlaceMatcher:
    """Goal scores of the context frames from a place model, through the navigator's own map
    (nolo.navigation.HierarchicalNavigator.prepare / locate_goal): what NOLO-H plans with."""

    def __init__(self, path: str, goal_steps: int, labels: str, feature_cache: Path | None, goal_match: str = "place",
                 options: dict | None = None):
        from nolo.navigation import HierarchicalNavigator

        self.nav = HierarchicalNavigator(path, goal_steps=goal_steps, feature_cache=feature_cache, num_threads=None,
                                         goal_match=goal_match, **(options or {}))
        self.labels = labels

    def scores(self, scene, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(goals, nodes) P(goal view within goal_steps of the node's view), and each node's frame."""
        lab = scene.labels(self.labels)
        m = self.nav.prepare(scene.frames(), lab.actions, lab.static)
        out, present = [], []
        for image in images:
            self.nav.locate_goal(image)
            out.append(self.nav.goal_scores)
            present.append(self.nav.goal_present)  # the navigator's "is the goal in this video" score
        self.present = np.asarray(present)
        return np.stack(out), m["graph"].frames


def score_scene(scene, descriptors: dict, places: dict, foreign=None) -> dict[str, np.ndarray]:
    """Per goal image of one scene: (goals, 3) bools [success region, in view, near] per matcher,
    "ceiling" (some context frame is in the success region), and per place model the best
    score in the scene's own video and in the ``foreign`` scene's video."""
    frames = scene.frames() if descriptors else None
    visible, in_region = scene.visible(), scene.success_region()
    goals = scene.goals
    cols = np.array([scene.object_column(g.object_id) for g in goals])
    images = np.stack([scene.goal_image(g) for g in goals])
    goal_xy = np.array([g.pose[:2] for g in goals])
    out = {"ceiling": in_region[:, cols].any(0)}

    def judge(best):
        near = np.hypot(*(scene.poses[best, :2] - goal_xy).T) <= NEAR
        return np.stack([in_region[best, cols], visible[best, cols], near], 1)

    for name, describe in descriptors.items():
        out[name] = judge((describe(images) @ describe.fit(frames).T).argmax(1))
    for name, matcher in places.items():
        s, node_frames = matcher.scores(scene, images)
        out[name] = judge(node_frames[s.argmax(1)])
        out[f"{name}/own"] = matcher.present
        if foreign is not None:
            matcher.scores(foreign, images)
            out[f"{name}/foreign"] = matcher.present
    return out


def main(argv: list[str] | None = None) -> int:
    from nolo.navigation.navigator import GOAL_MATCHES, NavigatorConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--descriptor", nargs="*", default=["thumbnail", "efficientnet_lite0"],
                    help="'thumbnail' and/or encoder names of nolo.model.encoders (none: only place models)")
    ap.add_argument("--place-model", nargs="*", default=[], help="place model files (nolo train-place)")
    ap.add_argument("--goal-steps", type=int, default=NavigatorConfig.goal_steps,
                    help="a frame shows the goal when the goal view is at most this many steps away")
    ap.add_argument("--absent", type=float, default=NavigatorConfig.goal_absent,
                    help="'goal not in this video' below this best goal score")
    ap.add_argument("--goal-match", nargs="*", default=["place"], choices=list(GOAL_MATCHES),
                    help="how the navigator ranks nodes for the goal (NavigatorConfig.goal_match); one row each")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="other NavigatorConfig fields for every place-model row (goal_advance=2 goal_colour=0.5)")
    ap.add_argument("--labels", default="dis", help="label set that gives the navigator's odometry")
    ap.add_argument("--image-size", type=int, default=128, help="side, pixels, frames are resized to for an encoder (cpu preset: 128)")
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    root = Path(args.dataset)
    if not root.is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.image_size < 16:
        ap.error(f"--image-size must be >= 16 pixels, got {args.image_size}")
    if args.max_scenes is not None and args.max_scenes < 1:
        ap.error(f"--max-scenes must be >= 1, got {args.max_scenes}")
    if args.goal_steps < 0:
        ap.error(f"--goal-steps must be >= 0, got {args.goal_steps}")
    if not args.descriptor and not args.place_model:
        ap.error("give at least one --descriptor or --place-model")
    for p in args.place_model:
        if not Path(p).is_file():
            ap.error(f"place model not found: {p}")
    options = {}
    for kv in args.set:
        key, eq, value = kv.partition("=")
        if not eq or not key:
            ap.error(f"--set takes KEY=VALUE, got {kv!r}")
        options[key] = value
    suffix = "".join(f",{k}={v}" for k, v in options.items())
    try:
        descriptors = {d: FrameDescriptor(d, image_size=args.image_size) for d in args.descriptor}
        cache = root / ".nolo_cache" / "navigator"
        places = {f"place:{Path(p).stem}:{gm}{suffix}": PlaceMatcher(p, args.goal_steps, args.labels, cache, gm, options)
                  for p in args.place_model for gm in args.goal_match}
    except ValueError as exc:
        ap.error(str(exc))
    scenes = Dataset(root).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        ap.error(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    t0 = time.time()
    results: dict[str, list[np.ndarray]] = {}
    for i, scene in enumerate(scenes):
        # the next scene of another house (another layout of the same house shows the same rooms)
        others = [s for s in scenes[i + 1:] + scenes[:i] if s.meta.get("topology") != scene.meta.get("topology")]
        foreign = others[0] if others else None
        for k, v in score_scene(scene, descriptors, places, foreign).items():
            results.setdefault(k, []).append(v)
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id} ({time.time() - t0:.0f} s)", file=sys.stderr)
    ceiling = np.concatenate(results.pop("ceiling"))
    print(f"{len(ceiling)} goal images of {len(scenes)} {args.family} {args.split} scenes; "
          f"goal object in its success region in some context frame: {100 * ceiling.mean():.1f} %\n")
    print("| matcher | matched frame in the success region (%) | goal object in view (%) | within 1.5 m of the goal image (%) |")
    print("|---|---|---|---|")
    for name, rows in results.items():
        if name.endswith(("/own", "/foreign")):  # "goal not in this video" scores, below
            continue
        r = 100 * np.concatenate(rows).mean(0)
        print(f"| {name} | {r[0]:.1f} | {r[1]:.1f} | {r[2]:.1f} |")
    for name in places:
        if f"{name}/foreign" not in results:
            continue
        own, foreign = np.concatenate(results[f"{name}/own"]), np.concatenate(results[f"{name}/foreign"])
        said_own, said_foreign = own < args.absent, foreign < args.absent
        tp, fp = int(said_foreign.sum()), int(said_own.sum())
        precision = 100 * tp / max(tp + fp, 1)
        print(f"\n{name}, 'goal not in this video' (best score < {args.absent}), {len(foreign)} foreign goals and "
              f"{len(own)} own goals: precision {precision:.1f} %, recall {100 * said_foreign.mean():.1f} %, "
              f"own goals wrongly rejected {100 * said_own.mean():.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
