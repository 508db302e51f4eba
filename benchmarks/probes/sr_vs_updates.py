"""Success rate against training length, from evaluation results files.

    .venv/bin/python benchmarks/probes/sr_vs_updates.py --out sr_vs_updates.png \
        --point NOLO:1500:bench/results/apartments/results.jsonl:NOLO \
        --point NOLO:5000:eval-nolo-5k/results.jsonl \
        --baseline Random:bench/results/apartments/results.jsonl

Each ``--point CURVE:UPDATES:RESULTS[:METHOD]`` reads the episode records of METHOD (default:
the only method in the file) from a results.jsonl written by ``nolo eval`` / ``nolo benchmark``;
several seeds of a method are averaged per seed first, then over seeds. Each ``--baseline
NAME:RESULTS`` draws a flat line. Prints a Markdown table and writes one panel per start
protocol.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def read_sr(path: str, method: str | None) -> dict[str, list[float]]:
    """{protocol: [SR (%) of each seed]} of one method in a results.jsonl."""
    if not Path(path).is_file():
        raise SystemExit(f"results file not found: {path}")
    try:
        records = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    except json.JSONDecodeError as exc:
        raise SystemExit(f"{path} is not a results.jsonl (one JSON record per line): {exc}") from None
    methods = sorted({r["method"] for r in records})
    if method is None:
        if len(methods) != 1:
            raise SystemExit(f"{path} holds methods {methods}: name one as CURVE:UPDATES:RESULTS:METHOD")
        method = methods[0]
    if method not in methods:
        raise SystemExit(f"{path} has no method {method!r} (it has {methods})")
    per_seed: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r["method"] == method:
            per_seed[r["protocol"]][r["seed"]].append(float(r["success"]))
    return {p: [100 * float(np.mean(v)) for v in seeds.values()] for p, seeds in per_seed.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--point", action="append", default=[], help="CURVE:UPDATES:RESULTS[:METHOD]")
    ap.add_argument("--baseline", action="append", default=[], help="NAME:RESULTS[:METHOD]")
    ap.add_argument("--out", default="sr_vs_updates.png")
    args = ap.parse_args()
    curves: dict[str, list[tuple[int, dict[str, list[float]]]]] = defaultdict(list)
    for spec in args.point:
        parts = spec.split(":")
        if len(parts) not in (3, 4) or not parts[1].isdigit():
            raise SystemExit(f"--point must be CURVE:UPDATES:RESULTS[:METHOD], got {spec!r}")
        curves[parts[0]].append((int(parts[1]), read_sr(parts[2], parts[3] if len(parts) == 4 else None)))
    baselines = {}
    for spec in args.baseline:
        parts = spec.split(":")
        if len(parts) not in (2, 3):
            raise SystemExit(f"--baseline must be NAME:RESULTS[:METHOD], got {spec!r}")
        baselines[parts[0]] = read_sr(parts[1], parts[2] if len(parts) == 3 else parts[0])

    protocols = sorted({p for pts in curves.values() for _, sr in pts for p in sr})
    print("| curve | updates | seeds | " + " | ".join(f"{p} start SR (%)" for p in protocols) + " |")
    print("|---" * (3 + len(protocols)) + "|")
    for name, pts in curves.items():
        for updates, sr in sorted(pts):
            cells = [f"{np.mean(sr[p]):.2f}" + (f" ± {np.std(sr[p]):.2f}" if len(sr[p]) > 1 else "") for p in protocols]
            print(f"| {name} | {updates} | {len(sr[protocols[0]])} | " + " | ".join(cells) + " |")
    for name, sr in baselines.items():
        print(f"| {name} | - | - | " + " | ".join(f"{np.mean(sr[p]):.2f}" for p in protocols) + " |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(protocols), figsize=(5 * len(protocols), 3.6), sharey=True)
    for ax, p in zip(np.atleast_1d(axes), protocols, strict=True):
        for name, pts in curves.items():
            pts = sorted(pts)
            x = [u for u, _ in pts]
            y = [np.mean(sr[p]) for _, sr in pts]
            err = [np.std(sr[p]) for _, sr in pts]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=name)
        for name, sr in baselines.items():
            ax.axhline(np.mean(sr[p]), ls="--", color="grey", lw=1)
            ax.text(ax.get_xlim()[0], np.mean(sr[p]) + 1, name, color="grey", fontsize=8)
        ax.set_title(f"{p} start")
        ax.set_xlabel("training updates")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("success rate (%)")
    np.atleast_1d(axes)[0].legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
