"""One evaluation episode: a policy drives the simulator from the episode's start until it
succeeds, stops or runs out of steps; the measures (SR, SPL, TL, NE, path, collisions) of it.

Every method sees the same episodes (both start protocols) with the same step budget (500,
the paper's). Two success conventions, recorded with every result:

* "visible" (the paper): the episode ends as soon as the goal object is visible within 1 m
  (`sim.is_success`, the backend's rule); a STOP from the policy ends it too, successful only
  at such a pose.
* "stop" (Habitat): the episode ends only at STOP (or the budget) and succeeds only when the
  agent stopped where the goal counts as reached.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nolo.actions import Action
from nolo.data.dataset import Episode, SceneRecord
from nolo.evaluation.metrics import episode_metrics
from nolo.simulator.protocol import Pose, Simulator

SUCCESS_MODES = ("visible", "stop")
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
    params = inspect.signature(policy.reset).parameters
    takes_any = any(p.kind == p.VAR_KEYWORD for p in params.values())
    kwargs = {}
    if "context_actions" in params or takes_any:
        kwargs["context_actions"] = actions
    if "seed" in params or takes_any:
        kwargs["seed"] = seed
    policy.reset(frames, goal, **kwargs)


def run_episode(sim: Simulator, policy, scene: SceneRecord, episode: Episode, context_frames: np.ndarray,
                context_actions: np.ndarray | None, cfg: RunConfig, seed: int = 0) -> dict[str, Any]:
    """One episode in a simulator whose scene is loaded; returns its result record."""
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
