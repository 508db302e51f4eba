"""Pseudo-odometry, the context graph and planning, on hand-made trajectories."""

import math

import numpy as np
import pytest

from nolo.actions import Action
from nolo.navigation.graph import ContextGraph, GraphConfig
from nolo.navigation.odometry import ARRIVED, dead_reckon, plan_steps, relative, same_place

F, L, R = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT)


def square_loop(side: int = 4, laps: int = 2) -> list[int]:
    """Walk a square of `side` steps `laps` times, turning left 90 degrees (3 x 30) at each corner."""
    return ([F] * side + [L, L, L]) * 4 * laps


def test_dead_reckon_square_returns_home():
    poses = dead_reckon(np.array(square_loop(4, 1)))
    assert np.allclose(poses[-1, :2], 0.0, atol=1e-9)
    assert math.isclose(poses[-1, 2] % (2 * math.pi), 0.0, abs_tol=1e-9)
    assert np.allclose(poses[4], [4, 0, 0])  # four steps along +x


def test_static_pairs_do_not_move():
    actions = np.array([F, F, F])
    poses = dead_reckon(actions, np.array([False, True, False]))
    assert np.allclose(poses[:, 0], [0, 1, 1, 2])


def test_plan_steps_and_first_action():
    a = np.array([0.0, 0.0, 0.0])
    ahead = np.array([3.0, 0.0, 0.0])
    left = np.array([0.0, 2.0, math.pi / 2])
    steps, first = plan_steps(np.stack([a, a, a]), np.stack([ahead, left, a]))
    assert steps.tolist() == [3, 3 + 2, 0]  # walk 3; turn 3 x 30 then walk 2; already there
    assert first.tolist() == [F, L, ARRIVED]
    _, first = plan_steps(a, np.array([0.0, 0.0, -math.pi / 3]))
    assert int(first) == R  # same spot, heading to the right: turn right


def test_relative_and_same_place():
    a = np.array([1.0, 1.0, math.pi / 2])  # facing +y
    b = np.array([1.0, 3.0, math.pi / 2])
    fwd, left, dh = relative(a, b)
    assert np.allclose([fwd, left, dh], [2.0, 0.0, 0.0])
    assert same_place(a, b)
    assert not same_place(a, np.array([1.0, 3.0, -math.pi / 2]))  # same spot, facing the other way
    assert not same_place(a, np.array([5.0, 1.0, math.pi / 2]))


def test_graph_finds_loop_closures_where_the_walk_revisits():
    actions = np.array(square_loop(4, 2))
    g = ContextGraph.from_labels(actions, None)
    assert g.n == len(actions) + 1
    assert len(g.loop_closures) > 0
    lap = len(actions) // 2
    # every closure joins a frame of the first lap with its twin of the second (or a corner's neighbours)
    gaps = np.abs(g.loop_closures[:, 1] - g.loop_closures[:, 0])
    assert (gaps >= lap - 6).all() or (np.isin(gaps % lap, [0, 1, 2, 3, lap - 1, lap - 2, lap - 3])).all()
    assert any(abs(int(j) - int(i)) == lap for i, j in g.loop_closures)


def test_a_straight_walk_has_no_loop_closures():
    g = ContextGraph.from_labels(np.array([F] * 30), None)
    assert len(g.loop_closures) == 0
    assert g.num_edges == 30


def test_blocked_repeats_are_not_nodes():
    actions = np.array([F, F, F, F])
    static = np.array([False, True, True, False])
    g = ContextGraph.from_labels(actions, static)
    assert g.frames.tolist() == [0, 1, 4]


def test_planning_takes_the_shortcut_a_loop_closure_opens():
    # out along +x, turn around, come back: the return path passes the outbound frames
    out = [F] * 8
    back = [L] * 6 + [F] * 8
    g = ContextGraph.from_labels(np.array(out + back), None, cfg=GraphConfig(link_radius=0.6))
    goal = len(out) + len(back)  # the last frame, back at the start
    dist, pred = g.plan([goal])
    # from the far end the way home is 8 steps (plus the least cost of joining the two views of
    # the start), not the walk's 6 turns + 8 steps of frames in time order
    assert dist[8] <= 8.0 + 0.25 + 1e-6
    assert dist[0] <= 0.25 + 1e-6  # frame 0 stands where the goal frame does
    # following the predecessors from frame 4 reaches the goal
    node, hops = 4, 0
    while pred[node] >= 0 and hops < 100:
        node, hops = int(pred[node]), hops + 1
    assert node == goal


def test_plan_with_goal_costs_prefers_the_confident_goal():
    g = ContextGraph.from_labels(np.array([F] * 20), None)
    dist, _ = g.plan([0, 20], goal_costs=[0.0, 50.0])
    assert dist[15] == pytest.approx(15.0)  # 15 steps to goal 0 beats 5 + 50 to goal 20
    assert g.waypoint(15, g.plan([0])[1], lookahead=3.0) == 12
    # a negative or infinite start cost would make Dijkstra's answer meaningless
    for bad in ([0.0, -1.0], [0.0, np.inf], [0.0]):
        with pytest.raises(ValueError, match="finite cost"):
            g.plan([0, 20], goal_costs=bad)


