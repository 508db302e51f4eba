"""The `nolo` command line: a thin layer over the Python API."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Video navigation from one walk-through video (NOLO).")


def _fail(message: str) -> None:
    """A bad input or fault: one line, exit code 2 (the rule: nolo/validation.py)."""
    typer.secho(f"error: {message}", fg="red", err=True)
    raise typer.Exit(2)


MAX_SEED = 2**32 - 1
MAX_WORKERS = 256


def _checked(*checks) -> None:
    """Run the argument checks of a command before it starts; the first failure is its one line."""
    from nolo.validation import InputError

    try:
        for check in checks:
            check()
    except InputError as exc:
        _fail(str(exc))


def _int(option: str, value, lo=None, hi=None):
    from nolo.validation import check_int

    return lambda: check_int(option, value, lo, hi)


def _out_dir(path, option: str = "--out"):
    from nolo.validation import check_output_dir

    return lambda: check_output_dir(path, option)


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _scene_ids(family: str, split: str, scenes: list[str] | None, limit: int | None) -> list[str]:
    from nolo.simulator.scenes import parse_scene_id, scene_id, split_scenes

    if scenes:
        for s in scenes:
            parse_scene_id(s)
        ids = list(scenes)
    else:
        ids = [scene_id(family, topo, lay) for topo, lay in split_scenes(family, split)]
    return ids[:limit] if limit is not None else ids


@app.command()
def collect(
    out: Path = typer.Option(..., "--out", "-o", help="Dataset folder to write scenes into."),
    family: str = typer.Option("apartments", help="Scene family: apartments or buildings."),
    split: str = typer.Option("train", help="apartments: train, unseen_layout, unseen_room; buildings: train, test; or all."),
    scenes: list[str] | None = typer.Option(None, "--scene", help="Collect these scene ids instead (repeatable)."),
    limit: int | None = typer.Option(None, help="Only the first N scenes of the split."),
    resolution: int = typer.Option(224, help="Frame size in pixels (64-224, even)."),
    frames: int = typer.Option(900, help="Frames per context video."),
    rollouts: int = typer.Option(5, help="Collector rollouts per scene (best one kept)."),
    episodes: int = typer.Option(10, help="Evaluation episodes per goal object and protocol."),
    workers: int = typer.Option(0, help="Parallel worker processes (0: one per CPU core)."),
    seed: int = typer.Option(0, help="Base seed."),
) -> None:
    """Collect context videos, goal images and evaluation episodes (resumable)."""
    _checked(_int("--limit", limit, 1), _int("--resolution", resolution, 64, 224), _int("--frames", frames, 10, 100_000),
             _int("--rollouts", rollouts, 1, 100), _int("--episodes", episodes, 1, 1000),
             _int("--workers", workers, 0, MAX_WORKERS), _int("--seed", seed, 0, MAX_SEED), _out_dir(out))
    from nolo.data.collect import CollectConfig
    from nolo.data.collect import collect as run_collect
    from nolo.data.dataset import DatasetError
    from nolo.simulator.protocol import SimulatorConfig

    try:
        ids = _scene_ids(family, split, scenes, limit)
        sim_cfg = SimulatorConfig(resolution=resolution)
        cfg = CollectConfig(num_frames=frames, rollouts=rollouts, episodes_per_goal=episodes, seed=seed)
        t0 = time.time()
        stats = run_collect(ids, out, sim_cfg, cfg, workers=workers or _cpu_count())
    except (ValueError, DatasetError) as exc:
        _fail(str(exc))
    done = [s for s in stats if not s.skipped]
    typer.echo(
        f"{len(done)} scenes collected, {len(stats) - len(done)} already complete, into {out} "
        f"in {time.time() - t0:.0f} s ({sum(s.frames for s in done)} frames)"
    )


@app.command()
def label(
    path: Path = typer.Argument(..., help="A dataset folder, one scene folder, any video file, a rosbag2 (folder, .mcap or .db3) or a LeRobotDataset v3 folder."),
    backend: str = typer.Option("dis", help="dis, farneback, raft_small, raft_large, orb, sift or matching (= orb)."),
    overwrite: bool = typer.Option(False, help="Relabel scenes that already have valid labels."),
    name: str | None = typer.Option(None, help="Label set name (default: the backend's); scenes get labels/<name>.json."),
    weights: Path | None = typer.Option(None, help="Local weights file for a learned flow backend (raft_small, raft_large)."),
    width: int | None = typer.Option(None, help="Working width in pixels for the decision rule, 16-1024 and at most the video's (default: the backend's)."),
    family: str | None = typer.Option(None, help="In a dataset folder: only the scenes of this family (apartments, buildings)."),
    split: str | None = typer.Option(None, help="In a dataset folder: only the scenes of this split (train, unseen_room, ...)."),
    accept_uncalibrated: bool = typer.Option(False, help="Write the labels of a video whose self-calibration found no turn (all MoveForward)."),
    topic: str | None = typer.Option(None, help="A rosbag2's image topic (default: its only one)."),
    camera: str | None = typer.Option(None, help="A LeRobotDataset's camera, e.g. observation.images.front (default: its only one)."),
    episode: int | None = typer.Option(None, help="A LeRobotDataset's episode (default: 0)."),
) -> None:
    """Label pseudo actions between adjacent frames from the pixels alone (resumable).

    A video file's labels go beside it: VIDEO.labels.json (dis), VIDEO.NAME.labels.json (any other
    label set). In a dataset folder a scene that cannot be labelled is reported and the others go
    on; the command then exits with code 1.
    """
    from nolo.validation import check_input_file, check_name

    _checked(_int("--width", width, 16, 1024), lambda: check_name("--name", name),
             lambda: weights is None or check_input_file(weights, "weights file"))
    from nolo.data.dataset import DatasetError
    from nolo.labeling.api import LabelingError, label_path

    options = {}
    if name is not None:
        options["name"] = name
    if width is not None:
        options["width"] = width
    if weights:
        options["backend_options"] = {"weights": str(weights)}
    recording = {k: v for k, v in (("topic", topic), ("camera", camera), ("episode", episode)) if v is not None}
    if recording:
        options["recording"] = recording
    try:
        summary = label_path(path, backend, overwrite=overwrite, family=family, split=split,
                             require_calibration=not accept_uncalibrated, **options)
    except (LabelingError, DatasetError, ValueError) as exc:
        _fail(str(exc))
    kind = summary.pop("kind")
    failed = summary.pop("failed", {})
    if kind == "video" and summary.pop("skipped", False):
        typer.echo(f"kept the labels of {path} in {summary['labels_path']} (--overwrite labels it again)")
        return
    details = ", ".join(f"{k}={v}" for k, v in summary.items() if k not in ("scenes",))
    typer.echo(f"labelled {kind} {path}: {details}")
    if failed:
        typer.secho(f"error: {len(failed)} of {summary['scenes']} scenes not labelled: {', '.join(failed)}", fg="red", err=True)
        raise typer.Exit(1)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": False})
def train(
    ctx: typer.Context,
    data: Path = typer.Option(..., "--data", "-d", help="Dataset folder (collected and labelled)."),
    run: Path = typer.Option(..., "--run", "-r", help="Run folder: checkpoints, config, logs (resumed if it exists)."),
    preset: str = typer.Option("cpu", help="Config preset: cpu or paper; 'resume' reuses the run's config."),
) -> None:
    """Train VN-Bert offline. Extra arguments override config fields: model.hidden=128 train.steps=500."""
    from nolo.data.dataset import DatasetError
    from nolo.training import train as run_train
    from nolo.validation import check_training

    try:
        check_training(preset, data, run, list(ctx.args) or None)
        result = run_train(preset, data, run, overrides=list(ctx.args) or None)
    except (ValueError, DatasetError) as exc:
        _fail(str(exc))
    typer.echo(f"trained to step {result['step']}; run folder {result['run_dir']}")


@app.command()
def info(dataset: Path = typer.Argument(..., help="Dataset folder.")) -> None:
    """Summarise a dataset folder: scenes per family and split, frames, goals, episodes."""
    from collections import Counter

    from nolo.data.dataset import Dataset, DatasetError

    try:
        ds = Dataset(dataset)
        counts: Counter = Counter()
        frames: Counter = Counter()
        goals: Counter = Counter()
        eps: Counter = Counter()
        for sc in ds.scenes():
            key = (sc.family, sc.split)
            counts[key] += 1
            frames[key] += sc.num_frames
            goals[key] += len(sc.goals)
            eps[key] += sum(len(sc.episodes(p)) for p in ("random", "trajectory"))
        if not counts:
            raise DatasetError(f"no scene folders (with a meta.json) in {dataset}")
    except (DatasetError, ValueError, KeyError) as exc:
        _fail(str(exc))
    typer.echo("family      split          scenes    frames  goal images  episodes")
    for (fam, sp), n in sorted(counts.items()):
        typer.echo(f"{fam:<11} {sp:<14} {n:>6}  {frames[(fam, sp)]:>8}  {goals[(fam, sp)]:>11}  {eps[(fam, sp)]:>8}")


@app.command("map")
def map_(
    scene: Path = typer.Argument(..., help="A collected scene folder."),
    out: Path = typer.Option(None, "--out", "-o", help="Folder for the PNGs (default: the scene folder)."),
) -> None:
    """Write a scene's top-down map with its context trajectory, and contact sheets of frames and goals."""
    from nolo.data.dataset import DatasetError, SceneRecord
    from nolo.data.pictures import write_scene_pictures

    try:
        record = SceneRecord(scene)
    except DatasetError as exc:
        _fail(str(exc))
    _checked(_out_dir(out or scene))
    try:
        for p in write_scene_pictures(record, out or scene):
            typer.echo(str(p))
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))


