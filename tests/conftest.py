"""Shared fixtures: one headless simulator per test process, hand-made floor plans."""

from __future__ import annotations

import math

import pytest

from nolo.simulator.scenes import DoorSpec, ObjectSpec, RoomSpec, SceneSpec, object_radius


def room(x0, x1, z0, z1):
    return RoomSpec(x0, x1, z0, z1, wall_tex="drywall", floor_tex="wood", ceil_tex="ceiling_tiles")


def box(id_, x, z, size=0.5, colour="green", target=True):
    return ObjectSpec(id_, f"{colour}_box", "box", colour, x, z, 0.0, size, object_radius("box", colour, size), size=size, is_target=target)


def mesh(id_, category, asset, x, z, height):
    return ObjectSpec(id_, category, "mesh", asset, x, z, 0.0, height, object_radius("mesh", asset, height), size=height)


def painting(id_, x, z, facing, asset="alexei_harlamov1"):
    return ObjectSpec(id_, "painting", "frame", asset, x, z, facing, 0.0, 0.0, size=0.8, elevation=1.25)


def make_spec(rooms, doors=(), objects=(), topology=1):
    return SceneSpec("apartments", topology, 1, tuple(rooms), tuple(doors), tuple(objects), split="train")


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


HEADINGS = {"east": 0.0, "north": math.pi / 2, "west": math.pi, "south": -math.pi / 2}
