"""Floor-plan geometry of a scene: walls, distances to objects, free space, geodesics.

Pure numpy / scipy / scikit-image (no rendering), so the evaluator and tests use it freely.

Definitions used everywhere in nolo:

* distance to an object = distance from the agent's centre (on the floor plane) to the
  object's surface: its footprint circle (centre distance minus footprint radius) for floor
  objects, the painting's segment on the wall for paintings. Never negative.
* success region of an object = the free poses whose distance to it is <= success_distance
  (1.0 m). Success itself also requires the object to be visible (see SimulatorConfig).
* geodesic distance = length of the shortest collision-free path of the agent's centre,
  on an occupancy grid of free space inflated by the agent radius (cells of `cell` metres),
  found with SciPy's multi-source Dijkstra (`scipy.sparse.csgraph.dijkstra`). Moves go to
  the 16 neighbours (including knight moves, whose two side cells must be free too), which
  keeps the grid's length error under 3 % in any direction (8 neighbours: up to 8 %).
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from nolo.simulator.protocol import Pose
from nolo.simulator.scenes import SceneSpec


def wall_segments(spec: SceneSpec) -> np.ndarray:
    """(K, 2, 2) wall segments [(x0, z0), (x1, z1)]: room edges minus doorway openings."""
    segs = []
    for i, r in enumerate(spec.rooms):
        edges = [  # (axis, at, lo, hi)
            ("x", r.min_x, r.min_z, r.max_z),
            ("x", r.max_x, r.min_z, r.max_z),
            ("z", r.min_z, r.min_x, r.max_x),
            ("z", r.max_z, r.min_x, r.max_x),
        ]
        for axis, at, lo, hi in edges:
            gaps = sorted(
                (d.lo, d.hi)
                for d in spec.doors
                if i in (d.room_a, d.room_b) and d.axis == axis and abs(d.at - at) < 1e-6 and d.lo < hi and d.hi > lo
            )
            start = lo
            for g0, g1 in gaps + [(hi, hi)]:
                if g0 - start > 1e-6:
                    a, b = (at, start), (at, g0)
                    if axis == "z":
                        a, b = (start, at), (g0, at)
                    segs.append((a, b))
                start = max(start, g1)
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)


def _point_segment_distance(px, pz, a, b):
    """Distance from points (px, pz) (any shape) to the segment a-b."""
    ax, az = a
    bx, bz = b
    dx, dz = bx - ax, bz - az
    L2 = dx * dx + dz * dz
    t = np.clip(((px - ax) * dx + (pz - az) * dz) / max(L2, 1e-12), 0.0, 1.0)
    return np.hypot(px - (ax + t * dx), pz - (az + t * dz))


def painting_segment(obj) -> tuple[tuple[float, float], tuple[float, float]]:
    # the frame lies along the wall, perpendicular to its facing direction
    tx, tz = -math.sin(obj.dir), -math.cos(obj.dir)
    h = obj.size / 2
    return (obj.x - h * tx, obj.z - h * tz), (obj.x + h * tx, obj.z + h * tz)


def surface_distance(obj, px, pz):
    """Distance from floor points (px, pz) to an object's surface (see module docstring)."""
    px, pz = np.asarray(px, dtype=np.float64), np.asarray(pz, dtype=np.float64)
    if obj.kind == "frame":
        return _point_segment_distance(px, pz, *painting_segment(obj))
    return np.maximum(np.hypot(px - obj.x, pz - obj.z) - obj.radius, 0.0)


def segments_cross(p, q, segs: np.ndarray) -> np.ndarray:
    """For each segment p[i]-q[i] (arrays (N, 2)), whether it properly crosses any wall in segs."""
    p = np.asarray(p, dtype=np.float64)[:, None, :]
    q = np.asarray(q, dtype=np.float64)[:, None, :]
    a, b = segs[None, :, 0, :], segs[None, :, 1, :]

    def cross(o, u, v):
        return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])

    d1, d2 = cross(a, b, p), cross(a, b, q)
    d3, d4 = cross(p, q, a), cross(p, q, b)
    hit = (d1 * d2 < 0) & (d3 * d4 < 0)
    return hit.any(axis=1)


