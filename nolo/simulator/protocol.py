"""The simulator protocol: what the rest of nolo asks of any backend.

A backend (the embedded MiniWorld house simulator; RoboTHOR or Habitat could be added)
implements `Simulator`. Everything above it (collection, evaluation) only uses this
surface, so a new backend needs no change elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, runtime_checkable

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


@runtime_checkable
class Simulator(Protocol):
    """A navigable 3D scene with one RGB camera and the four discrete actions."""

    config: SimulatorConfig

    def load_scene(self, scene) -> None:
        """Build the scene (a SceneSpec for the embedded backend)."""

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

    @property
    def pose(self) -> Pose: ...

    def set_pose(self, pose: Pose) -> None: ...

    def close(self) -> None: ...
