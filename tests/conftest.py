"""Shared fixtures: one headless simulator per test process, hand-made floor plans."""

from __future__ import annotations

import pytest

try:
    # Triton (pulled in by torch) must load before Mesa's llvmpipe (nolo/simulator/miniworld_backend.py
    # says why); a test that renders a stock MiniWorld environment first would otherwise leave the
    # first house simulator of the session to crash the process.
    import triton  # noqa: F401
except ImportError:
    pass

from nolo.simulator.scenes import DoorSpec
from tests.helpers.floor_plans import box, make_spec, room


@pytest.fixture(scope="session")
def two_rooms_spec():
    """Rooms A [0,4]x[0,4] and B [4,8]x[0,4]; a 1 m door in the shared wall x=4 at z in [3,4]."""
    return make_spec(
        [room(0, 4, 0, 4), room(4, 8, 0, 4)],
        [DoorSpec(0, 1, "x", 4.0, 3.0, 4.0)],
        [box(0, 6.0, 0.5), box(1, 2.0, 2.0, colour="purple")],
    )


@pytest.fixture(scope="session")
def sim():
    from nolo.simulator.miniworld_backend import MiniWorldSimulator
    from nolo.simulator.protocol import SimulatorConfig

    s = MiniWorldSimulator(SimulatorConfig(resolution=96))
    yield s
    s.close()

