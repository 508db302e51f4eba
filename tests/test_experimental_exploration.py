"""Frontier exploration and wall following off the map (nolo.experimental.exploration)."""

import math

import numpy as np

from nolo.actions import Action
from nolo.experimental.exploration import FrontierExplorer, WallFollower
from nolo.navigation.obstacles import ObstacleMemory

TURN = math.pi / 6
OPEN, WALL = np.array([0.02, 0.03, 0.05, 0.9]), np.array([0.9, 0.05, 0.03, 0.02])


def test_a_view_is_sure_of_as_many_steps_as_its_classes_guarantee():
    e = FrontierExplorer(ObstacleMemory(), sure=0.6)
    assert e.free_ahead(OPEN) == 6
    assert e.free_ahead(WALL) == 0
    assert e.free_ahead(np.array([0.1, 0.2, 0.5, 0.2])) == 3  # P(>= 3) = 0.7, P(>= 6) = 0.2
    assert e.free_ahead(np.array([0.3, 0.4, 0.2, 0.1])) == 1


def test_the_frontier_is_where_the_view_saw_room_and_the_robot_has_not_been():
    memory = ObstacleMemory()
    memory.visit(0.0, 0.0)
    e = FrontierExplorer(memory, scan_radius=8.0)
    assert e.act((0.0, 0.0), 0.0, math.radians(20)) == Action.TURN_LEFT  # a new place: it looks all around
    e.scan_turns = 0
    for k in range(12):  # a full turn on the spot: only the view along +y has room
        e.see((0.0, 0.0), k * TURN, OPEN if k == 3 else WALL)
    assert e.frontiers() == [memory.cell(0.0, 6.0)]
    assert e.act((0.0, 0.0), 0.0, math.radians(20)) == Action.TURN_LEFT  # +y is to the left of +x
    assert e.act((0.0, 0.0), math.pi / 2, math.radians(20)) == Action.MOVE_FORWARD
    for y in range(1, 6):  # walk there: a ray end the robot came near is no frontier any more
        memory.visit(0.0, float(y))
    assert e.frontiers() == [] and e.act((0.0, 5.0), math.pi / 2, math.radians(20)) is None


def test_a_ray_stops_at_a_refused_move_and_a_frontier_not_reached_in_time_is_given_up():
    memory = ObstacleMemory()
    memory.visit(0.0, 0.0)
    memory.refused(0.0, 0.0, 0.0)  # a wall one step along +x, whatever the head says
    e = FrontierExplorer(memory, patience=1.0)
    e.scanned((0.0, 0.0))
    e.see((0.0, 0.0), 0.0, OPEN)
    assert e.frontiers() == [] and memory.cell(3.0, 0.0) not in e.seen  # the ray stops at the mark
    e.see((0.0, 0.0), math.pi, OPEN)
    target = memory.cell(-6.0, 0.0)
    assert e.frontiers() == [target]
    for _ in range(6 + 8 + 1):  # the budget: patience x distance + 8 steps, and the robot never moves
        e.act((0.0, 0.0), 0.0, math.radians(20))
    assert target in e.given_up and e.target is None


