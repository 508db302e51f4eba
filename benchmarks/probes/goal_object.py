"""The goal's object cut out of the goal image: does comparing the object itself, not the whole
view, find the goal in the video or make a surer STOP?

    .venv/bin/python benchmarks/probes/goal_object.py localise PLACE_MODEL DATASET [--size 224]
    .venv/bin/python benchmarks/probes/goal_object.py stop PLACE_MODEL DATASET RUN_DIR [--size 224]

The object is segmented in the goal image by GrabCut (OpenCV), started from a box over the
image's middle (goal images are taken facing the object from within 1 m). Its descriptor is
the mean of the encoder's last feature map over the cells the mask covers (at least a quarter
of a cell), centred on the video's mean cell; a frame's *object cosine* is the highest cosine
of one of its cells with it.

`localise` ranks each goal's nodes by the navigator's goal score times exp((object cosine -
its best) / tau) for a few tau, and by the object cosine alone, and scores the best node as
`goal_localisation.py` does (in the goal's success region, the object in view), on the
unseen-room goals.

`stop` replays a run recorded by `goal_detectors.py record` and scores, as `goal_detectors.py
score` does (each rule at its first firing, exactly):

* `navigator`: the recorded goal detector;
* `pasted K`: the navigator's detector fitted with K more positives, the object pasted onto
  frames of the video that do not show the goal (scaled 0.6-1.3x, shifted, flipped, brighter
  or darker): the goal's object before the house's other backgrounds;
* `object cosine`: the view's object cosine (thresholds 0.40-0.84);
* `object cosine, detector >= 0.5`: the same where the recorded detector is at least 0.5.

Both encode frames at `--size` pixels (224: a 7 x 7 feature map; the navigator encodes at 128,
4 x 4); `stop` upsamples the recorded 128 px views to it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from goal_detectors import MAX_FALSE, best_rules, detector_prob, recorded_episodes, replay_navigator  # noqa: E402
from view_retrieval import centred_unit, feature_maps  # noqa: E402

TAUS = (0.02, 0.05, 0.1)
COSINE_THRESHOLDS = tuple(np.round(np.arange(0.40, 0.85, 0.02), 2))
PASTED = (32, 64)


def object_mask(goal: np.ndarray) -> np.ndarray:
    """(H, W) float32 in {0, 1}: the goal image's object, by GrabCut from a box over the middle
    (15-85 % of the width, 10-95 % of the height)."""
    import cv2

    h, w = goal.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    rect = (int(0.15 * w), int(0.1 * h), int(0.7 * w), int(0.85 * h))
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.grabCut(cv2.cvtColor(np.ascontiguousarray(goal), cv2.COLOR_RGB2BGR), mask, rect, bgd, fgd, 5, cv2.GC_INIT_WITH_RECT)
    return ((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)).astype(np.float32)


def pasted_views(goal: np.ndarray, mask: np.ndarray, backgrounds: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """(<= count, H, W, 3) uint8: the masked object pasted onto random ``backgrounds`` (N, h, w, 3),
    0.6-1.3x its size, its middle shifted by up to 30 % of the width, its foot by up to 10 %,
    flipped half the time, 0.8-1.2x as bright; the mask's edge feathered. None where the mask
    holds under 20 pixels."""
    import cv2

    h, w = goal.shape[:2]
    ys, xs = np.nonzero(mask)
    if len(ys) < 20 or len(backgrounds) == 0:
        return np.zeros((0, h, w, 3), np.uint8)
    rng = np.random.default_rng(seed)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    patch = goal[y0:y1, x0:x1].astype(np.float32)
    alpha = cv2.GaussianBlur(mask[y0:y1, x0:x1].astype(np.float32), (3, 3), 0)
    middle, foot = (x0 + x1) / 2 / w, y1 / h
    out = []
    for _ in range(count):
        view = cv2.resize(np.ascontiguousarray(backgrounds[rng.integers(len(backgrounds))]), (w, h),
                          interpolation=cv2.INTER_AREA).astype(np.float32)
        s = rng.uniform(0.6, 1.3)
        ph, pw = max(4, int((y1 - y0) * s)), max(4, int((x1 - x0) * s))
        p, a = cv2.resize(patch, (pw, ph)), cv2.resize(alpha, (pw, ph))[..., None]
        if rng.random() < 0.5:
            p, a = p[:, ::-1], a[:, ::-1]
        p = p * rng.uniform(0.8, 1.2)
        top = int(min(h, (foot + rng.uniform(-0.1, 0.1) * s) * h) - ph)
        left = int((middle + rng.uniform(-0.3, 0.3)) * w - pw / 2)
        t0, l0, t1, l1 = max(0, top), max(0, left), min(h, top + ph), min(w, left + pw)
        if t1 <= t0 or l1 <= l0:
            continue
        pp, aa = p[t0 - top:t1 - top, l0 - left:l1 - left], a[t0 - top:t1 - top, l0 - left:l1 - left]
        view[t0:t1, l0:l1] = aa * pp + (1 - aa) * view[t0:t1, l0:l1]
        out.append(np.clip(view, 0, 255).astype(np.uint8))
    return np.stack(out) if out else np.zeros((0, h, w, 3), np.uint8)


def object_descriptor(goal_map, mask: np.ndarray, cell_mean):
    """The object's unit descriptor: the goal image's feature map (C, s, s) averaged over the
    cells the mask covers by at least a quarter (by its cover; all cells by cover when none
    does), centred on ``cell_mean``."""
    import cv2
    import torch

    c, s = goal_map.shape[0], goal_map.shape[-1]
    cover = cv2.resize(mask, (s, s), interpolation=cv2.INTER_AREA).reshape(-1)
    weight = np.where(cover >= 0.25, cover, 0) if (cover >= 0.25).any() else cover
    weight = torch.from_numpy(weight / max(float(weight.sum()), 1e-9)).float()
    return centred_unit((goal_map.reshape(c, -1) * weight).sum(1), cell_mean)


def cells(maps):
    """(N, C, s, s) -> (N, s * s, C)."""
    return maps.permute(0, 2, 3, 1).reshape(maps.shape[0], -1, maps.shape[1])


def localise(args, nav) -> None:
    from nolo.data.dataset import Dataset

    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)[: args.max_scenes]
    if not scenes:
        raise ValueError(f"no {args.family} scenes of split {args.split!r} in {args.dataset}")
    rows: dict[str, list[tuple[bool, bool]]] = {}
    t0 = time.time()
    for i, scene in enumerate(scenes):
        labels, frames = scene.labels("dis"), scene.frames()
        nodes = nav.prepare(frames, labels.actions, labels.static)["graph"].frames
        node_cells = cells(feature_maps(nav.encoder, frames[nodes], args.size))
        mean = node_cells.reshape(-1, node_cells.shape[-1]).mean(0)
        node_unit = centred_unit(node_cells, mean)
        visible, in_region = scene.visible(), scene.success_region()
        for goal in scene.goals:
            column, image = scene.object_column(goal.object_id), scene.goal_image(goal)
            nav.locate_goal(image)
            base = nav.goal_scores
            obj = object_descriptor(feature_maps(nav.encoder, image[None], args.size)[0], object_mask(image), mean)
            cos = (node_unit @ obj).amax(1).numpy()
            ranking = {"the navigator's goal score": base, "object cosine alone": cos}
            for tau in TAUS:
                ranking[f"goal score x exp((object cosine - best) / {tau})"] = base * np.exp((cos - cos.max()) / tau)
            for name, score in ranking.items():
                best = nodes[int(np.argmax(score))]
                rows.setdefault(name, []).append((bool(in_region[best, column]), bool(visible[best, column])))
        print(f"[{i + 1}/{len(scenes)}] {scene.scene_id} ({time.time() - t0:.0f} s)", file=sys.stderr)
    n = len(next(iter(rows.values())))
    print(f"{n} goal images of {len(scenes)} {args.family} {args.split} scenes, frames encoded at {args.size} px\n")
    print("| ranking | best node in the success region (%) | the object in its view (%) |\n|---|---|---|")
    for name, r in rows.items():
        a = 100 * np.asarray(r, float).mean(0)
        print(f"| {name} | {a[0]:.1f} | {a[1]:.1f} |")


def stop(args, nav) -> None:
    from nolo.navigation.navigator import fit_goal_detector, goal_views

    signals: dict[str, list[np.ndarray]] = {}
    files, insides, video, t0 = [], [], None, time.time()
    for f, e, scene in recorded_episodes(args):
        files.append(f)
        sid, small, inside, detect, goal = e["scene"], e["small"], e["inside"], e["detect"], e["goal"]
        labels = scene.labels("dis")
        if video is None or video[0] != sid:  # files come sorted, a scene's episodes together
            frames = scene.frames()
            frames.flags.writeable = False
            nodes = nav.prepare(frames, labels.actions, labels.static)["graph"].frames
            node_cells = cells(feature_maps(nav.encoder, frames[nodes], args.size))
            video = (sid, frames, nodes, node_cells.reshape(-1, node_cells.shape[-1]).mean(0))
        _, frames, nodes, cell_mean = video
        nav.prepare(frames, labels.actions, labels.static)
        nav.locate_goal(goal)
        node_unit, mean = nav.map["unit"].numpy(), nav.map["mean"]
        cos = node_unit @ nav.goal_unit.numpy()
        far = cos < np.quantile(cos, 0.97)  # as the navigator: the frames most like the goal may show it
        pos = centred_unit(nav._features(np.concatenate([goal[None], goal_views(goal, 32)])), mean).numpy()
        views = small.transpose(0, 2, 3, 1)
        step_unit = centred_unit(nav._features(views), mean).numpy()
        mask, backgrounds = object_mask(goal), frames[nodes[far]]  # the frames that do not show the goal
        signals.setdefault("navigator", []).append(detect)
        for k in PASTED:
            extra = pasted_views(goal, mask, backgrounds, k)
            more = centred_unit(nav._features(extra), mean).numpy() if len(extra) else pos[:0]
            signals.setdefault(f"pasted {k}", []).append(detector_prob(fit_goal_detector(np.concatenate([pos, more]), node_unit[far]), step_unit))
        obj = object_descriptor(feature_maps(nav.encoder, goal[None], args.size)[0], mask, cell_mean)
        object_cos = (centred_unit(cells(feature_maps(nav.encoder, views, args.size)), cell_mean) @ obj).amax(1).numpy()
        signals.setdefault("object cosine", []).append(object_cos)
        signals.setdefault("object cosine, detector >= 0.5", []).append(np.where(detect >= 0.5, object_cos, 0.0))
        insides.append(inside)
        print(f"{f.stem} scored ({time.time() - t0:.0f} s)", file=sys.stderr)
    from sklearn.metrics import roc_auc_score

    entered = sum(i.any() for i in insides)
    print(f"{len(files)} episodes recorded without STOP; {entered} enter the goal's success region\n")
    print("| signal | ROC AUC, inside vs outside | " + " | ".join(f"best rule, <= {m} false STOPs" for m in MAX_FALSE) + " |")
    print("|---|---|" + "---|" * len(MAX_FALSE))
    every_inside = np.concatenate(insides)
    for name, s in signals.items():
        best = best_rules(s, insides, thresholds=COSINE_THRESHOLDS if name.startswith("object") else None)
        cells_ = ["none" if r is None else f"{r[0]} right, {r[1]} false (>= {r[2]} on {r[3]})" for r in (best[m] for m in MAX_FALSE)]
        print(f"| {name} | {roc_auc_score(every_inside, np.concatenate(s)):.3f} | " + " | ".join(cells_) + " |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=("localise", "stop"))
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("run_dir", nargs="?", help="`stop`: folder of a run recorded by goal_detectors.py record")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--size", type=int, default=224, help="side, pixels, frames are encoded at for the feature map")
    ap.add_argument("--max-scenes", type=int, default=None, help="`localise`: the first N scenes only")
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.size < 32:
        ap.error(f"--size must be >= 32 pixels, got {args.size}")
    if args.max_scenes is not None and args.max_scenes < 1:
        ap.error(f"--max-scenes must be >= 1, got {args.max_scenes}")
    if args.command == "stop" and args.run_dir is None:
        ap.error("`stop` needs RUN_DIR, a run folder recorded by `goal_detectors.py record`")
    if args.command == "stop" and not Path(args.run_dir).is_dir():
        ap.error(f"run folder not found: {args.run_dir} (run `goal_detectors.py record` first)")
    try:
        (localise if args.command == "localise" else stop)(args, replay_navigator(args.place_model, args.dataset))
    except ValueError as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