@app.command()
def demo(
    out: Path = typer.Option(Path("demo"), "--out", "-o", help="Folder for the demo's dataset, runs, results and report."),
    train_steps: int = typer.Option(200, help="Updates per training run (cpu preset)."),
    workers: int = typer.Option(0, help="Parallel worker processes (0: one per CPU core)."),
) -> None:
    """The main job, end to end on a small subset: collect, label, train NOLO, NOLO-C and NOLO-H's place model, evaluate, report."""
    _checked(_int("--train-steps", train_steps, 1, 10_000_000), _int("--workers", workers, 0, MAX_WORKERS), _out_dir(out))
    from nolo.data.dataset import DatasetError
    from nolo.demo import DemoConfig, run_demo

    try:
        result = run_demo(out, DemoConfig(train_steps=train_steps, workers=workers or _cpu_count()), log=typer.echo)
    except (ValueError, DatasetError) as exc:
        _fail(str(exc))
    typer.echo(f"done in {result['seconds'] / 60:.1f} min; open {result['index']}")


@app.command("eval")
def eval_(
    dataset: Path = typer.Argument(..., help="Dataset folder with evaluation episodes."),
    out: Path = typer.Option(..., "--out", "-o", help="Results folder (resumed if it exists)."),
    method: list[str] = typer.Option(..., "--method", "-m", help="NAME=KIND[:key=value,...], e.g. nolo=nolo:run_dir=runs/s0 (repeat a name for more seeds), or a .json file."),
    split: list[str] | None = typer.Option(None, help="Splits to evaluate (default: the test splits)."),
    scene: list[str] | None = typer.Option(None, help="Scene ids instead of splits (repeatable)."),
    protocol: str = typer.Option("both", help="Start protocol: random, trajectory or both."),
    success: str = typer.Option("visible", help="visible (the paper: ends when the goal is visible within 1 m) or stop (Habitat: needs STOP)."),
    max_steps: int = typer.Option(500, help="Step budget per episode, the same for every method."),
    max_episodes: int | None = typer.Option(None, help="Only N episodes per scene and protocol, spread evenly over its list."),
    held_out: bool = typer.Option(False, "--held-out", help="With --max-episodes N: N other episodes per scene and protocol, none of those run without it (a validation set for choosing options)."),
    workers: int = typer.Option(0, help="Parallel worker processes (0: one per CPU core)."),
    batch: int = typer.Option(8, help="Episodes of a scene each worker steps together, networks batched (NOLO-H; same results as 1)."),
) -> None:
    """Evaluate methods on a dataset's episodes: SR, SPL, TL, NE tables, charts, maps, index.html.

    A name given twice must name seeds of one method (the same kind and settings, another
    run_dir, place_model or seed); a results folder that holds another spec under a name is refused."""
    _checked(_int("--max-steps", max_steps, 1, 100_000), _int("--max-episodes", max_episodes, 1),
             _int("--workers", workers, 0, MAX_WORKERS), _int("--batch", batch, 1, 64), _out_dir(out))
    if held_out and max_episodes is None:
        _fail("--held-out needs --max-episodes N: with every episode evaluated none is held out")
    from nolo.data.dataset import DatasetError
    from nolo.evaluation import evaluate, parse_methods
    from nolo.evaluation.scheduling import WorkersDiedError

    try:
        result = evaluate(
            dataset,
            parse_methods(method),
            out,
            splits=split or None,
            scene_ids=scene or None,
            protocol=protocol,
            success=success,
            max_steps=max_steps,
            max_episodes=max_episodes,
            workers=workers or _cpu_count(),
            batch=batch,
            held_out=held_out,
        )
    except (ValueError, DatasetError) as exc:
        _fail(str(exc))
    except WorkersDiedError as exc:
        _fail(str(exc))
    typer.echo(f"{result['episodes']} episodes; report {result['index']}")


