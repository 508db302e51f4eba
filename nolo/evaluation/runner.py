"""Run policies on a dataset's evaluation episodes in the simulator; stream results to JSONL.

Every method sees the same episodes (both start protocols) with the same step budget (500,
the paper's). Two success conventions, recorded with every result:

* "visible" (the paper): the episode ends as soon as the goal object is visible within 1 m
  (`sim.is_success`); a STOP from the policy ends it too, successful only at such a pose.
* "stop" (Habitat): the episode ends only at STOP (or the budget) and succeeds only when the
  agent stopped where the goal is visible within 1 m.

Work is split into tasks, one per (method, seed, scene); worker processes (spawn context,
one simulator each, policies and context encodings cached per worker) run them; each finished episode is appended to the results file as one whole line (a single
O_APPEND write), so a killed run loses at most the episodes in progress, and a rerun skips
every (method, seed, protocol, success mode, episode) already in the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nolo.actions import Action
from nolo.data.dataset import Dataset, Episode, SceneRecord
from nolo.evaluation.metrics import episode_metrics
from nolo.evaluation.policies import labels_for, make_policy

SUCCESS_MODES = ("visible", "stop")
PROTOCOLS = ("random", "trajectory")
MAX_STEPS = 500


@dataclass(frozen=True)
class RunConfig:
    max_steps: int = MAX_STEPS
    success: str = "visible"
    """"visible" (the paper: ends when the goal is visible within 1 m) or "stop" (needs STOP)."""
    record_path: bool = True
    """Keep each episode's poses in its result (for maps); about 10 kB per 500-step episode."""

    def __post_init__(self) -> None:
        if self.success not in SUCCESS_MODES:
            raise ValueError(f"unknown success mode {self.success!r}; choose from {', '.join(SUCCESS_MODES)}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")


def episode_seed(episode_id: str, seed: int) -> int:
    """A per-episode seed independent of the worker and the order episodes run in."""
    return int.from_bytes(hashlib.blake2b(f"{episode_id}/{seed}".encode(), digest_size=8).digest(), "little") >> 1


def reset_policy(policy, frames, goal, actions, seed: int) -> None:
    """Call policy.reset with what it accepts: the minimal protocol is reset(context, goal);
    context_actions and seed are passed to policies whose reset takes them."""
    import inspect

    params = inspect.signature(policy.reset).parameters
    takes_any = any(p.kind == p.VAR_KEYWORD for p in params.values())
    kwargs = {}
    if "context_actions" in params or takes_any:
        kwargs["context_actions"] = actions
    if "seed" in params or takes_any:
        kwargs["seed"] = seed
    policy.reset(frames, goal, **kwargs)


def run_episode(sim, policy, scene: SceneRecord, episode: Episode, context_frames: np.ndarray,
                context_actions: np.ndarray | None, cfg: RunConfig, seed: int = 0) -> dict[str, Any]:
    """One episode in a simulator whose scene is loaded; returns its result record."""
    from nolo.simulator.protocol import Pose

    goal = _read_png(episode.goal_image)
    t0 = time.perf_counter()
    reset_policy(policy, context_frames, goal, context_actions, episode_seed(episode.episode_id, seed))
    obs = sim.reset(Pose(*episode.start))
    poses = [tuple(obs.pose)]
    path = 0.0
    steps = collisions = 0
    stopped = success = False
    if cfg.success == "visible" and sim.is_success(obs, episode.object_id):
        success = True  # episodes start > 2 m away, so this only happens with odd data
    while not success and steps < cfg.max_steps:
        action = int(policy.act(obs.frame))
        if action not in (0, 1, 2, 3):
            raise ValueError(f"policy {type(policy).__name__} returned {action!r}, not a primitive action code 0-3")
        steps += 1
        if action == Action.STOP:
            stopped = True
            success = sim.is_success(obs, episode.object_id)
            break
        before = obs.pose
        obs = sim.step(action)
        collisions += int(obs.collision)
        path += math.hypot(obs.pose.x - before.x, obs.pose.z - before.z)
        poses.append(tuple(obs.pose))
        if cfg.success == "visible" and sim.is_success(obs, episode.object_id):
            success = True
    final = sim.nav.geodesic_distance(obs.pose.x, obs.pose.z, episode.object_id)
    # off the navigation grid (never seen in practice): count no progress rather than infinity
    final = final if math.isfinite(final) else episode.geodesic_distance
    m = episode_metrics(success, episode.geodesic_distance, path, steps, final)
    rec = {
        "episode_id": episode.episode_id,
        "scene_id": scene.scene_id,
        "family": scene.family,
        "split": scene.split,
        "protocol": episode.protocol,
        "success_mode": cfg.success,
        "max_steps": cfg.max_steps,
        "object_id": episode.object_id,
        "goal_image": episode.goal_image.name,
        "start": list(episode.start),
        "geodesic_distance": episode.geodesic_distance,
        **m.as_dict(),
        "success": bool(success),
        "stopped": stopped,
        "path_length": path,
        "collisions": collisions,
        "final_distance": final,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    if cfg.record_path:
        rec["path"] = [[round(p[0], 3), round(p[1], 3), round(p[2], 3)] for p in poses]
    return rec


def _read_png(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))[..., :3]


