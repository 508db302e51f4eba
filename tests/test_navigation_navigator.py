"""The place model and the hierarchical navigator (NOLO-H) end to end on a small two-room house."""

import dataclasses

import numpy as np
import pytest
import torch

from nolo.data.dataset import Dataset
from tests.helpers.floor_plans import box, make_spec, room

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def nav_rooms_spec(two_rooms_spec):
    """The two-room house with brick walls in room A: rooms that look alike cannot be told apart
    from one view, by people or by a place model trained on one house."""
    a, b = two_rooms_spec.rooms
    return dataclasses.replace(two_rooms_spec, rooms=(dataclasses.replace(a, wall_tex="brick_wall"), b))


@pytest.fixture(scope="module")
def two_room_data(sim, nav_rooms_spec, tmp_path_factory):
    from nolo.data.collect import CollectConfig, collect_scene

    root = tmp_path_factory.mktemp("navds")
    collect_scene(sim, nav_rooms_spec, root, CollectConfig(num_frames=400, rollouts=2, goal_views=2, episodes_per_goal=4))
    return root


@pytest.fixture(scope="module")
def other_house(sim, tmp_path_factory):
    """A second house (one concrete room, a red box): the place model's "another house" pairs,
    and a goal that the two-room video never shows."""
    from nolo.data.collect import CollectConfig, collect_scene

    root = tmp_path_factory.mktemp("otherds")
    spec = make_spec([dataclasses.replace(room(0, 5, 0, 3), wall_tex="concrete")], (), [box(0, 4.0, 1.5, colour="red")], topology=2)
    collect_scene(sim, spec, root, CollectConfig(num_frames=300, rollouts=1, goal_views=2, episodes_per_goal=2))
    return root


@pytest.fixture(scope="module")
def place_model(two_room_data, other_house, tmp_path_factory):
    from nolo.model.place_model import PlaceModelConfig
    from nolo.training.place import PlaceTrainConfig, train_place_model

    path = tmp_path_factory.mktemp("place") / "place.safetensors"
    cfg = PlaceTrainConfig(model=PlaceModelConfig(encoder="efficientnet_lite0", feature_dim=1280, image_size=64, hidden=128, embed_dim=128),
                           labels="ground_truth", steps=400, batch_size=128, seed=0, threads=2, pixel_steps=80, pixel_frames=16,
                           free_steps=300)
    summary = train_place_model([two_room_data, other_house], path, cfg, log=lambda *_: None, progress=False)
    return path, summary


def test_place_model_trains_and_loads(place_model, tmp_path):
    from nolo.model.place_model import load_place_model, place_model_info

    path, summary = place_model
    # far better than chance (17 step classes) at telling how far apart two views are
    assert summary["metric/steps_within1"] > 0.5
    model = load_place_model(path)
    assert model.cfg.encoder == "efficientnet_lite0" and not model.training
    assert place_model_info(path)["train"]["steps"] == 400
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="cannot read place model"):
        load_place_model(bad)
    with pytest.raises(ValueError, match="place model not found"):
        load_place_model(tmp_path / "missing.safetensors")


def test_pixel_descriptor_tells_the_same_place_from_others(place_model, two_room_data):
    """The CNN trained contrastively on the walk's pixels: a frame's nearest frames by odometry
    are more alike to it than the frames far from it."""
    import torch

    from nolo.model.place_model import load_place_model, pixel_frames
    from nolo.navigation.odometry import dead_reckon
    from nolo.training.place import near_poses

    path, summary = place_model
    assert summary["metric/pixel_top1"] > 0.3  # of 32 frames in its batch; chance 1/32
    model = load_place_model(path)
    scene = Dataset(two_room_data).scenes()[0]
    labels = scene.labels("ground_truth")
    small = pixel_frames(scene.frames(), model.cfg.pixel_size)
    d = model.describe(small, small.float().mean(0))
    assert d.shape == (len(small), model.cfg.pixel_dim)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(len(d)))
    poses = dead_reckon(labels.actions, labels.static, 30.0)
    near = near_poses(poses, 1.0, 0, 30.0, max_gap=len(poses))
    np.fill_diagonal(near, False)
    far = ~near_poses(poses, 4.0, 3, 30.0, max_gap=len(poses))
    sim = (d @ d.T).numpy()
    assert sim[near].mean() > sim[far].mean() + 0.2, (sim[near].mean(), sim[far].mean())


