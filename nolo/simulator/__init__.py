"""Simulators behind one protocol; the embedded default is a MiniWorld house simulator.

`nolo.simulator.miniworld_backend.MiniWorldSimulator` opens a headless OpenGL context when
created, so it is imported on demand, not here.
"""

from nolo.simulator.navigation import NavigationGrid
from nolo.simulator.protocol import Observation, Pose, Simulator, SimulatorConfig
from nolo.simulator.scenes import FAMILIES, SPLITS, SceneSpec, generate_scene, scene_from_id, split_scenes


def make_simulator(backend: str = "miniworld", config: SimulatorConfig | None = None) -> Simulator:
    """Create a simulator by backend name."""
    if backend == "miniworld":
        from nolo.simulator.miniworld_backend import MiniWorldSimulator

        return MiniWorldSimulator(config)
    raise ValueError(f"unknown simulator backend {backend!r}; available: miniworld")


__all__ = [
    "FAMILIES", "SPLITS", "NavigationGrid", "Observation", "Pose", "SceneSpec", "Simulator", "SimulatorConfig",
    "generate_scene", "make_simulator", "scene_from_id", "split_scenes",
]
