"""Where on the map is the robot? Monte Carlo localisation over the context graph.

One view rarely says where the robot is: rooms of one house look alike, and the place model
scores the right node first for few single views. Views over several steps, with the robot's
own moves between them, do: a particle is a hypothesis of the robot's pose on the map, moved
by every executed action exactly as the robot moved (a blocked MoveForward, seen as an
unchanged frame, moves nothing), and weighted each step by how well the view matches the
nodes near it.

* Particles start at every node's pose, with the node's heading and one turn either side.
* Headings live on the turn lattice (multiples of the turn angle from the video's first
  frame), as the robot's own turns do.
* The view's match with node n is P(at most `match_steps` steps between them) from the place
  model; a particle's likelihood is the best match of the nodes within `radius` steps of its
  pose, falling off with the distance (Gaussian) and halved one turn off the node's heading (a
  look-up in a grid filled once per step), plus a floor, so that one bad view cannot kill the
  right hypothesis.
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

LOCALISER_METHODS = ("hypotheses", "mcl")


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
    method: str = "hypotheses"
    """"hypotheses" (`ParticleLocaliser`: one fixed hypothesis per node and heading, moved
    exactly, leaky log weights, the worst restarted at random nodes) or "mcl"
    (`MonteCarloLocaliser`: particles resampled by weight with motion noise, and new ones
    drawn from the nodes the view matches when the particles explain the views poorly)."""
    particles: int = 3000
    """"mcl": number of particles."""
    motion_noise: float = 0.15
    """"mcl": standard deviation of each forward move's error, steps (along and across); it
    lets the particles fit a map whose poses are a little off."""
    inject: float = 0.01
    """"mcl": share of the particles drawn from the view's best-matching nodes every step."""
    inject_max: float = 0.25
    """"mcl": the most drawn in one step when the views have been explained much worse of late
    than over the long run (Augmented MCL: 1 - fast / slow average likelihood)."""


class ParticleLocaliser:
    def __init__(self, node_poses: np.ndarray, turn: float, cfg: LocaliserConfig | None = None,
                 rng: np.random.Generator | None = None):
        self.cfg = cfg or LocaliserConfig()
        self.turn = float(turn)
        self.bins = max(1, int(round(2 * math.pi / self.turn)))
        self.rng = rng or np.random.default_rng(0)
        self.node_xy = np.asarray(node_poses, float)[:, :2]
        self.node_bin = np.mod(np.rint(np.asarray(node_poses, float)[:, 2] / self.turn).astype(np.int64), self.bins)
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
        self.reset()

    def reset(self) -> None:
        n = len(self.node_xy)
        offsets = np.repeat(np.array([-1, 0, 1]), n)
        nodes = np.tile(np.arange(n), 3)
        self.x, self.y = self.node_xy[nodes, 0].copy(), self.node_xy[nodes, 1].copy()
        self.h = np.mod(self.node_bin[nodes] + offsets, self.bins)
        self.logw = np.zeros(len(nodes))
        self.steps = 0

    def move(self, action: int, blocked: bool) -> None:
        """Apply one executed action to every particle."""
        if action == Action.MOVE_FORWARD and not blocked:
            a = self.h * self.turn
            self.x += np.cos(a)
            self.y += np.sin(a)
        elif action == Action.TURN_LEFT:
            self.h = np.mod(self.h + 1, self.bins)
        elif action == Action.TURN_RIGHT:
            self.h = np.mod(self.h - 1, self.bins)

    def likelihood(self, match: np.ndarray) -> np.ndarray:
        """Per particle: the best match of the nodes near its pose and heading (before the floor)."""
        cfg = self.cfg
        grid = np.zeros(self.shape[0] * self.shape[1] * self.bins)
        match = np.asarray(match, float)
        some = np.flatnonzero(match)
        if 4 * len(some) < len(match):  # the nodes that match at all, alone: the same grid, 10x faster
            np.maximum.at(grid, self.node_cells[some].ravel(), (match[some, None] * self.node_weight).ravel())
        else:
            grid[self.cover_cells] = np.maximum.reduceat(match[self.cover_node] * self.cover_weight, self.cover_starts)
        ix = np.floor((self.x - self.lo[0]) / cfg.cell).astype(np.int64)
        iy = np.floor((self.y - self.lo[1]) / cfg.cell).astype(np.int64)
        inside = (ix >= 0) & (ix < self.shape[0]) & (iy >= 0) & (iy < self.shape[1])
        like = np.zeros(len(self.x))
        like[inside] = grid[(ix[inside] * self.shape[1] + iy[inside]) * self.bins + self.h[inside]]
        return like

    def observe(self, match: np.ndarray) -> None:
        """Weigh every particle by the view's per-node match probabilities (N,)."""
        cfg = self.cfg
        like = self.likelihood(match)
        self.logw = cfg.memory * self.logw + np.log(like + cfg.floor)
        self.steps += 1
        k = int(cfg.reseed * len(self.x))
        if k:
            worst = np.argpartition(self.logw, k)[:k]
            nodes = self.rng.integers(len(self.node_xy), size=k)
            self.x[worst], self.y[worst] = self.node_xy[nodes, 0], self.node_xy[nodes, 1]
            self.h[worst] = np.mod(self.node_bin[nodes] + self.rng.integers(-1, 2, size=k), self.bins)
            self.logw[worst] = np.median(self.logw)

    def estimate(self) -> tuple[tuple[float, float, float], float]:
        """The best particle's pose (x, y, heading) and its log-weight margin over the best rival."""
        b = int(np.argmax(self.logw))
        far = np.hypot(self.x - self.x[b], self.y - self.y[b]) > self.cfg.radius
        margin = float(self.logw[b] - self.logw[far].max()) if far.any() else float("inf")
        return (float(self.x[b]), float(self.y[b]), float(self.h[b] * self.turn)), margin


