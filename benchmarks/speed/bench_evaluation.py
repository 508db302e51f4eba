"""Evaluation speed on this machine: simulator steps per second with each policy, worker
scaling, and NoloPolicy's look-once context encoding (cold reset vs cached reset vs one act).

    .venv/bin/python benchmarks/speed/bench_evaluation.py               # about 2-4 minutes on 2 cores
    .venv/bin/python benchmarks/speed/bench_evaluation.py --steps 50 --episodes 2 --frames 200

One apartment scene is collected into a temporary folder at --resolution; each method runs
the same episodes (both start protocols) with a budget of --steps steps. The NOLO policy is
an untrained cpu-preset VN-Bert (frozen EfficientNet-Lite0 features, 128-token context):
its speed does not depend on its weights. Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def untrained_cpu_run(run_dir: Path) -> Path:
    import torch

    from nolo.training import make_config
    from nolo.training.checkpoint import save_checkpoint, write_config
    from nolo.training.trainer import build_model

    torch.manual_seed(0)
    cfg = make_config("cpu", "train.labels=ground_truth")
    model = build_model(cfg, pretrained=False)
    run_dir.mkdir(parents=True)
    write_config(run_dir, cfg)
    save_checkpoint(run_dir, model, torch.optim.AdamW(model.parameters()), {"step": 0})
    return run_dir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--frames", type=int, default=300, help="context video length")
    ap.add_argument("--steps", type=int, default=100, help="step budget per episode")
    ap.add_argument("--episodes", type=int, default=3, help="episodes per protocol")
    ap.add_argument("--workers", type=int, default=2, help="worker count for the scaling row")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from nolo.data.collect import CollectConfig, collect_scene
    from nolo.data.dataset import Dataset
    from nolo.evaluation.runner import RunConfig, run_evaluation
    from nolo.serving.policy import NoloPolicy
    from nolo.simulator.miniworld_backend import MiniWorldSimulator
    from nolo.simulator.protocol import SimulatorConfig
    from nolo.simulator.scenes import generate_scene

    tmp = Path(tempfile.mkdtemp(prefix="bench_eval_"))
    sim = MiniWorldSimulator(SimulatorConfig(resolution=args.resolution))
    t0 = time.perf_counter()
    collect_scene(sim, generate_scene("apartments", 1, 1), tmp / "data",
                  CollectConfig(num_frames=args.frames, rollouts=1, goal_views=2, episodes_per_goal=args.episodes))
    print(f"collected one scene ({args.frames} frames, {args.resolution} px) in {time.perf_counter() - t0:.1f} s\n")
    scene = Dataset(tmp / "data").scenes()[0]
    run = untrained_cpu_run(tmp / "run")
    methods = {
        "random": {"kind": "random"},
        "topological": {"kind": "topological", "labels": "ground_truth"},
        # never stopping: an untrained termination head would end episodes at once
        "nolo (cpu preset)": {"kind": "nolo", "run_dir": str(run), "stop_threshold": 1.0},
    }
    cfg = RunConfig(max_steps=args.steps)
    print("| method | workers | episodes | steps | wall s | steps/s |\n|---|---|---|---|---|---|")
    rows = [(name, spec, 1) for name, spec in methods.items()] + [("random", methods["random"], args.workers)]
    for name, spec, workers in rows:
        out = tmp / f"res-{workers}-{name.split()[0]}.jsonl"
        t0 = time.perf_counter()
        recs = run_evaluation(tmp / "data", {name: spec}, out, [scene.scene_id], cfg=cfg, max_episodes=args.episodes,
                              workers=workers, show_progress=False, sim=sim if workers == 1 else None)
        wall = time.perf_counter() - t0
        steps = sum(int(r["tl"]) for r in recs)
        print(f"| {name} | {workers} | {len(recs)} | {steps} | {wall:.1f} | {steps / wall:.1f} |")

    frames, actions = scene.frames(), scene.actions
    goal = scene.goal_image(scene.goals[0])
    policy = NoloPolicy(run)
    t0 = time.perf_counter()
    policy.reset(frames, goal, actions)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    policy.reset(frames, goal, actions)
    warm = time.perf_counter() - t0
    n = 30
    t0 = time.perf_counter()
    for t in range(n):
        policy._pending = []  # time model decisions, not queued repeats
        policy.act(frames[t % len(frames)])
    act = (time.perf_counter() - t0) / n
    print(f"\nNoloPolicy (cpu preset, {len(frames)} context frames, 1 thread):\n")
    print("| reset, context encoded | reset, cached context | act (one decision) |\n|---|---|---|")
    print(f"| {cold * 1000:.0f} ms | {warm * 1000:.0f} ms | {act * 1000:.1f} ms |")
    sim.close()


if __name__ == "__main__":
    main()
