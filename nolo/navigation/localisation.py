"""Where on the map is the robot? Monte Carlo localisation over the context graph.

One view rarely says where the robot is: rooms of one house look alike, and the place model
scores the right node first for few single views. Views over several steps, with the robot's
own moves between them, do: a particle is a hypothesis of the robot's pose on the map, moved
by every executed action exactly as the robot moved (a blocked MoveForward, seen as an
unchanged frame, moves nothing), and weighted each step by how well the view matches the
nodes near it.

* Particles start at every node's pose, with the node's heading and one turn either side
  (`headings`).
* Headings live on the turn lattice (multiples of the turn angle from the video's first
  frame), as the robot's own turns do.
* The view's match with node n is P(at most `match_steps` steps between them) from the place
  model; a particle's likelihood is the best match of the nodes within `radius` steps of its
  pose, falling off with the distance (Gaussian) and halved one turn off the node's heading (a
  look-up in a grid filled once per step), plus a floor, so that one bad view cannot kill the
  right hypothesis.
* A forward move the robot found refused weighs down the particles whose step ahead lies on
  the walk, where the video went through (`bump`): they say the way was open.
* Log weights are a leaky sum (`memory`): old evidence fades, so the filter can move on.
* Each step the worst `reseed` share of particles restart at random nodes (relocalisation
  when lost: the robot may have entered the mapped part of the house only now).
* The estimate is the best particle; its confidence the log-weight margin over the best
  particle farther than `radius` steps from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nolo.actions import Action


@dataclass
class LocaliserConfig:
    """How particles are weighted and kept."""

    match_steps: int = 2
    """A view matches a node when the place model puts them at most this many steps apart."""
    radius: float = 1.5
    """A particle is explained by the nodes within this many steps of it (and one turn)."""
    floor: float = 0.05
    """Added to every likelihood: no single view rules a hypothesis out."""
    memory: float = 0.9
    """Log weights decay by this factor each step before the new evidence is added."""
    reseed: float = 0.02
    """Share of the particles restarted at random nodes each step."""
    confident: float = 2.0
    """Log-weight margin over the best rival (farther than `radius`) needed to call the robot localised."""
    cell: float = 0.5
    """Grid cell of the likelihood look-up, steps."""
    headings: int = 1
    """Particles start (and restart) at every node's pose with the node's heading and this many
    turns either side of it (at half a circle's turns or more: every heading). Measured over 3
    seeds: 0 reaches 242 of 378 apartments goals, 1 241; every heading 23 against 27 of 45
    (docs/results.md)."""
    bump: float = 0.05
    """Likelihood of a refused forward move for a particle whose step ahead lies on the walk (the
    video went through there, so the way was open): below 1 the particles that a bump
    contradicts lose weight, and a robot steered into a wall by a wrong pose is placed again
    sooner. 1: off. At 0.05 against off, over 3 seeds: 82 against 78 of the README's 135 random
    starts, 82 against 79 of 135 held-out ones, 115 against 110 trajectory starts, 57 against 53
    of 108 unseen-layout starts (docs/results.md)."""


def check_localiser(cfg: LocaliserConfig) -> None:
    """A one-line ValueError for a setting the localiser cannot run with."""
    if not 0 < cfg.bump <= 1:
        raise ValueError(f"localiser.bump must be in (0, 1] (1: off), got {cfg.bump}")
    if cfg.headings < 0:
        raise ValueError(f"localiser.headings must be >= 0 turns, got {cfg.headings}")


class ParticleLocaliser:
    def __init__(self, node_poses: np.ndarray, turn: float, cfg: LocaliserConfig | None = None,
                 rng: np.random.Generator | None = None):
        self.cfg = cfg or LocaliserConfig()
        check_localiser(self.cfg)
        self.turn = float(turn)
        self.bins = max(1, int(round(2 * math.pi / self.turn)))
        self.rng = rng or np.random.default_rng(0)
        self.node_xy = np.asarray(node_poses, float)[:, :2]
        self.node_bin = np.mod(np.rint(np.asarray(node_poses, float)[:, 2] / self.turn).astype(np.int64), self.bins)
        k = min(int(self.cfg.headings), self.bins // 2)
        self.offsets = np.arange(-k, k + 1)[-self.bins:]  # heading bins tried around a node's (-k and k: one bin at half a circle)
        c = self.cfg.cell
        self.lo = self.node_xy.min(0) - 2 * self.cfg.radius
        self.shape = tuple(np.ceil((self.node_xy.max(0) + 2 * self.cfg.radius - self.lo) / c).astype(int) + 1)
        # which grid cells and heading bins each node explains
        r = int(math.ceil(self.cfg.radius / c))
        dx, dy = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
        disk = (np.hypot(dx, dy) * c <= self.cfg.radius)
        dx, dy = dx[disk], dy[disk]
        base = np.floor((self.node_xy - self.lo) / c).astype(np.int64)
        cx = (base[:, None, 0] + dx[None]).ravel()
        cy = (base[:, None, 1] + dy[None]).ravel()
        # a Gaussian fall-off with the distance from the node's cell, and half weight one turn off
        near = np.tile(np.exp(-0.5 * (np.hypot(dx, dy) * c / (0.5 * self.cfg.radius)) ** 2), len(self.node_xy))
        node = np.repeat(np.arange(len(self.node_xy)), len(dx))
        cover, cover_node, cover_weight = [], [], []
        for off, w in ((-1, 0.5), (0, 1.0), (1, 0.5)):
            hb = np.mod(self.node_bin[node] + off, self.bins)
            cover.append((cx * self.shape[1] + cy) * self.bins + hb)
            cover_node.append(node)
            cover_weight.append(w * near)
        cover, cover_node, cover_weight = np.concatenate(cover), np.concatenate(cover_node), np.concatenate(cover_weight)
        # per node (N, 3 x disk): what a view matching only a few nodes fills (NavigatorConfig.view_candidates)
        n = len(self.node_xy)
        self.node_cells = cover.reshape(3, n, -1).transpose(1, 0, 2).reshape(n, -1)
        self.node_weight = cover_weight.reshape(3, n, -1)[:, 0].ravel()
        # sorted by grid entry, so that each entry's best match is one reduceat (np.maximum.at is 5x slower)
        order = np.argsort(cover, kind="stable")
        self.cover_node, self.cover_weight = cover_node[order], cover_weight[order]
        cover = cover[order]
        first = np.flatnonzero(np.concatenate([[True], cover[1:] != cover[:-1]]))
        self.cover_cells, self.cover_starts = cover[first], first
        self.walked = self._walked_cells() if self.cfg.bump < 1 else None
        self.reset()

    def _walked_cells(self) -> np.ndarray:
        """(grid) True in the cells the walk passed through: its nodes and the straight moves
        between consecutive ones (a step or two apart), sampled every quarter step."""
        xy = self.node_xy
        d = np.diff(xy, axis=0)
        moves = np.hypot(*d.T) <= 2.0
        points = [xy] + [xy[:-1][moves] + t * d[moves] for t in (0.25, 0.5, 0.75)]
        cells = np.floor((np.concatenate(points) - self.lo) / self.cfg.cell).astype(np.int64)
        walked = np.zeros(self.shape, dtype=bool)
        walked[cells[:, 0], cells[:, 1]] = True
        return walked

    def reset(self) -> None:
        n = len(self.node_xy)
        offsets = np.repeat(self.offsets, n)
        nodes = np.tile(np.arange(n), len(self.offsets))
        self.x, self.y = self.node_xy[nodes, 0].copy(), self.node_xy[nodes, 1].copy()
        self.h = np.mod(self.node_bin[nodes] + offsets, self.bins)
        self.logw = np.zeros(len(nodes))
        self.steps = 0

    def _cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Grid cell (ix, iy) of each point, and whether it lies on the grid."""
        ix = np.floor((x - self.lo[0]) / self.cfg.cell).astype(np.int64)
        iy = np.floor((y - self.lo[1]) / self.cfg.cell).astype(np.int64)
        return ix, iy, (ix >= 0) & (ix < self.shape[0]) & (iy >= 0) & (iy < self.shape[1])

    def move(self, action: int, blocked: bool) -> None:
        """Apply one executed action to every particle (and, with `bump`, weigh a refused move)."""
        if action == Action.MOVE_FORWARD and blocked and self.walked is not None:
            a = self.h * self.turn
            ix, iy, inside = self._cells(self.x + np.cos(a), self.y + np.sin(a))
            contradicted = np.zeros(len(self.x), dtype=bool)
            contradicted[inside] = self.walked[ix[inside], iy[inside]]
            self.logw[contradicted] += math.log(self.cfg.bump)
        if action == Action.MOVE_FORWARD and not blocked:
            a = self.h * self.turn
            self.x += np.cos(a)
            self.y += np.sin(a)
        elif action == Action.TURN_LEFT:
            self.h = np.mod(self.h + 1, self.bins)
        elif action == Action.TURN_RIGHT:
            self.h = np.mod(self.h - 1, self.bins)

    def observe(self, match: np.ndarray) -> None:
        """Weigh every particle by the view's per-node match probabilities (N,)."""
        cfg = self.cfg
        grid = np.zeros(self.shape[0] * self.shape[1] * self.bins)
        match = np.asarray(match, float)
        some = np.flatnonzero(match)
        if 4 * len(some) < len(match):  # the nodes that match at all, alone: the same grid, 10x faster
            np.maximum.at(grid, self.node_cells[some].ravel(), (match[some, None] * self.node_weight).ravel())
        else:
            grid[self.cover_cells] = np.maximum.reduceat(match[self.cover_node] * self.cover_weight, self.cover_starts)
        ix, iy, inside = self._cells(self.x, self.y)
        like = np.zeros(len(self.x))
        like[inside] = grid[(ix[inside] * self.shape[1] + iy[inside]) * self.bins + self.h[inside]]
        self.logw = cfg.memory * self.logw + np.log(like + cfg.floor)
        self.steps += 1
        k = int(cfg.reseed * len(self.x))
        if k:
            worst = np.argpartition(self.logw, k)[:k]
            nodes = self.rng.integers(len(self.node_xy), size=k)
            self.x[worst], self.y[worst] = self.node_xy[nodes, 0], self.node_xy[nodes, 1]
            self.h[worst] = np.mod(self.node_bin[nodes] + self.offsets[self.rng.integers(len(self.offsets), size=k)], self.bins)
            self.logw[worst] = np.median(self.logw)

    def estimate(self) -> tuple[tuple[float, float, float], float]:
        """The best particle's pose (x, y, heading) and its log-weight margin over the best rival."""
        b = int(np.argmax(self.logw))
        far = np.hypot(self.x - self.x[b], self.y - self.y[b]) > self.cfg.radius
        margin = float(self.logw[b] - self.logw[far].max()) if far.any() else float("inf")
        return (float(self.x[b]), float(self.y[b]), float(self.h[b] * self.turn)), margin