def _walk(world_free, start, goal_cells, steps, explorer=None, seed=0, wall=False):
    """Run a robot on a grid world of free unit cells (x, y) with exact moves, starting at
    ``start`` (x, y, heading); the free-space head is the true free distance along the heading.
    Returns the step at which it first stood in one of ``goal_cells`` (None: never)."""
    rng = np.random.default_rng(seed)
    x, y, h = map(float, start)
    memory = ObstacleMemory()
    memory.visit(0.0, 0.0)
    if explorer is not None:
        explorer = FrontierExplorer(memory, scan_radius=8.0)
    ox, oy, turns, blocked, action = 0.0, 0.0, 0, False, None
    follower = WallFollower() if wall else None

    def is_free(px, py):
        return (round(px), round(py)) in world_free

    def head():
        d = 0
        while d < 6 and is_free(x + (d + 1) * math.cos(h), y + (d + 1) * math.sin(h)):
            d += 1
        return np.eye(4)[0 if d == 0 else 1 if d < 3 else 2 if d < 6 else 3]

    for step in range(steps):
        if follower is not None:
            action = follower.act(action, blocked, head())
        elif explorer is not None:
            explorer.see((ox, oy), h, head())
            action = explorer.act((ox, oy), h, math.radians(20))
        else:
            action = None
        if action is None:  # the collector's walk: forward until blocked, then 1-3 turns one way
            if turns > 0:
                turns, action = turns - 1, Action.TURN_LEFT
            elif blocked:
                turns, action = int(rng.choice([1, 2, 3])) - 1, Action.TURN_LEFT
            else:
                action = Action.MOVE_FORWARD
        blocked = False
        if action == Action.MOVE_FORWARD:
            nx, ny = x + math.cos(h), y + math.sin(h)
            if is_free(nx, ny):
                x, y, ox, oy = nx, ny, ox + math.cos(h), oy + math.sin(h)
                memory.visit(ox, oy)
                if (round(x), round(y)) in goal_cells:
                    return step
            else:
                blocked = True
                memory.refused(ox, oy, h)
        else:
            h += TURN if action == Action.TURN_LEFT else -TURN
    return None


def test_frontier_exploration_finds_the_far_room_sooner_than_the_collectors_walk():
    # a 16 x 16 room (a step is a quarter of a metre: 4 m) whose 3-step door, off its middle and
    # behind the robot, opens on a 30-step corridor to a second room
    room = {(i, j) for i in range(16) for j in range(16)}
    corridor = {(i, j) for i in range(16, 46) for j in range(11, 14)}
    far_room = {(i, j) for i in range(46, 62) for j in range(16)}
    world = room | corridor | far_room
    start = (8, 4, math.pi)
    explorer = _walk(world, start, far_room, 600, explorer=True)
    assert explorer is not None, "the frontier explorer never reached the far room"
    collector = [_walk(world, start, far_room, 600, seed=s) for s in range(8)]
    collector = [600 if c is None else c for c in collector]
    assert explorer < np.median(collector), (explorer, collector)


def test_the_wall_follower_leaves_the_room_by_its_door_from_every_start():
    room = {(i, j) for i in range(16) for j in range(16)}
    corridor = {(i, j) for i in range(16, 46) for j in range(11, 14)}
    far_room = {(i, j) for i in range(46, 62) for j in range(16)}
    world = room | corridor | far_room
    starts = [(8, 4, math.pi), (3, 3, 0.0), (12, 2, 1.0), (2, 14, -1.5), (8, 8, 2.0), (14, 14, 0.5)]
    wall = [_walk(world, s, far_room, 600, wall=True) for s in starts]
    assert all(w is not None and w < 400 for w in wall), wall
    collector = [_walk(world, s, far_room, 600, seed=k) for s in starts for k in range(2)]
    assert sum(c is not None for c in collector) <= len(collector) // 2, collector


def test_the_wall_follower_turns_away_from_a_wall_and_toward_it_after_a_step():
    f = WallFollower(lost_after=2)
    assert f.act(None, False, OPEN) == Action.MOVE_FORWARD and not f.following  # open floor: straight on
    assert f.act(Action.MOVE_FORWARD, True, OPEN) == Action.TURN_LEFT and f.following  # a refused move
    assert f.act(Action.TURN_LEFT, False, WALL) == Action.TURN_LEFT  # the head says the next one would be
    assert f.act(Action.TURN_LEFT, False, OPEN) == Action.MOVE_FORWARD
    assert f.act(Action.MOVE_FORWARD, False, OPEN) == Action.TURN_RIGHT  # keep the wall near
    assert f.act(Action.TURN_RIGHT, False, OPEN) == Action.MOVE_FORWARD
    assert f.act(Action.MOVE_FORWARD, False, OPEN) == Action.TURN_RIGHT
    assert f.act(Action.TURN_RIGHT, False, OPEN) == Action.MOVE_FORWARD
    assert f.act(Action.MOVE_FORWARD, False, OPEN) == Action.MOVE_FORWARD and not f.following  # the wall is gone