# --------------------------------------------------------------------------- results file

def result_key(rec: dict) -> tuple:
    return (rec["method"], int(rec["seed"]), rec["protocol"], rec["success_mode"], int(rec["max_steps"]), rec["episode_id"])


def read_results(path: str | os.PathLike) -> list[dict]:
    """Every whole line of a results file; a torn last line (a killed writer) is ignored."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    with path.open("rb") as f:
        lines = f.read().split(b"\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # no newline after it: it was being written when the run died
                continue
            raise ValueError(f"damaged line {i + 1} in results file {path}") from None
    return out


def repair_results(path: Path) -> None:
    """Cut a torn last line so the next append starts on a line of its own."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    with path.open("rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return
        f.seek(0)
        data = f.read()
        f.truncate(data.rfind(b"\n") + 1)


def append_result(path: str | os.PathLike, rec: dict) -> None:
    """Append one record as a whole line in a single write (O_APPEND: lines never interleave)."""
    line = (json.dumps(rec, separators=(",", ":"), default=_jsonable) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --------------------------------------------------------------------------- workers

_state: dict[str, Any] = {}


def _worker_init(progress=None, in_subprocess: bool = False, backends: tuple = ()) -> None:
    # torch (when a policy needs it) sets its own thread count: NoloPolicy(num_threads=1)
    if in_subprocess and sys.platform.startswith("linux"):
        # a worker gets SIGTERM when the evaluating process dies, instead of running on
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        except OSError:
            pass
    from nolo.simulator.backends import get_backend

    for backend in backends:  # a backend registered in the parent only is registered here too
        get_backend(backend)
    _state.clear()
    _state["progress"] = progress


def _get_sim(scene: SceneRecord):
    """This worker's simulator for the scene's backend and settings (made again when they change)."""
    from nolo.simulator.backends import make_simulator

    cfg = scene.simulator_config
    key = json.dumps({"backend": scene.backend, **asdict(cfg)}, sort_keys=True)
    if _state.get("sim_key") != key:
        if "sim" in _state:
            _state["sim"].close()
        _state["sim"], _state["sim_key"] = make_simulator(scene.backend, cfg), key
    return _state["sim"]


def _prepare_scene(sim, scene: SceneRecord) -> None:
    from nolo.simulator.backends import get_backend

    if sim.spec is None or sim.spec.scene_id != scene.scene_id:
        sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))


def _context(scene: SceneRecord, labels: str | None):
    key = (scene.path, labels)
    if _state.get("context_key") != key:
        frames = scene.frames()
        actions = scene.labels(labels).actions if labels else None
        _state["context_key"], _state["context"] = key, (frames, actions)
    return _state["context"]


def _get_policy(method: str, spec: dict):
    policies = _state.setdefault("policies", {})
    key = (method, json.dumps(spec, sort_keys=True))
    if key not in policies:
        policies[key] = make_policy(spec)
    return policies[key]


def check_simulator(sim, scene: SceneRecord) -> None:
    """A given simulator must move and judge success like the one that made the episodes."""
    saved = scene.meta.get("simulator", {})
    cfg = asdict(sim.config)
    differ = [f"{k}: scene {saved[k]}, simulator {cfg[k]}" for k in cfg if k != "resolution" and k in saved and saved[k] != cfg[k]]
    if differ:
        raise ValueError(f"simulator settings differ from scene {scene.scene_id}'s: {'; '.join(differ)}")


