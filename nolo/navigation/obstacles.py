"""Where the robot's own moves were blocked, and the shortest way around those places.

Off the context walk the map knows nothing of walls: the nearest node may stand behind one,
and steering straight at it bumps into the wall for as long as the episode lasts. The robot
does know two things exactly, from its own moves: where it has been (free) and where a
MoveForward was refused (not free). Both are kept in the robot's own odometry frame, which
never jumps (a relocalisation moves the map, not the robot's memory of its bumps), on a grid
of half-step cells; a target is reached by a shortest grid path (scikit-image's geometric
minimum-cost path) that goes around every place a move was refused, a wall-following
"bug" behaviour that the grid gets for free.

A refused move at pose p, heading h, says the robot's centre cannot be one step ahead: the
cells along a short segment across the heading, one step ahead, are marked (a wall is
seldom hit exactly head-on, and the segment is what keeps the path from squeezing between
two marks of the same wall).
"""

from __future__ import annotations

import math

import numpy as np

CELL = 0.5
"""Grid cell side, in steps: a one-step move always changes cell."""
MARGIN = 16
"""Cells of room around the robot and the target that a path may use."""
ACROSS = (-0.375, 0.0, 0.375)
"""Offsets across the heading, in steps, of the cells a refused move marks."""


class ObstacleMemory:
    """Blocked and visited cells in the robot's own frame (x, y in steps, heading in radians)."""

    def __init__(self, visited_cost: float = 0.6):
        self.visited_cost = float(visited_cost)
        """Cost of a cell the robot has stood in (known free) against 1 for an unknown one."""
        self.blocked: set[tuple[int, int]] = set()
        self.visited: set[tuple[int, int]] = set()
        self.side: int | None = None  # the way `steer` turns while the step ahead is refused

    def reset(self) -> None:
        self.blocked.clear()
        self.visited.clear()
        self.side = None

    @staticmethod
    def cell(x: float, y: float) -> tuple[int, int]:
        return math.floor(x / CELL), math.floor(y / CELL)

    def visit(self, x: float, y: float) -> None:
        c = self.cell(x, y)
        self.visited.add(c)
        self.blocked.discard(c)  # it stood there: whatever was marked there was not in the way

    def refused(self, x: float, y: float, heading: float) -> None:
        """A MoveForward from (x, y) along ``heading`` did not move the robot."""
        here = self.cell(x, y)
        cx, cy = math.cos(heading), math.sin(heading)
        for s in ACROSS:
            c = self.cell(x + cx - s * cy, y + cy + s * cx)
            if c != here and c not in self.visited:
                self.blocked.add(c)

    def path(self, start: tuple[float, float], target: tuple[float, float]) -> np.ndarray | None:
        """Cell centres (P, 2), in steps, of the cheapest way from ``start`` to ``target`` around
        the refused cells, or None when none is known within the window (or none is needed:
        no refused cell in the window)."""
        from skimage.graph import route_through_array

        s, t = self.cell(*start), self.cell(*target)
        lo = (min(s[0], t[0]) - MARGIN, min(s[1], t[1]) - MARGIN)
        hi = (max(s[0], t[0]) + MARGIN, max(s[1], t[1]) + MARGIN)
        near = [(i, j) for i, j in self.blocked if lo[0] <= i <= hi[0] and lo[1] <= j <= hi[1]]
        if not near:
            return None
        cost = np.ones((hi[0] - lo[0] + 1, hi[1] - lo[1] + 1))
        for i, j in self.visited:
            if lo[0] <= i <= hi[0] and lo[1] <= j <= hi[1]:
                cost[i - lo[0], j - lo[1]] = self.visited_cost
        for i, j in near:
            cost[i - lo[0], j - lo[1]] = np.inf
        start_ij, target_ij = (s[0] - lo[0], s[1] - lo[1]), (t[0] - lo[0], t[1] - lo[1])
        cost[start_ij] = self.visited_cost
        if not np.isfinite(cost[target_ij]):
            cost[target_ij] = 1.0  # a target inside a mark: get as near as the marks allow
        try:
            cells, _ = route_through_array(cost, start_ij, target_ij, fully_connected=True, geometric=True)
        except ValueError:  # walled in within the window
            return None
        ij = np.asarray(cells, dtype=np.float64) + np.asarray(lo, dtype=np.float64)
        return (ij + 0.5) * CELL

    def ahead_refused(self, x: float, y: float, heading: float) -> bool:
        """Would a MoveForward from here land in a cell a refused move marked?"""
        return self.cell(x + math.cos(heading), y + math.sin(heading)) in self.blocked

    def steer(self, position: tuple[float, float], heading: float, target: tuple[float, float], face: float) -> int:
        """The action toward ``target`` around the refused cells: turn when the way is more than
        ``face`` radians off the heading, or when the step ahead is one a refused move marked
        (turning toward the way); else MoveForward."""
        from nolo.actions import Action

        wx, wy = self.waypoint(position, target)
        bearing = math.atan2(wy - position[1], wx - position[0]) - heading
        bearing = math.atan2(math.sin(bearing), math.cos(bearing))
        if self.ahead_refused(*position, heading):
            # keep turning the way first chosen until the step ahead is free: turning back toward
            # the way would face the same refused step again (the grid path cuts corners that
            # 30-degree turns and whole steps cannot)
            if self.side is None:
                self.side = int(Action.TURN_LEFT if bearing >= 0 else Action.TURN_RIGHT)
            return self.side
        if self.side is not None:  # turned away from a refused step: take the free one now
            self.side = None
            if abs(bearing) <= math.pi / 2 + 1e-6:
                return int(Action.MOVE_FORWARD)
        if abs(bearing) > face:
            return int(Action.TURN_LEFT if bearing >= 0 else Action.TURN_RIGHT)
        return int(Action.MOVE_FORWARD)

    def waypoint(self, start: tuple[float, float], target: tuple[float, float], ahead: float = 1.5) -> tuple[float, float]:
        """Where to steer for now: ``ahead`` steps along the way around the refused cells, or
        the target itself when nothing known is in the way."""
        p = self.path(start, target)
        if p is None or len(p) < 2:
            return target
        d = np.r_[0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))]
        k = int(np.searchsorted(d, ahead))
        return tuple(p[min(k, len(p) - 1)])
