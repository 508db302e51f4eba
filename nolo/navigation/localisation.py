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
    """Grid cell of the likelihood look-up (and of the vote grid), steps."""
    kind: str = "particles"
    """"particles" (`ParticleLocaliser`) or "votes" (`VoteLocaliser`: votes over the transform
    from the robot's own odometry to the map)."""
    vote_top: int = 8
    """Votes: the view's best-matching nodes that vote each step."""
    vote_sigma: float = 1.0
    """Votes: spread of each vote, steps (how near a matching view stands to its node)."""
    vote_turn_share: float = 0.25
    """Votes: weight of the transforms one turn either side of a matching node's heading."""
    vote_decay: float = 0.995
    """Votes: each step's votes fade by this factor a step (the map's own drift)."""
    vote_confident: float = 1.0
    """Votes: log ratio of the best transform's votes to its best rival's needed to call the robot localised."""
    vote_follow: bool = True
    """Votes: the navigator takes every confident estimate (else it keeps carrying its own
    pose until the estimate confidently disagrees for a few steps, as with particles)."""
    vote_reach: float = 120.0
    """Votes: how far from its start, steps, the robot may walk and stay placed."""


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
        self.cover, self.cover_node = np.concatenate(cover), np.concatenate(cover_node)
        self.cover_weight = np.concatenate(cover_weight)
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

    def observe(self, match: np.ndarray) -> None:
        """Weigh every particle by the view's per-node match probabilities (N,)."""
        cfg = self.cfg
        grid = np.zeros(self.shape[0] * self.shape[1] * self.bins)
        np.maximum.at(grid, self.cover, np.asarray(match, float)[self.cover_node] * self.cover_weight)
        ix = np.floor((self.x - self.lo[0]) / cfg.cell).astype(np.int64)
        iy = np.floor((self.y - self.lo[1]) / cfg.cell).astype(np.int64)
        inside = (ix >= 0) & (ix < self.shape[0]) & (iy >= 0) & (iy < self.shape[1])
        like = np.zeros(len(self.x))
        like[inside] = grid[(ix[inside] * self.shape[1] + iy[inside]) * self.bins + self.h[inside]]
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


