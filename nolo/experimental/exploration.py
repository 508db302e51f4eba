"""Frontier exploration off the map: go where the robot has seen room but has not been.

An experiment of NOLO-H (`NavigatorConfig.explore`), kept out of its main path: on the
buildings' random starts neither walk found the context walk more often than the collector's,
nor reached more goals (docs/results.md, 2026-12-24, sixth session).

The collector's walk (forward until blocked, then turn) is how the context video was made,
and it is a poor way to find anything: in a large building it circles the room it is in. A
frontier explorer (Yamauchi 1997, and the exploration policies of Active Neural SLAM and
its successors) keeps a map of what it knows and walks to the edge of the known. Ours needs
no depth sensor: the place model's free-space head says how many steps a view has free
ahead (nolo.model.place_model.FREE_BINS), so every view is a range reading along the
heading. The robot keeps, in its own odometry frame (the frame of
nolo.navigation.obstacles, which never jumps):

* the cells a view saw free: along the heading, as far as the head is sure of;
* the ends of those rays: places it could walk to;
* where it has been (ObstacleMemory.visited) and where its moves were refused
  (ObstacleMemory.blocked).

A frontier is a ray end no visited cell is near. The robot walks to the cheapest one (its
distance plus the turn toward it, so it keeps going the way it faces), around every refused
place (ObstacleMemory.steer), and picks another when it is there, when it has been nearby
on the way, or when reaching it took too long (a ray end behind glass, a head's mistake):
that frontier is given up. Wherever it comes more than `scan_radius` steps from every place
it turned all around, it turns all around again: twelve range readings, frontiers in every
direction (a heading-only range reading misses the door the robot walks past). With no
frontier left it says so (None), and the caller walks as the collector does.
"""

from __future__ import annotations

import math

import numpy as np

from nolo.navigation.obstacles import CELL, ObstacleMemory
from nolo.navigation.odometry import wrap

RAY_EDGES = (1, 3, 6)
"""Steps free ahead that the free-space head's classes (0, 1-2, 3-5, 6+) guarantee."""


def _centre(cell: tuple[int, int]) -> tuple[float, float]:
    """The middle of an obstacle-memory cell, in steps."""
    return (cell[0] + 0.5) * CELL, (cell[1] + 0.5) * CELL