def test_a_loop_closure_sends_the_plan_the_short_way_round_a_loop():
    # a square walk whose last frame closes on the first: two ways from node 0 to the far corner
    poses = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0], [2, 2, 0], [1, 2, 0], [0, 2, 0], [0, 1, 0]], float)
    g = ContextGraph(poses, cfg=GraphConfig(link_radius=0.5))
    assert g.plan([4])[1][0] == 1  # along the walk only
    g.add_closures(np.array([[7, 0]]))
    assert g.plan([4])[1][0] == 7  # the closure makes the way by node 7 the shorter (3.25 steps against 4)


def test_plan_needs_a_goal():
    g = ContextGraph.from_labels(np.array([F] * 5), None)
    with pytest.raises(ValueError, match="at least one goal"):
        g.plan([])


@pytest.mark.parametrize("wrong_turns", [1, 2])
def test_drift_correction_on_the_turn_lattice_undoes_wrong_turn_labels(wrong_turns):
    from nolo.navigation.posegraph import correct_poses

    # two laps of a square; turns of the second lap's first corner are read as MoveForward
    true = np.array(square_loop(4, 2))
    labels = true.copy()
    lap = len(true) // 2
    wrong = lap + 4 + np.arange(wrong_turns)  # TurnLefts of the second lap
    assert (labels[wrong] == L).all()
    labels[wrong] = F
    truth = dead_reckon(true)
    drifted = dead_reckon(labels)
    assert np.abs(drifted[-1, :2] - truth[-1, :2]).max() > 2  # the second lap is turned away
    # loop closures: each frame of the second lap is the same place as its twin of the first
    closures = np.array([(i, i + lap) for i in range(0, lap, 2)])
    steps = np.hypot(*np.diff(drifted[:, :2], axis=0).T)
    fixed = correct_poses(drifted, steps, closures, math.radians(30), tolerance=0.0, lattice=True)
    def heading_error(p):
        return np.abs((p[:, 2] - truth[:, 2] + np.pi) % (2 * np.pi) - np.pi).mean()

    assert heading_error(fixed) < 0.25 * heading_error(drifted)  # the missing turn is put back
    # positions: the wrong label's extra step stays, the turned lap comes back
    before = np.hypot(*(drifted[:, :2] - truth[:, :2]).T).mean()
    after = np.hypot(*(fixed[:, :2] - truth[:, :2]).T).mean()
    assert after < 0.7 * before
    # the default (one turn of tolerance, as measured in closed loop) sees only errors of two turns or more
    default = correct_poses(drifted, steps, closures, math.radians(30))
    assert (heading_error(default) < heading_error(drifted)) == (wrong_turns >= 2)
    # with no closures nothing changes
    assert np.allclose(correct_poses(drifted, steps, np.zeros((0, 2), int), math.radians(30)), drifted)


def test_closures_the_fit_cannot_make_meet_are_dropped():
    from nolo.navigation.posegraph import correct_poses, reject_closures

    # two laps of a square, labels exact: each frame of the second lap revisits its twin
    actions = np.array(square_loop(6, 2))
    truth = dead_reckon(actions)
    lap = len(actions) // 2
    revisits = [(i, i + lap) for i in range(0, lap, 3)]
    # look-alike places: corners joined to the opposite side of the square (> 4 steps apart)
    far = [(i, j) for i in range(0, 2 * lap, 7) for j in range(i + 10, 2 * lap, 11)
           if np.hypot(*(truth[i, :2] - truth[j, :2])) > 4][:4]
    assert len(far) == 4
    closures = np.array(revisits + far)
    steps = np.hypot(*np.diff(truth[:, :2], axis=0).T)
    turn = math.radians(30)
    bent = correct_poses(truth, steps, closures, turn)
    fitted, kept = reject_closures(truth, steps, closures, turn, max_gap=2.0)
    assert kept[: len(revisits)].all() and not kept[len(revisits):].any()
    def error(p):
        return np.hypot(*(p[:, :2] - truth[:, :2]).T).mean()

    assert error(fitted) < 0.01 < error(bent)  # the look-alikes bent the square; without them it is exact
    # nothing to drop: the same as correct_poses
    same, all_kept = reject_closures(truth, steps, np.array(revisits), turn, max_gap=2.0)
    assert all_kept.all() and np.allclose(same, correct_poses(truth, steps, np.array(revisits), turn))
    # max_gap 0 (the navigator's default): every closure kept, correct_poses alone
    off, none_dropped = reject_closures(truth, steps, closures, turn, max_gap=0.0)
    assert none_dropped.all() and np.allclose(off, bent)
