"""A second simulator backend, numpy only: a grid world drawn by a column ray caster.

It shares nothing with the MiniWorld backend but `nolo.simulator.protocol`: its own scenes
(ASCII maps named ``grid-NN``), its own navigation (4-neighbour moves between 0.5 m cells,
so geodesics are Manhattan lengths), its own distance (to the target cell's square, in the
max norm) and its own success rule (the target in sight and at most 1 m from its square in
that norm). Registered as the backend "gridworld" on import; the tests collect and evaluate
with it to prove that collection and evaluation need nothing of a backend beyond the protocol.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from nolo.actions import Action
from nolo.simulator.backends import register_backend
from nolo.simulator.protocol import Observation, Pose, SimulatorConfig

CELL = 0.5  # metres per map cell
MAX_RANGE = 9.0  # metres a ray travels
RAY_STEP = 0.02  # metres between ray samples

# '#' wall, '.' floor, a letter: a target standing on that cell (see CATEGORIES)
MAPS = {
    1: (
        "############",
        "#....#.....#",
        "#.a..#..b..#",
        "#....#.....#",
        "#..........#",
        "#....#.....#",
        "######..####",
        "#..........#",
        "#.c......d.#",
        "#..........#",
        "#....e.....#",
        "############",
    ),
    2: (
        "############",
        "#..........#",
        "#.b....#.c.#",
        "#......#...#",
        "####...#...#",
        "#......#...#",
        "#.a........#",
        "#......#####",
        "#..........#",
        "#.....d....#",
        "#..........#",
        "############",
    ),
}
SPLITS = {1: "train", 2: "test"}
CATEGORIES = {  # letter: (category, RGB)
    "a": ("red_ball", (220, 30, 30)),
    "b": ("blue_ball", (30, 60, 230)),
    "c": ("green_box", (30, 200, 40)),
    "d": ("cone", (245, 140, 20)),
    "e": ("purple_box", (150, 40, 210)),
}


@dataclass(frozen=True)
class GridObject:
    id: int
    category: str
    kind: str
    asset: str
    x: float
    z: float
    dir: float
    radius: float
    height: float
    size: float


@dataclass(frozen=True)
class GridScene:
    topology: int
    rows: tuple[str, ...]
    split: str
    family: str = "grid"
    layout: int = 1

    @property
    def scene_id(self) -> str:
        return f"grid-{self.topology:02d}"

    @property
    def targets(self) -> tuple[GridObject, ...]:
        cells = sorted((ch, r, c) for r, row in enumerate(self.rows) for c, ch in enumerate(row) if ch in CATEGORIES)
        return tuple(
            GridObject(i, CATEGORIES[ch][0], "cell", ch, (c + 0.5) * CELL, (r + 0.5) * CELL, 0.0, CELL / 2, CELL, CELL)
            for i, (ch, r, c) in enumerate(cells)
        )

    def to_dict(self) -> dict:
        return asdict(self)


def grid_scene(scene_id: str) -> GridScene:
    family, _, number = scene_id.partition("-")
    if family != "grid" or not number.isdigit() or int(number) not in MAPS:
        raise ValueError(f"not a grid-world scene id: {scene_id!r} (known: {', '.join(f'grid-{k:02d}' for k in MAPS)})")
    topology = int(number)
    return GridScene(topology, MAPS[topology], SPLITS[topology])


class GridNavigation:
    """Free cells of a grid scene; geodesic distance = 4-neighbour steps times the cell size."""

    def __init__(self, scene: GridScene, success_distance: float):
        self.scene = scene
        self.success_distance = success_distance
        free = np.array([[ch == "." for ch in row] for row in scene.rows])
        self.shape = free.shape
        self.navigable = self._largest_component(free)
        self._fields: dict[int, np.ndarray] = {}

    def _neighbours(self, r: int, c: int):
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < self.shape[0] and 0 <= cc < self.shape[1]:
                yield rr, cc

    def _largest_component(self, free: np.ndarray) -> np.ndarray:
        label = np.zeros(free.shape, dtype=int)
        sizes = [0]
        for start in map(tuple, np.argwhere(free)):
            if label[start]:
                continue
            sizes.append(0)
            label[start] = len(sizes) - 1
            todo = [start]
            while todo:
                cell = todo.pop()
                sizes[-1] += 1
                for n in self._neighbours(*cell):
                    if free[n] and not label[n]:
                        label[n] = label[start]
                        todo.append(n)
        return label == int(np.argmax(sizes))

    def to_cell(self, x: float, z: float) -> tuple[int, int]:
        return int(math.floor(z / CELL)), int(math.floor(x / CELL))

    def to_world(self, row: int, col: int) -> tuple[float, float]:
        return (col + 0.5) * CELL, (row + 0.5) * CELL

    def sample_pose(self, rng: np.random.Generator) -> Pose:
        cells = np.argwhere(self.navigable)
        r, c = cells[rng.integers(len(cells))]
        return Pose(*self.to_world(r, c), float(rng.integers(12)) * math.pi / 6)

    def object_distance(self, object_id: int, x, z):
        """Max-norm distance from floor points to the target's square."""
        obj = self.scene.targets[object_id]
        return np.maximum(np.maximum(np.abs(np.asarray(x) - obj.x), np.abs(np.asarray(z) - obj.z)) - CELL / 2, 0.0)

    def success_region(self, object_id: int) -> np.ndarray:
        rows, cols = np.indices(self.shape)
        x, z = (cols + 0.5) * CELL, (rows + 0.5) * CELL
        return self.navigable & (self.object_distance(object_id, x, z) <= self.success_distance)

    def distance_field(self, object_id: int) -> np.ndarray:
        if object_id not in self._fields:
            field = np.full(self.shape, np.inf)
            queue = deque(map(tuple, np.argwhere(self.success_region(object_id))))
            for cell in queue:
                field[cell] = 0.0
            while queue:
                cell = queue.popleft()
                for n in self._neighbours(*cell):
                    if self.navigable[n] and field[n] == np.inf:
                        field[n] = field[cell] + CELL
                        queue.append(n)
            self._fields[object_id] = field
        return self._fields[object_id]

    def geodesic_distance(self, x: float, z: float, object_id: int) -> float:
        r, c = self.to_cell(x, z)
        if 0 <= r < self.shape[0] and 0 <= c < self.shape[1]:
            return float(self.distance_field(object_id)[r, c])
        return math.inf