def test_view_match_by_pixels_needs_a_pixel_descriptor(place_model, two_room_data, tmp_path):
    """A place model written before the pixel descriptor (no pixel_size in its config) loads
    without one; the navigator refuses to match views by pixels with it, in one line."""
    import json

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from nolo.model.place_model import load_place_model
    from nolo.navigation import HierarchicalNavigator

    path = place_model[0]
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
    config = json.loads(meta["config"])
    del config["pixel_size"], config["pixel_dim"]
    meta["config"] = json.dumps(config)
    old = tmp_path / "old.safetensors"
    save_file({k: v for k, v in load_file(str(path)).items() if not k.startswith("pixels.")}, str(old), metadata=meta)
    assert load_place_model(old).pixels is None
    with pytest.raises(ValueError, match="needs a place model with a pixel descriptor"):
        HierarchicalNavigator(old, view_match="pixels")
    with pytest.raises(ValueError, match="view_match must be one of"):
        HierarchicalNavigator(path, view_match="pixel")
    # with one: the view's own frame is the best match
    scene = Dataset(two_room_data).scenes()[0]
    labels = scene.labels("ground_truth")
    frames = scene.frames()
    for mode in ("pixels", "pixels-place", "pixels-features"):
        nav = HierarchicalNavigator(path, view_match=mode)
        nav.reset(frames, scene.goal_image(scene.goals[0]), labels.actions, context_static=labels.static)
        node = len(nav.map["graph"].frames) // 2
        view = frames[nav.map["graph"].frames[node]]
        nav.act(view)
        match = nav._view_match(nav._centred_unit(nav.last_features[0]), nav._embed(nav.last_features)[0])
        assert match.shape == (len(nav.map["graph"].frames),) and match.max() <= 1.0 + 1e-6
        assert abs(int(np.argmax(match)) - node) <= 2, mode
    # goal nodes ranked by pixels leave the view match as it is
    by_pixels, default = HierarchicalNavigator(path, goal_match="pixels"), HierarchicalNavigator(path)
    for n in (by_pixels, default):
        n.reset(frames, scene.goal_image(scene.goals[0]), labels.actions, context_static=labels.static)
        n.act(view)
    assert by_pixels.goal_in_video == default.goal_in_video and np.isfinite(by_pixels.goal_scores).all()
    np.testing.assert_allclose(by_pixels.last_match, default.last_match)


def test_free_space_head_tells_a_wall_ahead_from_room_ahead(place_model, two_room_data):
    """The free-space head, trained on where the walk's own forward moves were refused: the
    frames right before a refused move look less open to it than frames with room ahead."""
    import torch

    from nolo.model.place_model import load_place_model
    from nolo.training.place import free_steps_ahead

    model = load_place_model(place_model[0])
    assert model.free_net is not None and place_model[1]["metric/free_space_acc"] > 0.5
    scene = Dataset(two_room_data).scenes()[0]
    labels = scene.labels("ground_truth")
    free = free_steps_ahead(labels.actions, labels.static)
    from nolo.model.encoders import build_goal_encoder, encode_frames, resize_frames

    enc = build_goal_encoder(model.cfg.encoder, model.cfg.encoder_weights)
    f = encode_frames(enc, resize_frames(scene.frames(), model.cfg.image_size))
    with torch.no_grad():
        p = model.free_logits(f, f.mean(0)).softmax(-1).numpy()
    wall, room_ahead = free == 0, free >= 3
    assert wall.sum() >= 5 and room_ahead.sum() >= 5
    assert p[wall, 0].mean() > p[room_ahead, 0].mean() + 0.2
    assert p[room_ahead, 2:].sum(1).mean() > p[wall, 2:].sum(1).mean() + 0.2