@app.command()
def benchmark(
    dataset: Path = typer.Argument(..., help="Collected dataset (all families' train and test splits)."),
    out: Path = typer.Option(Path("benchmark"), "--out", "-o", help="Folder for the runs, results and benchmark.md (resumed if it exists)."),
    family: list[str] | None = typer.Option(None, help="Training families (default: apartments and buildings)."),
    method: list[str] | None = typer.Option(None, "--method", "-m", help="Methods to train and evaluate (default: NOLO, NOLO-C (NOLO's runs without the video), NOLO-C (retrained), NOLO-T, NOLO(M), BC, oracle)."),
    baseline: list[str] | None = typer.Option(None, help="Baselines (default: Random, Topological)."),
    seeds: int = typer.Option(3, help="Training seeds per method (0..N-1)."),
    ablation_seeds: int | None = typer.Option(None, help="Seeds of the learned methods other than NOLO (default: --seeds)."),
    train_overrides: str = typer.Option("", help='Extra training settings for every run, e.g. "train.steps=3000".'),
    policy_args: str = typer.Option("", help='Extra settings of every learned policy at evaluation, e.g. "stop_threshold=1.0".'),
    split: list[str] | None = typer.Option(None, help='Only these test splits, e.g. "apartments/unseen_room" (repeatable).'),
    protocol: str = typer.Option("both", help="Start protocol: random, trajectory or both."),
    max_episodes: int | None = typer.Option(None, help="Only N episodes per scene and protocol."),
    cross_domain: bool = typer.Option(True, help="Also test NOLO across families."),
    workers: int = typer.Option(0, help="Evaluation worker processes (0: one per CPU core)."),
    train_jobs: int = typer.Option(0, help="Training runs side by side, one process each (0: one per CPU core; one on a GPU)."),
) -> None:
    """The full protocol: train every method with several seeds, evaluate them all, gather the tables."""
    _checked(_int("--seeds", seeds, 1, 1000), _int("--ablation-seeds", ablation_seeds, 1, 1000),
             _int("--max-episodes", max_episodes, 1), _int("--workers", workers, 0, MAX_WORKERS),
             _int("--train-jobs", train_jobs, 0, MAX_WORKERS), _out_dir(out))
    from nolo.benchmark import BASELINES, METHODS, BenchmarkConfig, run_benchmark
    from nolo.data.dataset import DatasetError
    from nolo.evaluation.scheduling import WorkersDiedError

    cfg = BenchmarkConfig(
        families=tuple(family or ("apartments", "buildings")),
        methods=tuple(method or METHODS),
        baselines=tuple(BASELINES if baseline is None else baseline),
        seeds=tuple(range(seeds)),
        ablation_seeds=None if ablation_seeds is None else tuple(range(ablation_seeds)),
        train_overrides=train_overrides,
        policy_args=policy_args,
        splits=tuple(split) if split else None,
        protocol=protocol,
        max_episodes=max_episodes,
        cross_domain=cross_domain,
        workers=workers or _cpu_count(),
        train_jobs=train_jobs,
    )
    try:
        result = run_benchmark(dataset, out, cfg, log=typer.echo)
    except (ValueError, DatasetError, WorkersDiedError) as exc:
        _fail(str(exc))
    typer.echo(f"tables: {result['markdown']}")


