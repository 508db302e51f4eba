"""Procedural house scenes: pure data, a function of (family, topology, layout).

A topology fixes rooms, walls, doorways, textures and furniture; a layout fixes where the
target objects stand. Everything that differs between families (counts, split rule, id
format, floor plan, palette, object counts) is one ``FamilySpec`` in ``FAMILY_SPECS``; a
family is added there and nowhere else. Two families mirror the paper's two benchmarks:

* ``apartments`` (like RoboTHOR): 15 room topologies x 5 object layouts. Splits as in the
  paper: train = topologies 1-12 x layouts 1-4, unseen layout = topologies 1-12 x layout 5,
  unseen room = topologies 13-15 x layouts 1-5.
* ``buildings`` (like Habitat / MP3D): 90 larger scenes (a corridor with 6-10 rooms off it),
  with their own palette of textures and furniture; scenes 1-70 train, 71-90 test.

Coordinates follow MiniWorld: metres, x to the east, z to the south, y up; a heading
``d`` (radians) looks along (cos d, -sin d) in the (x, z) plane, so turning left
increases it. Nothing here touches OpenGL, so specs can be made and inspected anywhere.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

WALL_HEIGHT = 2.5
DOOR_WIDTH = 1.0
DOOR_HEIGHT = 2.2


# --------------------------------------------------------------------------- data types


@dataclass(frozen=True)
class RoomSpec:
    """An axis-aligned rectangular room (MiniWorld rooms must be convex)."""

    min_x: float
    max_x: float
    min_z: float
    max_z: float
    wall_tex: str
    floor_tex: str
    ceil_tex: str

    @property
    def area(self) -> float:
        return (self.max_x - self.min_x) * (self.max_z - self.min_z)


@dataclass(frozen=True)
class DoorSpec:
    """An opening between two rooms sharing a wall: on x = const (axis "x") or z = const."""

    room_a: int
    room_b: int
    axis: str  # "x": the wall is the line x = at; "z": the line z = at
    at: float
    lo: float  # extent of the opening along the wall
    hi: float


@dataclass(frozen=True)
class ObjectSpec:
    """A placed object: a target (goal candidate) or a piece of furniture (obstacle).

    ``kind`` is "mesh" (a shipped OBJ mesh scaled to ``height``), "box" (a coloured box of
    side ``size``) or "frame" (a painting on a wall; ``pos`` is on the wall surface and
    ``dir`` is the wall's inward normal; ``size`` is its width).
    """

    id: int
    category: str
    kind: str
    asset: str  # mesh name, box colour, or painting texture name
    x: float
    z: float
    dir: float
    height: float
    radius: float  # footprint radius used for collisions and distances (0 for frames)
    size: float = 0.0
    is_target: bool = True
    elevation: float = 0.0  # height of the object's base above the floor (frames hang)


@dataclass(frozen=True)
class SceneSpec:
    family: str
    topology: int
    layout: int
    rooms: tuple[RoomSpec, ...]
    doors: tuple[DoorSpec, ...]
    objects: tuple[ObjectSpec, ...]  # targets first, then furniture
    split: str = ""

    @property
    def scene_id(self) -> str:
        return scene_id(self.family, self.topology, self.layout)

    @property
    def targets(self) -> tuple[ObjectSpec, ...]:
        return tuple(o for o in self.objects if o.is_target)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (
            min(r.min_x for r in self.rooms),
            max(r.max_x for r in self.rooms),
            min(r.min_z for r in self.rooms),
            max(r.max_z for r in self.rooms),
        )

    @property
    def floor_area(self) -> float:
        return sum(r.area for r in self.rooms)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SceneSpec:
        """The spec `to_dict` wrote (meta.json's "scene"): a hand-made house loads as a generated one."""
        return cls(d["family"], int(d["topology"]), int(d["layout"]), tuple(RoomSpec(**r) for r in d["rooms"]),
                   tuple(DoorSpec(**r) for r in d["doors"]), tuple(ObjectSpec(**o) for o in d["objects"]),
                   d.get("split", ""))


# --------------------------------------------------------------------------- families


@dataclass(frozen=True)
class FamilySpec:
    """One scene family: how many scenes, how they split, how they are named and built.

    Topologies 1..``train_topologies`` with layouts 1..``train_layouts`` are the train split;
    the other layouts of those topologies are ``held_out_layout_split`` (None: there are none)
    and every layout of the later topologies is ``held_out_topology_split``.
    """

    name: str
    topologies: int
    layouts: int  # per topology
    train_topologies: int
    train_layouts: int
    held_out_topology_split: str
    held_out_layout_split: str | None
    id_format: str  # str.format of topology= and layout=
    id_pattern: str  # a regex of the id with the groups "topology" and optionally "layout"
    plan: Callable[[np.random.Generator], _Plan]  # the floor plan of a topology
    palette: Mapping[str, tuple]  # wall / floor / ceil textures and furniture (name, kind, asset, height)
    furniture: tuple[int, int]  # pieces per topology: rng.integers(low, high), high excluded
    targets: tuple[int, int]  # targets per layout, likewise

    @property
    def splits(self) -> tuple[str, ...]:
        held_out_layout = (self.held_out_layout_split,) if self.held_out_layout_split else ()
        return ("train", *held_out_layout, self.held_out_topology_split)

    @property
    def test_splits(self) -> tuple[str, ...]:
        """The held-out splits, where evaluation and the benchmark test by default."""
        return tuple(sp for sp in self.splits if sp != "train")

    def split_of(self, topology: int, layout: int) -> str:
        if topology > self.train_topologies:
            return self.held_out_topology_split
        if layout > self.train_layouts and self.held_out_layout_split:
            return self.held_out_layout_split
        return "train"

    def scene_id(self, topology: int, layout: int) -> str:
        return self.id_format.format(topology=topology, layout=layout)

    def parse(self, sid: str) -> tuple[int, int] | None:
        """(topology, layout) of one of this family's ids, or None."""
        m = re.fullmatch(self.id_pattern, sid)
        if m is None:
            return None
        return int(m["topology"]), int(m.groupdict().get("layout") or 1)

    def scenes(self) -> list[tuple[int, int]]:
        """Every (topology, layout) pair, in order."""
        return [(t, lay) for t in range(1, self.topologies + 1) for lay in range(1, self.layouts + 1)]


def family_spec(family: str) -> FamilySpec:
    try:
        return FAMILY_SPECS[family]
    except KeyError:
        raise ValueError(f"unknown scene family {family!r}; choose from {', '.join(FAMILY_SPECS)}") from None


# --------------------------------------------------------------------------- ids and splits


def scene_id(family: str, topology: int, layout: int) -> str:
    return family_spec(family).scene_id(topology, layout)


def parse_scene_id(sid: str) -> tuple[str, int, int]:
    for fam in FAMILY_SPECS.values():
        parsed = fam.parse(sid)
        if parsed is not None:
            return (fam.name, *parsed)
    examples = " or ".join(f.scene_id(3, 2) for f in FAMILY_SPECS.values())
    raise ValueError(f"not a scene id: {sid!r} (expected e.g. {examples})")


def split_of(family: str, topology: int, layout: int) -> str:
    return family_spec(family).split_of(topology, layout)


def split_scenes(family: str, split: str) -> list[tuple[int, int]]:
    """(topology, layout) pairs of a split, in order."""
    fam = family_spec(family)
    if split not in fam.splits and split != "all":
        raise ValueError(f"unknown split {split!r} for {family}; choose from {', '.join(fam.splits + ('all',))}")
    return [p for p in fam.scenes() if split == "all" or fam.split_of(*p) == split]


# --------------------------------------------------------------------------- assets

# Target categories: (category, kind, asset, height or size). Both families share them, so
# a policy trained on one can be tested on the other (the paper's cross-domain protocol).
TARGET_CATEGORIES: tuple[tuple[str, str, str, float], ...] = (
    ("duckie", "mesh", "duckie", 0.45),
    ("cone", "mesh", "cone", 0.55),
    ("barrel", "mesh", "barrel", 0.75),
    ("medkit", "mesh", "medkit", 0.4),
    ("potion", "mesh", "potion", 0.45),
    ("plant", "mesh", "tree_pine", 1.1),
    ("chair", "mesh", "office_chair", 0.95),
    ("red_ball", "mesh", "ball_red", 0.5),
    ("blue_ball", "mesh", "ball_blue", 0.5),
    ("toy_house", "mesh", "building", 0.6),
    ("green_box", "box", "green", 0.5),
    ("purple_box", "box", "purple", 0.55),
    ("painting", "frame", "", 0.8),
)


def miniworld_asset_dir() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("miniworld")
    if spec is None or spec.origin is None:
        raise RuntimeError("the miniworld package is not installed")
    return Path(spec.origin).parent


@cache
def portrait_names() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in (miniworld_asset_dir() / "textures" / "portraits").glob("*.png")))