def test_free_steps_ahead_counts_the_moves_to_the_next_refused_one():
    from nolo.training.place import free_steps_ahead

    F, L, R = 0, 1, 2
    actions = np.array([F, F, F, F, L, L, F, F, F, R])
    static = np.array([0, 0, 0, 1, 0, 0, 0, 0, 0, 0], bool)
    # frames 0-3 walk into the wall (refused at pair 3); 4-5 turn; 6-8 walk on and the run ends in a turn
    np.testing.assert_array_equal(free_steps_ahead(actions, static), [3, 2, 1, 0, -1, -1, -1, -1, -1, -1, -1])


def test_explore_by_free_space_turns_until_the_view_is_open(place_model, two_room_data, tmp_path):
    """With free_space on (the default), a refused move starts a turn that lasts until the head
    sees room ahead, a move it foresees as refused is not tried, and a place model without the
    head walks as the collector does, with a warning."""
    import json
    import warnings

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from nolo.actions import Action
    from nolo.navigation import HierarchicalNavigator

    path = place_model[0]
    scene = Dataset(two_room_data).scenes()[0]
    labels = scene.labels("ground_truth")
    nav = HierarchicalNavigator(path)
    nav.reset(scene.frames(), scene.goal_image(scene.goals[0]), labels.actions, context_static=labels.static, seed=0)
    nav.act(scene.frames()[0])
    assert nav.free.shape == (4,) and abs(float(nav.free.sum()) - 1) < 1e-5
    nav.explore_turns, nav.free = 0, np.array([0.05, 0.05, 0.5, 0.4])
    assert nav._explore(blocked=False) == Action.MOVE_FORWARD
    turn = nav._explore(blocked=True)
    assert turn in (Action.TURN_LEFT, Action.TURN_RIGHT) and nav.explore_turns == 11
    nav.free = np.array([0.9, 0.05, 0.03, 0.02])  # still a wall: keep turning the same way
    assert nav._explore(blocked=False) == turn
    nav.free = np.array([0.1, 0.1, 0.4, 0.4])  # room ahead: go
    assert nav._explore(blocked=False) == Action.MOVE_FORWARD and nav.explore_turns == 0
    nav.free = np.array([0.9, 0.05, 0.03, 0.02])  # foreseen refusal: turn without the bump
    assert nav._explore(blocked=False) in (Action.TURN_LEFT, Action.TURN_RIGHT)
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
    config = json.loads(meta["config"])
    del config["free_space"]
    meta["config"] = json.dumps(config)
    old = tmp_path / "old.safetensors"
    save_file({k: v for k, v in load_file(str(path)).items() if not k.startswith("free_net.")}, str(old), metadata=meta)
    with pytest.warns(UserWarning, match="has no free-space head"):
        nav = HierarchicalNavigator(old)
    nav.reset(scene.frames(), scene.goal_image(scene.goals[0]), labels.actions, context_static=labels.static, seed=0)
    nav.act(scene.frames()[0])
    assert nav.free is None  # the collector's walk, as before the head
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        HierarchicalNavigator(old, free_space=False)


def _goal_signals(nav, frame):
    """The place model's outputs for ``frame`` against the navigator's goal (what `_decide` reads)."""
    import torch

    with torch.no_grad():
        return nav.model.pair(nav._embed(nav._features(frame[None]))[0], nav.goal_embedding)