@app.command()
def serve(
    target: str = typer.Argument(..., help="A run folder or .nolo bundle, or a method spec KIND[:key=value,...] (random, topological, import:factory=...)."),
    host: str = typer.Option("127.0.0.1", help="Address to listen on; anything but loopback needs a token."),
    port: int = typer.Option(8765, help="TCP port (0: any free port)."),
    token: str | None = typer.Option(None, envvar="NOLO_TOKEN", help="Bearer token clients must send (env NOLO_TOKEN)."),
    max_message_mb: float = typer.Option(64.0, help="Largest message answered, in MiB (twice that closes the connection)."),
    workers: int = typer.Option(2, help="Threads running decoding and the policy."),
    max_sessions: int = typer.Option(64, help="Sessions held at once."),
    session_ttl: float = typer.Option(600.0, help="Seconds an idle session is kept."),
    device: str | None = typer.Option(None, help="torch device of a NOLO policy (cpu, cuda)."),
) -> None:
    """Serve a navigator over a websocket (msgpack messages; docs/serving.md)."""
    from nolo.serving.server import serve as run_server

    kwargs = {"device": device} if device else {}

    def ready(bound: int) -> None:
        typer.echo(f"serving {target} on ws://{host}:{bound} (GET /healthz){' with a token' if token else ''}")

    try:
        run_server(target, host=host, port=port, token=token, max_message_bytes=int(max_message_mb * 2**20),
                   workers=workers, max_sessions=max_sessions, session_ttl=session_ttl, ready=ready, **kwargs)
    except (ValueError, OSError) as exc:
        _fail(str(exc))


