"""The localisers on a hand-made map: a robot that starts off the walk is placed by its matches."""

import math

import numpy as np

from nolo.actions import Action
from nolo.navigation.localisation import LocaliserConfig, ParticleLocaliser, VoteLocaliser

TURN = math.radians(30)


def _square_walk(side: int = 12) -> np.ndarray:
    """Node poses (x, y, heading) of a walk around a square, one node per step."""
    poses, h, xy = [], 0.0, np.zeros(2)
    for _ in range(4):
        for _ in range(side):
            poses.append((xy[0], xy[1], h))
            xy = xy + (math.cos(h), math.sin(h))
        h += 3 * TURN
    return np.array(poses)


def _match(nodes: np.ndarray, pose, rng, wrong: float) -> np.ndarray:
    """A view's per-node match: high at the nodes near ``pose`` facing its way, and now and then
    a look-alike somewhere else."""
    d = np.hypot(*(nodes[:, :2] - pose[:2]).T)
    dh = np.abs(np.angle(np.exp(1j * (nodes[:, 2] - pose[2]))))
    m = np.exp(-0.5 * (d / 0.8) ** 2) * (dh < TURN * 1.5)
    if rng.random() < wrong:
        m = np.zeros(len(nodes))
        m[rng.integers(len(nodes))] = 1.0
    return m + 0.01 * rng.random(len(nodes))


def _drive(loc, nodes, start, actions, rng, wrong):
    """Move the true pose (map frame) and the localiser together; the true pose at the end."""
    x, y, h = start
    for a in actions:
        loc.move(a, blocked=False)
        if a == Action.MOVE_FORWARD:
            x, y = x + math.cos(h), y + math.sin(h)
        else:
            h += TURN if a == Action.TURN_LEFT else -TURN
        loc.observe(_match(nodes, (x, y, h), rng, wrong))
    return x, y, h


def test_votes_place_a_robot_that_started_off_the_walk():
    nodes = _square_walk()
    rng = np.random.default_rng(0)
    loc = VoteLocaliser(nodes, TURN, LocaliserConfig(kind="votes"))
    # start 3 steps inside the square, facing down its first side's direction + 90 deg:
    # walk 3 steps onto the side, turn to follow it, and follow it (with 20 % wrong matches)
    F, L = Action.MOVE_FORWARD, Action.TURN_LEFT
    start = (5.0, 3.0, -3 * TURN)
    actions = [F, F, F, L, L, L] + [F] * 6 + [L, L, L] + [F] * 8
    x, y, h = _drive(loc, nodes, start, actions, rng, wrong=0.2)
    (ex, ey, eh), margin = loc.estimate()
    assert math.hypot(ex - x, ey - y) < 1.0
    assert abs(np.angle(np.exp(1j * (eh - h)))) < TURN / 2
    assert margin > 1.0
    # walked back off the walk, into the square, it stays placed: the transform holds
    x2, y2, _ = x, y, h
    for a in [L, L, L, F, F, F]:
        loc.move(a, blocked=False)
        if a == F:
            x2, y2 = x2 + math.cos(h), y2 + math.sin(h)
        else:
            h += TURN
        loc.observe(0.01 * rng.random(len(nodes)))  # no view matches off the walk
    (ex, ey, _), _ = loc.estimate()
    assert math.hypot(ex - x2, ey - y2) < 1.0


def test_a_refused_move_moves_no_vote():
    nodes = _square_walk()
    loc = VoteLocaliser(nodes, TURN, LocaliserConfig(kind="votes"))
    loc.move(Action.MOVE_FORWARD, blocked=True)
    assert np.allclose(loc.own, 0) and loc.own_bin == 0
    loc.move(Action.MOVE_FORWARD, blocked=False)
    loc.move(Action.TURN_RIGHT, blocked=False)
    assert np.allclose(loc.own, (1, 0)) and loc.own_bin == loc.bins - 1


def test_particles_and_votes_agree_on_a_robot_walking_the_walk():
    nodes = _square_walk()
    F = Action.MOVE_FORWARD
    for kind in (ParticleLocaliser, VoteLocaliser):
        rng = np.random.default_rng(1)
        loc = kind(nodes, TURN, LocaliserConfig())
        loc.observe(_match(nodes, tuple(nodes[2]), rng, 0.0))
        x, y, h = _drive(loc, nodes, tuple(nodes[2]), [F] * 6, rng, wrong=0.0)
        (ex, ey, _), _ = loc.estimate()
        assert math.hypot(ex - x, ey - y) < 1.0, kind.__name__
