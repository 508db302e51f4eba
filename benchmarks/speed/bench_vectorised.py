"""Vectorised evaluation: NOLO-H episodes stepped together against one at a time and against
the random policy, on the same episodes, in one process on one core.

    .venv/bin/python benchmarks/speed/bench_vectorised.py PLACE_MODEL DATASET [--scene ID]
        [--episodes 8] [--max-steps 150] [--batch 8] [--repeats 3] [--set view_candidates=64 ...]

What an evaluation worker does (nolo.evaluation.scheduling.run_chunk), timed:

* the random policy on the episodes, one at a time (a step is the simulator's render and
  success test, and nothing else): the reference steps per second;
* NOLO-H one at a time (`run_episode`, the navigator's `act` per step);
* NOLO-H with `--batch` episodes in lock step (`run_episodes`: the frame encoder runs once per
  step on all the views, a finished episode's slot takes the next one).

The map of the video is prepared before the clock starts (a worker prepares it once per
scene). The records of the two NOLO-H runs are compared field by field (all but the wall
time): vectorised evaluation must give exactly the results of one at a time. The three runs
are repeated `--repeats` times in turn, so a machine whose speed drifts over minutes slows
all three alike; the ratios are given per round (median, and the range).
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
    ap.add_argument("--repeats", type=int, default=3, help="rounds of the three runs, in turn")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="navigator options (NavigatorConfig fields)")
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if min(args.episodes, args.max_steps, args.batch, args.repeats) < 1:
        ap.error("--episodes, --max-steps, --batch and --repeats must be >= 1")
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
    frames.flags.writeable = False  # as the evaluator keeps it (nolo.evaluation.scheduling): hashed once
    sim = make_simulator(scene.backend, scene.simulator_config)
    sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
    cfg = RunConfig(max_steps=args.max_steps, record_path=True)
    actions = labels.actions  # what the evaluator passes (the static pairs the navigator finds itself)
    nav.prepare(frames, actions)  # once per scene in a worker: not timed

    def timed(fn):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        return out, time.perf_counter() - t0, time.process_time() - c0

    navs = [nav] + [nav.spawn() for _ in range(min(args.batch, len(eps)) - 1)]
    runs = {"random policy, one at a time": lambda: [run_episode(sim, RandomPolicy(args.seed), scene, e, frames, None, cfg, args.seed) for e in eps],
            "NOLO-H, one at a time": lambda: [run_episode(sim, nav, scene, e, frames, actions, cfg, args.seed) for e in eps],
            f"NOLO-H, {len(navs)} together": lambda: run_episodes(sim, navs, scene, eps, frames, actions, cfg, args.seed)}
    rounds = []  # per round: name -> (records, wall, cpu)
    for _ in range(args.repeats):
        rounds.append({name: timed(fn) for name, fn in runs.items()})
    sim.close()

    def records(name):
        return [[{k: v for k, v in r.items() if k != "seconds"} for r in rnd[name][0]] for rnd in rounds]

    names = list(runs)
    first = records(names[1])[0]
    same = all(a == first for a in records(names[1]) + records(names[2]))
    steps = {name: sum(r["tl"] for r in rounds[0][name][0]) for name in names}
    print(f"{scene.scene_id}: {len(eps)} episodes (both protocols), at most {args.max_steps} steps, "
          f"{len(frames)}-frame video; 1 torch thread; {args.repeats} rounds; options {options or 'default'}\n")
    print("| run | steps | wall (s) | CPU (s) | ms / step | steps / s | x random (median of rounds, range) |\n|---|---|---|---|---|---|---|")
    for name in names:
        wall = sum(rnd[name][1] for rnd in rounds)
        cpu = sum(rnd[name][2] for rnd in rounds)
        n = steps[name] * args.repeats
        ratio = sorted((steps[name] / rnd[name][1]) / (steps[names[0]] / rnd[names[0]][1]) for rnd in rounds)
        print(f"| {name} | {n:.0f} | {wall:.1f} | {cpu:.1f} | {1000 * wall / n:.2f} | {n / wall:.1f} | "
              f"{ratio[len(ratio) // 2]:.2f} ({ratio[0]:.2f}-{ratio[-1]:.2f}) |")
    succ = sum(r["success"] for r in rounds[0][names[1]][0])
    print(f"\nNOLO-H records equal together and one at a time, in every round (all fields but the wall time): {same}; "
          f"{succ} of {len(eps)} episodes reached the goal")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