def test_unstick_by_free_space_turns_until_the_view_is_open(place_model, two_room_data):
    """free_unstick: a blocked move off the map starts a turn one way that lasts until the head
    sees room ahead (at most half a turn), then a step."""
    from nolo.actions import Action
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    frames, labels = scene.frames(), scene.labels("ground_truth")
    nav = HierarchicalNavigator(place_model[0], free_unstick=True, approach_threshold=2.0)
    nav.reset(frames, scene.goal_image(scene.goals[0]), labels.actions, context_static=labels.static, seed=0)
    nav.act(frames[0])
    to_goal = _goal_signals(nav, frames[0])
    nav.pose, nav.last_mode = None, "explore"
    wall, room = np.array([0.9, 0.05, 0.03, 0.02]), np.array([0.1, 0.1, 0.4, 0.4])
    nav.free = wall
    turn, mode = nav._decide(to_goal, True, {}, 0.0)
    assert mode == "unstick" and turn in (Action.TURN_LEFT, Action.TURN_RIGHT)
    assert nav.unstick_turns == nav.turns_per_circle // 2
    assert nav._decide(to_goal, False, {}, 0.0) == (turn, "unstick")  # still a wall: the same way
    nav.free = room
    assert nav._decide(to_goal, False, {}, 0.0) == (Action.MOVE_FORWARD, "unstick") and nav.unstick_turns == 0
    nav.free = wall  # a wall all round: half a turn, then a step whatever the head says
    turn, _ = nav._decide(to_goal, True, {}, 0.0)
    acts = [nav._decide(to_goal, False, {}, 0.0)[0] for _ in range(nav.turns_per_circle // 2)]
    assert acts == [turn] * (len(acts) - 1) + [Action.MOVE_FORWARD]


def test_face_once_lets_the_action_head_steer_at_a_goal_node(place_model, two_room_data):
    """At a goal node the robot turns to the node's view; with face_once it is not turned back
    there after the action head turned it away."""
    import math

    from nolo.actions import Action
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    frames, labels = scene.frames(), scene.labels("ground_truth")
    modes = {}
    for face_once in (False, True):
        nav = HierarchicalNavigator(place_model[0], face_once=face_once, approach_threshold=2.0)
        nav.reset(frames, scene.goal_image(scene.goals[0]), labels.actions, context_static=labels.static, seed=0)
        nav.act(frames[0])
        to_goal = _goal_signals(nav, frames[0])
        g, nav.goal_in_video, nav.last_mode = nav.map["graph"], True, "navigate"
        node = int(nav.active_goals[np.argmax(nav.goal_scores[nav.active_goals])])
        x, y, h = (float(v) for v in g.poses[node])
        nav.pose = (x, y, h + math.pi / 2)
        assert nav._decide(to_goal, False, {}, 0.0) == (Action.TURN_RIGHT, "face_goal")
        nav.pose = (x, y, h)
        assert nav._decide(to_goal, False, {}, 0.0)[1] == "goal_node"
        nav.pose = (x, y, h + math.pi / 2)  # the action head turned it away from the node's view
        modes[face_once] = nav._decide(to_goal, False, {}, 0.0)[1]
    assert modes == {False: "face_goal", True: "goal_node"}


def test_goal_not_in_video_for_a_goal_of_another_scene(place_model, two_room_data, other_house):
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    nav = HierarchicalNavigator(place_model[0])
    frames, labels = scene.frames(), scene.labels("ground_truth")
    own = scene.goal_image(scene.goals[0])
    nav.reset(frames, own, labels.actions, context_static=labels.static)
    assert nav.goal_in_video and len(nav.goal_nodes) >= 1
    # the red box of the other house is nowhere in this video
    other = Dataset(other_house).scenes()[0]
    nav.reset(frames, other.goal_image(other.goals[0]), labels.actions, context_static=labels.static)
    assert not nav.goal_in_video
    # nodes ranked by the centred frozen features instead: the same map, the same absence call
    by_features = HierarchicalNavigator(place_model[0], goal_match="features", goal_advance=0, goal_colour=0.0)
    by_features.reset(frames, own, labels.actions, context_static=labels.static)
    assert by_features.goal_in_video and 1 <= len(by_features.goal_nodes) <= by_features.cfg.max_goal_nodes
    assert by_features.goal_scores[by_features.goal_nodes[0]] == pytest.approx(1.0)  # the best cosine scores 1
    # walked forward along the walk, with the colour term: the same absence call, the scores of
    # the plain ranking moved to later nodes of their straight runs
    from nolo.navigation.navigator import advance_scores

    ahead = HierarchicalNavigator(place_model[0], goal_match="features", goal_advance=2, goal_colour=0.0)
    ahead.reset(frames, own, labels.actions, context_static=labels.static)
    assert ahead.goal_present == by_features.goal_present
    np.testing.assert_allclose(ahead.goal_scores, advance_scores(by_features.goal_scores, by_features.map["forward"], 2))
    coloured = HierarchicalNavigator(place_model[0], goal_match="features", goal_advance=2, goal_colour=0.5)
    coloured.reset(frames, own, labels.actions, context_static=labels.static)
    assert coloured.map["colour"].shape == (len(coloured.map["graph"].frames), 48)
    assert coloured.goal_in_video and coloured.goal_scores.max() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="goal_advance"):
        HierarchicalNavigator(place_model[0], goal_advance=-1)
    with pytest.raises(ValueError, match="goal_match"):
        HierarchicalNavigator(place_model[0], goal_match="nearest")
    with pytest.raises(ValueError, match="stall_window"):
        HierarchicalNavigator(place_model[0], stall_window=0)


def test_navigator_reaches_a_goal_out_of_sight_of_the_start(sim, nav_rooms_spec, place_model, two_room_data):
    from nolo.evaluation.episode import RunConfig, run_episode
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    sim.load_scene(nav_rooms_spec)
    labels = scene.labels("ground_truth")
    # ground-truth labels: the odometry is exact, and a tiny place model's loop closures are not
    # what a drift correction should be tested with (tests/test_navigation_graph.py does that)
    nav = HierarchicalNavigator(place_model[0], stop_threshold=1.0, correct_drift=False)
    # the goal object stands in the other room: the door is the only way, nothing of it is in view
    far = [ep for ep in scene.episodes("random") if (ep.start[0] < 4.0) != (scene.objects[scene.object_column(ep.object_id)]["x"] < 4.0)]
    assert far, "the fixture should have episodes that start in the other room"
    results, modes = [], set()
    for ep in far[:8]:
        results.append(run_episode(sim, nav, scene, ep, scene.frames(), labels.actions, RunConfig(max_steps=300)))
        modes |= {t["mode"] for t in nav.trace}
    # measured over 4 seeds of this fixture's place model: 5-7 of the 8 reached (3-5 with
    # goal_match=place, view_match=place); 3 asked, for other CPUs' rounding
    assert sum(r["success"] for r in results) >= 3, [(r["success"], r["tl"]) for r in results]
    assert "navigate" in modes  # it followed the map, not only its eyes


def test_episodes_stepped_together_equal_one_at_a_time(sim, nav_rooms_spec, place_model, two_room_data):
    """Vectorised evaluation: four episodes in lock step, the encoder batched, a finished
    episode's slot taking the next one, give every record and every step's decision of one at a time."""
    from nolo.evaluation.episode import RunConfig, can_step_together, run_episode, run_episodes
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    sim.load_scene(nav_rooms_spec)
    labels = scene.labels("ground_truth")
    # the nearest goals first, and STOP once the view is this much like the goal: some episodes end early and free their slots
    episodes = sorted(scene.episodes("random") + scene.episodes("trajectory"), key=lambda e: e.geodesic_distance)[:6]
    cfg = RunConfig(max_steps=80)
    nav = HierarchicalNavigator(place_model[0], stop_threshold=0.7, stop_cosine=0.5, view_candidates=16)
    assert can_step_together(nav)
    alone, traces = [], []
    for ep in episodes:
        alone.append(run_episode(sim, nav, scene, ep, scene.frames(), labels.actions, cfg, seed=3))
        traces.append(nav.trace)
    navs = [nav] + [nav.spawn() for _ in range(3)]
    done = []
    together = run_episodes(sim, navs, scene, episodes, scene.frames(), labels.actions, cfg, seed=3, on_done=done.append)
    assert len(done) == len(episodes)
    for a, b in zip(alone, together, strict=True):
        a.pop("seconds"), b.pop("seconds")
        assert a == b
    assert any(r["tl"] < cfg.max_steps for r in alone), "some episode should end early (a STOP) and free its slot"
    # each navigator's trace is that of the last episode it ran, step for step as alone
    last = [next((i for i, t in enumerate(traces) if t == n.trace), None) for n in navs]
    assert None not in last and len(set(last)) == len(navs), last
    # the place model scored the view against its 16 most similar nodes only
    import torch

    with torch.no_grad():
        match = nav._view_match(nav._centred_unit(nav.last_features[0]), nav._embed(nav.last_features)[0])
    assert 0 < (match > 0).sum() <= 16
    with pytest.raises(ValueError, match="one observation per navigator"):
        HierarchicalNavigator.act_together(navs, [scene.frames()[0]])
    with pytest.raises(ValueError, match="reset"):
        nav.spawn().act(scene.frames()[0])
    # the views met on the way were encoded by ONNX Runtime, the video by PyTorch
    from nolo.model.runtime import OnnxRuntimeEncoder

    assert isinstance(nav.view_encoder, OnnxRuntimeEncoder) and all(n.view_encoder is nav.view_encoder for n in navs)
    from nolo.serving.server import fork_policy  # a server's sessions: copies that share the sessions

    twin = fork_policy(nav, lambda: pytest.fail("the navigator was built again instead of copied"))
    assert twin.view_encoder is nav.view_encoder and twin.place_steps is nav.place_steps
    plain = HierarchicalNavigator(place_model[0], runtime="torch")
    assert plain.view_encoder is plain.encoder
    with pytest.raises(ValueError, match="runtime must be 'onnx' or 'torch'"):
        HierarchicalNavigator(place_model[0], runtime="tensorrt")


def test_a_nolo_run_as_the_local_policy(sim, nav_rooms_spec, place_model, two_room_data, tmp_path):
    from nolo.evaluation.episode import RunConfig, run_episode
    from nolo.navigation import HierarchicalNavigator
    from nolo.training import train
    from tests.helpers.tiny_runs import TINY_OVERRIDES

    run = tmp_path / "nolo"
    train("cpu", two_room_data, run, TINY_OVERRIDES + " train.labels=ground_truth train.steps=2 train.family=apartments")
    scene = Dataset(two_room_data).scenes()[0]
    sim.load_scene(nav_rooms_spec)
    labels = scene.labels("ground_truth")
    nav = HierarchicalNavigator(place_model[0], local_policy=run, stop_threshold=1.0)
    ep = scene.episodes("random")[0]
    rec = run_episode(sim, nav, scene, ep, scene.frames(), labels.actions, RunConfig(max_steps=40))
    assert rec["tl"] >= 1 and len(nav.trace) == rec["tl"]
    # the local policy saw every frame and proposed an action each step
    assert nav.local_action in (0, 1, 2)
    nav.reset(None, scene.goal_image(scene.goals[0]))  # no video: it runs without context
    assert nav.local.use_context is False and not nav.goal_in_video


def test_arrival_walks_a_few_steps_then_stops(place_model, two_room_data):
    from nolo.actions import Action
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    frames, labels = scene.frames(), scene.labels("ground_truth")
    goal = scene.goal_image(scene.goals[0])
    # the goal image itself as the view: its cosine to the goal is 1, so arrival starts at once
    nav = HierarchicalNavigator(place_model[0], stop_threshold=1.0, stop_cosine=0.9, arrive_steps=2)
    nav.reset(frames, goal, labels.actions, context_static=labels.static)
    acts = []
    for _ in range(3):
        acts.append(nav.act(goal))
        nav.executed(int(Action.TURN_LEFT))  # the same frame after a forward move would read as blocked
    assert acts == [Action.MOVE_FORWARD, Action.MOVE_FORWARD, Action.STOP]
    assert [t["mode"] for t in nav.trace] == ["arrive", "arrive", "stop"] and nav.trace[0]["goal_cos"] > 0.99
    # a blocked move while arriving ends it at once: the object (or a wall) is right in front
    nav.reset(frames, goal, labels.actions, context_static=labels.static)
    nav.act(goal)
    nav.executed(int(Action.MOVE_FORWARD))
    assert nav.act(goal) == Action.STOP and nav.trace[-1]["blocked"]
    # a cosine above 1 turns it off
    off = HierarchicalNavigator(place_model[0], stop_threshold=1.0, stop_cosine=1.5)
    off.reset(frames, goal, labels.actions, context_static=labels.static)
    assert off.act(goal) != Action.STOP and off.trace[-1]["mode"] != "arrive"
    with pytest.raises(ValueError, match="arrive_steps"):
        HierarchicalNavigator(place_model[0], arrive_steps=-1)


def test_closure_candidates_find_the_exhaustive_search_closures(place_model, two_room_data):
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    frames, labels = scene.frames(), scene.labels("ground_truth")
    every = HierarchicalNavigator(place_model[0], closure_candidates=0)
    emb = every.prepare(frames, labels.actions, labels.static)["emb"]
    exhaustive = {tuple(c) for c in every._visual_closures(emb)}
    # the few nodes most like each query, by embedding cosine, hold its best match
    fast = HierarchicalNavigator(place_model[0], closure_candidates=16)
    assert {tuple(c) for c in fast._visual_closures(emb)} == exhaustive
    with pytest.raises(ValueError, match="closure_candidates"):
        HierarchicalNavigator(place_model[0], closure_candidates=-1)
    with pytest.raises(ValueError, match="closure_max_gap must be >= 0"):
        HierarchicalNavigator(place_model[0], closure_max_gap=-1)


def test_navigator_switches_given_as_text_read_false_as_false():
    from nolo.navigation.navigator import _option_value

    assert _option_value("plan_around", True, "false") is False
    assert _option_value("plan_around", False, "True") is True
    assert _option_value("lookahead", 2.0, "3") == 3.0
    with pytest.raises(ValueError, match="plan_around"):
        _option_value("plan_around", True, "maybe")


def test_a_read_only_video_given_again_is_not_hashed_again(monkeypatch):
    import nolo.navigation.navigator as navmod

    nav = object.__new__(navmod.HierarchicalNavigator)
    nav._last_video = None
    calls = []
    monkeypatch.setattr(navmod, "content_digest", lambda a: calls.append(1) or str(a.sum()))
    frames = np.zeros((3, 4, 4, 3), np.uint8)
    nav._video_digest(frames), nav._video_digest(frames)
    assert len(calls) == 2  # writeable: it may have changed, hashed every time
    frames[0, 0, 0, 0] = 7
    assert nav._video_digest(frames) == "7"
    frames.flags.writeable = False
    nav._video_digest(frames), nav._video_digest(frames)
    assert len(calls) == 4  # read-only: once
    view = frames[:2]  # read-only but not its own bytes: hashed every time
    nav._video_digest(view), nav._video_digest(view)
    assert len(calls) == 6


def test_the_goal_detector_is_sure_of_the_goal_s_views_and_stops_after_a_run_of_them(place_model, two_room_data):
    """goal_detector: a classifier fitted at reset on the goal image's views against the video's
    frames; STOP after stop_detect_steps views in a row it is sure of, not before."""
    from nolo.actions import Action
    from nolo.navigation import HierarchicalNavigator

    scene = Dataset(two_room_data).scenes()[0]
    frames, labels = scene.frames(), scene.labels("ground_truth")
    goal = scene.goal_image(scene.goals[0])
    nav = HierarchicalNavigator(place_model[0], stop_threshold=1.0, goal_detector=16, stop_detect=0.9, stop_detect_steps=2)
    nav.reset(frames, goal, labels.actions, context_static=labels.static, seed=0)
    cos = nav.map["unit"].numpy() @ nav.goal_unit.numpy()
    far = frames[nav.map["graph"].frames[int(np.argmin(cos))]]  # the view least like the goal image
    assert nav.act(far) != Action.STOP and nav.trace[-1]["goal_detect"] < 0.5
    nav.executed(int(Action.TURN_LEFT))
    acts = []
    for _ in range(2):
        acts.append(nav.act(goal))
        nav.executed(int(Action.TURN_LEFT))
    assert nav.trace[-2]["goal_detect"] >= 0.9 and acts == [acts[0], Action.STOP] and acts[0] != Action.STOP
    plain = HierarchicalNavigator(place_model[0], stop_threshold=1.0)  # off by default: nothing traced
    plain.reset(frames, goal, labels.actions, context_static=labels.static, seed=0)
    plain.act(goal)
    assert "goal_detect" not in plain.trace[-1]
    with pytest.raises(ValueError, match="goal_detector"):
        HierarchicalNavigator(place_model[0], stop_detect=0.9)
    with pytest.raises(ValueError, match="stop_detect_steps"):
        HierarchicalNavigator(place_model[0], goal_detector=8, stop_detect_steps=0)


def test_rendered_object_views_face_their_objects_and_are_cached(sim, two_room_data, tmp_path):
    """`render_views`: the views rendered near a goal object show it far more often than the views
    from anywhere, its labels are the simulator's, and a second call reads the cache (no simulator)."""
    from nolo.model.encoders import build_goal_encoder
    from nolo.training.goal_object import render_views

    scene = Dataset(two_room_data).scenes()[0]
    encoder = build_goal_encoder("efficientnet_lite0", None)
    ids = sorted({g.object_id for g in scene.goals})
    feats, labels = render_views(scene, sim, encoder, 64, tmp_path, near_per_object=10, random_views=30)
    assert feats.shape == (10 * len(ids) + 30, 1280) and labels.shape[:2] == (10 * len(ids) + 30, len(scene.objects))
    near = np.mean([labels[10 * i:10 * (i + 1), oid, 0].float().mean() for i, oid in enumerate(ids)])
    anywhere = labels[-30:, ids, 0].float().mean()
    assert near >= 0.5 and near > anywhere + 0.2
    assert bool((labels[..., 1] <= labels[..., 0]).all())  # inside the success region implies visible
    again = render_views(scene, None, encoder, 64, tmp_path, near_per_object=10, random_views=30)
    assert torch.equal(again[0], feats) and torch.equal(again[1], labels)


def test_goal_object_head_trains_on_the_annotations_and_stops_in_the_success_region(place_model, two_room_data, tmp_path):
    """The goal-object head (nolo.model.goal_object): trained on the scenes' object annotations tells the
    frames that show the goal's object from the rest, and `stop_object` STOPs on a view it puts
    inside the success region, not on one far from it."""
    import torch
    from sklearn.metrics import roc_auc_score

    from nolo.actions import Action
    from nolo.model.encoders import build_goal_encoder
    from nolo.model.goal_object import load_goal_object_head
    from nolo.navigation import HierarchicalNavigator
    from nolo.training.goal_object import scene_pairs, train_goal_object_head

    path = tmp_path / "object.safetensors"
    summary = train_goal_object_head([two_room_data], path, steps=100, seed=0, split=None, image_size=64,
                                     near_views=8, random_views=24, log=lambda *_: None)
    assert summary["scenes"] == 1 and summary["image_size"] == 64 and summary["near_views"] == 8
    head = load_goal_object_head(path)
    scene = Dataset(two_room_data).scenes()[0]
    views, goals, labels = scene_pairs(scene, build_goal_encoder("efficientnet_lite0", None), 64,
                                       two_room_data / ".nolo_cache" / "features")
    with torch.no_grad():
        p = torch.sigmoid(head(views, goals[0].expand(len(views), -1))).numpy()
    assert roc_auc_score(labels[0, :, 0].numpy(), p[:, 0]) > 0.8
    frames, lab = scene.frames(), scene.labels("ground_truth")
    nav = HierarchicalNavigator(place_model[0], object_head=str(path), stop_object=0.5)
    nav.reset(frames, scene.goal_image(scene.goals[0]), lab.actions, context_static=lab.static, seed=0)
    inside, outside = int(np.argmax(p[:, 1])), int(np.argmin(p[:, 1]))
    assert nav.act(frames[outside]) != Action.STOP and nav.trace[-1]["object_region"] < 0.5
    nav.executed(int(Action.TURN_LEFT))
    assert nav.act(frames[inside]) == Action.STOP and nav.trace[-1]["object_region"] >= 0.5
    two = HierarchicalNavigator(place_model[0], object_head=str(path), stop_object=0.5, stop_object_views=2)
    two.reset(frames, scene.goal_image(scene.goals[0]), lab.actions, context_static=lab.static, seed=0)
    assert two.act(frames[inside]) != Action.STOP  # one sure view is not yet two in a row
    two.executed(int(Action.TURN_LEFT))
    assert two.act(frames[inside]) == Action.STOP
    with pytest.raises(ValueError, match="stop_object_views must be >= 1"):
        HierarchicalNavigator(place_model[0], object_head=str(path), stop_object=0.5, stop_object_views=0)
    with pytest.raises(ValueError, match="needs an object_head"):
        HierarchicalNavigator(place_model[0], stop_object=0.5)
    with pytest.raises(ValueError, match="object_arrive_steps must be >= 0"):
        HierarchicalNavigator(place_model[0], object_arrive_steps=-1)
    with pytest.raises(ValueError, match="goal-object head not found"):
        HierarchicalNavigator(place_model[0], object_head=str(tmp_path / "missing.safetensors"))
    (tmp_path / "bad.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="cannot read goal-object head"):
        load_goal_object_head(tmp_path / "bad.safetensors")
