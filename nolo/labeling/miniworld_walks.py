"""A MiniWorld walk-through with known actions, to measure the labeler before a collected dataset exists.

The rollout imitates the collector's rule: move forward until blocked, then turn 1-3 times
(probabilities 0.5 / 0.3 / 0.2) in a random direction. Blocked forward moves stay in the
video (the frame does not change) and are MOVE_FORWARD in the ground truth, like the
collector's data. Only the benchmark and the tests use this module.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from nolo.actions import Action

# Environments that give visibly different scenes (rooms, corridors, mazes).
DEMO_ENVS = ("FourRooms", "Hallway", "ThreeRooms", "Maze", "TMaze", "YMaze", "OneRoom")


@dataclass
class DemoRollout:
    name: str
    frames: np.ndarray  # (N, H, W, 3) uint8
    actions: np.ndarray  # (N-1,) primitive action codes
    collisions: np.ndarray  # (N-1,) True where a forward move was blocked


def make_env(env_name: str = "FourRooms", size: int = 224, fov_y: float = 85.0, pitch: float = -8.0, cam_height: float = 0.9):
    """A deterministic MiniWorld env: 0.25 m steps, exactly 30 degree turns, no randomisation."""
    os.environ.setdefault("PYGLET_HEADLESS", "1")
    import miniworld.envs as envs
    from miniworld.params import DEFAULT_PARAMS

    params = DEFAULT_PARAMS.no_random()
    params.set("forward_step", 0.25)
    params.set("forward_drift", 0.0)
    params.set("turn_step", 30)
    params.set("cam_fov_y", fov_y)
    params.set("cam_pitch", pitch)
    params.set("cam_height", cam_height)
    cls = getattr(envs, env_name)
    return cls(obs_width=size, obs_height=size, window_width=64, window_height=64, params=params, domain_rand=False)


def rollout(
    env_name: str = "FourRooms",
    steps: int = 900,
    size: int = 224,
    seed: int = 0,
    fov_y: float = 85.0,
    pitch: float = -8.0,
) -> DemoRollout:
    """Render `steps + 1` frames of the collector-like rule and return them with the true actions."""
    env = make_env(env_name, size=size, fov_y=fov_y, pitch=pitch)
    rng = np.random.default_rng(seed)
    try:
        obs, _ = env.reset(seed=seed)
        frames = [obs]
        actions: list[int] = []
        collisions: list[bool] = []
        pending_turns: list[int] = []
        a = env.actions
        while len(actions) < steps:
            if pending_turns:
                act = pending_turns.pop()
            else:
                act = int(Action.MOVE_FORWARD)
            before = env.agent.pos.copy()
            sim_action = {int(Action.MOVE_FORWARD): a.move_forward, int(Action.TURN_LEFT): a.turn_left,
                          int(Action.TURN_RIGHT): a.turn_right}[act]
            obs, *_ = env.step(sim_action)
            blocked = act == Action.MOVE_FORWARD and bool(np.allclose(before, env.agent.pos))
            frames.append(obs)
            actions.append(act)
            collisions.append(blocked)
            if blocked:
                n = int(rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2]))
                turn = int(rng.choice([Action.TURN_LEFT, Action.TURN_RIGHT]))
                pending_turns = [turn] * n
    finally:
        env.close()
    return DemoRollout(
        name=f"{env_name.lower()}-s{seed}",
        frames=np.stack(frames).astype(np.uint8),
        actions=np.asarray(actions, dtype=np.int64),
        collisions=np.asarray(collisions, dtype=bool),
    )