class VoteLocaliser:
    """Where the robot's own frame lies on the map: votes over rigid transforms.

    In closed loop the robot knows its own moves exactly (every step and turn it executed, and
    which forward moves were refused), so its own dead-reckoned pose (x, y, heading bin) is off
    the map's frame by one fixed transform: a rotation by a whole number of turns and a
    translation. A view that matches node n says "the robot is near n's pose, facing its way",
    which gives one transform; every step's matches vote for theirs (weighted by the match,
    splatted with a Gaussian of `vote_sigma` steps, one turn either side at `vote_turn_share`), and
    the votes add up over the whole episode (fading by `vote_decay` a step). Right matches agree
    on one transform wherever the robot has been; wrong ones scatter. Unlike particles seeded at
    the nodes, the hypotheses come from the matches themselves, so a robot that started off the
    walk is placed as soon as it has matched the walk a few times, and stays placed (the pose
    off the walk is the transform applied to its own odometry).

    The estimate is the best transform applied to the own pose; its confidence the log ratio
    of the best vote to the best transform that puts the robot farther than `radius` steps
    (and three `vote_sigma`) away. Same interface as `ParticleLocaliser`.
    """

    POOL = 4

    def __init__(self, node_poses: np.ndarray, turn: float, cfg: LocaliserConfig | None = None,
                 rng: np.random.Generator | None = None):
        self.cfg = cfg or LocaliserConfig()
        self.turn = float(turn)
        self.bins = max(1, int(round(2 * math.pi / self.turn)))
        self.rng = rng or np.random.default_rng(0)
        poses = np.asarray(node_poses, float)
        self.node_xy = poses[:, :2]
        self.node_bin = np.mod(np.rint(poses[:, 2] / self.turn).astype(np.int64), self.bins)
        c = self.cfg.cell
        # translations t = node - R own: the map's extent plus as far as the robot may walk from its start
        reach = float(np.abs(self.node_xy).max()) + self.cfg.vote_reach
        self.lo = -reach
        self.size = int(math.ceil(2 * reach / c)) + 1
        r = int(math.ceil(2.5 * self.cfg.vote_sigma / c))
        dx, dy = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
        self.kernel_dx, self.kernel_dy = dx.ravel(), dy.ravel()
        self.kernel = np.exp(-0.5 * (np.hypot(self.kernel_dx, self.kernel_dy) * c / self.cfg.vote_sigma) ** 2)
        angles = np.arange(self.bins) * self.turn
        self.cos, self.sin = np.cos(angles), np.sin(angles)
        self.votes = np.zeros((self.bins, self.size, self.size), np.float32)
        # the largest vote in each POOL x POOL block: where the rival is looked for
        self.coarse = np.zeros((self.bins, -(-self.size // self.POOL), -(-self.size // self.POOL)), np.float32)
        self.reset()

    def reset(self) -> None:
        self.votes.fill(0.0)
        self.coarse.fill(0.0)
        self.best = (0, 0, 0)  # the largest vote's cell: votes only grow (fading is the scale), so it is kept as they come
        self.scale = 1.0  # new votes count 1 / decay^t: fading without touching the whole grid
        self.own = np.zeros(2)
        self.own_bin = 0
        self.steps = 0

    def move(self, action: int, blocked: bool) -> None:
        if action == Action.MOVE_FORWARD and not blocked:
            a = self.own_bin * self.turn
            self.own += (math.cos(a), math.sin(a))
        elif action == Action.TURN_LEFT:
            self.own_bin = (self.own_bin + 1) % self.bins
        elif action == Action.TURN_RIGHT:
            self.own_bin = (self.own_bin - 1) % self.bins

    def _translation(self, rot: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """t = xy - R(rot) own, per row."""
        ox, oy = self.own
        return np.stack([xy[:, 0] - (self.cos[rot] * ox - self.sin[rot] * oy),
                         xy[:, 1] - (self.sin[rot] * ox + self.cos[rot] * oy)], 1)

    def observe(self, match: np.ndarray) -> None:
        cfg = self.cfg
        match = np.asarray(match, float)
        k = min(cfg.vote_top, len(match))
        top = np.argpartition(-match, k - 1)[:k]
        total = float(match[top].sum())
        self.steps += 1
        self.scale /= cfg.vote_decay
        if total <= 0:
            return
        # a view's vote: its matches as a distribution, times how well it matches at all
        w = match[top] / total * float(match[top].max()) * self.scale
        rots, nodes, weights = [], [], []
        side = cfg.vote_turn_share
        for off, share in ((-1, side), (0, 1.0), (1, side)):
            rots.append(np.mod(self.node_bin[top] - self.own_bin + off, self.bins))
            nodes.append(top)
            weights.append(share * w)
        rot, node, weight = np.concatenate(rots), np.concatenate(nodes), np.concatenate(weights)
        t = self._translation(rot, self.node_xy[node])
        base = np.rint((t - self.lo) / cfg.cell).astype(np.int64)
        ix = (base[:, None, 0] + self.kernel_dx[None]).ravel()
        iy = (base[:, None, 1] + self.kernel_dy[None]).ravel()
        val = (weight[:, None] * self.kernel[None]).ravel()
        rr = np.repeat(rot, len(self.kernel))
        ok = (ix >= 0) & (ix < self.size) & (iy >= 0) & (iy < self.size)
        rr, ix, iy = rr[ok], ix[ok], iy[ok]
        np.add.at(self.votes, (rr, ix, iy), val[ok].astype(np.float32))
        now = self.votes[rr, ix, iy]
        np.maximum.at(self.coarse, (rr, ix // self.POOL, iy // self.POOL), now)
        k = int(np.argmax(now))
        if now[k] > self.votes[self.best]:
            self.best = (int(rr[k]), int(ix[k]), int(iy[k]))
        if self.scale > 1e20:  # keep the numbers finite: rescale everything now and then
            self.votes /= self.scale
            self.coarse /= self.scale
            self.scale = 1.0

    def _pose(self, rot: int, ix: int, iy: int) -> tuple[float, float, float]:
        tx, ty = self.lo + ix * self.cfg.cell, self.lo + iy * self.cfg.cell
        ox, oy = self.own
        x = self.cos[rot] * ox - self.sin[rot] * oy + tx
        y = self.sin[rot] * ox + self.cos[rot] * oy + ty
        return float(x), float(y), float(((self.own_bin + rot) % self.bins) * self.turn)

    def estimate(self) -> tuple[tuple[float, float, float], float]:
        rot, ix, iy = self.best
        best = float(self.votes[rot, ix, iy])
        pose = self._pose(rot, ix, iy)
        if best <= 0:
            return pose, 0.0
        # the rival: the best transform placing the robot farther than `radius` (and beyond the
        # best vote's own spread) from the estimate; for rotation r, those near it have t within
        # that distance of pose - R(r) own. Looked for block by block (a block touching the
        # disk counts as near).
        centres = self._translation(np.arange(self.bins), np.tile(np.asarray(pose[:2]), (self.bins, 1)))
        c, P = self.cfg.cell, self.POOL
        rad = max(self.cfg.radius, 3 * self.cfg.vote_sigma) / c
        lo = np.floor(((centres - self.lo) / c - rad) / P).astype(int).clip(0, self.coarse.shape[1])
        hi = (np.floor(((centres - self.lo) / c + rad) / P).astype(int) + 1).clip(0, self.coarse.shape[1])
        saved = []
        for r in range(self.bins):
            xs, ys = slice(lo[r, 0], hi[r, 0]), slice(lo[r, 1], hi[r, 1])
            saved.append((xs, ys, self.coarse[r, xs, ys].copy()))
            self.coarse[r, xs, ys] = 0.0
        rival = float(self.coarse.max())
        for r, (xs, ys, v) in enumerate(saved):
            self.coarse[r, xs, ys] = v
        margin = math.log(best / rival) if rival > 0 else float("inf")
        return pose, margin

