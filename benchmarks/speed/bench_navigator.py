"""How fast is NOLO-H? Preparing a context video, and one step with localisation, on one core.

    .venv/bin/python benchmarks/speed/bench_navigator.py PLACE_MODEL DATASET [--scene ID] [--steps 200] [--threads 1]
        [--set closure_candidates=32 ...]

Preparing: a 900-frame context video from pixels to a map (the encoder on every frame, the
place-model embeddings, the sequence-checked loop closures, the drift correction, the graph),
with its labels given and no feature cache (what a robot pays once per new video; labelling
the video from its pixels is `benchmarks/speed/bench_labeling.py`). Timed twice: the second
run of the same video is the cache hit every later goal in that video gets.

A step: `act(frame)` on frames of the scene's own video played back (the frame encoder, the
place model against the goal and every node, the particle filter and the planner), after
one `reset` with a goal of the scene. Reported as the median and 90th percentile in ms.

Wall time and the process's CPU time are both reported: on a machine shared with other jobs
the wall time grows with the load, while the CPU time of a one-thread run stays close to
what an idle core would take.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--scene", default=None, help="scene id (default: the first of the dataset)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: one core)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="navigator options (NavigatorConfig fields)")
    args = ap.parse_args(argv)
    from nolo.evaluation.methods import _value  # JSON values, as method specs: true / false, numbers

    options = {k: _value(v) for k, v in (kv.split("=", 1) for kv in args.set if "=" in kv)}
    if len(options) != len(args.set):
        ap.error(f"--set takes KEY=VALUE pairs, got {args.set}")
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if args.steps < 1 or args.threads < 1:
        ap.error("--steps and --threads must be >= 1")
    from nolo.data.dataset import Dataset
    from nolo.navigation import HierarchicalNavigator

    ds = Dataset(args.dataset)
    scene = ds.scene(args.scene) if args.scene else ds.scenes()[0]
    labels = scene.labels("dis")
    frames = scene.frames()
    try:
        nav = HierarchicalNavigator(args.place_model, num_threads=args.threads, **options)
    except ValueError as exc:
        ap.error(str(exc))
    times, cpu = [], []
    for _ in range(2):
        t, c = time.perf_counter(), time.process_time()
        nav.prepare(frames, labels.actions, labels.static)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    goal = scene.goal_image(scene.goals[0])
    nav.reset(frames, goal, labels.actions, context_static=labels.static)
    step, step_cpu = [], []
    for t in range(args.steps):
        frame = frames[t % len(frames)]
        t0, c0 = time.perf_counter(), time.process_time()
        nav.act(frame)
        step.append(time.perf_counter() - t0)
        step_cpu.append(time.process_time() - c0)
        nav.executed(int(scene.actions[t % (len(frames) - 1)]))
    step, step_cpu = 1000 * np.asarray(step[5:]), 1000 * np.asarray(step_cpu[5:])
    g = nav.map["graph"]
    print(f"{scene.scene_id}: {len(frames)} frames, {g.n} nodes, {len(nav.map['closures'])} visual loop closures; "
          f"{args.threads} torch thread(s)")
    print("| what | wall time | CPU time |\n|---|---|---|")
    print(f"| prepare a {len(frames)}-frame video (first time) | {times[0]:.2f} s | {cpu[0]:.2f} s |")
    print(f"| prepare the same video again (cached) | {1000 * times[1]:.1f} ms | {1000 * cpu[1]:.1f} ms |")
    print(f"| one step with localisation, median | {np.median(step):.1f} ms | {np.median(step_cpu):.1f} ms |")
    print(f"| one step with localisation, 90th percentile | {np.percentile(step, 90):.1f} ms | "
          f"{np.percentile(step_cpu, 90):.1f} ms |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
