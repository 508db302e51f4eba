"""Measure what serving adds: `act` over a loopback websocket against the in-process NoloPolicy,
and throughput with several sessions at once on one core.

    python -m nolo.serving.latency RUN_OR_BUNDLE [--size 224] [--steps 200] [--sessions 8] [--runtime onnx|torch]

The server runs in its own process pinned to one CPU core (one torch thread, one policy
thread); clients send JPEG frames (quality 90) of a smooth synthetic scene of ``size`` pixels.
Prints one JSON object: median / p90 milliseconds per act in-process and remote, the added
median, and acts per second with ``sessions`` clients at once. ``--runtime``: what encodes the
observation (NoloPolicy's ``runtime``), in-process and in the server alike.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import threading
import time

import numpy as np


def _frames(n: int, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    out = []
    for t in range(n):
        r = (np.sin(xx / 17 + t / 5) + 1) * 127
        g = (np.cos(yy / 13 - t / 7) + 1) * 127
        b = ((xx + yy + 2 * t) % 128) * 2
        out.append(np.stack([r, g, b], -1).astype(np.uint8))
    return np.stack(out)


def _serve(target: str, port_queue, core: int | None, runtime: str = "onnx") -> None:
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    import asyncio

    import torch

    torch.set_num_threads(1)
    from nolo.serving.server import PolicyServer, policy_factory

    factory, name = policy_factory(target, runtime=runtime)
    server = PolicyServer(factory, name=name, workers=1, max_sessions=256)
    asyncio.run(server.serve("127.0.0.1", 0, ready=port_queue.put))


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def measure(target: str, size: int = 224, steps: int = 200, sessions: int = 8, core: int | None = 0,
            runtime: str = "onnx") -> dict:
    import torch

    from nolo.client import PolicyClient
    from nolo.serving.policy import NoloPolicy
    from nolo.serving.wire import encode_image

    torch.set_num_threads(1)
    frames = _frames(max(steps, 60), size)
    context, goal = frames[:60], frames[-1]
    jpegs = [encode_image(f, "jpeg", 90) for f in frames]

    local = NoloPolicy(target, runtime=runtime)
    local.reset(context, goal, context_actions=np.zeros(len(context) - 1, np.int64))
    from nolo.serving.wire import decode_image

    local_ms = []
    for j in jpegs[:steps]:
        t = time.perf_counter()
        local.act(decode_image(j))  # the same JPEG decode a robot-side caller would do
        local_ms.append((time.perf_counter() - t) * 1e3)

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_serve, args=(target, q, core, runtime), daemon=True)
    proc.start()
    try:
        port = q.get(timeout=300)
        url = f"ws://127.0.0.1:{port}"
        client = PolicyClient(url, image_format="jpeg")
        client.reset(context, goal, context_actions=np.zeros(len(context) - 1, np.int64))
        remote_ms, server_ms = [], []
        for j in jpegs[:steps]:
            t = time.perf_counter()
            client.act(j)  # JPEG bytes sent as they are
            remote_ms.append((time.perf_counter() - t) * 1e3)
            server_ms.append(client.last_reply["timing"]["decode_ms"] + client.last_reply["timing"]["policy_ms"])
        client.close()

        clients = [PolicyClient(url, image_format="jpeg") for _ in range(sessions)]
        for c in clients:
            c.reset(context, goal, context_actions=np.zeros(len(context) - 1, np.int64))
        per = max(1, steps // 2)

        def drive(c):
            for j in jpegs[:per]:
                c.act(j)

        threads = [threading.Thread(target=drive, args=(c,)) for c in clients]
        t0 = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        wall = time.perf_counter() - t0
        for c in clients:
            c.close()
    finally:
        proc.terminate()
        proc.join(10)
    med_local, med_remote = statistics.median(local_ms), statistics.median(remote_ms)
    return {"size": size, "steps": steps, "runtime": runtime, "in_process_ms": {"median": round(med_local, 3), "p90": round(_pct(local_ms, 0.9), 3)},
            "remote_ms": {"median": round(med_remote, 3), "p90": round(_pct(remote_ms, 0.9), 3)},
            "server_side_ms_median": round(statistics.median(server_ms), 3),
            "added_ms_median": round(med_remote - med_local, 3),
            "concurrent": {"sessions": sessions, "acts": sessions * per, "wall_s": round(wall, 3),
                           "acts_per_s": round(sessions * per / wall, 1), "server_cores": 1 if core is not None else None}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("target", help="run folder or bundle")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--core", type=int, default=0, help="CPU core the server is pinned to (-1: not pinned)")
    ap.add_argument("--runtime", choices=("onnx", "torch"), default="onnx", help="what encodes the observation")
    a = ap.parse_args()
    print(json.dumps(measure(a.target, a.size, a.steps, a.sessions, None if a.core < 0 else a.core, a.runtime), indent=1))


if __name__ == "__main__":
    main()
