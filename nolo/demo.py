"""The end-to-end demo: collect, label, train, evaluate and report on a small subset.

Every stage is the real one, only smaller: a handful of scenes, a few hundred updates of the
`cpu` preset, a few episodes per method. The output folder holds the dataset, the pseudo
labels, the two training runs (NOLO and NOLO-C), the place model of the hierarchical navigator
(NOLO-H, the context video as a map), the evaluation results and the report.
Every stage resumes: running the demo again after an interruption continues where it stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

TRAIN_SCENES = ("apartments-t01-l1", "apartments-t02-l2", "apartments-t03-l3", "apartments-t04-l4")
TEST_SCENES = ("apartments-t13-l1", "apartments-t05-l5")


@dataclass
class DemoConfig:
    """Sizes of the demo; the defaults finish in about a quarter of an hour on 2 cores."""

    resolution: int = 224
    """Frame size of the collected videos."""
    num_frames: int = 900
    """Frames of each context video (30 s at 30 fps)."""
    train_scenes: tuple[str, ...] = TRAIN_SCENES
    """Scenes the policy learns from (apartments train split)."""
    test_scenes: tuple[str, ...] = TEST_SCENES
    """Scenes it is evaluated on (one unseen room, one unseen layout)."""
    train_steps: int = 200
    """Updates of the cpu preset per training run."""
    place_steps: int = 600
    """Updates of NOLO-H's place model (its free-space head gets as many); `nolo train-place`
    makes 3000 and 1500."""
    episodes_per_goal: int = 1
    """Evaluation episodes per (scene, goal object); every method gets the same ones."""
    episodes_per_scene: int = 6
    """At most this many episodes per test scene (one per goal object)."""
    max_steps: int = 500
    """Step budget per episode, the same for every method."""
    workers: int = 2
    """Worker processes for collection and evaluation."""


def run_demo(out: str | Path, cfg: DemoConfig | None = None, log=print) -> dict:
    from nolo.data.collect import CollectConfig, collect
    from nolo.data.dataset import Dataset
    from nolo.data.pictures import write_scene_pictures
    from nolo.evaluation import evaluate
    from nolo.labeling import label_dataset
    from nolo.simulator.protocol import SimulatorConfig
    from nolo.training.jobs import TrainJob, train_runs
    from nolo.training.place import PlaceTrainConfig, train_place_model

    cfg = cfg or DemoConfig()
    out = Path(out)
    data = out / "dataset"
    t_start = time.time()

    def stage(name: str):
        log(f"[demo {time.time() - t_start:6.0f} s] {name}")

    stage(f"1/5 collecting {len(cfg.train_scenes)} training + {len(cfg.test_scenes)} test scenes at {cfg.resolution} px")
    collect(
        list(cfg.train_scenes + cfg.test_scenes),
        data,
        SimulatorConfig(resolution=cfg.resolution),
        CollectConfig(num_frames=cfg.num_frames, episodes_per_goal=cfg.episodes_per_goal),
        workers=cfg.workers,
    )
    for sc in Dataset(data).scenes():
        write_scene_pictures(sc, out / "pictures")

    stage("2/5 labelling pseudo actions from the pixels (DIS optical flow)")
    failed = label_dataset(data, "dis")["failed"]
    if failed:  # each was reported as it failed; the later stages need every scene's labels
        raise ValueError(f"{len(failed)} scenes could not be labelled: {', '.join(failed)}")
    scenes = Dataset(data).scenes()
    agree = [float((sc.labels("dis").actions == sc.actions).mean()) for sc in scenes]
    log(f"        label accuracy against the simulator's true actions: {100 * sum(agree) / len(agree):.1f} % (the labeler never reads them)")

    stage(f"3/5 training NOLO and NOLO-C side by side ({cfg.train_steps} updates of the cpu preset on pseudo labels), "
          "then NOLO-H's place model")
    runs = {name: out / "runs" / name for name in ("nolo", "nolo-c")}
    jobs = [TrainJob(name, data, runs[name], "cpu", f"train.steps={cfg.train_steps} train.labels=dis{extra}".split())
            for name, extra in (("nolo", ""), ("nolo-c", " model.use_context=false"))]
    for job, result in zip(jobs, train_runs(jobs, workers=max(1, cfg.workers), log=lambda m: log(f"        {m}")), strict=True):
        hist = result.get("history") or []
        if hist:
            first, last = hist[0], hist[-1]
            log(f"        {job.name}: action loss {first.get('action', float('nan')):.3f} -> {last.get('action', float('nan')):.3f} over {last['step']} updates")
    place = out / "runs" / "place.safetensors"
    if not place.is_file():  # written atomically: a file there is a finished model
        log(f"        NOLO-H's place model: {cfg.place_steps} updates on the training videos' pseudo-odometry")
        train_place_model([data], place, PlaceTrainConfig(steps=cfg.place_steps, free_steps=cfg.place_steps, labels="dis"),
                          log=lambda m: log(f"        {m}"), progress=False)

    stage(f"4/5 evaluating NOLO-H, NOLO, NOLO-C and a random policy on {len(cfg.test_scenes)} unseen scenes")
    methods = {
        "NOLO-H": {"kind": "hierarchical", "place_model": str(place), "feature_cache": str(data / ".nolo_cache" / "navigator")},
        "NOLO": {"kind": "nolo", "run_dir": str(runs["nolo"])},
        "NOLO-C": {"kind": "nolo", "run_dir": str(runs["nolo-c"])},
        "Random": {"kind": "random"},
    }
    report = evaluate(
        data,
        methods,
        out / "results",
        scene_ids=list(cfg.test_scenes),
        protocol="random",
        max_steps=cfg.max_steps,
        workers=cfg.workers,
        max_episodes=cfg.episodes_per_scene,
    )
    stage(f"5/5 report: {report['index']}")
    return {"dataset": str(data), "runs": {k: str(v) for k, v in runs.items()}, "place_model": str(place), **report,
            "seconds": time.time() - t_start}
