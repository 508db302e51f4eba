"""Simulator backends by name: how collection and evaluation build a simulator and its scenes.

A backend is registered once with `register_backend(name, create, scene)`; the collector
records its name in every scene's meta.json (``simulator.backend``), and evaluation builds
the simulator and loads the scene from that name. Worker processes receive the `Backend`
itself (its functions pickle by module and name), so a backend registered by any importable
module also works in spawned workers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from nolo.simulator.protocol import Scene, Simulator, SimulatorConfig

DEFAULT_BACKEND = "miniworld"


@dataclass(frozen=True)
class Backend:
    """A simulator backend: a factory of simulators and the scenes they load, by scene id."""

    name: str
    create: Callable[[SimulatorConfig], Simulator]
    """Make a simulator with these agent and camera settings."""
    scene: Callable[[str], Scene]
    """The scene of an id (raises ValueError for an id the backend does not know)."""


_BACKENDS: dict[str, Backend] = {}


def register_backend(name: str, create: Callable[[SimulatorConfig], Simulator], scene: Callable[[str], Scene]) -> Backend:
    """Make a backend available by name (registering the same name again replaces it)."""
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"bad backend name {name!r}: letters, digits, '-' and '_' only")
    backend = Backend(name, create, scene)
    _BACKENDS[name] = backend
    return backend


def backend_names() -> list[str]:
    return sorted(_BACKENDS)


def get_backend(backend: str | Backend = DEFAULT_BACKEND) -> Backend:
    """The registered backend of a name (a Backend is returned as it is, and registered)."""
    if isinstance(backend, Backend):
        _BACKENDS.setdefault(backend.name, backend)
        return backend
    try:
        return _BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown simulator backend {backend!r}; available: {', '.join(backend_names())}") from None


def make_simulator(backend: str | Backend = DEFAULT_BACKEND, config: SimulatorConfig | None = None) -> Simulator:
    """Create a simulator of a backend (by name or Backend)."""
    return get_backend(backend).create(config or SimulatorConfig())


def _miniworld_simulator(config: SimulatorConfig) -> Simulator:
    # imported here: the module opens a headless OpenGL context when a simulator is made
    from nolo.simulator.miniworld_backend import MiniWorldSimulator

    return MiniWorldSimulator(config)


def _miniworld_scene(scene_id: str) -> Scene:
    from nolo.simulator.scenes import scene_from_id

    return scene_from_id(scene_id)


register_backend("miniworld", _miniworld_simulator, _miniworld_scene)
