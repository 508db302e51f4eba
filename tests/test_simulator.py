import math

import numpy as np
import pytest

from nolo.actions import Action
from nolo.simulator.protocol import Pose, Simulator, SimulatorConfig
from nolo.simulator.scenes import TARGET_CATEGORIES, generate_scene, object_radius
from tests.helpers.floor_plans import box, make_spec, mesh, painting, room


def test_implements_the_protocol(sim):
    assert isinstance(sim, Simulator)


def test_action_geometry_is_exact(sim, two_rooms_spec):
    sim.load_scene(two_rooms_spec)
    sim.reset(Pose(1.0, 1.0, 0.0))
    obs = sim.step(Action.MOVE_FORWARD)
    assert obs.pose.x == pytest.approx(1.25, abs=1e-9) and obs.pose.z == pytest.approx(1.0, abs=1e-9)
    assert not obs.collision
    obs = sim.step(Action.TURN_LEFT)
    assert obs.pose.heading == pytest.approx(math.radians(30), abs=1e-9)
    assert (obs.pose.x, obs.pose.z) == pytest.approx((1.25, 1.0))
    obs = sim.step(Action.MOVE_FORWARD)  # forward = (cos d, -sin d): north-east
    assert obs.pose.x == pytest.approx(1.25 + 0.25 * math.cos(math.radians(30)), abs=1e-9)
    assert obs.pose.z == pytest.approx(1.0 - 0.25 * math.sin(math.radians(30)), abs=1e-9)
    for _ in range(2):
        obs = sim.step(Action.TURN_RIGHT)
    assert obs.pose.heading == pytest.approx(math.radians(-30), abs=1e-9)
    before = obs.pose
    obs = sim.step(Action.STOP)
    assert obs.pose == before


def test_blocked_forward_is_a_collision_and_stays_put(sim, two_rooms_spec):
    sim.load_scene(two_rooms_spec)
    sim.reset(Pose(0.35, 1.0, math.pi))  # facing the west wall, 0.35 m away, radius 0.2
    obs = sim.step(Action.MOVE_FORWARD)
    assert obs.collision and obs.pose == Pose(0.35, 1.0, math.pi)
    obs = sim.step(Action.TURN_LEFT)
    assert not obs.collision
    # objects block too
    b = two_rooms_spec.objects[1]
    sim.reset(Pose(b.x + b.radius + 0.3, b.z, math.pi))
    assert sim.step(Action.MOVE_FORWARD).collision


