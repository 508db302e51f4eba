"""Which STOP rule would do best under the Habitat rule? Every rule scored exactly, from one run without STOP.

    .venv/bin/python benchmarks/probes/navigator_diagnostics.py PLACE_MODEL DATASET --episodes 3 \\
        --success stop --stop-threshold 1.0 --set stop_cosine=2.0 --dump nostop.jsonl
    .venv/bin/python benchmarks/probes/stop_rules.py nostop.jsonl [--max-false 0.10]

A STOP only ends an episode: up to the step where a rule would first fire, the episode is the
one the run without STOP recorded. So every rule that STOPs at once on the navigator's own
per-step signals (P(goal view within 1 step) `p_stop`, within 5 `p_near`, the view's
centred-feature cosine to the goal image `goal_cos`, in a dump made with `--set
goal_detector=32` the goal detector's probability `goal_detect`, alone, on k views in a row,
or with `p_near`, and in one made with `--set object_head=F` the goal-object head's
P(in the success region) `object_region` on k views in a row, alone or with a cosine gate:
`stop_object`, `stop_object_views`, `stop_object_cos`) is scored exactly from that one dump: its
STOP succeeds when that step's pose is in the goal's success region (the Habitat rule), and is
a false STOP otherwise. The share of episodes that ever enter the region is what the same run
reaches under the paper's rule, the ceiling of any STOP.

Prints the ceiling, the best rules (most successes with at most `--max-false` of the episodes
ending in a false STOP), each as SR, false STOPs and the ratio to the ceiling, and how many of
the episodes that enter the region never show `p_stop` above a few levels while inside it (no
threshold on it can STOP them there).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

SIGNALS = ("p_stop", "p_near", "goal_cos")
DETECTOR = "goal_detect"  # the goal detector's probability, in dumps made with goal_detector on
OBJECT = "object_region"  # the goal-object head's P(in the success region), in dumps made with object_head on
OBJECT_THRESHOLDS = (0.5, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)
OBJECT_COSINES = (-1.0, 0.2, 0.3, 0.4)
THRESHOLDS = tuple(round(t, 2) for t in np.arange(0.3, 1.0, 0.05))
DETECTOR_THRESHOLDS = (0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.999)
COSINES = (0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75)


def read_episodes(path: str | Path) -> dict[str, list[dict]]:
    """The dump's steps per episode, in order. A dump with a STOP in it was made with STOP on
    (its episodes end at the first firing of that rule) and is refused."""
    episodes: dict[str, list[dict]] = defaultdict(list)
    with open(path) as f:
        for line in f:
            step = json.loads(line)
            if not isinstance(step, dict):
                raise ValueError(f"{path}: a line is not a step record (a navigator_diagnostics.py --dump file?)")
            if step.get("mode") == "stop":
                raise ValueError(f"{path}: episode {step['episode']} STOPs at step {step['step']}: make the dump "
                                 "with STOP off (--stop-threshold 1.0 --set stop_cosine=2.0)")
            for key in ("episode", "inside", *SIGNALS):
                if key not in step:
                    raise ValueError(f"{path}: a step has no {key!r} (a navigator_diagnostics.py --dump file?)")
            episodes[step["episode"]].append(step)
    if not episodes:
        raise ValueError(f"{path} has no steps")
    return dict(episodes)


def score(episodes: dict[str, list[dict]], fires) -> tuple[int, int]:
    """(STOPs inside the success region, STOPs outside it) of a rule: ``fires(steps)`` gives,
    per step of an episode, whether the rule would STOP there; the first such step counts."""
    good = bad = 0
    for steps in episodes.values():
        hit = np.flatnonzero(fires(steps))
        if len(hit):
            if steps[int(hit[0])]["inside"]:
                good += 1
            else:
                bad += 1
    return good, bad


def signal(steps: list[dict], key: str) -> np.ndarray:
    return np.array([float(s[key]) for s in steps])


def in_a_row(fires: np.ndarray, k: int) -> np.ndarray:
    """Per step: ``fires`` held on this step and the k - 1 before it (`stop_detect_steps`)."""
    run = np.convolve(fires.astype(int), np.ones(k, int))[: len(fires)]
    return run >= k


def rules(detector: bool = False, object_head: bool = False):
    """(name, fires) of every rule tried: one signal above a threshold, and P(stop) and the
    cosine together; with ``detector``, the goal detector alone and with P(near) too; with
    ``object_head``, the goal-object head on k views in a row, with and without a cosine gate."""
    for key, t in itertools.product(SIGNALS, THRESHOLDS):
        yield f"{key} >= {t:g}", lambda s, key=key, t=t: signal(s, key) >= t
    for t, c in itertools.product(THRESHOLDS, COSINES):
        yield (f"p_stop >= {t:g} and goal_cos >= {c:g}",
               lambda s, t=t, c=c: (signal(s, "p_stop") >= t) & (signal(s, "goal_cos") >= c))
    if detector:
        for d, k in itertools.product(DETECTOR_THRESHOLDS, (1, 2, 3)):
            name = f"{DETECTOR} >= {d:g}" + ("" if k == 1 else f" on {k} views in a row")
            yield name, lambda s, d=d, k=k: in_a_row(signal(s, DETECTOR) >= d, k)
        for d in DETECTOR_THRESHOLDS:
            for t in THRESHOLDS:
                yield (f"{DETECTOR} >= {d:g} and p_near >= {t:g}",
                       lambda s, d=d, t=t: (signal(s, DETECTOR) >= d) & (signal(s, "p_near") >= t))
    if object_head:
        for t, c, k in itertools.product(OBJECT_THRESHOLDS, OBJECT_COSINES, (1, 2, 3)):
            name = f"{OBJECT} >= {t:g}" + ("" if c < -0.5 else f" and goal_cos >= {c:g}") + ("" if k == 1 else f" on {k} views in a row")
            yield name, lambda s, t=t, c=c, k=k: in_a_row((signal(s, OBJECT) >= t) & (signal(s, "goal_cos") >= c), k)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", help="a navigator_diagnostics.py --dump file of a run without STOP")
    ap.add_argument("--max-false", type=float, default=0.10, help="share of episodes a false STOP may end")
    ap.add_argument("--top", type=int, default=8)
    args = ap.parse_args(argv)
    if not Path(args.dump).is_file():
        ap.error(f"dump {args.dump} is not a file")
    if not 0 <= args.max_false <= 1:
        ap.error(f"--max-false must be between 0 and 1, got {args.max_false}")
    try:
        episodes = read_episodes(args.dump)
    except (ValueError, json.JSONDecodeError) as e:
        ap.error(str(e))
    n = len(episodes)
    ceiling = sum(any(s["inside"] for s in steps) for steps in episodes.values())
    print(f"{n} episodes, {sum(len(s) for s in episodes.values())} steps; {ceiling} enter the success region "
          f"({ceiling / n:.1%}: the paper's rule, the ceiling of any STOP)")
    detector = all(DETECTOR in s for steps in episodes.values() for s in steps)
    object_head = all(OBJECT in s for steps in episodes.values() for s in steps)
    scored = [(name, *score(episodes, fires)) for name, fires in rules(detector, object_head)]
    within = sorted((r for r in scored if r[2] <= args.max_false * n), key=lambda r: (-r[1], r[2]))
    print("\n| rule (STOP at the first step where) | SR under the Habitat rule | false STOPs | x the paper's rule |")
    print("|---|---|---|---|")
    for name, good, bad in within[: args.top]:
        print(f"| {name} | {good / n:.1%} ({good}) | {bad / n:.1%} ({bad}) | {good / max(ceiling, 1):.2f} |")
    print(f"\n(rules with at most {args.max_false:.0%} false STOPs; {len(scored)} tried)")
    inside_max = [max(float(s["p_stop"]) for s in steps if s["inside"]) for steps in episodes.values()
                  if any(s["inside"] for s in steps)]
    for t in (0.5, 0.7, 0.8):
        low = sum(m < t for m in inside_max)
        print(f"episodes in the region whose p_stop stays below {t:g} there: {low} of {len(inside_max)}")
    for key, present, levels in ((DETECTOR, detector, (0.5, 0.9, 0.99)), (OBJECT, object_head, (0.5, 0.7, 0.9))):
        if not present:
            continue
        inside_max = [max(float(s[key]) for s in steps if s["inside"]) for steps in episodes.values()
                      if any(s["inside"] for s in steps)]
        for t in levels:
            low = sum(m < t for m in inside_max)
            print(f"episodes in the region whose {key} stays below {t:g} there: {low} of {len(inside_max)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
