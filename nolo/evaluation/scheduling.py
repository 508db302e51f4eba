"""Scheduling an evaluation: tasks (one per method, seed and scene), the worker processes that
run them, and what each worker caches (its simulator, the loaded scene, policies, context
videos).

A task holds all remaining episodes of one (method, seed, scene) over the start protocols, so
a worker loads the scene and encodes its context once; worker processes (spawn context, one
simulator each, built from the backend the scene's meta.json names) run tasks and append
every finished episode to the results store (nolo.evaluation.results).
"""

from __future__ import annotations

import json
import warnings
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from nolo.data.dataset import PROTOCOLS, Dataset, SceneRecord
from nolo.evaluation.episode import RunConfig, can_step_together, run_episode, run_episodes
from nolo.evaluation.methods import normalise_methods
from nolo.evaluation.policies import labels_for, make_policy
from nolo.evaluation.results import append_result, read_results, repair_results, result_key
from nolo.workers import report_progress, run_in_workers

_state: dict[str, Any] = {}

WORKER_RESTARTS = 2
"""Times the workers are started again after one of them died (a native crash, killed for
memory): the episodes already appended are kept, and the rest run again from their start
(an episode's result depends only on its seed, not on which worker runs it)."""


class WorkersDiedError(RuntimeError):
    """The evaluation workers died `WORKER_RESTARTS` + 1 times; the finished episodes are kept."""


def _worker_init(backends: tuple = ()) -> None:
    # torch (when a policy needs it) sets its own thread count: NoloPolicy(num_threads=1)
    from nolo.simulator.backends import get_backend

    for backend in backends:  # a backend registered in the parent only is registered here too
        get_backend(backend)
    _state.clear()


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
        frames.flags.writeable = False  # shared by every episode of the scene: nothing may edit it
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
    seed = int(task["seed"])
    episodes = []
    for protocol, ids in task["episodes"].items():
        wanted = set(ids)
        episodes += [ep for ep in scene.episodes(protocol) if ep.episode_id in wanted]
    out = []

    def finished(rec: dict) -> None:
        rec = {"method": task["method"], "seed": seed, "labels": task["labels"], "spec": spec, **rec}
        if hasattr(policy, "stop_threshold"):  # the threshold in force, also where the spec left it to the run
            rec["stop_threshold"] = float(policy.stop_threshold)
        append_result(task["results"], rec)
        out.append(rec)
        (progress or report_progress)(1)

    if cfg.batch > 1 and len(episodes) > 1 and can_step_together(policy):
        run_episodes(sim, _spawned(policy, min(cfg.batch, len(episodes))), scene, episodes, frames, actions, cfg,
                     seed=seed, on_done=finished)
    else:
        for ep in episodes:
            finished(run_episode(sim, policy, scene, ep, frames, actions, cfg, seed=seed))
    return out


def _spawned(policy, n: int) -> list:
    """The policy and n - 1 more made by its spawn() (kept for the worker's later tasks)."""
    copies = _state.setdefault("spawned", {}).get(id(policy))
    if not copies or copies[0] is not policy:
        copies = _state["spawned"][id(policy)] = [policy]
    while len(copies) < n:
        copies.append(policy.spawn())
    return copies[:n]


def _spread_indices(count: int, n: int | None) -> list[int]:
    if not n or n >= count:
        return list(range(count))
    return [int(i) for i in np.unique(np.linspace(0, count - 1, n).round().astype(int))]


def spread_subset(episodes: list, n: int | None) -> list:
    """n evenly spaced items of the list (all when n is None or >= its length), in order."""
    return [episodes[i] for i in _spread_indices(len(episodes), n)]


