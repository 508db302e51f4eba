"""NoloPolicy: look-once context cache, recurrent state, the appendix inference rule,
semantic-action repeats, STOP, any resolution, and one-line errors."""


import numpy as np
import pytest
import torch

from nolo.actions import Action, from_semantic
from nolo.data.dataset import Dataset
from nolo.serving.policy import NoloPolicy
from nolo.training import train
from tests.helpers.tiny_runs import TINY_OVERRIDES, make_tiny_run

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_tiny_run(tmp_path_factory, "train.labels=ground_truth")


def counting(policy, name):
    """Wrap a model method to count its calls and keep what it returned."""
    calls = []
    original = getattr(policy.model, name)

    def wrapper(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(out)
        return out

    setattr(policy.model, name, wrapper)
    return calls


def test_context_is_encoded_once(run):
    root, run_dir = run
    scenes = Dataset(root).scenes()
    frames, actions = scenes[0].frames(), scenes[0].actions
    policy = NoloPolicy(run_dir)
    encodes = counting(policy, "encode_context")
    steps = counting(policy, "step")
    policy.reset(frames, frames[-1], actions)
    for t in range(6):
        policy.act(frames[t])
    assert len(encodes) == 1 and 1 <= len(steps) <= 6
    policy.reset(frames, frames[10], actions)  # same video, new goal: no new encoding
    policy.reset(scenes[0].video_path, frames[5], actions)  # the same video from its file
    assert len(encodes) == 1 and policy.context_encodings == 1
    policy.reset(scenes[1].frames(), frames[-1], scenes[1].actions)
    assert len(encodes) == 2
    policy.reset(frames, frames[-1], actions)  # back to the first video: still cached
    assert len(encodes) == 2


def test_reset_restarts_the_recurrent_state(run):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    policy = NoloPolicy(run_dir, epsilon=0.5)
    policy.reset(frames, frames[-1], actions, seed=7)
    first = [policy.act(frames[t]) for t in range(12)]
    assert not torch.equal(policy.state, policy.memory.h0)
    policy.reset(frames, frames[-1], actions, seed=7)
    assert torch.equal(policy.state, policy.memory.h0)
    assert [policy.act(frames[t]) for t in range(12)] == first


@pytest.mark.parametrize("epsilon", [1.0, 0.0])
def test_appendix_inference_rule_and_repeats(run, epsilon):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    policy = NoloPolicy(run_dir, epsilon=epsilon, stop_threshold=1.0, seed=1, update_every_frame=False, unstick=False)
    outs = counting(policy, "step")
    policy.reset(frames, frames[-1], actions)
    produced, decisions = [], []
    for t in range(40):
        before = len(outs)
        produced.append(policy.act(frames[t % len(frames)]))
        if len(outs) > before:
            decisions.append((len(produced) - 1, policy.last_semantic, outs[-1]))
    greedy_differs = 0
    for (start, k, out), nxt in zip(decisions, decisions[1:] + [(len(produced), None, None)]):
        probs = out.logits.softmax(-1)[0]
        allowed = np.flatnonzero((probs / probs.max() > 0.5).numpy())
        q = out.q[0].numpy()
        best = int(allowed[np.argmax(q[allowed])])
        assert k in allowed  # epsilon or not, only actions of A^beta are taken
        if epsilon == 1.0:
            assert k == best
        greedy_differs += k != best
        action, repeat = from_semantic(k)
        run_ = produced[start : nxt[0]]
        assert run_ == [int(action)] * len(run_) and len(run_) == (repeat if nxt[1] is not None else len(run_))
        assert len(run_) <= repeat
    assert len(decisions) >= 40 // 3
    if epsilon == 0.0 and len(decisions) > 10:
        # uniform over the allowed set: over many decisions it is not always the greedy one
        assert greedy_differs > 0 or all(len(np.flatnonzero((o.logits.softmax(-1)[0] / o.logits.softmax(-1)[0].max() > 0.5).numpy())) == 1 for _, _, o in decisions)


def test_state_follows_every_frame_while_repeats_run(run):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    policy = NoloPolicy(run_dir, stop_threshold=1.0, seed=1)
    outs = counting(policy, "step")
    policy.reset(frames, frames[-1], actions)
    states = []
    for t in range(20):
        policy.act(frames[t])
        states.append(policy.state.clone())
    assert len(outs) == 20  # one recurrent step per observation, decisions or repeats alike
    assert all(not torch.equal(a, b) for a, b in zip(states, states[1:]))


def test_stop_when_the_termination_head_fires_and_any_resolution(run):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    policy = NoloPolicy(run_dir, stop_threshold=-1.0)
    policy.reset(frames, frames[-1], actions)
    assert policy.act(frames[0]) == Action.STOP and 0.0 <= policy.last_stop_probability <= 1.0
    never = NoloPolicy(run_dir, stop_threshold=1.0)
    big = np.repeat(np.repeat(frames, 3, axis=1), 2, axis=2)  # another size and aspect for everything
    never.reset(big, np.zeros((50, 70, 3), np.uint8), actions)
    assert never.act(np.full((200, 120, 3), 90, np.uint8)) in (0, 1, 2)


def test_stop_threshold_defaults_to_the_runs_own(run):
    from nolo.serving.policy import default_stop_threshold
    from nolo.training.config import make_config

    _, run_dir = run  # trained on samples of one length: its termination head counts steps
    assert NoloPolicy(run_dir).stop_threshold == 1.0 and NoloPolicy(run_dir, stop_threshold=0.3).stop_threshold == 0.3
    assert default_stop_threshold(make_config("cpu", "train.horizon_min=2")) == 0.5
    assert default_stop_threshold(make_config("cpu")) == 1.0
    assert default_stop_threshold(make_config("cpu", "experiment.termination_from=view")) == 0.5
    # evaluating it under the Habitat rule (success needs a STOP) says so
    from nolo.evaluation.api import _warn_policies_that_never_stop

    with pytest.warns(UserWarning, match="never stops by default"):
        _warn_policies_that_never_stop({"NOLO": [{"kind": "nolo", "run_dir": str(run_dir)}]})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _warn_policies_that_never_stop({"NOLO": {"kind": "nolo", "run_dir": str(run_dir), "stop_threshold": 0.5}})
        _warn_policies_that_never_stop({"H": {"kind": "hierarchical", "place_model": "p", "stop_cosine": 0.65}})
    with pytest.warns(UserWarning, match="NOLO-H never stops by default"):
        _warn_policies_that_never_stop({"H": {"kind": "hierarchical", "place_model": "p"}})


def test_context_without_labels_is_pseudo_labelled(run):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    policy = NoloPolicy(run_dir)
    policy.reset(scene.video_path, scene.goal_image(scene.goals[0]) if scene.goals else scene.frames()[-1])
    assert policy.context_encodings == 1 and policy.act(scene.frames()[0]) in (0, 1, 2, 3)


def test_bad_input_is_a_one_line_error(run, tmp_path):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    policy = NoloPolicy(run_dir)
    with pytest.raises(ValueError, match="reset"):
        policy.act(frames[0])
    with pytest.raises(ValueError, match="goal image not found"):
        policy.reset(frames, tmp_path / "nope.png", actions)
    with pytest.raises(ValueError, match="N-1 = 47 context actions"):
        policy.reset(frames, frames[0], actions[:-2])
    with pytest.raises(ValueError, match="uint8"):
        policy.reset(frames.astype(np.float32), frames[0], actions)
    with pytest.raises(ValueError, match="context video not found"):
        policy.reset(tmp_path / "none.mp4", frames[0], actions)
    with pytest.raises(ValueError, match="beta"):
        NoloPolicy(run_dir, beta=1.5)
    with pytest.raises(ValueError, match="not a training run folder"):
        NoloPolicy(tmp_path)


def test_unstick_turns_after_a_blocked_forward(run):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    plain, unstick = NoloPolicy(run_dir, stop_threshold=1.0, unstick=False), NoloPolicy(run_dir, stop_threshold=1.0)
    for p in (plain, unstick):
        p.reset(frames, frames[-1], actions)
        p._decide = lambda obs: int(Action.MOVE_FORWARD)  # a policy that always walks ahead
    wall = frames[3]
    assert [plain.act(wall) for _ in range(4)] == [Action.MOVE_FORWARD] * 4
    got = [unstick.act(wall) for _ in range(4)]
    assert got[0] == Action.MOVE_FORWARD and all(a in (Action.TURN_LEFT, Action.TURN_RIGHT) for a in got[1::2])
    assert unstick.act(frames[10]) == Action.MOVE_FORWARD  # the view changed: no longer blocked


def test_a_context_file_seen_before_is_not_decoded_again(run, monkeypatch):
    import nolo.data.video as video

    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames = scene.frames()
    decodes = []
    original = video.read_video
    monkeypatch.setattr(video, "read_video", lambda p: decodes.append(p) or original(p))
    policy = NoloPolicy(run_dir)
    policy.reset(scene.video_path, frames[-1], scene.actions)
    policy.reset(scene.video_path, frames[3], scene.actions)
    assert len(decodes) == 1 and policy.context_encodings == 1
    policy.reset(scene.video_path, frames[3], scene.actions[::-1].copy())  # other labels: a new context
    assert policy.context_encodings == 2


def test_bc_runs_rank_allowed_actions_by_the_policy(run, tmp_path):
    root, run_dir = run
    assert NoloPolicy(run_dir).rank_by == "q"
    bc = tmp_path / "bc"
    train("cpu", root, bc, TINY_OVERRIDES + " train.labels=ground_truth train.steps=2 train.bc_only=true")
    assert NoloPolicy(bc).rank_by == "policy" and NoloPolicy(bc, rank_by="q").rank_by == "q"
    with pytest.raises(ValueError, match="rank_by"):
        NoloPolicy(run_dir, rank_by="value")
    # the decision is the allowed action with the highest policy logit
    policy = NoloPolicy(bc, epsilon=1.0)
    sc = Dataset(root).scenes()[0]
    frames = sc.frames()
    policy.reset(frames, frames[-1], context_actions=sc.actions)
    seen = counting(policy, "step")
    policy.act(frames[0])
    logits = seen[-1].logits[0]
    assert policy.last_semantic == int(logits.argmax()) or policy.last_semantic is None


def test_select_action_is_the_appendix_rule():
    from nolo.model.vn_bert import StepOutput
    from nolo.serving.policy import select_action

    logits = torch.log(torch.tensor([[0.5, 0.3, 0.2] + [1e-6] * 6]))  # A^0.5 = {0, 1}
    q = torch.tensor([[1.0, 5.0, 10.0] + [100.0] * 6])
    out = StepOutput(logits, torch.zeros(1, 4), q, torch.tensor([[3.0, 0.0]]))
    rng = np.random.default_rng(0)
    assert select_action(out, rng, beta=0.5, epsilon=1.0) == (1, pytest.approx(0.0474, abs=1e-3))  # Q's best allowed
    assert select_action(out, rng, epsilon=1.0, rank_by="policy")[0] == 0  # a BC run: the policy's best
    explored = {select_action(out, rng, epsilon=0.0)[0] for _ in range(50)}
    assert explored == {0, 1}  # exploring stays inside A^beta
    stopping = StepOutput(logits, torch.zeros(1, 4), q, torch.tensor([[0.0, 3.0]]))
    state = rng.bit_generator.state
    assert select_action(stopping, rng, stop_threshold=0.5)[0] is None
    assert rng.bit_generator.state == state  # a STOP draws nothing
    with pytest.raises(ValueError, match="rank_by"):
        select_action(out, rng, rank_by="value")


def drive(policy, scene, goal_index, seed, steps=30, reset=None):
    """The runner's way: reset with the episode's seed (reset_policy), then act on each frame."""
    frames = scene.frames()
    if reset is None:
        policy.reset(frames, frames[goal_index], scene.actions, seed=seed)
    else:
        reset(policy, frames, frames[goal_index], scene.actions, seed)
    return [int(policy.act(frames[(goal_index + 7 * t) % len(frames)])) for t in range(steps)]


def test_the_evaluation_path_and_the_serving_path_choose_the_same_actions(run):
    from nolo.evaluation.policies import make_policy
    from nolo.evaluation.runner import episode_seed, reset_policy

    root, run_dir = run
    scenes = Dataset(root).scenes()
    for extra in ({}, {"epsilon": 0.6}):
        evaluated = make_policy({"kind": "nolo", "run_dir": str(run_dir), **extra})
        served = NoloPolicy(run_dir, **extra)
        assert type(evaluated) is NoloPolicy
        runs = []
        for scene in scenes:
            for goal_index in (5, 30):
                seed = episode_seed(f"{scene.scene_id}-{goal_index}", 0)
                a = drive(evaluated, scene, goal_index, seed, reset=reset_policy)
                b = drive(served, scene, goal_index, seed)
                assert a == b
                runs.append(a)
        if extra:  # exploring: the episode seed decides the draws, so another seed acts otherwise
            other = [drive(served, scenes[0], 5, s) for s in range(4)]
            assert len({tuple(o) for o in other}) > 1


def test_nolo_c_is_the_same_run_evaluated_without_its_video(run):
    from nolo.evaluation.api import parse_methods
    from nolo.evaluation.policies import make_policy

    root, run_dir = run
    scenes = Dataset(root).scenes()
    spec = parse_methods([f"NOLO-C=nolo:run_dir={run_dir},use_context=false"])["NOLO-C"][0]
    blind = make_policy(spec)
    assert blind.use_context is False
    encodes = counting(blind, "encode_context")
    a, b = (drive(blind, sc, 10, seed=3) for sc in scenes)  # two different videos, the same goal frame index
    frames = scenes[0].frames()
    blind.reset(scenes[1].frames(), frames[10], scenes[1].actions, seed=3)
    other_video = [int(blind.act(frames[(10 + 7 * t) % len(frames)])) for t in range(30)]
    assert other_video == a  # the video changes nothing
    assert encodes == [] and blind.context_encodings == 1  # the empty context, computed once
    torch.testing.assert_close(blind.memory.h0, blind.model.empty_context(1).h0)
    blind.reset(None, frames[10])  # no video at all is fine
    assert blind.act(frames[0]) in (0, 1, 2, 3)
    with pytest.raises(ValueError, match="use_context"):
        NoloPolicy(run_dir, use_context="no")


def test_the_recurrent_state_can_restart_every_k_steps(run):
    root, run_dir = run
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    policy = NoloPolicy(run_dir, stop_threshold=1.0, state_reset_every=3)
    inputs = []
    original = policy.model.step

    def spy(memory, state, obs, goal):
        inputs.append(state.clone())
        return original(memory, state, obs, goal)

    policy.model.step = spy
    policy.reset(frames, frames[-1], actions, seed=0)
    for t in range(10):
        policy.act(frames[t])
    h0 = policy.memory.h0
    restarted = [t for t, s in enumerate(inputs) if torch.equal(s, h0)]
    assert len(inputs) == 10 and restarted == [0, 3, 6, 9]
    plain = NoloPolicy(run_dir, stop_threshold=1.0)
    assert plain.state_reset_every is None  # the default never restarts it
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="state_reset_every"):
            NoloPolicy(run_dir, state_reset_every=bad)


