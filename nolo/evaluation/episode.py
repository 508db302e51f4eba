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
    batch: int = 8
    """Episodes of one scene a worker steps together when the policy can (`can_step_together`:
    NOLO-H), its networks run once per step on all their views; 1: one at a time. The results
    are the same either way; only the wall time differs."""

    def __post_init__(self) -> None:
        if self.success not in SUCCESS_MODES:
            raise ValueError(f"unknown success mode {self.success!r}; choose from {', '.join(SUCCESS_MODES)}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if int(self.batch) < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")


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


class EpisodeRun:
    """One episode's state in the simulator, stepped from outside: `start` places the agent,
    `step(action)` applies one action of the policy, `record()` is its result once `done`.

    The simulator's world holds nothing but the agent's pose, so one simulator serves several
    episodes in lock step (`run_episodes`): each step starts with the episode's own pose."""

    def __init__(self, sim: Simulator, scene: SceneRecord, episode: Episode, cfg: RunConfig):
        self.sim, self.scene, self.episode, self.cfg = sim, scene, episode, cfg
        self.goal = _read_png(episode.goal_image)
        self.t0 = time.perf_counter()
        self.steps = self.collisions = 0
        self.path = 0.0
        self.stopped = self.success = False
        self.obs = None
        self.poses: list[tuple] = []

    def start(self) -> None:
        self.obs = self.sim.reset(Pose(*self.episode.start))
        self.poses.append(tuple(self.obs.pose))
        if self.cfg.success == "visible" and self.sim.is_success(self.obs, self.episode.object_id):
            self.success = True  # episodes start > 2 m away, so this only happens with odd data

    @property
    def done(self) -> bool:
        return self.success or self.stopped or self.steps >= self.cfg.max_steps

    def step(self, action, policy) -> None:
        action = int(action)
        if action not in (0, 1, 2, 3):
            raise ValueError(f"policy {type(policy).__name__} returned {action!r}, not a primitive action code 0-3")
        sim, obs = self.sim, self.obs
        self.steps += 1
        if action == Action.STOP:
            self.stopped = True
            self.success = sim.is_success(obs, self.episode.object_id)
            return
        sim.set_pose(obs.pose)
        self.obs = sim.step(action)
        self.collisions += int(self.obs.collision)
        self.path += math.hypot(self.obs.pose.x - obs.pose.x, self.obs.pose.z - obs.pose.z)
        self.poses.append(tuple(self.obs.pose))
        if self.cfg.success == "visible" and sim.is_success(self.obs, self.episode.object_id):
            self.success = True

    def record(self) -> dict[str, Any]:
        episode, obs, cfg = self.episode, self.obs, self.cfg
        final = self.sim.nav.geodesic_distance(obs.pose.x, obs.pose.z, episode.object_id)
        # off the navigation grid (never seen in practice): count no progress rather than infinity
        final = final if math.isfinite(final) else episode.geodesic_distance
        m = episode_metrics(self.success, episode.geodesic_distance, self.path, self.steps, final)
        rec = {
            "episode_id": episode.episode_id,
            "scene_id": self.scene.scene_id,
            "family": self.scene.family,
            "split": self.scene.split,
            "protocol": episode.protocol,
            "success_mode": cfg.success,
            "max_steps": cfg.max_steps,
            "object_id": episode.object_id,
            "goal_image": episode.goal_image.name,
            "start": list(episode.start),
            "geodesic_distance": episode.geodesic_distance,
            **m.as_dict(),
            "success": bool(self.success),
            "stopped": self.stopped,
            "path_length": self.path,
            "collisions": self.collisions,
            "final_distance": final,
            "seconds": round(time.perf_counter() - self.t0, 3),
        }
        if cfg.record_path:
            rec["path"] = [[round(p[0], 3), round(p[1], 3), round(p[2], 3)] for p in self.poses]
        return rec


def run_episode(sim: Simulator, policy, scene: SceneRecord, episode: Episode, context_frames: np.ndarray,
                context_actions: np.ndarray | None, cfg: RunConfig, seed: int = 0) -> dict[str, Any]:
    """One episode in a simulator whose scene is loaded; returns its result record."""
    run = EpisodeRun(sim, scene, episode, cfg)
    reset_policy(policy, context_frames, run.goal, context_actions, episode_seed(episode.episode_id, seed))
    run.start()
    while not run.done:
        run.step(policy.act(run.obs.frame), policy)
    return run.record()


def can_step_together(policy) -> bool:
    """Whether a policy steps several episodes at once: it has ``spawn()`` (another policy for
    one more episode, sharing its networks) and a class method ``act_together(policies, frames)``."""
    return callable(getattr(policy, "spawn", None)) and callable(getattr(type(policy), "act_together", None))


def run_episodes(sim: Simulator, policies: list, scene: SceneRecord, episodes: list[Episode], context_frames: np.ndarray,
                 context_actions: np.ndarray | None, cfg: RunConfig, seed: int = 0, on_done=None) -> list[dict[str, Any]]:
    """Episodes of one scene in lock step, as habitat-lab's vectorised environments run them:
    up to len(policies) at a time in the one simulator, the policies' networks run once per step
    on all their views (`act_together`). A finished episode's slot takes the next episode.
    Every episode's record equals `run_episode`'s (each policy is reset with the episode's own
    seed; the networks give the same numbers batched); ``on_done(record)`` is told of each as
    it finishes. Records come back in the order of ``episodes``."""
    if not policies or not can_step_together(policies[0]):
        raise ValueError("run_episodes needs policies with spawn() and act_together(); use run_episode")
    queue = list(enumerate(episodes))
    slots: list[tuple[int, EpisodeRun, Any]] = []
    free = list(policies)
    out: dict[int, dict] = {}

    def fill() -> None:
        while queue and free:
            i, ep = queue.pop(0)
            policy = free.pop(0)
            run = EpisodeRun(sim, scene, ep, cfg)
            reset_policy(policy, context_frames, run.goal, context_actions, episode_seed(ep.episode_id, seed))
            run.start()
            slots.append((i, run, policy))

    def retire() -> None:
        for entry in [s for s in slots if s[1].done]:
            slots.remove(entry)
            free.append(entry[2])
            out[entry[0]] = rec = entry[1].record()
            if on_done is not None:
                on_done(rec)

    fill()
    retire()
    while slots:
        actions = type(slots[0][2]).act_together([p for _, _, p in slots], [r.obs.frame for _, r, _ in slots])
        for (_, run, policy), action in zip(slots, actions, strict=True):
            run.step(action, policy)
        retire()
        fill()
        retire()
    return [out[i] for i in range(len(episodes))]


def _read_png(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))[..., :3]
