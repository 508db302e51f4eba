"""What the per-video second stage (`nolo.labeling.rule.self_train`) can and cannot do, against the truth.

    .venv/bin/python benchmarks/engines/self_training_probe.py results/engine_videos results/effect_videos \
        [--houses results/houses] [--json out.json]

Each video of the folders (``index.json`` of make_engine_videos.py / camera_effects.py) and each
scene of ``--houses`` (a dataset) is labelled once with the second stage switched off (the labels
the rule gives before it) and its per-pair details kept. Then, per video:

* the stage replayed on those labels: pairs it fixes and breaks (a wrong label made right, a right
  label made wrong), whether it ran;
* the unsure pairs (confidence < 0.6): how many, the rule right on them, and the classifier the
  stage fits (on the video's confident pairs) right on them by its most likely action;
* that classifier right on held-out confident pairs (5-fold, against the truth);
* an oracle: the same features, a classifier fitted on the video's own unsure pairs with their
  *true* actions (5-fold), right on them: what any classifier on these features could do;
* the margin (next-best residual minus the best, in units of the temperature, capped at 10),
  median over the confident and over the unsure pairs;
* the errors: among unsure pairs, among the stage's candidates, among sure pairs (of which
  no-motion pairs).

The statistics on unsure pairs cover the videos with at least 10 unsure pairs, confident pairs of
every action, and (for the oracle) at least 5 unsure pairs of each true action present.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np

UNSURE = 0.6


def _videos(folder: Path):
    index = json.loads((folder / "index.json").read_text())
    for name in index:
        truth = np.load(folder / f"{name}.npz")
        yield folder.name, name, folder / f"{name}.mp4", np.asarray(truth["actions"])


def _houses(root: Path):
    from nolo.data import Dataset

    for sc in Dataset(root).scenes():
        yield "houses", sc.scene_id, sc.video_path, np.asarray(sc.actions)


def probe(video, true: np.ndarray) -> dict:
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.preprocessing import StandardScaler

    import nolo.labeling.rule as rule
    from nolo.labeling import label_video

    keep = rule.SELF_PROB
    rule.SELF_PROB = 2.0  # the stage fits but relabels nothing: the labels before it
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            labels, d = label_video(video, decode_threads=1, return_details=True)
    finally:
        rule.SELF_PROB = keep
    a, c = np.asarray(labels.actions).copy(), np.asarray(labels.confidence).copy()
    st, e, cal = d.static.astype(bool), d.errors, d.calibration
    tau = float(cal.get("temperature") or 1.0)
    n = len(a)
    repeated = d.features.get("repeated", np.zeros(n))
    zoom = d.features.get("best_zoom", np.ones(n))
    row: dict = {"pairs": n, "errors": int((a != true).sum())}
    if cal.get("turn_shift") is None:
        return row
    # the stage, replayed
    a2, c2 = a.copy(), c.copy()
    out = rule.self_train(a2, c2, e, st, tau, repeated, zoom, cal)
    row.update(ran=bool(out["self_training_pairs"]), relabelled=out["self_training_relabelled"],
               fixed=int(((a2 == true) & (a != true)).sum()), broken=int(((a2 != true) & (a == true)).sum()))
    fin = np.where(np.isfinite(e), e, np.inf)
    scored = np.isfinite(fin).any(axis=1) & ~st
    srt = np.sort(np.where(np.isfinite(fin), fin, np.nan), axis=1)
    margin = np.minimum(np.nan_to_num((srt[:, 1] - srt[:, 0]) / tau, nan=10.0), 10.0)
    best = np.where(scored, fin.argmin(axis=1), -1)
    wrong = a != true
    sure, un = scored & (c >= rule.SELF_SURE), scored & (c < UNSURE)
    cand = un & (best == a)
    row.update(unsure=int(un.sum()), unsure_errors=int((wrong & un).sum()), candidate_errors=int((wrong & cand).sum()),
               sure_errors=int((wrong & ~un).sum()), sure_static_errors=int((wrong & st).sum()),
               margin_sure=float(np.median(margin[sure])) if sure.any() else None,
               margin_unsure=float(np.median(margin[un])) if un.any() else None)
    if un.sum() < 10 or (np.bincount(a[sure], minlength=3) < rule.SELF_MIN_CLASS).any():
        return row
    x = rule.self_training_features(a, c, e, st, tau, repeated, zoom)
    scaler = StandardScaler().fit(x[sure])
    xs = scaler.transform(x)
    model = LogisticRegression(max_iter=1000).fit(xs[sure], a[sure])
    held = cross_val_predict(LogisticRegression(max_iter=1000), xs[sure], a[sure], cv=5)
    row.update(rule_right_unsure=int((a == true)[un].sum()),
               self_right_unsure=int((model.predict(xs[un]) == true[un]).sum()),
               self_right_sure_heldout=float((held == true[sure]).mean()))
    classes, counts = np.unique(true[un], return_counts=True)
    if len(classes) > 1 and (counts >= 5).all():
        xu = StandardScaler().fit_transform(x[un])
        folds = StratifiedKFold(min(5, int(counts.min())), shuffle=True, random_state=0)
        oracle = cross_val_predict(LogisticRegression(max_iter=1000, C=0.3), xu, true[un], cv=folds)
        row.update(oracle_videos_unsure=int(un.sum()), oracle_right_unsure=int((oracle == true[un]).sum()),
                   oracle_rule_right=int((a == true)[un].sum()))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="*")
    ap.add_argument("--houses", default=None, help="a dataset (nolo's scene folders): its scenes' context videos")
    ap.add_argument("--json", default=None, help="write the per-video rows here")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    items = [v for f in args.folders for v in _videos(Path(f))]
    if args.houses:
        items += list(_houses(Path(args.houses)))
    rows = []
    for group, name, video, true in items:
        r = probe(video, true)
        r.update(group=group, name=name)
        rows.append(r)
        print(f"{group}/{name}: {json.dumps({k: v for k, v in r.items() if k not in ('group', 'name')})}", file=sys.stderr,
              flush=True)
    print("| set | videos | stage ran | fixed / broken | unsure pairs (videos) | rule right | self-trained right | "
          "self-trained on held-out sure | oracle right (rule) | margin sure / unsure | errors: unsure / candidates / sure (no motion) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for group in dict.fromkeys(r["group"] for r in rows):
        g = [r for r in rows if r["group"] == group]
        s = [r for r in g if "self_right_unsure" in r]
        o = [r for r in g if "oracle_right_unsure" in r]
        nu = sum(r["unsure"] for r in s)
        ms = [r["margin_sure"] for r in g if r.get("margin_sure") is not None]
        mu = [r["margin_unsure"] for r in g if r.get("margin_unsure") is not None]

        def pct(key: str, s=s, nu=nu) -> str:
            return f"{100 * sum(r[key] for r in s) / nu:.1f} %" if nu else ""

        orc = (f"{100 * sum(r['oracle_right_unsure'] for r in o) / sum(r['oracle_videos_unsure'] for r in o):.1f} % "
               f"({100 * sum(r['oracle_rule_right'] for r in o) / sum(r['oracle_videos_unsure'] for r in o):.1f} %)") if o else ""
        held = f"{100 * np.mean([r['self_right_sure_heldout'] for r in s]):.2f} %" if s else ""
        print(f"| {group} | {len(g)} | {sum(r.get('ran', False) for r in g)} | {sum(r.get('fixed', 0) for r in g)} / "
              f"{sum(r.get('broken', 0) for r in g)} | {nu} ({len(s)}) | {pct('rule_right_unsure')} | {pct('self_right_unsure')} | "
              f"{held} | {orc} | {np.median(ms) if ms else float('nan'):.2f} / {np.median(mu) if mu else float('nan'):.2f} | "
              f"{sum(r.get('unsure_errors', 0) for r in g)} / {sum(r.get('candidate_errors', 0) for r in g)} / "
              f"{sum(r.get('sure_errors', 0) for r in g)} ({sum(r.get('sure_static_errors', 0) for r in g)}) |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