class FrontierExplorer:
    """Frontiers from the free-space head's range readings, in the robot's own frame (steps)."""

    def __init__(self, obstacles: ObstacleMemory, sure: float = 0.6, visited_radius: float = 1.5,
                 turn_cost: float = 2.0, patience: float = 2.0, scan_radius: float = 0.0, turns_per_circle: int = 12):
        self.obstacles = obstacles
        self.sure = float(sure)
        """P(at least k steps free) at which a view's ray counts as free for k steps."""
        self.visited_radius = float(visited_radius)
        """A ray end within this many steps of a visited cell is not a frontier."""
        self.turn_cost = float(turn_cost)
        """Steps a frontier counts farther per radian it lies off the heading."""
        self.patience = float(patience)
        """A frontier not reached within this many times its distance (plus 8 steps) is given up."""
        self.scan_radius = float(scan_radius)
        """Turn all around wherever the robot is this many steps from every place it did (0: never)."""
        self.turns_per_circle = int(turns_per_circle)
        self.reset()

    def reset(self) -> None:
        self.seen: set[tuple[int, int]] = set()
        self.ends: set[tuple[int, int]] = set()
        self.given_up: set[tuple[int, int]] = set()
        self.target: tuple[int, int] | None = None
        self.budget = 0
        self.scans: list[tuple[float, float]] = []  # where it turned all around
        self.scan_turns = 0

    def free_ahead(self, free_probs: np.ndarray) -> int:
        """Steps the view is sure to have free ahead: the largest RAY_EDGES k with
        P(at least k steps free) >= `sure` (0 when not even one)."""
        p = np.asarray(free_probs, dtype=np.float64)
        tail = np.cumsum(p[::-1])[::-1]  # tail[i]: P(class >= i)
        free = 0
        for i, k in enumerate(RAY_EDGES, start=1):
            if tail[i] >= self.sure:
                free = k
        return free

    def see(self, xy: tuple[float, float], heading: float, free_probs: np.ndarray) -> None:
        """A view from ``xy`` along ``heading`` with the free-space head's class probabilities."""
        free = self.free_ahead(free_probs)
        if free == 0:
            return
        c, s = math.cos(heading), math.sin(heading)
        end = None
        for k in range(1, 2 * free + 1):  # every half step along the ray
            cell = self.obstacles.cell(xy[0] + 0.5 * k * c, xy[1] + 0.5 * k * s)
            if cell in self.obstacles.blocked:
                break  # a refused move says the ray stops here, whatever the head says
            self.seen.add(cell)
            end = cell
        if end is not None:
            self.ends.add(end)

    def _near_visited(self, cell: tuple[int, int]) -> bool:
        r = math.ceil(self.visited_radius / CELL)
        visited = self.obstacles.visited
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                if (di * di + dj * dj) * CELL * CELL <= self.visited_radius ** 2 and (cell[0] + di, cell[1] + dj) in visited:
                    return True
        return False

    def frontiers(self) -> list[tuple[int, int]]:
        """Ray ends no visited cell is near, not refused, not given up."""
        self.ends = {e for e in self.ends if not self._near_visited(e)}
        return [e for e in self.ends if e not in self.obstacles.blocked and e not in self.given_up]

    def _choose(self, xy: tuple[float, float], heading: float) -> tuple[int, int] | None:
        best, best_cost, best_distance = None, math.inf, 0.0
        for e in self.frontiers():
            tx, ty = _centre(e)
            d = math.hypot(tx - xy[0], ty - xy[1])
            cost = d + self.turn_cost * abs(float(wrap(math.atan2(ty - xy[1], tx - xy[0]) - heading)))
            if cost < best_cost:
                best, best_cost, best_distance = e, cost, d
        if best is not None:
            self.budget = int(self.patience * best_distance) + 8
        return best

    def act(self, xy: tuple[float, float], heading: float, face: float) -> int | None:
        """The action toward the current frontier (chosen anew when it is reached, visited
        near, or taking too long), a turn of a scan for some, or None when there is none."""
        from nolo.actions import Action

        if self.scan_turns > 0:
            self.scan_turns -= 1
            return int(Action.TURN_LEFT)
        if self.scan_radius > 0 and all(math.dist(xy, p) > self.scan_radius for p in self.scans):
            self.scanned(xy)  # a new place: look all around (side openings the walk passes by)
            self.scan_turns = self.turns_per_circle - 1
            return int(Action.TURN_LEFT)
        if self.target is not None:
            self.budget -= 1
            if self._near_visited(self.target) or self.target in self.obstacles.blocked:
                self.target = None
            elif self.budget <= 0:
                self.given_up.add(self.target)
                self.target = None
        if self.target is None:
            self.target = self._choose(xy, heading)
            if self.target is None:
                return None
        return self.obstacles.steer(xy, heading, _centre(self.target), face)

    def scanned(self, xy: tuple[float, float]) -> None:
        """The robot turned all around at ``xy`` (here, or by the caller's own look around)."""
        self.scans.append((float(xy[0]), float(xy[1])))

    def drop_target(self) -> None:
        """Give the current frontier up (the robot got stuck on the way to it)."""
        if self.target is not None:
            self.given_up.add(self.target)
        self.target = None


class WallFollower:
    """The right-hand rule with a bump sensor and 30-degree turns: walk straight until a wall,
    then keep it on the right (after each step a turn toward it and a try; a refused move,
    or one the free-space head says would be refused, turns away from it), so the walk leads
    along the room's walls and out through the first door it passes, where the collector's
    walk bounces around the room. Turning toward the wall `lost_after` times in a row without
    meeting it means it is gone (open floor): straight on until the next wall."""

    def __init__(self, refused: float = 0.8, lost_after: int = 6):
        self.refused = float(refused)
        """P(the next move is refused) at which the robot turns instead of trying it."""
        self.lost_after = int(lost_after)
        self.reset()

    def reset(self) -> None:
        self.following = False
        self.probed = False  # the last action was a turn toward the wall
        self.free_turns = 0  # turns toward the wall in a row that did not meet it

    def act(self, last_action: int | None, blocked: bool, free_probs: np.ndarray | None) -> int:
        from nolo.actions import Action

        wall_ahead = blocked or (free_probs is not None and float(free_probs[0]) >= self.refused)
        if not self.following:
            if not wall_ahead:
                return int(Action.MOVE_FORWARD)
            self.following, self.free_turns = True, 0
        if wall_ahead:  # the wall (or a corner) is in front: turn away from it, left
            self.probed = False
            self.free_turns = 0
            return int(Action.TURN_LEFT)
        if last_action == Action.MOVE_FORWARD:  # a step done: turn toward the wall to keep it near
            self.free_turns += 1
            if self.free_turns > self.lost_after:
                self.following = False  # the wall is gone: open floor, straight on
                return int(Action.MOVE_FORWARD)
            return int(Action.TURN_RIGHT)
        return int(Action.MOVE_FORWARD)
