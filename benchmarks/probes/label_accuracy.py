"""Accuracy of the pseudo labels already written into a dataset (by `nolo label`), per family and scene.

    python benchmarks/probes/label_accuracy.py DATASET [--name dis]

Reads labels/<name>.json of every scene and compares with the simulator's true actions.
"""

from __future__ import annotations

import argparse

import numpy as np

from nolo.actions import ACTION_NAMES
from nolo.data import Dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--name", default="dis")
    args = ap.parse_args()
    rows = {}
    for sc in Dataset(args.dataset).scenes():
        if not sc.has_labels(args.name):
            continue
        pred, true = sc.labels(args.name).actions, sc.actions
        cm = np.zeros((3, 3), dtype=np.int64)
        np.add.at(cm, (true, pred), 1)
        rows.setdefault(sc.family, []).append((sc.scene_id, cm))
    print("| family | scenes | pairs | accuracy | worst scene | scenes < 95 % |")
    print("|---|---|---|---|---|---|")
    total = np.zeros((3, 3), dtype=np.int64)
    for fam, items in sorted(rows.items()):
        cms = np.stack([cm for _, cm in items])
        acc = np.trace(cms.sum(0)) / cms.sum()
        per = [np.trace(cm) / cm.sum() for _, cm in items]
        worst = int(np.argmin(per))
        total += cms.sum(0)
        print(f"| {fam} | {len(items)} | {cms.sum()} | {100 * acc:.2f} % | {100 * per[worst]:.2f} % ({items[worst][0]}) | {sum(p < 0.95 for p in per)} |")
    print(f"\nOverall: {100 * np.trace(total) / total.sum():.2f} % of {total.sum()} pairs")
    names = [ACTION_NAMES[i] for i in range(3)]
    print("\nConfusion (rows: true, columns: label)\n")
    print("| | " + " | ".join(names) + " |")
    print("|---" * 4 + "|")
    for i, n in enumerate(names):
        print(f"| {n} | " + " | ".join(str(v) for v in total[i]) + " |")


if __name__ == "__main__":
    main()
