"""The simulator protocol: what the rest of nolo asks of any backend.

A backend (the embedded MiniWorld house simulator; RoboTHOR or Habitat could be added)
implements `Simulator` for scenes that implement `Scene`, with a `Navigation` for the loaded
scene, and is registered by name (`nolo.simulator.register_backend`). Everything above it
(collection, evaluation) only uses this surface, and builds simulators and scenes from the
backend named in a dataset's metadata, so a new backend needs no change elsewhere.
tests/gridworld.py is a second backend, in numpy only, that collection and evaluation run on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np


class Pose(NamedTuple):
    """Agent pose on the floor plane: x, z in metres, heading in radians (left turns add)."""

    x: float
    z: float
    heading: float


@dataclass
class SimulatorConfig:
    """Agent and camera settings shared by every backend."""

    resolution: int = 224
    """Square RGB frame size in pixels (64-224)."""
    fov_y: float = 90.0
    """Vertical (= horizontal, frames are square) field of view, degrees."""
    camera_height: float = 0.8
    """Camera height above the floor, metres (a LoCoBot carries it at about 0.8-0.9 m)."""
    camera_pitch: float = -20.0
    """Camera tilt in degrees, negative looks down: keeps objects within 1 m in frame."""
    agent_radius: float = 0.2
    """Collision radius of the robot base, metres (LoCoBot: about 0.18 m)."""
    forward_step: float = 0.25
    """MoveForward distance, metres."""
    turn_step: float = 30.0
    """TurnLeft / TurnRight angle, degrees."""
    success_distance: float = 1.0
    """A goal counts as reached within this distance of the object's surface, metres."""
    min_visible_fraction: float = 0.001
    """An object is 'visible' when at least this fraction of the frame's pixels show it
    (50 pixels at 224 x 224), so the threshold does not depend on the resolution."""

    def __post_init__(self) -> None:
        if not 64 <= int(self.resolution) <= 224:
            raise ValueError(f"resolution must be in 64..224 pixels, got {self.resolution}")
        if int(self.resolution) % 2:
            raise ValueError(f"resolution must be even (H.264 video), got {self.resolution}")
        if not 20.0 <= self.fov_y <= 150.0:
            raise ValueError(f"fov_y must be in 20..150 degrees, got {self.fov_y}")

    @property
    def min_visible_pixels(self) -> int:
        return max(1, int(round(self.min_visible_fraction * self.resolution**2)))


@dataclass
class Observation:
    """What one step reports."""

    frame: np.ndarray  # (H, W, 3) uint8 RGB
    pose: Pose
    collision: bool  # the last MoveForward was blocked (the agent did not move)
    visible_pixels: np.ndarray  # (M,) int: pixels of each target object, with occlusion
    distances: np.ndarray  # (M,) float: agent centre to each object's surface, metres
    info: dict = field(default_factory=dict)


class SceneObject(Protocol):
    """A target object of a scene (a goal candidate), as the collector records it in meta.json."""

    id: int
    """Index of the object in the scene's target list and in every per-object array."""
    category: str
    """What a goal image shows, e.g. "chair"; the same name across scenes and backends."""
    kind: str
    """How the backend draws it (MiniWorld: "mesh", "box" or "frame")."""
    asset: str
    """The backend's name for its look (a mesh, a colour, a texture)."""
    x: float
    """Position on the floor plane, metres."""
    z: float
    dir: float
    """Facing direction, radians."""
    radius: float
    """Footprint radius, metres (0 for objects on a wall)."""
    height: float
    """Height, metres."""
    size: float
    """Side or width, metres."""


class Scene(Protocol):
    """A scene a backend loads: pure data, a function of its id (no rendering context needed)."""

    family: str
    """Scene family, e.g. "apartments"; recorded in meta.json and used to select scenes."""
    topology: int
    """Which floor plan of the family."""
    layout: int
    """Which placement of the targets in that floor plan."""
    split: str
    """Train / test split of the scene within its family, e.g. "train" or "unseen_room"."""

    @property
    def scene_id(self) -> str:
        """Unique name of the scene, also its folder name in a dataset (lower case, "family-rest")."""

    @property
    def targets(self) -> Sequence[SceneObject]:
        """The goal candidates, in id order."""

    def to_dict(self) -> dict[str, Any]:
        """Everything that defines the scene, JSON-serialisable (written into meta.json)."""


class Navigation(Protocol):
    """Free space and geodesic distances of a loaded scene, on a grid of cells over the floor.

    Cells are indexed (row, column); `to_world` gives a cell's centre. Every array is one
    value per cell, shaped like `navigable`.
    """

    navigable: np.ndarray
    """(R, C) bool: cells where the agent may stand and that connect to each other (episode starts)."""

    def to_world(self, row: int, col: int) -> tuple[float, float]:
        """(x, z) in metres of a cell's centre."""

    def sample_pose(self, rng: np.random.Generator) -> Pose:
        """A random navigable pose (a heading the actions can reach)."""

    def success_region(self, object_id: int) -> np.ndarray:
        """(R, C) bool: navigable cells within the success distance of the object (visibility not included)."""

    def distance_field(self, object_id: int) -> np.ndarray:
        """(R, C) float: geodesic distance in metres from each cell to the object's success region (inf: unreachable)."""

    def geodesic_distance(self, x: float, z: float, object_id: int) -> float:
        """Geodesic distance in metres from a floor point to the object's success region."""


@runtime_checkable
class Simulator(Protocol):
    """A navigable scene with one RGB camera and the four discrete actions (nolo.actions.Action).

    After `load_scene`, `spec` is the loaded scene and `nav` its navigation grid; before, both
    are None.
    """

    config: SimulatorConfig
    spec: Scene | None
    nav: Navigation | None

    def load_scene(self, scene: Scene) -> None:
        """Build the scene (what the backend's registered `scene(scene_id)` returns)."""

    def reset(self, pose: Pose | None = None) -> Observation:
        """Place the agent (a random navigable pose when None) and observe."""

    def step(self, action: int) -> Observation:
        """Execute a primitive action (nolo.actions.Action) and observe."""

    def move(self, action: int) -> bool:
        """Execute an action without rendering; returns False when it was blocked."""

    def observe(self) -> Observation:
        """Render and measure at the current pose without moving."""

    def render_at(self, pose: Pose) -> Observation:
        """Observe from another pose, leaving the agent where it is."""

    def is_success(self, obs: Observation, object_id: int) -> bool:
        """Whether the observation counts as having reached the object (the backend's success rule;
        the embedded one: visible in at least `config.min_visible_pixels` and within `config.success_distance`)."""

    def objects_in_sight(self, poses: np.ndarray, sight_range: float) -> set[int]:
        """Ids of the targets that some pose of (N, 3) x, z, heading sees within `sight_range` metres,
        without rendering: a cheap estimate the collector ranks its rollouts by."""

    @property
    def pose(self) -> Pose:
        """The agent's current pose."""

    def set_pose(self, pose: Pose) -> None:
        """Move the agent to a pose without observing."""

    def close(self) -> None:
        """Release what the backend holds (a rendering context, a server)."""
