"""The parts of a NOLO-H step, timed at batch 1 and batched, on one core, against the random
policy's step: what stepping several episodes together in one worker can buy (the real thing,
timed: bench_vectorised.py).

    .venv/bin/python benchmarks/speed/bench_batching.py PLACE_MODEL DATASET [--scene ID] [--batches 1 2 4 8 16]

Vectorised evaluation (habitat-lab's VectorEnv) steps B episodes of one scene in lock step and
runs the networks once per step on the B views. What that can save is what batching saves in
the networks, so this measures each part of a NOLO-H step on the scene's own frames:

* the simulator step the random policy pays (render + success test), which batching leaves as it is;
* the frame encoder (`encode_frames`) per frame at each batch size, under PyTorch and under
  the runtime the navigator encodes its views with (ONNX Runtime by default, nolo.model.runtime);
* the place model per view: the embedding and the pair with every node of the map
  (the view match), at batch 1 and at the largest batch, and whether batched outputs are
  bit-identical to batch-1 outputs (needed for results identical to one-at-a-time evaluation);
* the place model's step under that runtime: the view's embedding, and the view against the
  `view_candidates` nodes its features find most alike (`pair_rows`, what `act` runs);
* the whole `act` at batch 1, and what is left of it besides the encoder and the place model.

From these, the best a batched worker could do: simulator + encoder(B) + place model(B) +
the rest, as a share of the random policy's steps per second. Wall and CPU time of one torch
thread; on a machine shared with other jobs compare only numbers of the same run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def timed(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls, after one warm-up call."""
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return float(np.median(out))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("--scene", default=None, help="scene id (default: the first of the dataset)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--repeats", type=int, default=15, help="timed calls per measurement (median)")
    ap.add_argument("--steps", type=int, default=150, help="simulator and act() steps timed")
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if min(args.batches) < 1 or args.repeats < 1 or args.steps < 10:
        ap.error("--batches and --repeats must be >= 1, --steps >= 10")
    import torch

    torch.set_num_threads(1)
    from nolo.data.dataset import Dataset
    from nolo.model.encoders import encode_frames, resize_frames
    from nolo.navigation import HierarchicalNavigator
    from nolo.simulator.backends import get_backend, make_simulator

    ds = Dataset(args.dataset)
    try:
        scene = ds.scene(args.scene) if args.scene else ds.scenes()[0]
    except (KeyError, ValueError) as exc:
        ap.error(str(exc))
    labels, frames = scene.labels("dis"), scene.frames()
    nav = HierarchicalNavigator(args.place_model, num_threads=1)
    goal = scene.goal_image(scene.goals[0])
    nav.reset(frames, goal, labels.actions, context_static=labels.static)
    m = nav.map
    n_nodes = len(m["emb"])
    biggest = max(args.batches)
    views = frames[np.linspace(0, len(frames) - 1, biggest).astype(int)]

    # the random policy's step: what batching cannot shrink
    sim = make_simulator(scene.backend, scene.simulator_config)
    sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
    rng = np.random.default_rng(0)
    obs = sim.reset(sim.nav.sample_pose(rng))
    t0 = time.perf_counter()
    for _ in range(args.steps):
        obs = sim.step(int(rng.integers(3)))
        sim.is_success(obs, 0)
    sim_step = (time.perf_counter() - t0) / args.steps
    sim.close()

    with torch.no_grad():
        enc = {b: timed(lambda b=b: encode_frames(nav.encoder, resize_frames(views[:b], nav.mcfg.image_size)), args.repeats) / b
               for b in args.batches}
        enc_rt = {b: timed(lambda b=b: encode_frames(nav.view_encoder, resize_frames(views[:b], nav.mcfg.image_size)), args.repeats) / b
                  for b in args.batches}
        rt_feats = encode_frames(nav.view_encoder, resize_frames(views, nav.mcfg.image_size))
        rt_same = torch.equal(rt_feats, torch.cat([encode_frames(nav.view_encoder, resize_frames(views[i:i + 1], nav.mcfg.image_size))
                                                   for i in range(biggest)]))
        feats1 = torch.cat([encode_frames(nav.encoder, resize_frames(views[i:i + 1], nav.mcfg.image_size)) for i in range(biggest)])
        feats_b = encode_frames(nav.encoder, resize_frames(views, nav.mcfg.image_size))
        enc_same = torch.equal(feats1, feats_b)
        emb1 = torch.cat([nav.model.embed(feats1[i:i + 1], m["mean"]) for i in range(biggest)])
        emb_b = nav.model.embed(feats1, m["mean"])
        emb_same = torch.equal(emb1, emb_b)
        k = nav.cfg.localiser.match_steps

        def place(e):  # what a step asks of the place model: the view against every node
            return nav.model.pair(e[:, None], m["emb"][None]).within(k)

        place_1 = timed(lambda: place(emb1[:1]), args.repeats)
        place_b = timed(lambda: place(emb1), args.repeats) / biggest
        pair_same = torch.equal(torch.cat([place(emb1[i:i + 1]) for i in range(biggest)]), place(emb1))
        embed_1 = timed(lambda: nav.model.embed(feats1[:1], m["mean"]), args.repeats)
        steps = nav.place_steps
        cand = torch.arange(min(nav.cfg.view_candidates or n_nodes, n_nodes))
        views_rt = timed(lambda: steps.views(feats1[:1], m["mean"]), args.repeats)
        rows_rt = timed(lambda: steps.pair_rows(emb1[0], m["emb"][cand], m["pair_b"][cand]).within(k), args.repeats)
        rows_torch = timed(lambda: nav.model.pair_rows(emb1[0], m["emb"][cand], m["pair_b"][cand]).within(k), args.repeats)

    acts = []
    for t in range(args.steps):
        t0 = time.perf_counter()
        nav.act(frames[t % len(frames)])
        acts.append(time.perf_counter() - t0)
        nav.executed(int(labels.actions[t % (len(frames) - 1)]))
    act = float(np.median(acts[5:]))
    rest = max(0.0, act - enc_rt[1] - rows_rt - views_rt)

    ms = 1000.0
    print(f"{scene.scene_id}: {len(frames)} frames, {n_nodes} map nodes, {nav.mcfg.image_size} px encoder input; 1 torch thread\n")
    print("| part of a step | batch 1 (ms) | batched (ms per view) |\n|---|---|---|")
    print(f"| random policy: simulator step + success test | {ms * sim_step:.2f} | (unchanged) |")
    runtime = "ONNX Runtime" if steps.onnx else "PyTorch"
    for b in args.batches[1:]:
        print(f"| frame encoder (PyTorch), batch {b} | {ms * enc[1]:.2f} | {ms * enc[b]:.2f} |")
    for b in args.batches[1:]:
        print(f"| frame encoder (the navigator's, {runtime}), batch {b} | {ms * enc_rt[1]:.2f} | {ms * enc_rt[b]:.2f} |")
    print(f"| place model: view against {n_nodes} nodes, batch {biggest} | {ms * place_1:.2f} | {ms * place_b:.2f} |")
    print(f"| place model: embedding | {ms * embed_1:.2f} | - |")
    print(f"| place model step ({runtime}): embedding and free space | {ms * views_rt:.2f} | - |")
    print(f"| place model step: view against {len(cand)} nodes, PyTorch / {runtime} | {ms * rows_torch:.2f} / {ms * rows_rt:.2f} | - |")
    print(f"| NOLO-H act(), whole | {ms * act:.2f} | - |")
    print(f"| act() besides the networks | {ms * rest:.2f} | (unchanged) |")
    print(f"\nbatched outputs bit-identical to batch 1 (batch {biggest}): encoder {enc_same}, "
          f"embedding {emb_same}, view against nodes {pair_same}; the navigator's encoder ({runtime}) {rt_same}")
    one = sim_step + act
    best = sim_step + enc_rt[biggest] + rows_rt + views_rt + rest
    print(f"\nNOLO-H episode step, one at a time: {ms * one:.1f} ms = {sim_step / one:.2f}x the random policy's steps/s")
    print(f"batch {biggest}, best case (the encoder batched, nothing else changed): {ms * best:.1f} ms = "
          f"{sim_step / best:.2f}x (target 0.5x: a step within {ms * 2 * sim_step:.1f} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