class GridWorldSimulator:
    """The grid world behind `nolo.simulator.Simulator`."""

    def __init__(self, config: SimulatorConfig | None = None):
        self.config = config or SimulatorConfig()
        self.spec: GridScene | None = None
        self.nav: GridNavigation | None = None
        self._pose = Pose(0.0, 0.0, 0.0)
        self._collision = False

    def load_scene(self, scene: GridScene) -> None:
        self.spec = scene
        self.nav = GridNavigation(scene, self.config.success_distance)
        # per cell: -2 floor, -1 wall, i >= 0 target i
        cells = np.where(np.array([[ch == "#" for ch in row] for row in scene.rows]), -1, -2)
        for obj in scene.targets:
            cells[self.nav.to_cell(obj.x, obj.z)] = obj.id
        self._cells = cells
        self._colours = np.array([CATEGORIES[o.asset][1] for o in scene.targets], dtype=np.uint8).reshape(-1, 3)

    # --- pose and motion
    @property
    def pose(self) -> Pose:
        return self._pose

    def set_pose(self, pose: Pose) -> None:
        self._pose = Pose(float(pose.x), float(pose.z), float(pose.heading))

    def reset(self, pose: Pose | None = None) -> Observation:
        self._require_scene()
        self.set_pose(pose if pose is not None else self.nav.sample_pose(np.random.default_rng()))
        self._collision = False
        return self.observe()

    def move(self, action: int) -> bool:
        action = Action(int(action))
        x, z, heading = self._pose
        moved = True
        if action == Action.MOVE_FORWARD:
            nx, nz = x + self.config.forward_step * math.cos(heading), z - self.config.forward_step * math.sin(heading)
            r, c = self.nav.to_cell(nx, nz)
            moved = 0 <= r < self.nav.shape[0] and 0 <= c < self.nav.shape[1] and bool(self.nav.navigable[r, c])
            if moved:
                x, z = nx, nz
        elif action in (Action.TURN_LEFT, Action.TURN_RIGHT):
            heading += math.radians(self.config.turn_step) * (1 if action == Action.TURN_LEFT else -1)
            heading = math.atan2(math.sin(heading), math.cos(heading))
        self._pose = Pose(x, z, heading)
        self._collision = not moved
        return moved

    def step(self, action: int) -> Observation:
        self._require_scene()
        self.move(action)
        return self.observe()

    # --- observation
    def observe(self) -> Observation:
        self._require_scene()
        frame, visible = self._render(self._pose)
        distances = np.array([float(self.nav.object_distance(o.id, self._pose.x, self._pose.z)) for o in self.spec.targets])
        return Observation(frame, self._pose, self._collision, visible, distances)

    def render_at(self, pose: Pose) -> Observation:
        saved, collision = self._pose, self._collision
        self.set_pose(pose)
        self._collision = False
        try:
            return self.observe()
        finally:
            self._pose, self._collision = saved, collision

    def is_success(self, obs: Observation, object_id: int) -> bool:
        return bool(obs.visible_pixels[object_id] >= self.config.min_visible_pixels
                    and obs.distances[object_id] <= self.config.success_distance)

    def objects_in_sight(self, poses: np.ndarray, sight_range: float) -> set[int]:
        """Targets within range and the field of view of some pose with no wall cell on the line between."""
        poses = np.asarray(poses, dtype=np.float64)
        half = math.radians(self.config.fov_y) / 2
        seen = set()
        for obj in self.spec.targets:
            dx, dz = obj.x - poses[:, 0], obj.z - poses[:, 1]
            off = np.abs((np.arctan2(-dz, dx) - poses[:, 2] + np.pi) % (2 * np.pi) - np.pi)
            cand = np.nonzero((np.hypot(dx, dz) < sight_range) & (off < half))[0]
            if len(cand) == 0:
                continue
            t = np.linspace(0.0, 0.9, 40)[None, :]
            rows = np.floor((poses[cand, 1:2] + dz[cand, None] * t) / CELL).astype(int)
            cols = np.floor((poses[cand, 0:1] + dx[cand, None] * t) / CELL).astype(int)
            if (self._cells[rows, cols] != -1).all(axis=1).any():
                seen.add(obj.id)
        return seen

    def close(self) -> None:
        pass

    # --- internals
    def _require_scene(self) -> None:
        if self.spec is None:
            raise RuntimeError("no scene loaded: call load_scene(scene) first")

    def _render(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """One ray per pixel column; a wall or target column's height falls off with distance."""
        n = self.config.resolution
        half = math.radians(self.config.fov_y) / 2
        angles = pose.heading + np.arctan(np.linspace(1, -1, n) * math.tan(half))  # left of the frame first
        t = np.arange(RAY_STEP, MAX_RANGE, RAY_STEP)
        xs = pose.x + np.cos(angles)[:, None] * t
        zs = pose.z - np.sin(angles)[:, None] * t
        rows = np.clip(np.floor(zs / CELL).astype(int), 0, self._cells.shape[0] - 1)
        cols = np.clip(np.floor(xs / CELL).astype(int), 0, self._cells.shape[1] - 1)
        kinds = self._cells[rows, cols]
        first = np.argmax(kinds != -2, axis=1)
        hit = kinds[np.arange(n), first]
        depth = t[first] * np.cos(angles - pose.heading)
        heights = np.clip((n * 0.45 / np.maximum(depth, 1e-3)).astype(int), 1, n)
        # the wall's texture: stripes along it, from where the ray met it
        along = xs[np.arange(n), first] + zs[np.arange(n), first]
        shade = np.where((np.floor(along / 0.25) % 2) == 0, 170, 120).astype(np.uint8)
        frame = np.empty((n, n, 3), dtype=np.uint8)
        frame[: n // 2] = (200, 200, 215)  # ceiling
        frame[n // 2:] = (110, 85, 60)  # floor
        rows_px = np.arange(n)[:, None]
        top, bottom = (n - heights) // 2, (n + heights) // 2
        in_column = (rows_px >= top[None, :]) & (rows_px < bottom[None, :])
        wall_rgb = np.stack([shade, shade, (shade * 0.8).astype(np.uint8)], axis=1)
        target_rgb = self._colours[np.maximum(hit, 0)] if len(self._colours) else wall_rgb
        colour = np.where((hit >= 0)[:, None], target_rgb, wall_rgb)
        frame[in_column] = np.broadcast_to(colour[None, :, :], (n, n, 3))[in_column]
        visible = np.zeros(len(self.spec.targets), dtype=np.int64)
        np.add.at(visible, hit[hit >= 0], heights[hit >= 0])
        return frame, visible


BACKEND = register_backend("gridworld", GridWorldSimulator, grid_scene)
