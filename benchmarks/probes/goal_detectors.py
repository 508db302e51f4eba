"""Goal detectors for STOP, replayed exactly on one recorded run without STOP.

    .venv/bin/python benchmarks/probes/goal_detectors.py record PLACE_MODEL DATASET RUN_DIR [--episodes 3]
    .venv/bin/python benchmarks/probes/goal_detectors.py score PLACE_MODEL DATASET RUN_DIR

`record` runs NOLO-H with STOP off and its goal detector on (`goal_detector=32`) on the random
starts of a split and keeps, per episode (one `.npz` each, written atomically; an interrupted
run resumes), every step's view at the encoder's input size, the truth (in the goal's success
region or not) and the navigator's mode and detector probability. The navigator is seeded per
navigator, not per episode, so a second `record` makes the same steps.

`score` fits detector variants at reset as the navigator does and scores each on every
recorded view. A STOP only ends an episode, so a rule "probability >= t on k views in a row"
is scored exactly: its STOP succeeds where that step is inside the region (the Habitat rule)
and is false otherwise. Variants:

* `navigator`: the recorded `goal_detect` (the goal image and 32 views of it against the
  video's frames less the 3 % most like it; nolo.navigation.navigator.fit_goal_detector);
* `walk's best K goal nodes` for K in 1, 3: the same refitted with the frames of the K best goal
  nodes among the positives (and out of the negatives): the walk's own view where it passed
  the goal, against the background the robot will see there;
* `96 views`: the same with 96 views of the goal image;
* `windows`: the navigator's detector applied to the whole view and to the four windows of
  3 x 3 cells of the encoder's 4 x 4 feature map (each centred on the video's mean window), the
  highest: an object off the view's centre, or only partly in view, fills a window better;
* `windows, window negatives`: fitted with the video's windows among the negatives too;
* `navigator, goal modes`: the navigator's detector, a STOP only while the navigator is at a
  goal node, facing it or approaching (`goal_node`, `face_goal`, `approach`);
* `navigator, not escaping`: no STOP during an escape walk.

Prints the ceiling (episodes that enter the region: the run's SR under the paper's rule), how
many of them the navigator's detector never puts at 0.93 inside the region, how many steps are
escape walks (and how many escapes start near the goal), and per variant the ROC AUC of inside
against outside over all steps and the best rule with at most 0, 2 and 4 false STOPs.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stop_rules import in_a_row  # noqa: E402 - sibling probes
from view_retrieval import centred_unit, feature_maps  # noqa: E402

THRESHOLDS = (0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99)
RUNS = (1, 2, 3, 4)
MAX_FALSE = (0, 2, 4)
GOAL_MODES = ("goal_node", "face_goal", "approach")
WALK_NODES = (1, 3)  # the best goal nodes whose frames join the positives


def first_fire(p: np.ndarray, threshold: float, k: int, allowed: np.ndarray | None = None) -> int | None:
    """The first step where ``p`` has been >= ``threshold`` on ``k`` views in a row (and
    ``allowed`` there, when given), or None."""
    fires = in_a_row(np.asarray(p) >= threshold, k)
    if allowed is not None:
        fires &= allowed
    return int(np.argmax(fires)) if fires.any() else None


def score_rule(signals, insides, threshold: float, k: int, allowed=None) -> tuple[int, int]:
    """(right STOPs, false STOPs) of one rule over the episodes."""
    ok = bad = 0
    for i, (p, inside) in enumerate(zip(signals, insides, strict=True)):
        t = first_fire(p, threshold, k, None if allowed is None else allowed[i])
        if t is not None:
            ok, bad = ok + bool(inside[t]), bad + (not inside[t])
    return ok, bad


def best_rules(signals, insides, allowed=None, thresholds=None) -> dict[int, tuple[int, int, float, int] | None]:
    """Per false-STOP limit: (right, false, threshold, k) of the rule with the most right STOPs,
    over ``thresholds`` (default `THRESHOLDS`, for probabilities)."""
    best: dict[int, tuple[int, int, float, int] | None] = dict.fromkeys(MAX_FALSE)
    for threshold in THRESHOLDS if thresholds is None else thresholds:
        for k in RUNS:
            ok, bad = score_rule(signals, insides, threshold, k, allowed)
            for limit in MAX_FALSE:
                if bad <= limit and ok > (best[limit] or (0,))[0]:
                    best[limit] = (ok, bad, threshold, k)
    return best


def window_features(maps):
    """(N, C, 4, 4) feature maps -> the whole view's pooled feature (N, C) and the four 3 x 3
    windows' (N, 4, C)."""
    whole = maps.mean((2, 3))
    windows = [maps[:, :, i:i + 3, j:j + 3].mean((2, 3)) for i in range(maps.shape[2] - 2) for j in range(maps.shape[3] - 2)]
    import torch

    return whole, torch.stack(windows, 1)


