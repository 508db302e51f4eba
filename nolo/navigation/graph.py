"""A graph of the context video: where the camera went, with the revisits that close loops.

Nodes are the video's frames minus the repeats of blocked moves (a static pair shows one
place twice), each at its pseudo-odometry pose (nolo.navigation.odometry). Edges join

    consecutive nodes                     the walk itself
    revisits (loop closures)              nodes farther apart in time than `loop_min_gap` whose
                                          odometry puts them within `link_radius` steps
    visual loop closures (optional)       nodes the place model calls the same place, whatever
                                          the odometry says (add_closures)

and cost their distance in steps (at least `min_cost`). The walk was free space, so a path
along the graph is one a robot of the same size can drive; planning is one multi-source
Dijkstra from the goal nodes (scipy.sparse.csgraph), and following the predecessors from any
node leads to the nearest goal node.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree


@dataclass
class GraphConfig:
    """How the graph of a context video is built."""

    link_radius: float = 1.2
    """Nodes within this many steps of each other (by odometry) are joined (a revisit when far apart in time)."""
    loop_min_gap: int = 10
    """A join of nodes fewer frames apart than this along the walk is not counted as a loop closure."""
    min_cost: float = 0.25
    """The least cost of an edge, steps (two views of one spot still cost a little to go between)."""
    visual_threshold: float = 0.95
    """Visual loop closures: the place model's same-place probability needed."""


class ContextGraph:
    """Nodes, edges and planning over one context video; see the module docstring."""

    def __init__(self, poses: np.ndarray, frames: np.ndarray | None = None, cfg: GraphConfig | None = None):
        """``poses`` (M, 3) odometry poses of the node frames; ``frames`` (M,) their indices in the video."""
        self.cfg = cfg or GraphConfig()
        self.poses = np.asarray(poses, dtype=np.float64)
        if self.poses.ndim != 2 or self.poses.shape[1] != 3 or len(self.poses) < 2:
            raise ValueError(f"a graph needs (M >= 2, 3) poses, got shape {self.poses.shape}")
        self.frames = np.arange(len(self.poses)) if frames is None else np.asarray(frames, dtype=np.int64)
        self.n = len(self.poses)
        self.tree = cKDTree(self.poses[:, :2])
        src, dst = [np.arange(self.n - 1)], [np.arange(1, self.n)]
        pairs = self.tree.query_pairs(self.cfg.link_radius, output_type="ndarray")
        far = np.abs(pairs[:, 0] - pairs[:, 1]) >= self.cfg.loop_min_gap if len(pairs) else np.zeros(0, bool)
        self.loop_closures = pairs[far] if len(pairs) else np.zeros((0, 2), np.int64)
        if len(pairs):
            src.append(pairs[:, 0])
            dst.append(pairs[:, 1])
        self.visual_closures = np.zeros((0, 2), np.int64)
        self._src, self._dst = np.concatenate(src), np.concatenate(dst)
        self._fixed = np.full(len(self._src), np.nan)  # a cost that is not the odometric distance
        self._rebuild()

    @classmethod
    def from_labels(cls, actions: np.ndarray, static: np.ndarray | None, turn_degrees: float = 30.0,
                    cfg: GraphConfig | None = None) -> ContextGraph:
        """The graph of a video from its N-1 primitive action labels and static flags."""
        from nolo.navigation.odometry import dead_reckon

        poses = dead_reckon(actions, static, turn_degrees)
        static = np.zeros(len(actions), bool) if static is None else np.asarray(static, bool)
        keep = np.concatenate([[0], np.flatnonzero(~static) + 1])  # a blocked move repeats its frame
        return cls(poses[keep], keep, cfg)

    def add_closures(self, pairs: np.ndarray) -> int:
        """Join node pairs (L, 2) seen to be the same place (visual loop closures), whatever the
        odometry says (it drifts on real videos), at the least edge cost."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.visual_closures = pairs
        if len(pairs):
            self._src = np.concatenate([self._src, pairs[:, 0]])
            self._dst = np.concatenate([self._dst, pairs[:, 1]])
            self._fixed = np.concatenate([self._fixed, np.full(len(pairs), self.cfg.min_cost)])
            self._rebuild()
        return len(pairs)

    def _rebuild(self) -> None:
        d = np.hypot(*(self.poses[self._src, :2] - self.poses[self._dst, :2]).T)
        cost = np.where(np.isnan(self._fixed), np.maximum(d, self.cfg.min_cost), self._fixed)
        self.adjacency = _min_duplicates(self._src, self._dst, cost, self.n)

    @property
    def num_edges(self) -> int:
        return int(self.adjacency.nnz // 2)

    def plan(self, goal_nodes, goal_costs=None) -> tuple[np.ndarray, np.ndarray]:
        """Cost to the nearest goal node from every node and each node's next node toward it
        (-1 at a goal node or where no goal is reachable). ``goal_costs`` start each goal node
        with a cost (e.g. less confident goals farther away)."""
        goal_nodes = np.asarray(goal_nodes, dtype=np.int64)
        if len(goal_nodes) == 0:
            raise ValueError("plan needs at least one goal node")
        adjacency = self.adjacency
        if goal_costs is None:
            dist, pred, _ = dijkstra(adjacency, directed=False, indices=goal_nodes, min_only=True,
                                     return_predecessors=True)
            return dist, pred
        goal_costs = np.asarray(goal_costs, dtype=np.float64)
        if goal_costs.shape != goal_nodes.shape or not np.all(np.isfinite(goal_costs) & (goal_costs >= 0)):
            raise ValueError(f"plan needs one finite cost >= 0 per goal node, got {goal_costs}")
        # a virtual source joined to every goal node by its start cost
        n = self.n
        extra = coo_matrix((goal_costs + 1e-9, (np.full(len(goal_nodes), n), goal_nodes)), shape=(n + 1, n + 1))
        adj = adjacency.copy()
        adj.resize((n + 1, n + 1))
        adj = (adj + extra + extra.T).tocsr()
        dist, pred = dijkstra(adj, directed=False, indices=n, return_predecessors=True)
        pred = np.where(pred == n, -1, pred)
        return dist[:n], pred[:n]

    def nearest(self, xy, k: int = 1):
        """The node(s) nearest a position (steps) and their distances."""
        d, i = self.tree.query(np.asarray(xy, float)[:2], k=k)
        return i, d

    def waypoint(self, node: int, pred: np.ndarray, lookahead: float) -> int:
        """The node on the way to the goal that is `lookahead` steps of path ahead of ``node``
        (or the goal node, if it is nearer)."""
        travelled, cur = 0.0, int(node)
        for _ in range(self.n):
            nxt = int(pred[cur])
            if nxt < 0:
                return cur
            travelled += float(np.hypot(*(self.poses[nxt, :2] - self.poses[cur, :2])))
            cur = nxt
            if travelled >= lookahead:
                return cur
        return cur


def _min_duplicates(src: np.ndarray, dst: np.ndarray, cost: np.ndarray, n: int):
    """A symmetric CSR matrix with the least cost of every (i, j) edge given more than once."""
    i = np.concatenate([src, dst])
    j = np.concatenate([dst, src])
    c = np.concatenate([cost, cost])
    keep = i != j
    i, j, c = i[keep], j[keep], c[keep]
    order = np.lexsort((c, j, i))
    i, j, c = i[order], j[order], c[order]
    first = np.ones(len(i), bool)
    first[1:] = (i[1:] != i[:-1]) | (j[1:] != j[:-1])
    return coo_matrix((c[first], (i[first], j[first])), shape=(n, n)).tocsr()