@app.command("train-place")
def train_place(
    data: list[Path] = typer.Option(..., "--data", "-d", help="Dataset folder(s), collected and labelled (repeatable)."),
    out: Path = typer.Option(..., "--out", "-o", help="Place model file to write (.safetensors)."),
    steps: int = typer.Option(3000, help="Optimiser updates (>= 1)."),
    batch_size: int = typer.Option(256, help="Frame pairs per update (>= 8)."),
    seed: int = typer.Option(0, help="Seed of the initialisation and the pair draws."),
    labels: str = typer.Option("dis", help="Label set that gives the pseudo-odometry."),
    split: str = typer.Option("train", help="Scenes of this split of every dataset."),
    image_size: int = typer.Option(128, help="Side (px) frames are resized to before the frozen encoder (32..512)."),
    pixel_steps: int = typer.Option(0, help="Updates of the pixel descriptor, a small CNN on the frames (0: none; 800: ~10 min more), for view_match=pixels."),
    pixel_size: int = typer.Option(64, help="Side (px) of the frames the pixel descriptor reads (32..256, a multiple of 16)."),
    free_steps: int = typer.Option(1500, help="Updates of the free-space head, learned from the videos' refused moves (0: none), for free_space=true."),
) -> None:
    """Train the place model of the hierarchical navigator (NOLO-H) on context videos and pseudo labels."""
    import dataclasses

    from nolo.data.dataset import DatasetError
    from nolo.model.place_model import PlaceModelConfig
    from nolo.training.place import PlaceTrainConfig, train_place_model
    from nolo.validation import check_int, check_name, check_output_file

    try:
        check_int("--steps", steps, 1)
        check_int("--batch-size", batch_size, 8)
        check_name("--labels", labels)
        check_int("--image-size", image_size, 32, 512)
        check_int("--pixel-steps", pixel_steps, 0)
        check_int("--free-steps", free_steps, 0)
        check_int("--pixel-size", pixel_size, 32, 256)
        if pixel_size % 16:
            raise ValueError(f"--pixel-size must be a multiple of 16, got {pixel_size}")
        check_output_file(out, "--out")
        model = dataclasses.replace(PlaceModelConfig(), image_size=image_size, pixel_size=pixel_size)
        cfg = PlaceTrainConfig(model=model, steps=steps, batch_size=batch_size, seed=seed, labels=labels, split=split,
                               pixel_steps=pixel_steps, free_steps=free_steps)
        train_place_model([str(d) for d in data], out, cfg)
    except (ValueError, DatasetError) as exc:
        _fail(str(exc))


