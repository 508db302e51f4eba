"""Simulators behind one protocol; the embedded default is a MiniWorld house simulator.

`nolo.simulator.miniworld_backend.MiniWorldSimulator` opens a headless OpenGL context when
created, so it is imported on demand (`make_simulator("miniworld", config)`), not here.
"""

from nolo.simulator.backends import Backend, backend_names, get_backend, make_simulator, register_backend
from nolo.simulator.navigation import NavigationGrid
from nolo.simulator.protocol import Navigation, Observation, Pose, Scene, SceneObject, Simulator, SimulatorConfig
from nolo.simulator.scenes import FAMILIES, SPLITS, SceneSpec, generate_scene, scene_from_id, split_scenes

__all__ = [
    "FAMILIES", "SPLITS", "Backend", "Navigation", "NavigationGrid", "Observation", "Pose", "Scene", "SceneObject",
    "SceneSpec", "Simulator", "SimulatorConfig", "backend_names", "generate_scene", "get_backend", "make_simulator",
    "register_backend", "scene_from_id", "split_scenes",
]
