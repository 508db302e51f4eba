"""Simulator and collection speed on this machine.

    python benchmarks/speed/bench_simulator.py                    # steps/s, 96/128/224 px, both families
    python benchmarks/speed/bench_simulator.py --collect 6        # + collect 6 scenes per family at 224 px, 2 workers
    python benchmarks/speed/bench_simulator.py --collect all      # + the full 165-scene collection (the 45-minute target)

Steps/s include rendering and the occlusion-aware visibility of every target (what the
collector and the evaluator pay per step); "render only" is MiniWorld's plain render_obs.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def steps_per_second(family: str, resolution: int, steps: int) -> tuple[float, float]:
    from nolo.simulator.miniworld_backend import MiniWorldSimulator
    from nolo.simulator.protocol import SimulatorConfig
    from nolo.simulator.scenes import generate_scene

    sim = MiniWorldSimulator(SimulatorConfig(resolution=resolution))
    rng = np.random.default_rng(0)
    rates, plain = [], []
    for topology in (1, 2, 3):
        sim.load_scene(generate_scene(family, topology, 1))
        sim.reset(sim.nav.sample_pose(rng))
        actions = rng.choice(3, size=steps, p=[0.6, 0.2, 0.2])
        t0 = time.perf_counter()
        for a in actions:
            sim.step(int(a))
        rates.append(steps / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for a in actions:
            sim.move(int(a))
            sim._env.render_obs()
        plain.append(steps / (time.perf_counter() - t0))
    sim.close()
    return float(np.mean(rates)), float(np.mean(plain))


def collection(n: str, workers: int) -> None:
    from nolo.data.collect import CollectConfig, collect
    from nolo.simulator.protocol import SimulatorConfig
    from nolo.simulator.scenes import scene_id, split_scenes

    ids = {fam: [scene_id(fam, t, lay) for t, lay in split_scenes(fam, "all")] for fam in ("apartments", "buildings")}
    if n != "all":
        k = int(n)
        ids = {fam: v[:: max(1, len(v) // k)][:k] for fam, v in ids.items()}
    print(f"\n## Collection at 224 px, {workers} workers")
    print("| family | scenes | seconds | s/scene (wall) | frames/s (wall) |")
    print("|---|---|---|---|---|")
    totals = {}
    for fam, scene_ids in ids.items():
        with tempfile.TemporaryDirectory() as out:
            t0 = time.time()
            stats = collect(scene_ids, out, SimulatorConfig(resolution=224), CollectConfig(), workers=workers, show_progress=False)
            dt = time.time() - t0
        frames = sum(s.frames for s in stats)
        totals[fam] = dt / len(scene_ids)
        print(f"| {fam} | {len(scene_ids)} | {dt:.0f} | {dt / len(scene_ids):.1f} | {frames / dt:.0f} |")
    full = 75 * totals["apartments"] + 90 * totals["buildings"]
    print(f"\nAll 165 scenes (75 apartments + 90 buildings) at these rates: {full / 60:.1f} min")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300, help="steps per scene for the steps/s measurement")
    ap.add_argument("--collect", default=None, help="scenes per family to collect (a number, or 'all')")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-steps", action="store_true", help="only the collection measurement")
    args = ap.parse_args()
    if not args.skip_steps:
        print("## Simulator steps/s, one process (mean over 3 scenes)")
        print("| family | resolution | steps/s (render + visibility) | steps/s (render only) |")
        print("|---|---|---|---|")
        for fam in ("apartments", "buildings"):
            for res in (96, 128, 224):
                full, plain = steps_per_second(fam, res, args.steps)
                print(f"| {fam} | {res} | {full:.0f} | {plain:.0f} |", flush=True)
    if args.collect:
        collection(args.collect, args.workers)


if __name__ == "__main__":
    main()
