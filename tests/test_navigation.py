import math

import numpy as np
import pytest

from nolo.simulator.navigation import NavigationGrid, segments_cross, surface_distance, wall_segments
from tests.helpers.floor_plans import box, make_spec, painting, room


def test_geodesic_in_a_straight_corridor_is_the_straight_line():
    spec = make_spec([room(0, 10, 0, 2)], objects=[box(0, 9.5, 1.0)])
    nav = NavigationGrid(spec, agent_radius=0.2, success_distance=1.0)
    r = spec.objects[0].radius
    # the success region starts where the centre is 1 m + radius from the box centre
    expected = (9.5 - (1.0 + r)) - 1.0
    assert nav.geodesic_distance(1.0, 1.0, 0) == pytest.approx(expected, abs=0.08)
    assert nav.geodesic_distance(9.0, 1.0, 0) == 0.0


def test_geodesic_goes_through_the_door(two_rooms_spec):
    nav = NavigationGrid(two_rooms_spec, agent_radius=0.2, success_distance=1.0)
    r = two_rooms_spec.objects[0].radius
    d = nav.geodesic_distance(2.0, 0.5, 0)
    straight = 4.0 - (1.0 + r)
    # any path passes the wall's end (4, 3) at a distance >= the agent radius: bounds by hand
    via_corner = math.hypot(2, 2.5) + math.hypot(2, 2.5) - (1.0 + r)
    via_clearance = math.hypot(2, 2.7) + math.hypot(2, 2.7) - (1.0 + r)
    assert via_corner * 0.99 <= d <= via_clearance * 1.03
    assert d > straight + 2.0
    path = nav.shortest_path(2.0, 0.5, 0)
    assert path[:, 1].max() > 3.0  # it really goes up to the door


def test_no_door_means_unreachable():
    spec = make_spec([room(0, 4, 0, 4), room(4, 8, 0, 4)], objects=[box(0, 6.0, 0.5)])
    nav = NavigationGrid(spec)
    assert math.isinf(nav.geodesic_distance(2.0, 0.5, 0))


def test_free_space_keeps_the_agent_radius_from_walls_and_objects(two_rooms_spec):
    nav = NavigationGrid(two_rooms_spec, agent_radius=0.2)
    assert nav.is_navigable(1.0, 1.0)
    assert not nav.is_navigable(0.1, 1.0)  # 0.1 m from the west wall
    assert not nav.is_navigable(4.0, 1.0)  # inside the shared wall
    assert nav.is_navigable(4.0, 3.5)  # in the doorway
    o = two_rooms_spec.objects[1]
    assert not nav.is_navigable(o.x + o.radius + 0.1, o.z)
    assert nav.is_navigable(o.x + o.radius + 0.3, o.z)


def test_surface_distance_definition():
    b = box(0, 0.0, 0.0)
    assert surface_distance(b, 3.0, 0.0) == pytest.approx(3.0 - b.radius)
    assert surface_distance(b, 0.1, 0.0) == 0.0
    p = painting(1, 0.0, 2.0, facing=-math.pi / 2)  # on the wall z = 2, facing +z... along x
    assert surface_distance(p, 0.0, 3.0) == pytest.approx(1.0)
    assert surface_distance(p, 0.4 + 1.0, 2.0) == pytest.approx(1.0)


def test_walls_have_door_gaps(two_rooms_spec):
    segs = wall_segments(two_rooms_spec)
    through_door = segments_cross(np.array([[3.5, 3.5]]), np.array([[4.5, 3.5]]), segs)
    through_wall = segments_cross(np.array([[3.5, 1.0]]), np.array([[4.5, 1.0]]), segs)
    assert not through_door[0] and through_wall[0]


def test_sample_pose_is_navigable(two_rooms_spec):
    nav = NavigationGrid(two_rooms_spec)
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = nav.sample_pose(rng)
        assert nav.is_navigable(p.x, p.z)
