"""Goal ranking helpers of NOLO-H: the walk-forward advance of the goal scores and the
distinctive-colour term, the goal detector's views and fit (nolo.navigation.navigator)."""

import numpy as np

from nolo.navigation.navigator import advance_scores, colour_histograms, colour_match


def test_advance_moves_scores_forward_along_straight_runs_only():
    # nodes 0-3 one straight run, a turn after 3, nodes 4-6 the next run
    forward = np.array([True, True, True, False, True, True, False])
    score = np.array([0.1, 0.9, 0.2, 0.3, 0.8, 0.1, 0.05])
    out = advance_scores(score, forward, 2)
    assert out.argmax() == 3  # node 1's score two steps on, still before the turn
    assert out[3] == 0.9
    assert out[6] == 0.8  # node 4's run ends at node 6: the score stops there
    assert out[0] == out[1] == out[4] == score.min()  # nothing arrives at a run's first nodes
    np.testing.assert_array_equal(advance_scores(score, forward, 0), score)
    # every node's score lands on the node found by walking forward
    one = advance_scores(score, forward, 1)
    assert one[2] == 0.9 and one[5] == 0.8


def test_colour_match_prefers_the_frame_with_the_goal_s_rare_colour():
    grey = np.full((32, 32, 3), 128, np.uint8)
    red = grey.copy()
    red[8:24, 8:24] = (220, 30, 30)
    blue = grey.copy()
    blue[:, :16] = (30, 30, 220)
    frames = np.stack([grey, blue, red, blue, grey])
    hist = colour_histograms(frames)
    assert hist.shape == (5, 48) and hist[0].sum() == 0  # grey is in no bin
    goal = colour_histograms(np.stack([red]))[0]
    match = colour_match(hist, goal)
    assert match.argmax() == 2 and match[2] > 0.9 and match[1] == 0
    # a goal whose colours are all grey gives no colour evidence
    assert not colour_match(hist, colour_histograms(grey[None])[0]).any()


def test_goal_views_are_nearer_crops_of_the_goal_made_the_same_from_a_seed():
    from nolo.navigation.navigator import goal_views

    rng = np.random.default_rng(0)
    goal = rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)
    views = goal_views(goal, 5, seed=3)
    assert views.shape == (5, 40, 60, 3) and views.dtype == np.uint8
    assert np.array_equal(views, goal_views(goal, 5, seed=3)) and not np.array_equal(views, goal_views(goal, 5, seed=4))
    assert not any(np.array_equal(v, goal) for v in views)


def test_goal_detector_tells_the_goal_s_views_from_the_video_s_frames():
    from nolo.navigation.navigator import fit_goal_detector

    rng = np.random.default_rng(0)
    d = 32
    direction = np.zeros(d, np.float32)
    direction[0] = 1.0
    pos = rng.normal(0, 0.3, (20, d)).astype(np.float32) + 2 * direction
    neg = rng.normal(0, 0.3, (300, d)).astype(np.float32)
    w, b = fit_goal_detector(pos, neg)
    prob = lambda x: 1 / (1 + np.exp(-(x @ w + b)))  # noqa: E731
    assert prob(2 * direction) > 0.9 and prob(np.zeros(d, np.float32)) < 0.1