@cache
def mesh_footprint(mesh: str) -> tuple[float, float]:
    """(footprint radius, height) of a shipped OBJ mesh in its own units, from its vertices."""
    path = miniworld_asset_dir() / "meshes" / f"{mesh}.obj"
    verts = []
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(v) for v in line.split()[1:4]])
    v = np.asarray(verts)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = (lo + hi) / 2
    r = float(np.sqrt((v[:, 0] - centre[0]) ** 2 + (v[:, 2] - centre[2]) ** 2).max())
    return r, float(hi[1] - lo[1])


def object_radius(kind: str, asset: str, height: float) -> float:
    if kind == "mesh":
        r, h = mesh_footprint(asset)
        return r * height / h
    if kind == "box":
        return height * math.sqrt(2) / 2
    return 0.0


# --------------------------------------------------------------------------- generation


def _rng(*key: object) -> np.random.Generator:
    digest = hashlib.sha256("/".join(map(str, key)).encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


@dataclass
class _Plan:
    rooms: list[tuple[float, float, float, float]] = field(default_factory=list)
    doors: list[DoorSpec] = field(default_factory=list)


def _shared_wall(a, b, min_overlap: float):
    """The wall two touching rectangles share: (axis, at, lo, hi), or None."""
    ax0, ax1, az0, az1 = a
    bx0, bx1, bz0, bz1 = b
    for at, cond in ((ax1, abs(ax1 - bx0) < 1e-6), (ax0, abs(ax0 - bx1) < 1e-6)):
        if cond:
            lo, hi = max(az0, bz0), min(az1, bz1)
            if hi - lo >= min_overlap:
                return "x", at, lo, hi
    for at, cond in ((az1, abs(az1 - bz0) < 1e-6), (az0, abs(az0 - bz1) < 1e-6)):
        if cond:
            lo, hi = max(ax0, bx0), min(ax1, bx1)
            if hi - lo >= min_overlap:
                return "z", at, lo, hi
    return None


def _door(rng, i, j, wall) -> DoorSpec:
    axis, at, lo, hi = wall
    margin = 0.3
    start = rng.uniform(lo + margin, hi - margin - DOOR_WIDTH)
    start = round(float(start) * 20) / 20  # 5 cm grid keeps the geometry tidy
    return DoorSpec(i, j, axis, float(at), start, start + DOOR_WIDTH)


def _connect(rng, rects, candidates, extra_loops: float) -> list[DoorSpec]:
    """A random spanning tree over the room adjacency graph, plus some loop doors."""
    n = len(rects)
    adj = {}
    for i in range(n):
        for j in range(i + 1, n):
            if (i, j) in candidates:
                wall = _shared_wall(rects[i], rects[j], DOOR_WIDTH + 0.6)
                if wall is not None:
                    adj[(i, j)] = wall
    edges = list(adj)
    order = rng.permutation(len(edges))
    parent = list(range(n))

    def find(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    doors, unused = [], []
    for e in order:
        i, j = edges[e]
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[ri] = rj
            doors.append(_door(rng, i, j, adj[(i, j)]))
        else:
            unused.append((i, j))
    if len({find(k) for k in range(n)}) != 1:
        raise RuntimeError("floor plan is not connected")
    for i, j in unused:
        if rng.random() < extra_loops:
            doors.append(_door(rng, i, j, adj[(i, j)]))
    return doors


def _apartment_plan(rng) -> _Plan:
    width = float(rng.uniform(7.0, 10.0))
    depth = float(rng.uniform(6.0, 8.5))
    n_rooms = int(rng.integers(3, 6))
    rects = [(0.0, round(width, 1), 0.0, round(depth, 1))]
    while len(rects) < n_rooms:
        # split the largest room across its longer side
        k = int(np.argmax([(r[1] - r[0]) * (r[3] - r[2]) for r in rects]))
        x0, x1, z0, z1 = rects.pop(k)
        frac = float(rng.uniform(0.38, 0.62))
        if (x1 - x0) >= (z1 - z0):
            cut = round(x0 + frac * (x1 - x0), 1)
            rects[k:k] = [(x0, cut, z0, z1), (cut, x1, z0, z1)]
        else:
            cut = round(z0 + frac * (z1 - z0), 1)
            rects[k:k] = [(x0, x1, z0, cut), (x0, x1, cut, z1)]
    all_pairs = {(i, j) for i in range(len(rects)) for j in range(i + 1, len(rects))}
    return _Plan(rects, _connect(rng, rects, all_pairs, extra_loops=0.4))


def _building_plan(rng) -> _Plan:
    """A corridor along x with rooms on both sides; each side is a row of rooms."""
    corridor_w = float(rng.choice([1.8, 2.0, 2.4]))
    length = float(rng.uniform(16.0, 26.0))
    rects = [(0.0, round(length, 1), 0.0, corridor_w)]
    side_rooms = {"north": [], "south": []}
    for side in ("north", "south"):
        depth = round(float(rng.uniform(4.0, 6.0)), 1)
        x = 0.0
        while length - x > 3.0:
            w = round(float(rng.uniform(3.5, 6.0)), 1)
            if length - (x + w) < 3.0:
                w = round(length - x, 1)
            x1 = min(round(x + w, 1), round(length, 1))
            rect = (x, x1, -depth, 0.0) if side == "north" else (x, x1, corridor_w, corridor_w + depth)
            side_rooms[side].append(len(rects))
            rects.append(rect)
            x = x1
    # every room opens onto the corridor; neighbours along a side may connect as well
    doors = []
    for ids in side_rooms.values():
        for i in ids:
            doors.append(_door(rng, 0, i, _shared_wall(rects[0], rects[i], DOOR_WIDTH + 0.6)))
        for a, b in zip(ids, ids[1:]):
            wall = _shared_wall(rects[a], rects[b], DOOR_WIDTH + 0.6)
            if wall is not None and rng.random() < 0.35:
                doors.append(_door(rng, a, b, wall))
    return _Plan(rects, doors)


def _door_clear_zones(plan: _Plan, clearance: float) -> list[tuple[float, float, float, float]]:
    """Rectangles in front of and behind each doorway that must stay free of objects."""
    zones = []
    for d in plan.doors:
        if d.axis == "x":
            zones.append((d.at - clearance, d.at + clearance, d.lo - 0.2, d.hi + 0.2))
        else:
            zones.append((d.lo - 0.2, d.hi + 0.2, d.at - clearance, d.at + clearance))
    return zones


def _free_spot(rng, rect, radius, taken, zones, margin=0.15, tries=200):
    x0, x1, z0, z1 = rect
    lo_x, hi_x = x0 + radius + margin, x1 - radius - margin
    lo_z, hi_z = z0 + radius + margin, z1 - radius - margin
    if lo_x >= hi_x or lo_z >= hi_z:
        return None
    for _ in range(tries):
        x, z = float(rng.uniform(lo_x, hi_x)), float(rng.uniform(lo_z, hi_z))
        if any(zx0 - radius < x < zx1 + radius and zz0 - radius < z < zz1 + radius for zx0, zx1, zz0, zz1 in zones):
            continue
        # keep a passage (an agent diameter and more) between any two objects
        if all(math.hypot(x - tx, z - tz) > radius + tr + 0.6 for tx, tz, tr in taken):
            return x, z
    return None


def _wall_spot(rng, rect, plan, width, taken_walls):
    """A point on one of the room's walls, away from doorways and corners, for a painting."""
    x0, x1, z0, z1 = rect
    walls = [  # (axis, at, lo, hi, inward heading)
        ("x", x0, z0, z1, 0.0),  # west wall, facing east
        ("x", x1, z0, z1, math.pi),
        ("z", z0, x0, x1, -math.pi / 2),  # north wall, facing south (+z)
        ("z", z1, x0, x1, math.pi / 2),
    ]
    for _ in range(50):
        axis, at, lo, hi, heading = walls[int(rng.integers(4))]
        if hi - lo < width + 1.0:
            continue
        c = float(rng.uniform(lo + width / 2 + 0.4, hi - width / 2 - 0.4))
        blocked = any(
            d.axis == axis and abs(d.at - at) < 1e-6 and d.lo - width / 2 - 0.2 < c < d.hi + width / 2 + 0.2
            for d in plan.doors
        )
        if blocked or any(a == axis and abs(b - at) < 1e-6 and abs(cc - c) < width + 0.5 for a, b, cc in taken_walls):
            continue
        taken_walls.append((axis, at, c))
        return (at, c, heading) if axis == "x" else (c, at, heading)
    return None


# --------------------------------------------------------------------------- the families

FAMILY_SPECS: dict[str, FamilySpec] = {
    f.name: f
    for f in (
        FamilySpec(
            name="apartments",  # like RoboTHOR
            topologies=15,
            layouts=5,
            train_topologies=12,
            train_layouts=4,
            held_out_topology_split="unseen_room",
            held_out_layout_split="unseen_layout",
            id_format="apartments-t{topology:02d}-l{layout}",
            id_pattern=r"apartments-t(?P<topology>\d+)-l(?P<layout>\d+)",
            plan=_apartment_plan,
            palette={
                "wall": ("drywall", "stucco", "wood_planks", "wood", "marble"),
                "floor": ("wood", "wood_planks", "floor_tiles_white", "marble", "cardboard"),
                "ceil": ("ceiling_tiles",),
                "furniture": (("office_desk", "mesh", "office_desk", 0.8), ("cabinet", "box", "grey", 0.8)),
            },
            furniture=(2, 5),
            targets=(9, 13),
        ),
        FamilySpec(
            name="buildings",  # like Habitat / MP3D
            topologies=90,
            layouts=1,
            train_topologies=70,
            train_layouts=1,
            held_out_topology_split="test",
            held_out_layout_split=None,
            id_format="buildings-{topology:03d}",
            id_pattern=r"buildings-(?P<topology>\d+)",
            plan=_building_plan,
            palette={
                "wall": ("brick_wall", "cinder_blocks", "concrete", "metal_grill", "rock"),
                "floor": ("concrete_tiles", "floor_tiles_bw", "asphalt", "concrete", "grass"),
                "ceil": ("ceiling_tile_noborder",),
                "furniture": (("indoor_tree", "mesh", "tree", 1.2), ("crate", "box", "yellow", 0.9)),
            },
            furniture=(5, 10),
            targets=(12, 16),
        ),
    )
}

FAMILIES = tuple(FAMILY_SPECS)
SPLITS = {name: f.splits for name, f in FAMILY_SPECS.items()}
TEST_SPLITS = {name: f.test_splits for name, f in FAMILY_SPECS.items()}
PALETTES = {name: f.palette for name, f in FAMILY_SPECS.items()}


def generate_scene(family: str, topology: int, layout: int = 1) -> SceneSpec:
    """The scene of a (family, topology, layout): the same result on every run and machine."""
    fam = family_spec(family)
    if not 1 <= topology <= fam.topologies:
        raise ValueError(f"{family} topology must be in 1..{fam.topologies}, got {topology}")
    if not 1 <= layout <= fam.layouts:
        raise ValueError(f"{family} layout must be in 1..{fam.layouts}, got {layout}")

    palette = fam.palette
    trng = _rng("topology", family, topology)
    plan = fam.plan(trng)
    rooms = tuple(
        RoomSpec(
            *map(float, r),
            wall_tex=str(trng.choice(palette["wall"])),
            floor_tex=str(trng.choice(palette["floor"])),
            ceil_tex=str(trng.choice(palette["ceil"])),
        )
        for r in plan.rooms
    )
    zones = _door_clear_zones(plan, clearance=1.0)
    room_areas = np.array([r.area for r in rooms])

    # furniture belongs to the topology: the same in every layout
    furniture_specs = []
    taken: list[tuple[float, float, float]] = []
    n_furniture = int(trng.integers(*fam.furniture))
    for _ in range(n_furniture):
        name, kind, asset, h = palette["furniture"][int(trng.integers(len(palette["furniture"])))]
        radius = object_radius(kind, asset, h)
        room = int(trng.choice(len(rooms), p=room_areas / room_areas.sum()))
        spot = _free_spot(trng, plan.rooms[room], radius, taken, zones)
        if spot is None:
            continue
        taken.append((*spot, radius))
        furniture_specs.append((name, kind, asset, h, radius, spot, float(trng.uniform(-math.pi, math.pi))))

    # targets belong to the layout
    lrng = _rng("layout", family, topology, layout)
    n_targets = int(lrng.integers(*fam.targets))
    floor_cats = [c for c in TARGET_CATEGORIES if c[1] != "frame"]
    picks = list(lrng.permutation(len(floor_cats)))
    n_paintings = n_targets - min(n_targets - 1, len(floor_cats))
    n_paintings = max(n_paintings, int(lrng.integers(1, 4)))
    n_floor = n_targets - n_paintings
    portraits = portrait_names()
    painting_assets = [portraits[i] for i in lrng.choice(len(portraits), size=n_paintings, replace=False)]

    objects: list[ObjectSpec] = []
    for k in picks[:n_floor]:
        cat, kind, asset, h = floor_cats[k]
        radius = object_radius(kind, asset, h)
        for _ in range(20):
            room = int(lrng.choice(len(rooms), p=room_areas / room_areas.sum()))
            spot = _free_spot(lrng, plan.rooms[room], radius, taken, zones)
            if spot is not None:
                break
        if spot is None:
            continue
        taken.append((*spot, radius))
        objects.append(
            ObjectSpec(len(objects), cat, kind, asset, spot[0], spot[1], float(lrng.uniform(-math.pi, math.pi)), h, radius, size=h)
        )
    taken_walls: list = []
    for asset in painting_assets:
        room = int(lrng.choice(len(rooms), p=room_areas / room_areas.sum()))
        spot = _wall_spot(lrng, plan.rooms[room], plan, 0.8, taken_walls)
        if spot is None:
            continue
        x, z, heading = spot
        objects.append(ObjectSpec(len(objects), "painting", "frame", asset, x, z, heading, 0.0, 0.0, size=0.8, elevation=1.25))
    for name, kind, asset, h, radius, (x, z), d in furniture_specs:
        objects.append(ObjectSpec(len(objects), name, kind, asset, x, z, d, h, radius, size=h, is_target=False))

    return SceneSpec(
        family=family,
        topology=topology,
        layout=layout,
        rooms=rooms,
        doors=tuple(plan.doors),
        objects=tuple(objects),
        split=fam.split_of(topology, layout),
    )


def scene_from_id(sid: str) -> SceneSpec:
    return generate_scene(*parse_scene_id(sid))