def run_chunk(task: dict, sim=None, progress=None) -> list[dict]:
    """Run one task's episodes (one method, seed and scene; its protocols in turn), appending
    each result to the results file as it finishes. `progress(n)` is told of every episode."""
    scene = SceneRecord(task["scene_dir"])
    if sim is not None:
        check_simulator(sim, scene)
    sim = sim if sim is not None else _get_sim(scene)
    _prepare_scene(sim, scene)
    spec = task["spec"]
    policy = _get_policy(task["method"], spec)
    frames, actions = _context(scene, task["labels"])
    cfg = RunConfig(**task["run"])
    queue = _state.get("progress") if progress is None else None
    out = []
    for protocol, ids in task["episodes"].items():
        wanted = set(ids)
        for ep in scene.episodes(protocol):
            if ep.episode_id not in wanted:
                continue
            rec = run_episode(sim, policy, scene, ep, frames, actions, cfg, seed=int(task["seed"]))
            rec = {"method": task["method"], "seed": int(task["seed"]), "labels": task["labels"], "spec": spec, **rec}
            if hasattr(policy, "stop_threshold"):  # the threshold in force, also where the spec left it to the run
                rec["stop_threshold"] = float(policy.stop_threshold)
            append_result(task["results"], rec)
            out.append(rec)
            if progress is not None:
                progress(1)
            elif queue is not None:
                queue.put(1)
    return out


def spread_subset(episodes: list, n: int | None) -> list:
    """n evenly spaced items of the list (all when n is None or >= its length), in order."""
    if not n or n >= len(episodes):
        return list(episodes)
    idx = np.unique(np.linspace(0, len(episodes) - 1, n).round().astype(int))
    return [episodes[i] for i in idx]


def plan_tasks(dataset_root, methods: dict[str, Any], results_path: Path, scene_ids: list[str],
               protocols: tuple[str, ...], cfg: RunConfig, chunk_size: int | None, max_episodes: int | None) -> tuple[list[dict], int]:
    """The tasks still to run and the number of episodes already in the results file.

    A task is one (method, seed, scene) with all its remaining episodes of every protocol, so a
    worker loads the scene and encodes its context once; `chunk_size` splits it further (more
    parallelism for few scenes, at the cost of encoding a context once per chunk).
    """
    ds = Dataset(dataset_root)
    existing = read_results(results_path)
    done = {result_key(r) for r in existing}
    known_specs = {(r["method"], int(r["seed"])): r.get("spec") for r in existing}
    tasks, skipped = [], 0
    for method, specs in methods.items():
        for seed_index, spec in enumerate(specs):
            labels = labels_for(spec)
            seed = int(spec.get("seed", seed_index))
            old = known_specs.get((method, seed), spec)
            if old != spec:
                # resuming must not mix two different policies under one name
                raise ValueError(f"{results_path} already holds method {method!r} seed {seed} with spec {old}, "
                                 f"not {spec}: rename the method or use another output folder")
            for sid in scene_ids:
                scene = ds.scene(sid)
                if labels and labels != "ground_truth" and not scene.has_labels(labels):
                    raise ValueError(f"method {method!r} needs labels {labels!r}, missing for scene {sid} (run `nolo label`)")
                todo = []
                for protocol in protocols:
                    eps = spread_subset(scene.episodes(protocol), max_episodes)
                    left = [(protocol, e.episode_id) for e in eps
                            if (method, seed, protocol, cfg.success, cfg.max_steps, e.episode_id) not in done]
                    skipped += len(eps) - len(left)
                    todo += left
                size = chunk_size or len(todo) or 1
                for i in range(0, len(todo), size):
                    episodes: dict[str, list[str]] = {}
                    for protocol, eid in todo[i : i + size]:
                        episodes.setdefault(protocol, []).append(eid)
                    tasks.append({"method": method, "seed": seed, "spec": spec, "labels": labels, "scene_dir": str(scene.path),
                                  "episodes": episodes, "run": asdict(cfg), "results": str(results_path)})
    return tasks, skipped