def test_the_observation_is_encoded_by_onnx_runtime_with_pytorchs_outputs(tmp_path_factory):
    from nolo.model.runtime import OnnxRuntimeEncoder

    root, run_dir = make_tiny_run(tmp_path_factory, "train.labels=ground_truth model.visual_mode=frozen")
    scene = Dataset(root).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    fast, plain = NoloPolicy(run_dir), NoloPolicy(run_dir, runtime="torch")
    assert fast.cfg.model.visual_mode == "frozen" and isinstance(fast.network.view_encoder, OnnxRuntimeEncoder)
    assert plain.network.view_encoder is plain.network.feature_encoder
    for p in (fast, plain):
        p.reset(frames, frames[-1], actions)
    for t in range(4):
        a, b = (p.network.step(p.memory, p.state, frames[t], p.goal) for p in (fast, plain))
        torch.testing.assert_close(a.logits, b.logits, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(a.termination, b.termination, rtol=1e-4, atol=1e-4)
    # a server's sessions are copies of one policy: they share its ONNX Runtime session
    from nolo.serving.server import fork_policy

    twin = fork_policy(fast, lambda: pytest.fail("the policy was built again instead of copied"))
    assert twin is not fast and twin.network.view_encoder is fast.network.view_encoder
    with pytest.raises(ValueError, match="runtime must be 'onnx' or 'torch'"):
        NoloPolicy(run_dir, runtime="tflite")
