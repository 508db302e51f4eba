"""Several training runs side by side, one process each.

A `cpu`-preset run uses one thread, so on a machine with N cores N runs train in about the time
of one. Each run is an ordinary `train()` call in its own folder, so it resumes the same way
and a killed batch of jobs continues where each run stopped.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class TrainJob:
    """One training run: what `nolo train --preset PRESET --data DATASET --run RUN OVERRIDES` does."""

    name: str
    """A label for the log lines."""
    dataset_root: str | os.PathLike
    """The collected, labelled dataset."""
    run_dir: str | os.PathLike
    """The run's folder (resumed if it holds a run)."""
    preset: str = "cpu"
    """Config preset."""
    overrides: list[str] = field(default_factory=list)
    """key=value settings on top of the preset."""


def default_train_jobs() -> int:
    """One run per CPU core when training on the CPU; one at a time on a GPU."""
    import torch

    return 1 if torch.cuda.is_available() else max(1, os.cpu_count() or 1)


def _step(job: TrainJob) -> int:
    from nolo.fileio import read_json
    from nolo.training.checkpoint import checkpoint_dir

    ckpt = checkpoint_dir(job.run_dir)
    return 0 if ckpt is None else int(read_json(ckpt / "state.json").get("step", 0))


def finished(job: TrainJob) -> bool:
    """Whether the job's run folder already holds its last checkpoint, made with the same config
    (so training it again would do nothing)."""
    from nolo.training.checkpoint import check_config, checkpoint_dir
    from nolo.training.config import make_config

    if checkpoint_dir(job.run_dir) is None:
        return False
    cfg = make_config(job.preset, list(job.overrides))
    try:
        check_config(job.run_dir, cfg)
    except ValueError:
        return False  # train() will say what differs
    return _step(job) >= cfg.train.steps


def _run(job: TrainJob, threads: int) -> dict[str, Any]:
    import torch

    from nolo.training import train

    # a run whose config leaves the thread count to torch gets its share of the cores
    torch.set_num_threads(threads)
    return train(job.preset, job.dataset_root, job.run_dir, overrides=[*job.overrides, "train.progress=false"])


def train_runs(jobs: Sequence[TrainJob], workers: int = 1, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Train every job, ``workers`` at a time; returns each run's `train()` result, in order.

    With one worker the runs train one after another in this process, with progress bars. With
    more, each runs in a spawned process without a bar (its losses still go to the run's
    metrics.jsonl and TensorBoard); a failing run stops the others and raises its error.
    """
    if workers < 1:
        raise ValueError(f"training workers must be >= 1, got {workers}")
    left = [i for i, job in enumerate(jobs) if not finished(job)]
    if len(left) < len(jobs):
        log(f"{len(jobs) - len(left)} of {len(jobs)} runs already trained")
    # a finished run returns what train() would: its step and no new history
    results: list[dict[str, Any] | None] = [
        None if i in left else {"run_dir": str(job.run_dir), "step": _step(job), "history": []} for i, job in enumerate(jobs)
    ]
    if workers == 1 or len(left) <= 1:
        from nolo.training import train

        for i in left:
            log(f"train {jobs[i].name} -> {jobs[i].run_dir}")
            results[i] = train(jobs[i].preset, jobs[i].dataset_root, jobs[i].run_dir, overrides=list(jobs[i].overrides))
        return results  # type: ignore[return-value]

    workers = min(workers, len(left))
    threads = max(1, (os.cpu_count() or 1) // workers)
    t0 = time.time()
    ctx = multiprocessing.get_context("spawn")  # no forked torch / OpenGL state in the children
    log(f"training {len(left)} runs, {workers} at a time (losses: <run>/metrics.jsonl)")
    pool = ctx.Pool(workers)
    try:
        pending = {i: pool.apply_async(_run, (jobs[i], threads)) for i in left}
        while pending:
            for i in [i for i, res in pending.items() if res.ready()]:
                results[i] = pending.pop(i).get()  # re-raises a run's error here
                log(f"trained {jobs[i].name} to step {results[i]['step']} ({time.time() - t0:.0f} s) -> {Path(jobs[i].run_dir)}")
            time.sleep(0.5)
        pool.close()
    finally:
        pool.terminate()  # after an error: stop the other runs (each keeps its last checkpoint)
        pool.join()
    return results  # type: ignore[return-value]
