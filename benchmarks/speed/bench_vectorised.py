"""Vectorised evaluation: NOLO-H episodes stepped together against one at a time and against
the random policy, on the same episodes, in one process on one core.

    .venv/bin/python benchmarks/speed/bench_vectorised.py PLACE_MODEL DATASET [--scene ID]
        [--episodes 8] [--max-steps 150] [--batch 8] [--set view_candidates=64 ...]

What an evaluation worker does (nolo.evaluation.scheduling.run_chunk), timed:

* the random policy on the episodes, one at a time (a step is the simulator's render and
  success test, and nothing else): the reference steps per second;
* NOLO-H one at a time (`run_episode`, the navigator's `act` per step);
* NOLO-H with `--batch` episodes in lock step (`run_episodes`: the frame encoder runs once per
  step on all the views, a finished episode's slot takes the next one).

The map of the video is prepared before the clock starts (a worker prepares it once per
scene). The records of the two NOLO-H runs are compared field by field (all but the wall
time): vectorised evaluation must give exactly the results of one at a time. On a machine
shared with other jobs compare only the numbers of one run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--scene", default=None, help="scene id (default: the first of the dataset)")
    ap.add_argument("--episodes", type=int, default=8, help="episodes of the scene, both protocols in turn")
    ap.add_argument("--max-steps", type=int, default=150, help="step budget per episode")
    ap.add_argument("--batch", type=int, default=8, help="episodes stepped together")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="navigator options (NavigatorConfig fields)")
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.episodes < 1 or args.max_steps < 1 or args.batch < 1:
        ap.error("--episodes, --max-steps and --batch must be >= 1")
    from nolo.evaluation.methods import _value  # JSON values, as method specs: true / false, numbers

    options = {k: _value(v) for k, v in (kv.split("=", 1) for kv in args.set if "=" in kv)}
    if len(options) != len(args.set):
        ap.error(f"--set takes KEY=VALUE pairs, got {args.set}")
    import torch

    torch.set_num_threads(1)
    from nolo.data.dataset import Dataset
    from nolo.evaluation.episode import RunConfig, run_episode, run_episodes
    from nolo.evaluation.policies import RandomPolicy
    from nolo.navigation import HierarchicalNavigator
    from nolo.simulator.backends import get_backend, make_simulator

    ds = Dataset(args.dataset)
    try:
        scene = ds.scene(args.scene) if args.scene else ds.scenes()[0]
        nav = HierarchicalNavigator(args.place_model, num_threads=1, seed=args.seed, **options)
    except (KeyError, ValueError) as exc:
        ap.error(str(exc))
    eps = [e for pair in zip(scene.episodes("random"), scene.episodes("trajectory")) for e in pair][: args.episodes]
    labels, frames = scene.labels("dis"), scene.frames()
    sim = make_simulator(scene.backend, scene.simulator_config)
    sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
    cfg = RunConfig(max_steps=args.max_steps, record_path=True)
    actions = labels.actions  # what the evaluator passes (the static pairs the navigator finds itself)
    nav.prepare(frames, actions)  # once per scene in a worker: not timed

    def timed(fn):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        return out, time.perf_counter() - t0, time.process_time() - c0

    rand, t_rand, c_rand = timed(lambda: [run_episode(sim, RandomPolicy(args.seed), scene, e, frames, None, cfg, args.seed)
                                          for e in eps])
    alone, t_alone, c_alone = timed(lambda: [run_episode(sim, nav, scene, e, frames, actions, cfg, args.seed) for e in eps])
    navs = [nav] + [nav.spawn() for _ in range(min(args.batch, len(eps)) - 1)]
    together, t_tog, c_tog = timed(lambda: run_episodes(sim, navs, scene, eps, frames, actions, cfg, args.seed))
    sim.close()

    same = all({k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}
               for a, b in zip(alone, together, strict=True))
    steps_rand = sum(r["tl"] for r in rand)
    steps_nav = sum(r["tl"] for r in alone)
    ref = steps_rand / t_rand
    print(f"{scene.scene_id}: {len(eps)} episodes (both protocols), at most {args.max_steps} steps, "
          f"{len(frames)}-frame video; 1 torch thread; options {options or 'default'}\n")
    print("| run | steps | wall (s) | CPU (s) | ms / step | steps / s | x random |\n|---|---|---|---|---|---|---|")
    for name, steps, wall, cpu in (("random policy, one at a time", steps_rand, t_rand, c_rand),
                                   ("NOLO-H, one at a time", steps_nav, t_alone, c_alone),
                                   (f"NOLO-H, {len(navs)} together", steps_nav, t_tog, c_tog)):
        print(f"| {name} | {steps} | {wall:.1f} | {cpu:.1f} | {1000 * wall / steps:.2f} | {steps / wall:.1f} | "
              f"{steps / wall / ref:.2f} |")
    succ = sum(r["success"] for r in alone)
    print(f"\nNOLO-H records equal together and one at a time (all fields but the wall time): {same}; "
          f"{succ} of {len(eps)} episodes reached the goal")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