def test_frames_are_deterministic(sim):
    spec = generate_scene("apartments", 2, 3)
    sim.load_scene(spec)
    pose = sim.nav.sample_pose(np.random.default_rng(1))
    a = [sim.reset(pose).frame] + [sim.step(x).frame for x in (0, 1, 0, 2)]
    sim.load_scene(generate_scene("apartments", 5, 1))
    sim.load_scene(spec)
    b = [sim.reset(pose).frame] + [sim.step(x).frame for x in (0, 1, 0, 2)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert a[0].shape == (96, 96, 3) and a[0].dtype == np.uint8
    assert not np.array_equal(a[0], a[2])


def test_two_simulators_in_one_process_each_show_their_own_scene(sim):
    """Their GL contexts share MiniWorld's display list of the static scene (the report renders
    its videos with a second simulator beside an evaluation's): neither may draw the other's rooms."""
    from nolo.simulator.miniworld_backend import MiniWorldSimulator

    sim.load_scene(generate_scene("apartments", 2, 3))
    pose = sim.nav.sample_pose(np.random.default_rng(1))
    mine = sim.reset(pose).frame
    other = MiniWorldSimulator(SimulatorConfig(resolution=96))
    try:
        other.load_scene(generate_scene("apartments", 5, 1))
        theirs = other.reset(pose).frame
        assert np.array_equal(sim.reset(pose).frame, mine)
        assert np.array_equal(other.reset(pose).frame, theirs) and not np.array_equal(mine, theirs)
    finally:
        other.close()


def test_visibility_respects_occlusion(sim):
    # a box in room B seen from room A through the shared wall (no door): not visible
    spec = make_spec([room(0, 4, 0, 4), room(4, 8, 0, 4)], objects=[box(0, 6.0, 2.0)])
    sim.load_scene(spec)
    behind = sim.reset(Pose(3.0, 2.0, 0.0))
    assert behind.visible_pixels[0] == 0
    # the same box, same direction and distance, with no wall between: visible
    open_spec = make_spec([room(0, 8, 0, 4)], objects=[box(0, 6.0, 2.0)])
    sim.load_scene(open_spec)
    seen = sim.reset(Pose(3.0, 2.0, 0.0))
    assert seen.visible_pixels[0] > 30
    # partly hidden behind another box: fewer pixels than in the open
    sim.load_scene(make_spec([room(0, 8, 0, 4)], objects=[box(0, 6.0, 2.0), box(1, 4.6, 2.15, size=0.4, colour="purple")]))
    partly = sim.reset(Pose(3.0, 2.0, 0.0))
    assert 0 < partly.visible_pixels[0] < seen.visible_pixels[0]
    # looking away: nothing
    sim.load_scene(open_spec)
    assert sim.reset(Pose(3.0, 2.0, math.pi)).visible_pixels[0] == 0


def test_visible_pixels_match_the_rendered_object(sim):
    """The occlusion count agrees with the object's pixels in the frame (a green box on a plain floor)."""
    sim.load_scene(make_spec([room(0, 8, 0, 4)], objects=[box(0, 5.0, 2.0)]))
    obs = sim.reset(Pose(3.0, 2.0, 0.0))
    f = obs.frame.astype(int)
    green = (f[..., 1] > 120) & (f[..., 0] < 90) & (f[..., 2] < 90)
    assert abs(int(green.sum()) - int(obs.visible_pixels[0])) < 0.2 * obs.visible_pixels[0]


@pytest.mark.parametrize("category", [c for c in TARGET_CATEGORIES if c[1] != "frame"], ids=lambda c: c[0])
def test_objects_within_one_metre_are_in_frame(sim, category):
    name, kind, asset, h = category
    r = object_radius(kind, asset, h)
    obj = mesh(0, name, asset, 4.0, 2.0, h) if kind == "mesh" else box(0, 4.0, 2.0, size=h, colour=asset)
    sim.load_scene(make_spec([room(0, 8, 0, 4)], objects=[obj]))
    for surface in (0.25, 0.5, 0.99):
        d = r + max(surface, sim.config.agent_radius - r + 0.05)
        obs = sim.reset(Pose(4.0 - d, 2.0, 0.0))
        assert obs.distances[0] <= 1.0 + 1e-6
        assert obs.visible_pixels[0] >= sim.config.min_visible_pixels, (name, surface)
        assert sim.is_success(obs, 0)


def test_paintings_within_one_metre_are_in_frame(sim):
    sim.load_scene(make_spec([room(0, 8, 0, 4)], objects=[painting(0, 8.0, 2.0, facing=math.pi)]))
    for d in (0.5, 1.0):
        obs = sim.reset(Pose(8.0 - d, 2.0, 0.0))
        assert obs.distances[0] == pytest.approx(d)
        assert sim.is_success(obs, 0)


def test_success_needs_visible_and_within_one_metre(sim):
    sim.load_scene(make_spec([room(0, 8, 0, 4)], objects=[box(0, 4.0, 2.0)]))
    r = sim.spec.objects[0].radius
    assert sim.is_success(sim.reset(Pose(4.0 - r - 0.8, 2.0, 0.0)), 0)
    assert not sim.is_success(sim.reset(Pose(4.0 - r - 0.8, 2.0, math.pi)), 0)  # close but looking away
    far = sim.reset(Pose(4.0 - r - 2.0, 2.0, 0.0))
    assert far.visible_pixels[0] > 0 and not sim.is_success(far, 0)  # seen but too far


def test_render_at_leaves_the_agent_in_place(sim, two_rooms_spec):
    sim.load_scene(two_rooms_spec)
    sim.reset(Pose(1.0, 1.0, 0.0))
    sim.render_at(Pose(6.0, 2.0, 1.0))
    assert sim.pose == Pose(1.0, 1.0, 0.0)


def test_config_validation():
    with pytest.raises(ValueError, match="resolution must be in 64..224"):
        SimulatorConfig(resolution=32)
    with pytest.raises(ValueError, match="even"):
        SimulatorConfig(resolution=101)


def test_view_cone_cull_never_loses_a_visible_object(sim):
    rng = np.random.default_rng(5)
    for fam, topo in (("apartments", 7), ("buildings", 5)):
        sim.load_scene(generate_scene(fam, topo, 1))
        every = np.arange(len(sim.spec.targets))
        culled = sim._maybe_in_view
        for _ in range(25):
            sim.set_pose(sim.nav.sample_pose(rng))
            fast = sim.observe().visible_pixels
            sim._maybe_in_view = lambda every=every: every
            try:
                exact = sim.observe().visible_pixels
            finally:
                sim._maybe_in_view = culled
            assert np.array_equal(fast, exact)


def test_vectorised_intersect_matches_miniworld(sim):
    from miniworld.miniworld import MiniWorldEnv

    sim.load_scene(generate_scene("buildings", 4, 1))
    env = sim._env
    rng = np.random.default_rng(2)
    lo_x, hi_x, lo_z, hi_z = sim.spec.bounds
    for _ in range(300):
        pos = np.array([rng.uniform(lo_x, hi_x), 0.0, rng.uniform(lo_z, hi_z)])
        fast = env.intersect(env.agent, pos, env.agent.radius)
        slow = MiniWorldEnv.intersect(env, env.agent, pos, env.agent.radius)
        assert (fast is True) == (slow is True) and (fast is None) == (slow is None)
        if fast not in (True, None):
            assert fast is slow


def test_building_a_simulator_prints_nothing():
    """MiniWorld's "Falling back to num_samples=4" (llvmpipe offers 4 samples) is not printed."""
    import subprocess
    import sys

    code = (
        "from nolo.simulator.miniworld_backend import MiniWorldSimulator\n"
        "from nolo.simulator.protocol import SimulatorConfig\n"
        "MiniWorldSimulator(SimulatorConfig(resolution=64)).close()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert "Falling back" not in out.stdout + out.stderr