def held_out_subset(episodes: list, n: int) -> list:
    """n items of the list that `spread_subset(episodes, n)` does not pick, in order: the free
    ones nearest the middles of n equal stretches of the list (fewer where too few are left).
    Options chosen on these leave the `spread_subset` episodes, the ones reported, untouched."""
    taken = set(_spread_indices(len(episodes), n))
    free = [i for i in range(len(episodes)) if i not in taken]
    picked: list[int] = []
    for k in range(n):
        if not free:
            break
        middle = (k + 0.5) * len(episodes) / n
        picked.append(free.pop(min(range(len(free)), key=lambda j: abs(free[j] - middle))))
    return [episodes[i] for i in sorted(picked)]


def pick_episodes(episodes: list, n: int | None, held_out: bool = False) -> list:
    """The episodes an evaluation runs: `spread_subset`, or with ``held_out`` `held_out_subset`."""
    if held_out:
        if not n:
            raise ValueError("held_out needs max_episodes: with every episode evaluated none is held out")
        return held_out_subset(episodes, n)
    return spread_subset(episodes, n)


def plan_tasks(dataset_root, methods: dict[str, Any], results_path: Path, scene_ids: list[str],
               protocols: tuple[str, ...], cfg: RunConfig, chunk_size: int | None, max_episodes: int | None,
               held_out: bool = False) -> tuple[list[dict], int]:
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
                    eps = pick_episodes(scene.episodes(protocol), max_episodes, held_out)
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


def _scene_backends(dataset_root, scene_ids: list[str]) -> tuple:
    """The simulator backends the scenes were collected with (an unknown one fails here, before any worker starts)."""
    from nolo.simulator.backends import get_backend

    ds = Dataset(dataset_root)
    return tuple({get_backend(ds.scene(s).backend) for s in scene_ids})


def run_evaluation(dataset_root, methods: dict[str, Any], results_path, scene_ids: list[str],
                   protocols=PROTOCOLS, cfg: RunConfig | None = None, workers: int = 1, chunk_size: int | None = None,
                   max_episodes: int | None = None, show_progress: bool = True, sim=None,
                   held_out: bool = False) -> list[dict]:
    """Run every method on every episode not yet in `results_path`; return all its records.

    methods: {name: spec or [spec per training seed]} (see policies.make_policy).
    max_episodes: n episodes of each protocol per scene, spread evenly over the scene's list
        (which is ordered by goal object), so a quick run still covers every goal object.
    held_out: with max_episodes, n other episodes per scene and protocol, none of those
        (`held_out_subset`): a validation set for choosing options.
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
    tasks, skipped = plan_tasks(dataset_root, methods, results_path, scene_ids, protocols, cfg, chunk_size, max_episodes,
                                held_out)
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
            def replan() -> tuple[list[dict], int]:
                return plan_tasks(dataset_root, methods, results_path, scene_ids, protocols, cfg, chunk_size,
                                  max_episodes, held_out)

            _run_restarting(tasks, replan, workers, backends, bar, results_path, total)
    finally:
        bar.close()
    return read_results(results_path)


def _run_restarting(tasks: list[dict], replan, workers: int, backends: tuple, bar, results_path: Path, total: int) -> None:
    """`run_chunk` over the tasks in worker processes; when a worker dies, the workers start again
    on ``replan()``'s tasks (the episodes not yet in the results file), `WORKER_RESTARTS` times."""
    for restart in range(WORKER_RESTARTS + 1):
        try:
            run_in_workers(run_chunk, [(t,) for t in tasks], workers, initializer=_worker_init, initargs=(backends,),
                           on_progress=bar.update)
            return
        except BrokenProcessPool as exc:
            repair_results(results_path)  # the line a dying worker was writing, if any
            tasks, done = replan()
            if restart == WORKER_RESTARTS:
                raise WorkersDiedError(f"evaluation workers died {restart + 1} times ({exc}); the {done} finished "
                                       f"episodes are kept in {results_path}: run the same command again to resume") from None
            warnings.warn(f"an evaluation worker died ({exc}); the {done} finished episodes are kept, starting the "
                          f"workers again for the other {total - done}", RuntimeWarning, stacklevel=3)
            bar.n = done
            bar.refresh()
