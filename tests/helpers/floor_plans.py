"""Hand-made floor plans for the simulator and navigation tests: rooms, doors and objects by hand."""

from __future__ import annotations

from nolo.simulator.scenes import ObjectSpec, RoomSpec, SceneSpec, object_radius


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