@app.command("train-object")
def train_object(
    data: list[Path] = typer.Option(..., "--data", "-d", help="Dataset folder(s) collected by `nolo collect` (repeatable): their object annotations are the labels."),
    out: Path = typer.Option(..., "--out", "-o", help="Goal-object head file to write (.safetensors)."),
    steps: int = typer.Option(1500, help="Optimiser updates (>= 1)."),
    seed: int = typer.Option(0, help="Seed of the initialisation and the draws."),
    split: str = typer.Option("train", help="Scenes of this split of every dataset."),
    image_size: int = typer.Option(128, help="Side (px) frames are resized to before the frozen encoder: the place model's (32..512)."),
    near_views: int = typer.Option(40, help="Views rendered near each goal object of a scene, facing it (0 with --random-views 0: the video frames alone)."),
    random_views: int = typer.Option(240, help="Views rendered anywhere in each scene."),
    rendered_share: float = typer.Option(0.5, help="Share of each goal's views in a batch that are rendered ones (0..1)."),
) -> None:
    """Train the goal-object head behind NOLO-H's STOP (`stop_object`) on annotated scenes."""
    from nolo.data.dataset import DatasetError
    from nolo.training.goal_object import train_goal_object_head
    from nolo.validation import check_int, check_output_file

    try:
        check_int("--steps", steps, 1)
        check_int("--image-size", image_size, 32, 512)
        check_int("--near-views", near_views, 0)
        check_int("--random-views", random_views, 0)
        if not 0.0 <= rendered_share <= 1.0:
            raise ValueError(f"--rendered-share must be in [0, 1], got {rendered_share}")
        for d in data:
            if not d.is_dir():
                raise ValueError(f"dataset folder not found: {d}")
        check_output_file(out, "--out")
        train_goal_object_head([str(d) for d in data], out, steps=steps, seed=seed, split=split, image_size=image_size,
                               near_views=near_views, random_views=random_views, rendered_share=rendered_share)
    except (ValueError, DatasetError) as exc:
        _fail(str(exc))


@app.command("export")
def export(
    run: Path = typer.Argument(..., help="A training run folder."),
    out: Path = typer.Argument(..., help="The bundle to write: NAME.nolo (zip) or NAME.safetensors (one tensor file)."),
    label_backend: str | None = typer.Option(None, help="Pseudo-labeler for new context videos (default: the run's label set if it is a backend, else dis)."),
) -> None:
    """Bundle a trained run into one file (weights, config, encoders, labeler); never a pickle."""
    from nolo.training.bundle import describe, export_bundle

    try:
        export_bundle(run, out, label_backend=label_backend)
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"wrote {out}: {describe(out)}")


@app.command("export-dataset")
def export_dataset(
    data: Path = typer.Argument(..., help="A labelled nolo dataset folder."),
    out: Path = typer.Argument(..., help="The LeRobotDataset v3 folder to write."),
    labels: str = typer.Option("dis", help="The label set whose pseudo actions go in (or ground_truth)."),
    family: str | None = typer.Option(None, help="Only the scenes of this family."),
    split: str | None = typer.Option(None, help="Only the scenes of this split."),
    camera: str = typer.Option("observation.images.front", help="The camera feature name."),
    overwrite: bool = typer.Option(False, help="Replace OUT if it exists."),
) -> None:
    """Write the context videos and their pseudo actions as a LeRobotDataset v3 (parquet + MP4)."""
    from nolo.data.dataset import DatasetError
    from nolo.data.lerobot import export_lerobot

    try:
        result = export_lerobot(data, out, labels=labels, family=family, split=split, camera=camera, overwrite=overwrite)
    except (ValueError, DatasetError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"wrote {result['episodes']} episodes, {result['frames']} frames to {result['out']} (LeRobotDataset v3)")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