class MonteCarloLocaliser(ParticleLocaliser):
    """Monte Carlo localisation on the same map and likelihood (Thrun et al., Probabilistic
    Robotics, Table 8.3: Augmented MCL).

    * Particles are drawn at the nodes (position jittered by one step, the node's heading or
      one turn either side), and after every move carry the robot's exact move plus
      `motion_noise`: a cloud that can settle where the map's poses are a little off.
    * Weights multiply by each view's likelihood (`likelihood` plus `floor`); when the
      effective sample size falls under half the particles they are resampled (low
      variance), so the cloud gathers on the hypotheses the views keep supporting.
    * Each step `inject` of the particles, and up to `inject_max` when the recent views are
      explained much worse than usual (a lost robot), are replaced by particles drawn at the
      nodes in proportion to the view's match (sensor resetting).
    * The estimate is the heaviest cell (`radius` steps, one heading): the weighted mean of
      its particles; the margin is the log of its weight over the heaviest cell farther than
      `radius` steps (the same scale as `ParticleLocaliser`'s log-weight margin).
    """

    def reset(self) -> None:
        cfg = self.cfg
        nodes = self.rng.integers(len(self.node_xy), size=cfg.particles)
        self._place(np.arange(cfg.particles), nodes)
        self.logw = np.full(cfg.particles, -math.log(cfg.particles))
        self.w_slow = self.w_fast = None
        self.steps = 0

    def _place(self, idx: np.ndarray, nodes: np.ndarray) -> None:
        if not hasattr(self, "x") or len(self.x) != self.cfg.particles:
            self.x, self.y = np.zeros(self.cfg.particles), np.zeros(self.cfg.particles)
            self.h = np.zeros(self.cfg.particles, dtype=np.int64)
        jitter = self.rng.uniform(-0.5, 0.5, (len(idx), 2))
        self.x[idx] = self.node_xy[nodes, 0] + jitter[:, 0]
        self.y[idx] = self.node_xy[nodes, 1] + jitter[:, 1]
        self.h[idx] = np.mod(self.node_bin[nodes] + self.rng.integers(-1, 2, size=len(idx)), self.bins)

    def move(self, action: int, blocked: bool) -> None:
        if action == Action.MOVE_FORWARD and not blocked:
            a = self.h * self.turn
            n = self.rng.normal(0.0, self.cfg.motion_noise, (2, len(a)))
            self.x += np.cos(a) * (1 + n[0]) - np.sin(a) * n[1]
            self.y += np.sin(a) * (1 + n[0]) + np.cos(a) * n[1]
        elif action == Action.TURN_LEFT:
            self.h = np.mod(self.h + 1, self.bins)
        elif action == Action.TURN_RIGHT:
            self.h = np.mod(self.h - 1, self.bins)

    def observe(self, match: np.ndarray) -> None:
        cfg = self.cfg
        match = np.asarray(match, float)
        like = self.likelihood(match) + cfg.floor
        logw = cfg.memory * self.logw + np.log(like)
        logw -= logw.max()
        w = np.exp(logw)
        # Augmented MCL: how well the particles explained this view, fast and slow averages
        mean_like = float((w * like).sum() / w.sum())
        if self.w_slow is None:
            self.w_slow = self.w_fast = mean_like
        self.w_slow += 0.05 * (mean_like - self.w_slow)
        self.w_fast += 0.5 * (mean_like - self.w_fast)
        w /= w.sum()
        n = len(w)
        if 1.0 / float((w * w).sum()) < n / 2:  # low-variance resampling
            picks = np.searchsorted(np.cumsum(w), (self.rng.random() + np.arange(n)) / n).clip(0, n - 1)
            self.x, self.y, self.h = self.x[picks], self.y[picks], self.h[picks]
            w = np.full(n, 1.0 / n)
        share = cfg.inject + cfg.inject_max * max(0.0, 1.0 - self.w_fast / self.w_slow)
        k = int(round(min(share, cfg.inject + cfg.inject_max) * n))
        total = match.sum()
        if k and total > 0:
            idx = self.rng.choice(n, size=k, replace=False)
            self._place(idx, self.rng.choice(len(match), size=k, p=match / total))
            w[idx] = 1.0 / n
            w /= w.sum()
        self.logw = np.log(w)
        self.steps += 1

    def estimate(self) -> tuple[tuple[float, float, float], float]:
        r = self.cfg.radius
        w = np.exp(self.logw - self.logw.max())
        cx, cy = np.floor(self.x / r).astype(np.int64), np.floor(self.y / r).astype(np.int64)
        keys, inverse = np.unique(np.stack([cx, cy, self.h]), axis=1, return_inverse=True)
        inverse = inverse.ravel()
        mass = np.bincount(inverse, weights=w)
        best = int(np.argmax(mass))
        mine = inverse == best
        x = float((self.x[mine] * w[mine]).sum() / w[mine].sum())
        y = float((self.y[mine] * w[mine]).sum() / w[mine].sum())
        centres = (keys[:2].T + 0.5) * r
        far = np.hypot(centres[:, 0] - x, centres[:, 1] - y) > 1.5 * r
        margin = float(np.log(mass[best] / mass[far].max())) if far.any() else float("inf")
        return (x, y, float(keys[2, best] * self.turn)), margin


def make_localiser(node_poses: np.ndarray, turn: float, cfg: LocaliserConfig | None = None,
                   rng: np.random.Generator | None = None) -> ParticleLocaliser:
    """The localiser `cfg.method` names."""
    cfg = cfg or LocaliserConfig()
    if cfg.method not in LOCALISER_METHODS:
        raise ValueError(f"localiser.method must be one of {', '.join(LOCALISER_METHODS)}, got {cfg.method!r}")
    kind = MonteCarloLocaliser if cfg.method == "mcl" else ParticleLocaliser
    return kind(node_poses, turn, cfg, rng)