def normalise_methods(methods: dict[str, Any]) -> dict[str, list[dict]]:
    """{name: spec or [spec per training seed]} -> {name: [spec, ...]}, validated."""
    if not isinstance(methods, dict) or not methods:
        raise ValueError("methods must be a non-empty dict {name: spec or list of specs}")
    out = {}
    for name, specs in methods.items():
        if not isinstance(name, str) or not name or any(c in name for c in "/\\\n"):
            raise ValueError(f"bad method name {name!r}")
        specs = [specs] if isinstance(specs, dict) else list(specs)
        if not specs:
            raise ValueError(f"method {name!r} has no spec")
        for s in specs:
            make_policy_check(name, {k: (os.fspath(v) if isinstance(v, os.PathLike) else v) for k, v in s.items()} if isinstance(s, dict) else s)
        # paths become strings: specs are stored in every result line and sent to workers
        out[name] = [{k: (os.fspath(v) if isinstance(v, os.PathLike) else v) for k, v in s.items()} for s in specs]
    return out


def make_policy_check(name: str, spec: dict) -> None:
    from nolo.evaluation.policies import POLICY_KINDS

    if not isinstance(spec, dict) or spec.get("kind") not in POLICY_KINDS:
        raise ValueError(f"method {name!r}: spec needs 'kind' in {', '.join(POLICY_KINDS)}, got {spec!r}")
    if spec["kind"] == "nolo" and not (Path(str(spec.get("run_dir", ""))) / "config.json").is_file():
        raise ValueError(f"method {name!r}: run_dir {spec.get('run_dir')!r} is not a training run folder")
    try:
        json.dumps(spec)
    except TypeError:
        raise ValueError(f"method {name!r}: spec must be JSON-serialisable (worker processes rebuild it)") from None


def _scene_backends(dataset_root, scene_ids: list[str]) -> tuple:
    """The simulator backends the scenes were collected with (an unknown one fails here, before any worker starts)."""
    from nolo.simulator.backends import get_backend

    ds = Dataset(dataset_root)
    return tuple({get_backend(ds.scene(s).backend) for s in scene_ids})


def run_evaluation(dataset_root, methods: dict[str, Any], results_path, scene_ids: list[str],
                   protocols=PROTOCOLS, cfg: RunConfig | None = None, workers: int = 1, chunk_size: int | None = None,
                   max_episodes: int | None = None, show_progress: bool = True, sim=None) -> list[dict]:
    """Run every method on every episode not yet in `results_path`; return all its records.

    methods: {name: spec or [spec per training seed]} (see policies.make_policy).
    max_episodes: n episodes of each protocol per scene, spread evenly over the scene's list
        (which is ordered by goal object), so a quick run still covers every goal object.
    sim: a simulator to use in this process when workers <= 1 (else each worker makes one).
    """
    from tqdm import tqdm

    cfg = cfg or RunConfig()
    methods = normalise_methods(methods)
    protocols = tuple(protocols)
    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad or not protocols:
        raise ValueError(f"unknown start protocol {bad or protocols!r}; choose from {', '.join(PROTOCOLS)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1 or None, got {chunk_size}")
    results_path = Path(results_path)
    results_path.parent.mkdir(parents=True, exist_ok=True)
    repair_results(results_path)
    tasks, skipped = plan_tasks(dataset_root, methods, results_path, scene_ids, protocols, cfg, chunk_size, max_episodes)
    backends = _scene_backends(dataset_root, scene_ids)
    total = skipped + sum(len(ids) for t in tasks for ids in t["episodes"].values())
    bar = tqdm(total=total, initial=skipped, desc="evaluate", unit="ep", disable=not show_progress)
    try:
        if workers <= 1:
            if sim is None:
                _worker_init()
            for t in tasks:
                run_chunk(t, sim=sim, progress=bar.update)
        else:
            import multiprocessing as mp
            import queue as queue_mod

            ctx = mp.get_context("spawn")
            progress = ctx.Queue()
            with ProcessPoolExecutor(max_workers=min(workers, len(tasks) or 1), mp_context=ctx,
                                     initializer=_worker_init, initargs=(progress, True, backends)) as pool:
                futures = [pool.submit(run_chunk, t) for t in tasks]
                pending = set(futures)
                while pending:
                    try:
                        bar.update(progress.get(timeout=0.5))
                    except queue_mod.Empty:
                        pass
                    for fut in [f for f in pending if f.done()]:
                        pending.discard(fut)
                        fut.result()  # a worker's error stops the run here
                while True:  # the last counts may still be in the queue
                    try:
                        bar.update(progress.get(timeout=0.1))
                    except queue_mod.Empty:
                        break
    finally:
        bar.close()
    return read_results(results_path)
