"""Pseudo-odometry: where the camera was at every frame, dead-reckoned from the pseudo labels.

The robot's moves have fixed sizes (MoveForward one step, a turn `turn_degrees`), so the
labels of a video say how it moved: a pair flagged static (the same picture twice, a
blocked MoveForward) does not move; MoveForward advances one step along the heading;
TurnLeft / TurnRight change the heading. Positions are in units of one forward step.

From two poses follow the place model's training targets (nothing here reads a simulator
pose): the number of primitive actions that take the camera from one pose to the other
(turn to face, walk, turn to the final heading), the first of those actions, and whether the
two frames are the same place.
"""

from __future__ import annotations

import math

import numpy as np

from nolo.actions import Action


def dead_reckon(actions: np.ndarray, static: np.ndarray | None = None, turn_degrees: float = 30.0) -> np.ndarray:
    """(N, 3) poses [x, y, heading] (steps, steps, radians) of the N frames of a video whose
    N-1 adjacent pairs have primitive ``actions`` (and ``static`` no-motion flags); frame 0 is
    at the origin facing +x, left turns add to the heading."""
    actions = np.asarray(actions, dtype=np.int64)
    static = np.zeros(len(actions), bool) if static is None else np.asarray(static, bool)
    if static.shape != actions.shape:
        raise ValueError(f"need one static flag per action, got {static.shape} for {actions.shape}")
    turn = math.radians(turn_degrees)
    poses = np.zeros((len(actions) + 1, 3))
    x = y = h = 0.0
    for t, (a, s) in enumerate(zip(actions, static)):
        if not s:
            if a == Action.MOVE_FORWARD:
                x, y = x + math.cos(h), y + math.sin(h)
            elif a == Action.TURN_LEFT:
                h += turn
            elif a == Action.TURN_RIGHT:
                h -= turn
        poses[t + 1] = (x, y, h)
    return poses


def wrap(angle: np.ndarray | float) -> np.ndarray | float:
    """Angles folded into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def relative(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose ``b`` seen from pose ``a`` (both (..., 3)): forward, left offsets and heading change."""
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])


ARRIVED = -1  # "first action" of a pair that needs none (already at the target pose)


def plan_steps(a: np.ndarray, b: np.ndarray, turn_degrees: float = 30.0, reach: float = 0.5
               ) -> tuple[np.ndarray, np.ndarray]:
    """Actions from pose ``a`` to pose ``b`` ignoring walls, and the first of them.

    Farther than ``reach`` steps: turn to face b, walk, turn to b's heading; closer: only turn
    to b's heading. Returns (steps (...,) int, first action (...,) int: a primitive code, or
    ARRIVED when no action is needed)."""
    turn = math.radians(turn_degrees)
    fwd, left, dh = relative(a, b)
    dist = np.hypot(fwd, left)
    bearing = np.arctan2(left, fwd)
    far = dist > reach
    face = np.where(far, np.rint(np.abs(bearing) / turn), 0)
    walk = np.where(far, np.rint(dist), 0)
    align = np.rint(np.abs(wrap(np.where(far, dh - bearing, dh))) / turn)
    steps = (face + walk + align).astype(np.int64)
    first_turn = np.where(np.where(far, bearing, dh) > 0, int(Action.TURN_LEFT), int(Action.TURN_RIGHT))
    first = np.where(far & (face == 0), int(Action.MOVE_FORWARD), first_turn)
    first = np.where(steps == 0, ARRIVED, first)
    return steps, first


def same_place(a: np.ndarray, b: np.ndarray, turn_degrees: float = 30.0, radius: float = 2.0) -> np.ndarray:
    """Within ``radius`` steps of each other and at most one turn apart in heading."""
    fwd, left, dh = relative(a, b)
    return (np.hypot(fwd, left) <= radius) & (np.abs(dh) <= math.radians(turn_degrees) + 1e-6)