def record(args, nav) -> None:
    import imageio.v3 as iio

    from nolo.data.dataset import Dataset
    from nolo.model.encoders import resize_frames
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    out = Path(args.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenes = Dataset(args.dataset).scenes(family=args.family, split=args.split)
    sim, t0 = None, time.time()
    for scene in scenes:
        episodes = [e for e in scene.episodes("random")[: args.episodes] if not (out / f"{e.episode_id}.npz").is_file()]
        if not episodes:
            continue
        if sim is None:
            sim = make_simulator(scene.backend, scene.simulator_config)
        sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
        labels, frames = scene.labels("dis"), scene.frames()
        frames.flags.writeable = False  # hashed once by the navigator, not at every reset
        for ep in episodes:
            goal = np.asarray(iio.imread(ep.goal_image))[..., :3]
            nav.reset(frames, goal, labels.actions, context_static=labels.static)
            obs = sim.reset(Pose(*ep.start))
            small, inside, detect = [], [], []
            for _ in range(args.max_steps):
                action = nav.act(obs.frame)
                small.append(resize_frames(obs.frame[None], nav.mcfg.image_size)[0].numpy())
                inside.append(sim.is_success(obs, ep.object_id))
                detect.append(nav.trace[-1]["goal_detect"])
                if action == 3:  # a place model sure to the last bit STOPs even at threshold 1.0
                    break
                obs = sim.step(action)
            tmp = out / f".{ep.episode_id}.{os.getpid()}.npz"
            np.savez_compressed(tmp, small=np.stack(small), inside=np.array(inside), detect=np.array(detect, np.float32),
                                modes=np.array([s["mode"] for s in nav.trace]), goal=goal, scene=scene.scene_id)
            os.replace(tmp, out / f"{ep.episode_id}.npz")
            print(f"{ep.episode_id}: entered {any(inside)} ({time.time() - t0:.0f} s)", file=sys.stderr)
    if sim is not None:
        sim.close()


def recorded_episodes(args):
    """The episodes of a `record` run, one at a time (sorted: a scene's episodes together), each
    as (its file, its arrays, its scene)."""
    from nolo.data.dataset import Dataset

    # `.EPISODE.PID.npz`: an episode `record` is writing, or was stopped while writing
    files = sorted(f for f in Path(args.run_dir).glob("*.npz") if not f.name.startswith("."))
    if not files:
        raise ValueError(f"{args.run_dir} holds no recorded episodes: run `goal_detectors.py record` first")
    scenes = {s.scene_id: s for s in Dataset(args.dataset).scenes(family=args.family, split=args.split)}
    for f in files:
        try:
            e = dict(np.load(f))
        except (OSError, ValueError) as exc:
            raise ValueError(f"{f}: not an episode recorded by `goal_detectors.py record` ({exc})") from None
        missing = sorted({"scene", "small", "inside", "detect", "modes", "goal"} - set(e))
        if missing:
            raise ValueError(f"{f}: not an episode recorded by `goal_detectors.py record` (no {', '.join(missing)})")
        e["scene"], e["inside"] = str(e["scene"]), e["inside"].astype(bool)
        if e["scene"] not in scenes:
            raise ValueError(f"{f.name}: scene {e['scene']} is not in {args.dataset}'s {args.family} {args.split} scenes")
        yield f, e, scenes[e["scene"]]


def detector_prob(detector, unit: np.ndarray) -> np.ndarray:
    """A goal detector's (`fit_goal_detector`) probability for centred unit features."""
    return 1.0 / (1.0 + np.exp(-(unit @ detector[0] + detector[1])))


def score(args, nav) -> None:
    from nolo.navigation.navigator import fit_goal_detector, goal_views

    files = []
    signals: dict[str, list[np.ndarray]] = {}
    insides, modes, video = [], [], None  # video: (scene id, frames, node windows, their mean)
    size = nav.mcfg.image_size

    def unit(x, mean):
        return centred_unit(x, mean).numpy()

    for f, e, scene in recorded_episodes(args):
        files.append(f)
        sid, small, inside, detect = e["scene"], e["small"], e["inside"], e["detect"]
        labels = scene.labels("dis")
        if video is None or video[0] != sid:  # files come sorted, a scene's episodes together
            frames = scene.frames()
            frames.flags.writeable = False
            nav.prepare(frames, labels.actions, labels.static)
            _, win = window_features(feature_maps(nav.encoder, frames[nav.map["graph"].frames], size))
            video = (sid, frames, win, win.reshape(-1, win.shape[-1]).mean(0))  # windows centred on their own mean
        _, frames, win, win_mean = video
        nav.prepare(frames, labels.actions, labels.static)  # the map, from the navigator's cache
        goal_nodes, _ = nav.locate_goal(e["goal"])
        node_unit, mean = nav.map["unit"].numpy(), nav.map["mean"]
        cos = node_unit @ nav.goal_unit.numpy()
        far = cos < np.quantile(cos, 0.97)  # as the navigator: the frames most like the goal may show it
        views = np.concatenate([e["goal"][None], goal_views(e["goal"], 96)])
        pos = unit(nav._features(views), mean)
        navigator = fit_goal_detector(pos[:33], node_unit[far])
        with_windows = fit_goal_detector(pos[:33], np.concatenate([node_unit[far], unit(win[far], win_mean).reshape(-1, pos.shape[1])]))
        whole, step_windows = window_features(feature_maps(nav.encoder, small.transpose(0, 2, 3, 1), size))
        step_unit, step_win = unit(whole, mean), unit(step_windows, win_mean)
        signals.setdefault("navigator", []).append(detect)
        for k in WALK_NODES:
            walk = goal_nodes[:k]
            rest = far & ~np.isin(np.arange(len(node_unit)), walk)
            signals.setdefault(f"walk's best {k} goal nodes", []).append(
                detector_prob(fit_goal_detector(np.concatenate([pos[:33], node_unit[walk]]), node_unit[rest]), step_unit))
        signals.setdefault("96 views", []).append(detector_prob(fit_goal_detector(pos, node_unit[far]), step_unit))
        signals.setdefault("windows", []).append(np.maximum(detector_prob(navigator, step_unit), detector_prob(navigator, step_win).max(1)))
        signals.setdefault("windows, window negatives", []).append(
            np.maximum(detector_prob(with_windows, step_unit), detector_prob(with_windows, step_win).max(1)))
        insides.append(inside)
        modes.append(np.array([str(m) for m in e["modes"]]))
        print(f"{f.stem} scored", file=sys.stderr)
    from sklearn.metrics import roc_auc_score

    gates = {"navigator, goal modes": [np.isin(m, GOAL_MODES) for m in modes],
             "navigator, not escaping": [m != "escape" for m in modes]}
    entered = sum(i.any() for i in insides)
    print(f"{len(files)} episodes recorded without STOP; {entered} enter the goal's success region (the ceiling "
          f"of any STOP: SR {100 * entered / len(files):.1f} % under the paper's rule)\n")
    quiet = [float(p[i].max()) for p, i in zip(signals["navigator"], insides, strict=True) if i.any() and p[i].max() < 0.93]
    escape = np.concatenate([m == "escape" for m in modes])
    starts = near = 0
    for m, inside in zip(modes, insides, strict=True):
        for t in np.flatnonzero((m == "escape") & np.r_[True, m[:-1] != "escape"]):
            starts, near = starts + 1, near + bool(inside[max(0, t - 24):t].any())
    print(f"Of the {entered} episodes that enter the region, {len(quiet)} never put the navigator's detector at 0.93 "
          f"inside it (their highest there: {min(quiet, default=0):.2f}-{max(quiet, default=0):.2f}). Escape walks: "
          f"{100 * escape.mean():.1f} % of the {len(escape)} steps; {starts} escapes start, {near} of them with the "
          "robot inside the region in the 24 steps before.\n")
    print("| detector | ROC AUC, inside vs outside | " + " | ".join(f"best rule, <= {m} false STOPs" for m in MAX_FALSE) + " |")
    print("|---|---|" + "---|" * len(MAX_FALSE))
    every_inside = np.concatenate(insides)

    def cell(rule):
        return "none" if rule is None else f"{rule[0]} right, {rule[1]} false (>= {rule[2]} on {rule[3]})"

    rows = [(name, s, None) for name, s in signals.items()] + [(name, signals["navigator"], g) for name, g in gates.items()]
    for name, s, gate in rows:
        auc = roc_auc_score(every_inside, np.concatenate(s)) if gate is None else float("nan")
        best = best_rules(s, insides, gate)
        print(f"| {name} | {'-' if gate is not None else f'{auc:.3f}'} | " + " | ".join(cell(best[m]) for m in MAX_FALSE) + " |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=("record", "score"))
    ap.add_argument("place_model")
    ap.add_argument("dataset")
    ap.add_argument("run_dir", help="folder of the recorded episodes (one .npz each)")
    ap.add_argument("--family", default="apartments")
    ap.add_argument("--split", default="unseen_room")
    ap.add_argument("--episodes", type=int, default=3, help="random starts per scene")
    ap.add_argument("--max-steps", type=int, default=500)
    args = ap.parse_args(argv)
    if not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    if args.episodes < 1 or args.max_steps < 1:
        ap.error("--episodes and --max-steps must be >= 1")
    if args.command == "record" and Path(args.run_dir).exists() and not Path(args.run_dir).is_dir():
        ap.error(f"{args.run_dir} is a file, not a run folder")
    if args.command == "score" and not Path(args.run_dir).is_dir():
        ap.error(f"run folder not found: {args.run_dir} (run `record` first)")
    try:
        (record if args.command == "record" else score)(args, replay_navigator(args.place_model, args.dataset))
    except ValueError as exc:
        ap.error(str(exc))
    return 0


def replay_navigator(place_model, dataset):
    """NOLO-H as `record` runs it: one thread, STOP off, the goal detector on
    (`goal_detector=32`), the dataset's feature cache."""
    import torch

    from nolo.navigation import HierarchicalNavigator

    torch.set_num_threads(1)
    return HierarchicalNavigator(place_model, stop_threshold=1.0, stop_cosine=2.0, goal_detector=32,
                                 feature_cache=Path(dataset) / ".nolo_cache" / "navigator")


if __name__ == "__main__":
    raise SystemExit(main())
