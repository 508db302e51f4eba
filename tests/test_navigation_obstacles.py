"""The obstacle memory: a robot that steers for a target behind a wall finds the way round."""

import math

import numpy as np

from nolo.actions import Action
from nolo.navigation.obstacles import ObstacleMemory

TURN = math.radians(30)


def blocked(x0: float, y0: float, x1: float, y1: float) -> bool:
    """Does a move from (x0, y0) to (x1, y1) cross a wall along x = 3 (its centre-space band
    2.6-3.4) outside its door at y 4-6?"""
    for f in np.linspace(0.0, 1.0, 9):
        x, y = x0 + f * (x1 - x0), y0 + f * (y1 - y0)
        if 2.6 < x < 3.4 and not (4.0 < y < 6.0):
            return True
    return False


def drive(memory: ObstacleMemory | None, steps: int = 200) -> tuple[bool, int]:
    """Steer for (6, 0) from (0, 0) with 30 degree turns and one-step moves, as the navigator does."""
    x, y, h = 0.0, 0.0, 0.0
    target = (6.0, 0.0)
    for t in range(steps):
        if math.hypot(target[0] - x, target[1] - y) < 1.0:
            return True, t
        if memory is not None:
            action = memory.steer((x, y), h, target, math.radians(20))
        else:
            b = math.atan2(target[1] - y, target[0] - x) - h
            b = math.atan2(math.sin(b), math.cos(b))
            action = Action.MOVE_FORWARD if abs(b) <= math.radians(20) else (Action.TURN_LEFT if b > 0 else Action.TURN_RIGHT)
        if action != Action.MOVE_FORWARD:
            h += TURN if action == Action.TURN_LEFT else -TURN
            continue
        nx, ny = x + math.cos(h), y + math.sin(h)
        if blocked(x, y, nx, ny):
            if memory is not None:
                memory.refused(x, y, h)
            else:  # a random turn, as the navigator did before
                h += TURN * (1 if t % 2 else -1)
            continue
        x, y = nx, ny
        if memory is not None:
            memory.visit(x, y)
    return False, steps


def test_steering_around_refused_moves_finds_the_door():
    reached, steps = drive(ObstacleMemory())
    assert reached, "the robot should find the door 4 steps up the wall"
    assert steps < 120
    reached_straight, _ = drive(None)
    assert not reached_straight  # straight at the target, it stays at the wall


def test_refused_moves_mark_cells_ahead_and_a_visit_clears_them():
    m = ObstacleMemory()
    m.visit(0.2, 0.2)
    m.refused(0.2, 0.2, 0.0)
    assert m.cell(1.2, 0.2) in m.blocked and m.cell(0.2, 0.2) not in m.blocked
    m.visit(1.2, 0.2)
    assert m.cell(1.2, 0.2) not in m.blocked
    assert m.path((0.2, 0.2), (-3.0, 0.2)) is not None  # marks in the window: a path is planned
    assert ObstacleMemory().path((0.0, 0.0), (5.0, 0.0)) is None  # nothing known in the way
    assert np.allclose(ObstacleMemory().waypoint((0.0, 0.0), (5.0, 0.0)), (5.0, 0.0))
