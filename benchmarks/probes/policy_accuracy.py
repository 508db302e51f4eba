"""Offline action accuracy of a trained policy on hindsight samples of any split.

    .venv/bin/python benchmarks/probes/policy_accuracy.py RUN_DIR DATASET [--split unseen_room] [--batches 8]
        [--hide-observed W] [--shuffle-goals]

Samples are built exactly as in training (goal = a frame of the video, observations = the
`horizon` frames before it, teacher-forced), from the split's own videos and pseudo labels.
Prints the confusion of the primitive action (forward / left / right) chosen by the policy
head's argmax and by the inference rule (A^beta, then argmax Q), and the mean stop
probability at the goal step and elsewhere. It tells what the policy can recognise,
separately from how it fares in closed loop.

In these samples the observations are frames of the context video itself, which a policy
never gets in closed loop. ``--hide-observed W`` masks out of each sample's context the frames
of its observation window and the W frames before it (the goal frame stays), so a policy that
only copies the video's action at an exact match loses that help.

``--shuffle-goals`` gives every sample the goal of the next sample in its batch (another goal,
mostly in the same scene) and keeps the rest: if the accuracy does not drop, the policy does
not steer by its goal.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from nolo.actions import ACTION_NAMES
from nolo.experimental.training import hidden_observed_memory
from nolo.model.vn_bert import allowed_actions
from nolo.training.data import Sampler, TrainingData, batch_memory
from nolo.training.trainer import load_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir")
    ap.add_argument("dataset")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--horizon", type=int, default=None,
                    help="sample windows of this many steps instead of the run's train.horizon, and print the "
                         "stop probability at each step: a head that fires at the trained horizon, not at the "
                         "goal, counts steps")
    ap.add_argument("--hide-observed", type=int, default=None, metavar="W",
                    help="mask the observation window's frames and the W before them out of each sample's context")
    ap.add_argument("--shuffle-goals", action="store_true",
                    help="give each sample another sample's goal: does the policy steer by its goal at all?")
    args = ap.parse_args()
    if args.hide_observed is not None and args.hide_observed < 0:
        ap.error(f"--hide-observed must be >= 0, got {args.hide_observed}")
    if args.shuffle_goals and args.batch_size < 2:
        ap.error(f"--shuffle-goals needs --batch-size >= 2 (another sample's goal), got {args.batch_size}")
    torch.set_num_threads(1)
    model, cfg = load_policy(args.run_dir)
    cfg.train.split = args.split
    cfg.experiment.negative_goals = 0.0  # score the policy on goals it is meant to reach (the plain Sampler)
    trained_horizon = cfg.train.horizon
    if args.horizon is not None:
        cfg.train.horizon, cfg.train.horizon_min = args.horizon, None
    data = TrainingData(cfg, args.dataset, log=lambda m: None)
    sampler = Sampler(data, cfg, seed=args.seed)
    head = np.zeros((3, 3), int)
    rule = np.zeros((3, 3), int)
    stop_goal, stop_other, stop_by_step = [], [], []
    with torch.no_grad():
        for _ in range(args.batches):
            b = sampler.sample(args.batch_size, augment=False)
            ctx_e = model.embed_frames(b["ctx_inputs"])
            if args.hide_observed is None:
                memory = batch_memory(model, b, ctx_e)
            else:
                memory = hidden_observed_memory(model, b, ctx_e, cfg.train.horizon, args.hide_observed)
            valid = b["valid"]  # real (not padded) steps of shorter samples
            goal = b["goal"].roll(1, 0) if args.shuffle_goals else b["goal"]
            out = model.unroll(memory, model.embed_frames(b["obs_inputs"]), goal, valid=valid)
            logits, q = out["logits"], out["q"]
            allowed = allowed_actions(logits.reshape(-1, logits.shape[-1]), cfg.train.bcq_beta).reshape(logits.shape)
            keep = valid.numpy().ravel()
            true = (b["actions"] // 3).numpy().ravel()[keep]  # semantic class -> primitive action
            by_head = (logits.argmax(-1) // 3).numpy().ravel()[keep]
            by_rule = (q.masked_fill(~allowed, float("-inf")).argmax(-1) // 3).numpy().ravel()[keep]
            np.add.at(head, (true, by_head), 1)
            np.add.at(rule, (true, by_rule), 1)
            p_stop = out["termination"].softmax(-1)[..., 1]
            stop_by_step.append(p_stop.numpy())
            stop_goal.append(p_stop[:, -1].numpy())
            stop_other.append(p_stop[:, :-1][valid[:, :-1]].numpy())
    names = [ACTION_NAMES[a] for a in range(3)]
    hidden = "" if args.hide_observed is None else f", observed frames hidden from the context (W = {args.hide_observed})"
    hidden += ", each sample given another sample's goal" if args.shuffle_goals else ""
    print(f"# Offline action accuracy: {args.run_dir} on {args.split} ({head.sum()} steps){hidden}\n")
    for title, m in (("policy head argmax", head), ("inference rule (A^beta, argmax Q)", rule)):
        print(f"**{title}**: {100 * np.trace(m) / m.sum():.1f} %\n")
        print("| true \\ chosen | " + " | ".join(names) + " | recall |")
        print("|---" * (len(names) + 2) + "|")
        for i, n in enumerate(names):
            print(f"| {n} | " + " | ".join(str(v) for v in m[i]) + f" | {100 * m[i, i] / max(m[i].sum(), 1):.1f} % |")
        print()
    print(f"stop probability: {np.concatenate(stop_goal).mean():.3f} at the goal step, "
          f"{np.concatenate(stop_other).mean():.3f} elsewhere")
    if args.horizon is not None:
        by_step = np.concatenate(stop_by_step).mean(0)  # (T,): the goal is reached on the last step
        print(f"\nmean stop probability at each step of a {args.horizon}-step window (goal on the last step; "
              f"trained horizon {trained_horizon}):\n")
        print("| step | " + " | ".join(str(i + 1) for i in range(len(by_step))) + " |")
        print("|---" * (len(by_step) + 1) + "|")
        print("| p(stop) | " + " | ".join(f"{p:.2f}" for p in by_step) + " |")


if __name__ == "__main__":
    main()
