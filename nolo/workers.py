"""Worker processes for collection and evaluation: one pool, spawned, that dies with its parent.

    run_in_workers(fn, jobs, workers=2, initializer=init, initargs=(...,), on_result=..., on_progress=bar.update)

Each worker is a fresh interpreter (the spawn context: OpenGL contexts and torch threads do
not survive a fork), runs `initializer(*initargs)` once, then `fn(*job)` for the jobs it is
given. On Linux a worker is sent SIGTERM when the parent dies (PR_SET_PDEATHSIG) instead of
running on. Inside a job, `report_progress(n)` counts finished work towards the parent's
`on_progress` while the job is still running; the first job that raises stops the run there
with its error.
"""

from __future__ import annotations

import queue as queue_mod
import sys
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

_progress_queue = None


def die_with_parent() -> None:
    """Linux: this process is sent SIGTERM when its parent dies (a no-op elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except OSError:
        pass


def report_progress(n: int = 1) -> None:
    """In a worker of `run_in_workers`: count `n` more units of work done (elsewhere: nothing)."""
    if _progress_queue is not None:
        _progress_queue.put(n)


def _start_worker(progress, initializer, initargs) -> None:
    global _progress_queue
    die_with_parent()
    _progress_queue = progress
    if initializer is not None:
        initializer(*initargs)


def _drain(progress, on_progress, timeout: float) -> bool:
    """Pass queued counts to on_progress; False once the queue stayed empty for `timeout` seconds."""
    try:
        n = progress.get(timeout=timeout)
    except queue_mod.Empty:
        return False
    if on_progress is not None:
        on_progress(n)
    return True


def run_in_workers(
    fn: Callable[..., Any],
    jobs: Iterable[Sequence[Any]],
    workers: int,
    initializer: Callable[..., None] | None = None,
    initargs: Sequence[Any] = (),
    on_result: Callable[[Any], None] | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> None:
    """Run `fn(*job)` for every job in up to `workers` spawned processes.

    `on_result` is called in this process with each job's return value as it finishes (in
    the order they finish); `on_progress` with the counts the jobs report (`report_progress`).
    `fn`, `initializer` and their arguments must pickle (module-level functions, plain data).
    """
    import multiprocessing as mp

    jobs = [tuple(j) for j in jobs]
    if not jobs:
        return
    ctx = mp.get_context("spawn")
    progress = ctx.Queue()
    with ProcessPoolExecutor(max_workers=max(1, min(workers, len(jobs))), mp_context=ctx, initializer=_start_worker,
                             initargs=(progress, initializer, tuple(initargs))) as pool:
        pending = {pool.submit(fn, *job) for job in jobs}
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            while _drain(progress, on_progress, 0.0):
                pass
            for fut in done:
                result = fut.result()  # a worker's error stops the run here
                if on_result is not None:
                    on_result(result)
        while _drain(progress, on_progress, 0.1):  # the last counts may still be on their way
            pass
