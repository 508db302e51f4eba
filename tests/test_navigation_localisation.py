"""The particle localiser on a hand-made map: a robot walking the walk is placed by its views."""

import math

import numpy as np
import pytest

from nolo.actions import Action
from nolo.navigation.localisation import LocaliserConfig, MonteCarloLocaliser, ParticleLocaliser, make_localiser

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


@pytest.mark.parametrize("method", ["hypotheses", "mcl"])
def test_particles_follow_a_robot_walking_the_walk_and_a_refused_move_moves_none(method):
    nodes = _square_walk()
    rng = np.random.default_rng(1)
    loc = make_localiser(nodes, TURN, LocaliserConfig(method=method), np.random.default_rng(0))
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


def test_monte_carlo_particles_gather_on_the_robot_and_a_lost_robot_is_found_again():
    """MCL: after a few views the particles' weight sits near the robot; carried to the wrong
    place (a kidnapped robot), the particles drawn from the views find it again."""
    nodes = _square_walk()
    rng = np.random.default_rng(3)
    loc = MonteCarloLocaliser(nodes, TURN, LocaliserConfig(method="mcl", particles=1500), np.random.default_rng(0))
    x, y, h = nodes[3]
    for _ in range(5):
        loc.observe(_match(nodes, (x, y, h), rng))
        loc.move(Action.MOVE_FORWARD, blocked=False)
        x, y = x + math.cos(h), y + math.sin(h)
    loc.observe(_match(nodes, (x, y, h), rng))
    near = np.hypot(loc.x - x, loc.y - y) < 1.5
    assert np.exp(loc.logw)[near].sum() > 0.5
    x, y, h = nodes[30]  # kidnapped: the moves say nothing of this
    for _ in range(12):
        loc.observe(_match(nodes, (x, y, h), rng))
        loc.move(Action.MOVE_FORWARD, blocked=False)
        x, y = x + math.cos(h), y + math.sin(h)
    loc.observe(_match(nodes, (x, y, h), rng))
    (ex, ey, eh), margin = loc.estimate()
    assert math.hypot(ex - x, ey - y) < 1.5 and margin > 0


def test_an_unknown_localiser_method_is_refused():
    with pytest.raises(ValueError, match="localiser.method"):
        make_localiser(_square_walk(), TURN, LocaliserConfig(method="kalman"))