def objects_in_sight(spec: SceneSpec, walls: np.ndarray, poses: np.ndarray, fov_deg: float, sight_range: float) -> set[int]:
    """Targets that some pose sees by line of sight (used to rank rollouts cheaply)."""
    seen: set[int] = set()
    half = math.radians(fov_deg) / 2 + math.radians(5)
    for i, obj in enumerate(spec.targets):
        dx, dz = obj.x - poses[:, 0], obj.z - poses[:, 1]
        dist = np.hypot(dx, dz)
        bearing = np.arctan2(-dz, dx)  # heading convention: forward = (cos d, -sin d)
        off = np.abs((bearing - poses[:, 2] + np.pi) % (2 * np.pi) - np.pi)
        cand = np.nonzero((dist < sight_range) & (off < half))[0]
        if len(cand) == 0:
            continue
        # pull the end point slightly towards the agent so a painting on a wall is not "behind" it
        k = np.maximum(dist[cand] - 0.05, 0) / np.maximum(dist[cand], 1e-6)
        ends = np.stack([poses[cand, 0] + dx[cand] * k, poses[cand, 1] + dz[cand] * k], axis=1)
        if (~segments_cross(poses[cand, :2], ends, walls)).any():
            seen.add(i)
    return seen


# the 16-neighbourhood: steps (dr, dc) with max(|dr|, |dc|) <= 2 that are not multiples of shorter ones
_OFFSETS = np.array(
    [(dr, dc) for dr in range(-2, 3) for dc in range(-2, 3) if (dr or dc) and math.gcd(abs(dr), abs(dc)) == 1]
)


