"""The particle localiser on a hand-made map: a robot walking the walk is placed by its views."""

import math

import numpy as np
import pytest

from nolo.actions import Action
from nolo.navigation.localisation import LocaliserConfig, ParticleLocaliser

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


def _match(nodes: np.ndarray, pose, rng) -> np.ndarray:
    """A view's per-node match: high at the nodes near ``pose`` facing its way."""
    d = np.hypot(*(nodes[:, :2] - pose[:2]).T)
    dh = np.abs(np.angle(np.exp(1j * (nodes[:, 2] - pose[2]))))
    return np.exp(-0.5 * (d / 0.8) ** 2) * (dh < TURN * 1.5) + 0.01 * rng.random(len(nodes))


def test_particles_follow_a_robot_walking_the_walk_and_a_refused_move_moves_none():
    nodes = _square_walk()
    rng = np.random.default_rng(1)
    loc = ParticleLocaliser(nodes, TURN, LocaliserConfig())
    x, y, h = nodes[2]
    loc.observe(_match(nodes, (x, y, h), rng))
    for blocked in [False] * 6 + [True] * 2:
        loc.move(Action.MOVE_FORWARD, blocked=blocked)
        if not blocked:
            x, y = x + math.cos(h), y + math.sin(h)
        loc.observe(_match(nodes, (x, y, h), rng))
    (ex, ey, eh), margin = loc.estimate()
    assert math.hypot(ex - x, ey - y) < 1.0
    assert abs(np.angle(np.exp(1j * (eh - h)))) < TURN / 2
    assert margin > 0


def test_a_view_matching_few_nodes_weighs_particles_as_the_full_grid_does():
    """observe() fills its look-up grid from the matching nodes alone when few match (the
    navigator's view_candidates); the particles' weights are those of the full grid."""
    rng = np.random.default_rng(0)
    poses = np.c_[rng.uniform(0, 12, (200, 2)), rng.integers(0, 12, 200) * math.pi / 6]
    sparse, full = ParticleLocaliser(poses, math.pi / 6), ParticleLocaliser(poses, math.pi / 6)
    for _ in range(5):
        match = np.zeros(200)
        some = rng.choice(200, 20, replace=False)
        match[some] = rng.random(20)
        sparse.observe(match)
        # the same values, with every node given a tiny match: the full grid's path
        full.observe(np.where(match > 0, match, 0.0) + np.where(match > 0, 0.0, 1e-300))
    assert np.allclose(sparse.logw, full.logw, rtol=0, atol=1e-12)
    assert sparse.logw.max() > full.logw.min()  # the matching nodes' particles gained weight


def test_particles_start_at_the_nodes_headings_and_as_many_turns_either_side_as_asked():
    nodes = _square_walk()
    bins = round(2 * math.pi / TURN)
    node_bin = np.mod(np.rint(nodes[:, 2] / TURN).astype(int), bins)
    for headings, per_node in ((0, 1), (1, 3), (2, 5), (6, bins), (20, bins)):
        loc = ParticleLocaliser(nodes, TURN, LocaliserConfig(headings=headings, reseed=0.5))
        assert len(loc.x) == per_node * len(nodes)
        for _ in range(3):  # restarted particles keep to the same headings around their node's
            loc.observe(np.random.default_rng(headings).random(len(nodes)))
            node = np.argmin(np.hypot(loc.x[:, None] - nodes[None, :, 0], loc.y[:, None] - nodes[None, :, 1]), axis=1)
            off = np.mod(loc.h - node_bin[node] + bins // 2, bins) - bins // 2
            assert np.abs(off).max() <= min(headings, bins // 2)


def test_a_refused_move_weighs_down_the_particles_that_face_along_the_walk():
    """bump: a blocked forward move contradicts the particles whose step ahead is where the walk
    went (the way was open there), not those facing off it; at 1 (off) it changes nothing."""
    nodes = _square_walk()
    loc = ParticleLocaliser(nodes, TURN, LocaliserConfig(bump=0.1, headings=0, reseed=0.0))
    off = ParticleLocaliser(nodes, TURN, LocaliserConfig(bump=1.0, headings=0, reseed=0.0))
    loc.move(Action.MOVE_FORWARD, blocked=True)
    off.move(Action.MOVE_FORWARD, blocked=True)
    assert not off.logw.any()
    # every particle sits on a node facing the walk's way: the walk's next node is a step ahead
    # (the last node of a side faces the corner, where the next side starts)
    assert np.allclose(loc.logw[:-1], math.log(0.1))
    loc.logw[:] = 0.0
    loc.h = np.mod(loc.h - 3, loc.bins)  # a quarter turn right: out of the square, off the walk
    loc.move(Action.MOVE_FORWARD, blocked=True)
    assert not loc.logw.any()
    with pytest.raises(ValueError, match="bump"):
        ParticleLocaliser(nodes, TURN, LocaliserConfig(bump=0.0))
    with pytest.raises(ValueError, match="headings must be >= 0"):
        ParticleLocaliser(nodes, TURN, LocaliserConfig(headings=-1))
