"""Training throughput, peak memory and per-step policy latency of VN-Bert on this machine.

    .venv/bin/python benchmarks/speed/bench_training.py                 # everything, a few minutes
    .venv/bin/python benchmarks/speed/bench_training.py --quick         # fewer steps and lengths

Training: a full update (context encoding, 30-step unroll, all losses, backward, AdamW, Polyak)
on synthetic inputs of the preset's shapes, each preset in its own process so that its peak
resident memory (ru_maxrss) is its own. Frozen-feature mode is timed for both presets: the
paper's pixel fine-tuning of ResNet18 over 900 context frames per update does not fit a CPU
machine (tens of GB of activations); its encoder cost is listed per frame instead.

Two threads on a 2-core machine that other processes also use can be many times slower
than one (OpenMP threads spin-wait for a busy core): the cpu preset is timed with both.

Latency: one policy step (batch 1, context already encoded, keys/values cached) on ONE thread
vs context length, and the one-off cost of encoding the context.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch

from nolo.model.encoders import build_encoder
from nolo.model.vn_bert import NO_ACTION, VNBert
from nolo.training.config import make_config
from nolo.training.trainer import compute_losses, parameter_groups

PRESET_OVERRIDES = {
    "cpu": "",
    # paper sizes (BERT-base, 9 SA + 4 CA, 900 tokens, batch 26) with cached visual features
    "paper": "model.visual_mode=frozen",
}


def synthetic_batch(cfg, batch_size: int, seed: int = 0) -> dict[str, torch.Tensor]:
    m, t = cfg.model, cfg.train
    g = torch.Generator().manual_seed(seed)
    G = min(t.scenes_per_batch, batch_size)
    L, T = m.context_length, t.horizon
    done = torch.zeros(batch_size, T)
    done[:, -1] = 1
    return {
        "ctx_inputs": torch.randn(G, L, m.visual_feature_dim, generator=g),
        "ctx_actions": torch.randint(0, NO_ACTION + 1, (G, L), generator=g),
        "ctx_mask": torch.ones(G, L, dtype=torch.bool),
        "ctx_len": torch.full((G,), L),
        "group": torch.arange(batch_size) % G,
        "obs_inputs": torch.randn(batch_size, T, m.visual_feature_dim, generator=g),
        "goal": torch.randn(batch_size, m.goal_dim, generator=g),
        "actions": torch.randint(0, m.num_actions, (batch_size, T), generator=g),
        "confidence": torch.ones(batch_size, T),
        "reward": done.clone(),
        "done": done,
        "terminal": done.clone(),
    }


def bench_train_one(preset: str, steps: int, batch_size: int | None, threads: int) -> dict:
    torch.set_num_threads(threads)
    cfg = make_config(preset, PRESET_OVERRIDES[preset])
    B = batch_size or cfg.train.batch_size
    torch.manual_seed(0)
    model = VNBert(cfg.model).train()
    opt = torch.optim.AdamW(parameter_groups(model, cfg.train.weight_decay), lr=cfg.train.lr, betas=cfg.train.betas)
    batch = synthetic_batch(cfg, B)
    times = []
    for i in range(steps + 1):  # the first update is a warm-up
        t0 = time.perf_counter()
        total, _ = compute_losses(model, batch, cfg, augment=False)
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        model.update_target(cfg.train.tau)
        if i:
            times.append(time.perf_counter() - t0)
    per_update = sum(times) / len(times)
    return {
        "preset": preset,
        "params_m": sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6,
        "batch": B,
        "context": cfg.model.context_length,
        "horizon": cfg.train.horizon,
        "threads": threads,
        "s_per_update": per_update,
        "samples_per_s": B / per_update,
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2,
    }


@torch.no_grad()
def bench_latency(lengths: list[int], reps: int) -> list[dict]:
    torch.set_num_threads(1)
    rows = []
    models = {}
    for preset in ("paper", "cpu"):
        cfg = make_config(preset, "model.visual_mode=frozen model.context_length=900 model.context_select=uniform")
        torch.manual_seed(0)
        models[preset] = (VNBert(cfg.model).eval(), cfg.model)
    for L in lengths:
        row = {"context": L}
        for preset, (model, m) in models.items():
            ctx = model.embed_frames(torch.randn(1, L, m.visual_feature_dim))
            t0 = time.perf_counter()
            mem = model.encode_context(ctx, torch.randint(0, NO_ACTION, (1, L)))
            row[f"{preset}_encode_ms"] = 1e3 * (time.perf_counter() - t0)
            obs = torch.randn(1, m.visual_feature_dim)
            goal = torch.randn(1, m.goal_dim)
            state = mem.h0
            for _ in range(3):
                model.step(mem, state, model.embed_frames(obs), goal)
            t0 = time.perf_counter()
            for _ in range(reps):
                state = model.step(mem, state, model.embed_frames(obs), goal).state
            row[f"{preset}_step_ms"] = 1e3 * (time.perf_counter() - t0) / reps
            # the same measurement 500 steps into the episode: the recurrent state keeps it flat
            for _ in range(500 - reps):
                state = model.step(mem, state, model.embed_frames(obs), goal).state
            t0 = time.perf_counter()
            for _ in range(reps):
                state = model.step(mem, state, model.embed_frames(obs), goal).state
            row[f"{preset}_step500_ms"] = 1e3 * (time.perf_counter() - t0) / reps
        rows.append(row)
    return rows


@torch.no_grad()
def bench_encoders(reps: int) -> list[dict]:
    torch.set_num_threads(1)
    rows = []
    for name, size, pretrained in (("efficientnet_lite0", 128, True), ("efficientnet_lite0", 224, True), ("resnet18", 224, False)):
        enc = build_encoder(name, pretrained=pretrained).eval()
        x = torch.rand(1, 3, size, size)
        enc(x)
        t0 = time.perf_counter()
        for _ in range(reps):
            enc(x)
        rows.append({"encoder": name, "size": size, "ms": 1e3 * (time.perf_counter() - t0) / reps})
    return rows


def print_latency(lat: list[dict]) -> None:
    print("### Policy step latency, batch 1, one thread (context encoded once, keys/values cached)\n")
    print("| context tokens | paper: step (ms) | paper: step 500 (ms) | paper: encode context (ms) "
          "| cpu: step (ms) | cpu: step 500 (ms) | cpu: encode context (ms) |")
    print("|---|---|---|---|---|---|---|")
    for r in lat:
        print(f"| {r['context']} | {r['paper_step_ms']:.1f} | {r['paper_step500_ms']:.1f} | {r['paper_encode_ms']:.0f} "
              f"| {r['cpu_step_ms']:.1f} | {r['cpu_step500_ms']:.1f} | {r['cpu_encode_ms']:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer updates, lengths and repetitions")
    ap.add_argument("--paper-batch", type=int, default=2, help="batch for the paper preset (26 takes minutes per update here)")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one training preset, print JSON
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--latency-only", action="store_true", help="only the policy step latency table")
    args = ap.parse_args()
    steps = 2 if args.quick else 4
    if args.one:
        preset = args.one
        print(json.dumps(bench_train_one(preset, 1 if preset == "paper" else steps,
                                         args.paper_batch if preset == "paper" else None, args.threads)))
        return

    if args.latency_only:
        print_latency(bench_latency([100, 300, 500, 900], 10 if args.quick else 30))
        return
    train_rows = []
    for preset, threads in (("cpu", 1), ("cpu", 2), ("paper", 1)):
        cmd = [sys.executable, __file__, "--one", preset, "--threads", str(threads), "--paper-batch", str(args.paper_batch)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        train_rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    lengths = [100, 300, 900] if args.quick else [100, 200, 300, 500, 700, 900]
    lat = bench_latency(lengths, 10 if args.quick else 30)
    enc = bench_encoders(5 if args.quick else 20)

    print("### Training update (synthetic inputs, frozen visual features)\n")
    print("| preset | trainable params (M) | batch | context tokens | horizon | threads | s / update | samples / s | peak RSS (GB) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in train_rows:
        print(f"| {r['preset']} | {r['params_m']:.1f} | {r['batch']} | {r['context']} | {r['horizon']} | {r['threads']} | "
              f"{r['s_per_update']:.2f} | {r['samples_per_s']:.1f} | {r['peak_rss_gb']:.2f} |")
    print()
    print_latency(lat)
    print("\n### Frame encoder, one image, one thread (add once per step for the observation)\n")
    print("| encoder | px | ms |")
    print("|---|---|---|")
    for r in enc:
        print(f"| {r['encoder']} | {r['size']} | {r['ms']:.1f} |")


if __name__ == "__main__":
    main()
