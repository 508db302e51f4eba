"""Does a navigator's behaviour depend on its context video? Same observations, other videos.

    .venv/bin/python benchmarks/probes/context_use.py DATASET -m NAME=KIND:key=value,... [-m ...]
        [--family apartments] [--split unseen_room] [--scenes 5] [--episodes 2] [--max-steps 120]

For each method, episodes (random starts) are run in closed loop with the scene's own context
video, and every observation and executed action is kept. The same observation sequence is
then replayed to fresh copies of the method given (a) the scene's own video again, (b) the
video of the next scene of another house, (c) no video (`reset(None, goal)`, for methods that accept it). At each
step the replayed method's action is compared with the own-video replay's. Methods with an
`executed(action)` hook are told the action that was really executed after each step, so
their dead-reckoning follows the recorded trajectory; others are not.

Reported over the steps where the goal object is out of view (where only the video can say
where to go) and over all steps: top-action agreement with the own-video replay, and the
total variation distance between the two action frequency distributions (0: identical
behaviour, 1: disjoint).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from nolo.data.dataset import Dataset
from nolo.evaluation.api import parse_methods
from nolo.evaluation.episode import episode_seed, reset_policy
from nolo.evaluation.policies import labels_for, make_policy


def run_own(sim, policy, scene, episode, frames, actions, max_steps: int, seed: int):
    from nolo.simulator.protocol import Pose

    goal = _read(episode.goal_image)
    reset_policy(policy, frames, goal, actions, episode_seed(episode.episode_id, seed))
    obs = sim.reset(Pose(*episode.start))
    col = scene.object_column(episode.object_id)
    min_px = scene.simulator_config.min_visible_pixels
    seen, executed, visible = [], [], []
    for _ in range(max_steps):
        a = int(policy.act(obs.frame))
        seen.append(obs.frame)
        executed.append(a)
        visible.append(bool(obs.visible_pixels[col] >= min_px))
        if a == 3 or sim.is_success(obs, episode.object_id):
            break
        obs = sim.step(a)
    return goal, seen, np.asarray(executed), np.asarray(visible)


def _read(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))[..., :3]


def replay(policy, frames, actions, goal, seen, executed, seed: int) -> np.ndarray:
    reset_policy(policy, frames, goal, actions, seed)
    out = []
    for frame, a in zip(seen, executed):
        out.append(int(policy.act(frame)))
        if hasattr(policy, "executed"):
            policy.executed(int(a))
    return np.asarray(out)


def tv(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = np.bincount(a, minlength=4) / max(len(a), 1), np.bincount(b, minlength=4) / max(len(b), 1)
    return 0.5 * float(np.abs(pa - pb).sum())


def main(argv: list[str] | None = None) -> int:
    from nolo.simulator.backends import get_backend, make_simulator

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("-m", "--method", action="append", required=True, help="NAME=KIND:key=value,... as for nolo eval")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--scenes", type=int, default=5, help="N scenes spread over the split")
    ap.add_argument("--episodes", type=int, default=2, help="random-start episodes per scene")
    ap.add_argument("--max-steps", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    for name in ("scenes", "episodes", "max_steps"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    try:
        methods = parse_methods(args.method)
    except ValueError as exc:
        ap.error(str(exc))
    split_scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)
    # spread over the split: its scenes come house by house, five layouts of one house in a row
    scenes = split_scenes[:: max(1, len(split_scenes) // max(1, args.scenes))][: args.scenes]
    if len(scenes) < 2:
        ap.error(f"need at least 2 {args.family} {args.split} scenes (one gives the other's video), found {len(scenes)}")
    t0 = time.time()
    sim = None
    rows = []
    for name, specs in methods.items():
        spec = specs[0]
        labels = labels_for(spec)
        agree = {"other": [], "none": []}
        agree_all = {"other": [], "none": []}
        acts = {"own": [], "other": [], "none": []}
        own_consistent = []
        for scene in scenes:
            if sim is None or sim.config != scene.simulator_config:
                sim = make_simulator(scene.backend, scene.simulator_config)
            sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
            # the next scene of another house (another layout of one house shows the same rooms)
            at = split_scenes.index(scene)
            other = next((s for s in split_scenes[at + 1:] + split_scenes[:at] if s.meta.get("topology") != scene.meta.get("topology")), None)
            if other is None:
                ap.error(f"the split {args.split!r} has one house only: no other house's video to swap in")
            own_ctx = (scene.frames(), scene.labels(labels).actions if labels else None)
            other_ctx = (other.frames(), other.labels(labels).actions if labels else None)
            for ep in scene.episodes("random")[: args.episodes]:
                s = episode_seed(ep.episode_id, args.seed)
                policy = make_policy(spec)
                goal, seen, executed, visible = run_own(sim, policy, scene, ep, *own_ctx, args.max_steps, args.seed)
                own = replay(make_policy(spec), *own_ctx, goal, seen, executed, s)
                own_consistent.append(float((own == executed).mean()))
                acts["own"].append(own[~visible])
                for variant, ctx in (("other", other_ctx), ("none", (None, None))):
                    try:
                        got = replay(make_policy(spec), *ctx, goal, seen, executed, s)
                    except (ValueError, TypeError, AttributeError):
                        continue  # a method that needs a video
                    agree[variant].append(got[~visible] == own[~visible])
                    agree_all[variant].append(got == own)
                    acts[variant].append(got[~visible])
                print(f"[{name}] {scene.scene_id} {ep.episode_id}: {len(seen)} steps, {int((~visible).sum())} with the goal "
                      f"out of view ({time.time() - t0:.0f} s)", file=sys.stderr)
        for variant in ("other", "none"):
            if not agree[variant]:
                rows.append((name, variant, None, None, None, None))
                continue
            a = np.concatenate(agree[variant])
            rows.append((name, variant, 100 * a.mean(), tv(np.concatenate(acts["own"]), np.concatenate(acts[variant])),
                         100 * np.concatenate(agree_all[variant]).mean(), len(a)))
        print(f"[{name}] own-video replay reproduces the executed actions on {100 * np.mean(own_consistent):.1f} % of steps",
              file=sys.stderr)
    print(f"{len(scenes)} {args.family} {args.split} scenes x {args.episodes} random-start episodes, at most "
          f"{args.max_steps} steps, seed {args.seed}\n")
    print("| method | video replaced by | top action agrees, goal out of view (%) | TV distance, goal out of view | "
          "top action agrees, all steps (%) | steps (goal out of view) |")
    print("|---|---|---|---|---|---|")
    for name, variant, ag, d, ag_all, n in rows:
        what = "the next scene's video" if variant == "other" else "no video"
        if ag is None:
            print(f"| {name} | {what} | - | - | - | - |")
        else:
            print(f"| {name} | {what} | {ag:.1f} | {d:.3f} | {ag_all:.1f} | {n} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