class NavigationGrid:
    """Occupancy grid of a scene's free space and geodesic distances on it."""

    def __init__(self, spec: SceneSpec, agent_radius: float = 0.2, success_distance: float = 1.0, cell: float = 0.05):
        self.spec = spec
        self.agent_radius = float(agent_radius)
        self.success_distance = float(success_distance)
        self.cell = float(cell)
        min_x, max_x, min_z, max_z = spec.bounds
        self.origin = (min_x - 0.5, min_z - 0.5)
        self.shape = (int(math.ceil((max_z - min_z + 1.0) / cell)), int(math.ceil((max_x - min_x + 1.0) / cell)))
        self.walls = wall_segments(spec)
        self._fields: dict[int, np.ndarray] = {}

    # --- grid <-> world
    @cached_property
    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        rows, cols = np.indices(self.shape)
        return self.origin[0] + (cols + 0.5) * self.cell, self.origin[1] + (rows + 0.5) * self.cell

    def to_cell(self, x: float, z: float) -> tuple[int, int]:
        return int((z - self.origin[1]) / self.cell), int((x - self.origin[0]) / self.cell)

    def to_world(self, row: int, col: int) -> tuple[float, float]:
        return self.origin[0] + (col + 0.5) * self.cell, self.origin[1] + (row + 0.5) * self.cell

    # --- free space
    @cached_property
    def free(self) -> np.ndarray:
        """Cells where the agent's centre may stand: inside a room, clear of walls and objects."""
        X, Z = self.cell_centres
        inside = np.zeros(self.shape, dtype=bool)
        for r in self.spec.rooms:
            inside |= (X > r.min_x) & (X < r.max_x) & (Z > r.min_z) & (Z < r.max_z)
        clear = inside
        # walls: exact point-segment distances, only near each segment (cheap)
        for (ax, az), (bx, bz) in self.walls:
            pad = self.agent_radius + self.cell
            r0, c0 = self.to_cell(min(ax, bx) - pad, min(az, bz) - pad)
            r1, c1 = self.to_cell(max(ax, bx) + pad, max(az, bz) + pad)
            r0, c0 = max(r0, 0), max(c0, 0)
            sub = (slice(r0, r1 + 1), slice(c0, c1 + 1))
            d = _point_segment_distance(X[sub], Z[sub], (ax, az), (bx, bz))
            clear[sub] &= d > self.agent_radius
        for obj in self.spec.objects:
            if obj.kind != "frame":
                clear &= np.hypot(X - obj.x, Z - obj.z) > self.agent_radius + obj.radius
        return clear

    @cached_property
    def navigable(self) -> np.ndarray:
        """The largest connected part of free space: where episodes may start."""
        labels, n = ndimage.label(self.free, structure=np.ones((3, 3)))
        if n == 0:
            raise RuntimeError(f"scene {self.spec.scene_id} has no free space")
        sizes = ndimage.sum(self.free, labels, index=np.arange(1, n + 1))
        return labels == (1 + int(np.argmax(sizes)))

    def is_navigable(self, x: float, z: float) -> bool:
        r, c = self.to_cell(x, z)
        return 0 <= r < self.shape[0] and 0 <= c < self.shape[1] and bool(self.navigable[r, c])

    def sample_pose(self, rng: np.random.Generator) -> Pose:
        """A uniformly random navigable pose, heading a multiple of 30 degrees like the action grid."""
        cells = np.argwhere(self.navigable)
        r, c = cells[rng.integers(len(cells))]
        x, z = self.to_world(r, c)
        heading = float(rng.integers(12)) * math.pi / 6
        return Pose(x, z, heading)

    # --- distances
    def success_region(self, object_id: int) -> np.ndarray:
        X, Z = self.cell_centres
        return self.navigable & (surface_distance(self.spec.objects[object_id], X, Z) <= self.success_distance)

    @cached_property
    def graph(self):
        """Sparse graph over navigable cells, 16-neighbour moves weighted by their length in metres."""
        free = self.navigable
        H, W = self.shape
        index = np.full(self.shape, -1, dtype=np.int64)
        index[free] = np.arange(int(free.sum()))
        rows, cols, weights = [], [], []
        for dr, dc in _OFFSETS:
            if (dr, dc) < (0, 0):
                continue  # each undirected edge once
            r0, r1 = max(0, -dr), min(H, H - dr)
            c0, c1 = max(0, -dc), min(W, W - dc)
            ok = free[r0:r1, c0:c1] & free[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
            if abs(dr) == 2 or abs(dc) == 2:  # knight move: the two cells it passes between must be free
                hr, hc = (dr // 2, dc) if abs(dr) == 2 else (dr, dc // 2)
                mr, mc = (dr // 2, 0) if abs(dr) == 2 else (0, dc // 2)
                ok &= free[r0 + hr : r1 + hr, c0 + hc : c1 + hc] & free[r0 + mr : r1 + mr, c0 + mc : c1 + mc]
            a = index[r0:r1, c0:c1][ok]
            b = index[r0 + dr : r1 + dr, c0 + dc : c1 + dc][ok]
            rows.append(a)
            cols.append(b)
            weights.append(np.full(len(a), math.hypot(dr, dc) * self.cell))
        n = int(free.sum())
        g = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
        return g, index

    def distance_field(self, object_id: int) -> np.ndarray:
        """Geodesic distance (metres) from every cell to the object's success region (inf: unreachable)."""
        if object_id not in self._fields:
            goal = self.success_region(object_id)
            field = np.full(self.shape, np.inf)
            if goal.any():
                g, index = self.graph
                dist = dijkstra(g, directed=False, indices=index[goal], min_only=True)
                field[self.navigable] = dist
            self._fields[object_id] = field
        return self._fields[object_id]

    def geodesic_distance(self, x: float, z: float, object_id: int) -> float:
        """Shortest-path length (metres) from (x, z) to where the object counts as reached."""
        field = self.distance_field(object_id)
        r, c = self.to_cell(x, z)
        if 0 <= r < self.shape[0] and 0 <= c < self.shape[1] and np.isfinite(field[r, c]):
            return float(field[r, c])
        # a pose on the edge of a blocked cell (grid discretisation): use the nearest free cell
        r0, r1, c0, c1 = max(r - 2, 0), r + 3, max(c - 2, 0), c + 3
        window = field[r0:r1, c0:c1]
        return float(window.min()) if window.size else math.inf

    def shortest_path(self, x: float, z: float, object_id: int) -> np.ndarray:
        """(P, 2) world points of a shortest path from (x, z) into the success region."""
        field = self.distance_field(object_id)
        r, c = self.to_cell(x, z)
        if not (0 <= r < self.shape[0] and 0 <= c < self.shape[1]) or not np.isfinite(field[r, c]):
            return np.zeros((0, 2))
        path = [(r, c)]
        offsets = _OFFSETS.tolist()
        while field[path[-1]] > 0:
            pr, pc = path[-1]
            best = min(
                ((pr + dr, pc + dc) for dr, dc in offsets if 0 <= pr + dr < self.shape[0] and 0 <= pc + dc < self.shape[1]),
                key=lambda rc: field[rc],
            )
            if field[best] >= field[path[-1]]:
                break
            path.append(best)
        return np.array([self.to_world(*rc) for rc in path])

    def object_distances(self, x: float, z: float) -> np.ndarray:
        """Surface distance from (x, z) to every target object, metres."""
        return np.array([float(surface_distance(o, x, z)) for o in self.spec.targets])
