"""nolo.experimental: the measured-and-off experiments still train, save, load and act, under
their ``experiment.`` settings and under the names older run folders used."""

import json

import numpy as np
import pytest
import torch

from nolo.actions import Action
from nolo.data.dataset import Dataset
from nolo.experimental.config import ExperimentConfig
from nolo.experimental.model import ExperimentalVNBert
from nolo.experimental.training import NegativeGoalSampler, context_without_observed, far_context_tokens
from nolo.model.vn_bert import NO_ACTION, VNBert
from nolo.training import Config, make_config, train
from nolo.training.data import Sampler, TrainingData
from nolo.training.trainer import build_model, make_sampler
from tests.helpers.tiny_runs import TINY_OVERRIDES, make_tiny_dataset
from tests.test_model_vn_bert import make_inputs, tiny_cfg

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny") / "data", n_scenes=3, num_frames=48)


def tiny(extra: str = "") -> str:
    return TINY_OVERRIDES + " train.labels=ground_truth " + extra


# ---- configuration


def test_experiments_are_off_by_default_and_read_under_their_old_names():
    cfg = make_config("cpu")
    assert not cfg.experiment.active() and type(build_model(cfg, pretrained=False)) is VNBert
    old = make_config("cpu", "model.termination_from=view train.termination_negatives=2 train.negative_goals=0.25")
    new = make_config("cpu", "experiment.termination_from=view experiment.termination_negatives=2 experiment.negative_goals=0.25")
    assert old.to_dict() == new.to_dict() and new.experiment.model_changes()
    # an old run folder's config.json: the settings sat in the model and train sections
    d = make_config("cpu").to_dict()
    d.pop("experiment")
    d["model"]["context_cue"], d["model"]["termination_from"] = False, "view"
    d["train"].update(hide_observed=None, negative_goals=0.0, termination_negatives=3)
    loaded = Config.from_dict(d)
    assert loaded.experiment == ExperimentConfig(termination_from="view", termination_negatives=3)
    from nolo.training.config import config_differences

    assert config_differences(d, loaded.to_dict()) == []  # an old run resumes under the new layout
    with pytest.raises(ValueError, match="termination_from"):
        make_config("cpu", "experiment.termination_from=goal")
    with pytest.raises(ValueError, match="view termination head"):
        make_config("cpu", "experiment.termination_negatives=2")
    with pytest.raises(ValueError, match="hide_observed"):
        make_config("cpu", "experiment.hide_observed=-1")
    with pytest.raises(ValueError, match="negative_goals"):
        make_config("cpu", "experiment.negative_goals=1.0")


# ---- retrieval cue (experiment.context_cue)


def cue_model(**kw):
    cfg = tiny_cfg(**kw)
    return cfg, ExperimentalVNBert(cfg, ExperimentConfig(context_cue=True))


def test_context_cue_config_needs_the_context_and_one_feature_space():
    with pytest.raises(ValueError, match="use_context"):
        cue_model(use_context=False)
    with pytest.raises(ValueError, match="same goal_encoder"):
        cue_model(goal_encoder="efficientnet_lite0")
    with pytest.raises(ValueError, match="frozen"):
        ExperimentConfig(context_cue=True).validate(tiny_cfg(visual_mode="finetune", visual_encoder="random"))


def test_gradients_reach_every_part_of_the_cue_model():
    cfg, model = cue_model()
    model.train()
    ctx_feat, ctx_act, obs, goal = make_inputs(cfg)
    e = model.embed_frames(ctx_feat)
    mem = model.encode_context(e, ctx_act).select(torch.tensor([0, 1, 1]))
    out = model.unroll(mem, model.embed_frames(obs), goal)
    loss = out["logits"].square().mean() + out["q"].mean() + out["termination"].mean() + model.utility_head(e).mean()
    loss.backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert no_grad == []


def test_context_cue_reads_the_video_at_the_matched_frames():
    cfg, model = cue_model()
    model.eval()
    ctx_feat, _, _, _ = make_inputs(cfg, G=1, L=12)
    acts = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 7, 8, 0, 1, NO_ACTION]])
    with torch.no_grad():
        model.cue_log_temperature.fill_(-10.0)  # a hard match
        mem = model.encode_context(model.embed_frames(ctx_feat), acts)
        obs, goal = model.embed_frames(ctx_feat[:, 3]), ctx_feat[:, 6]  # observation = frame 3, goal = frame 6
        state_cue, candidate_cue = model.retrieval_cue(mem, obs, goal)
    here, path = state_cue[0, :10], state_cue[0, 10:20]
    ahead, best_obs, best_goal = state_cue[0, 20:].tolist()
    torch.testing.assert_close(here, torch.nn.functional.one_hot(torch.tensor(3), 10).float())
    # the video's actions from the observation's frame up to the goal's: frames 3, 4, 5
    expected = torch.zeros(10)
    expected[[3, 4, 5]] = 1 / 3
    torch.testing.assert_close(path, expected, atol=1e-4, rtol=0)
    assert ahead == pytest.approx(3 / 11, abs=1e-4) and best_obs == pytest.approx(1.0) and best_goal == pytest.approx(1.0)
    torch.testing.assert_close(candidate_cue[0], torch.stack([here[:9], path[:9]], -1))
    with torch.no_grad():  # goal earlier in the video than the observation: behind, and no path
        state_cue, _ = model.retrieval_cue(mem, model.embed_frames(ctx_feat[:, 8]), ctx_feat[:, 2])
    assert state_cue[0, 20] == pytest.approx(-6 / 11, abs=1e-4) and state_cue[0, 10:20].abs().sum() < 1e-3


def test_context_cue_ignores_masked_frames_and_survives_select():
    cfg, model = cue_model()
    model.eval()
    ctx_feat, ctx_act, _, _ = make_inputs(cfg, G=1, L=12)
    mask = torch.ones(1, 12, dtype=torch.bool)
    mask[0, 3] = False
    with torch.no_grad():
        model.cue_log_temperature.fill_(-10.0)
        mem = model.encode_context(model.embed_frames(ctx_feat), ctx_act, mask).select(torch.tensor([0, 0]))
        state_cue, _ = model.retrieval_cue(mem, model.embed_frames(ctx_feat[[0, 0], 3]), ctx_feat[[0, 0], 6])
    assert mem.cue_keys.shape[0] == 2 and mem.cue_position.shape == (2, 12)
    assert state_cue[:, 21].max() < 0.999  # the masked copy of the observation is not found
    assert mem.cue_position[0, -1] == pytest.approx(1.0)


def test_a_run_with_the_retrieval_cue_trains_saves_and_acts(tiny_root, tmp_path):
    from nolo.serving.policy import NoloPolicy

    cue = tmp_path / "cue"
    train("cpu", tiny_root, cue, tiny("train.steps=2 experiment.context_cue=true"))
    assert json.loads((cue / "config.json").read_text())["experiment"]["context_cue"] is True
    policy = NoloPolicy(cue)
    assert isinstance(policy.model, ExperimentalVNBert) and policy.cfg.experiment.context_cue
    sc = Dataset(tiny_root).scenes()[0]
    frames = sc.frames()
    policy.reset(frames, frames[-1], context_actions=sc.actions)
    assert policy.memory.cue_keys is not None
    assert policy.act(frames[0]) in {int(a) for a in Action}


# ---- training experiments


def test_observed_frames_can_be_hidden_from_each_samples_context(tiny_root, tmp_path):
    cfg = make_config("cpu", tiny("experiment.hide_observed=2 train.steps=2 experiment.context_cue=true"))
    batch = Sampler(TrainingData(cfg, tiny_root, log=lambda m: None), cfg, seed=0).sample(16)
    mask = context_without_observed(batch, cfg.train.horizon, 2)
    frame = batch["ctx_index"][batch["group"]]
    goal = batch["goal_index"][:, None]
    observed = (frame >= goal - cfg.train.horizon - 2) & (frame < goal)
    assert mask.shape == frame.shape and observed.any()
    assert not (mask & observed).any()  # no observed frame is left
    assert torch.equal(mask, batch["ctx_mask"][batch["group"]] & ~observed)  # nothing else is hidden
    result = train("cpu", tiny_root, tmp_path / "run", tiny("experiment.hide_observed=2 train.steps=2 experiment.context_cue=true"))
    assert result["step"] == 2 and np.isfinite(result["history"][-1]["total"])


def test_negative_goals_are_far_frames_never_reached(tiny_root, tmp_path):
    cfg = make_config("cpu", tiny("experiment.negative_goals=0.5 train.steps=2"))
    data = TrainingData(cfg, tiny_root, log=lambda m: None)
    sampler, h = make_sampler(data, cfg, seed=0), cfg.train.horizon
    assert isinstance(sampler, NegativeGoalSampler)
    batch = sampler.sample(32)
    done, terminal = batch["done"], batch["terminal"]
    assert terminal[:, -1].eq(1).all() and terminal[:, :-1].eq(0).all()  # every sample ends on its last step
    assert done[:, :-1].eq(0).all() and torch.equal(batch["reward"], done)
    reached = done[:, -1].bool()
    assert 0 < reached.sum() < 32  # both kinds in one batch (p = 0.5, 32 draws)
    for i in range(32):
        sd = data.scenes[int(batch["scene_index"][batch["group"][i]])]
        end = int(batch["goal_index"][i])
        same = (sd.goal == batch["goal"][i]).all(1).nonzero().ravel().tolist()
        if reached[i]:
            assert end in same
        else:  # a frame at least `horizon` from the observation window [end - h, end]
            assert any(j < end - 2 * h or j > end + h for j in same)
    # the window's neighbourhood covering the whole video: the farthest end is taken
    assert sampler._far_frame(10, 2, 8, 5) in (0, 9) and sampler._far_frame(10, 6, 8, 5) == 0
    assert sampler._far_frame(10, 1, 3, 5) == 9
    result = train("cpu", tiny_root, tmp_path / "run", tiny("experiment.negative_goals=0.5 train.steps=2"))
    assert result["step"] == 2 and np.isfinite(result["history"][-1]["total"])


def test_a_view_termination_head_reads_only_goal_and_view_and_gets_far_negatives(tiny_root, tmp_path):
    extra = "experiment.termination_from=view experiment.termination_negatives=3 train.steps=3"
    cfg = make_config("cpu", tiny(extra))
    batch = Sampler(TrainingData(cfg, tiny_root, log=lambda m: None), cfg, seed=0).sample(16)
    rows, tokens, weight = far_context_tokens(batch, cfg.train.horizon, 3)
    assert rows.tolist() == [b for b in range(16) for _ in range(3)]
    frame = batch["ctx_index"][batch["group"][rows], tokens]
    far = (frame - batch["goal_index"][rows]).abs() > cfg.train.horizon
    assert batch["ctx_mask"][batch["group"][rows], tokens].all()
    assert torch.equal(far.float() * weight, weight) and weight.sum() > 0  # every weighted pair is far

    model = build_model(cfg, pretrained=False).eval()
    assert isinstance(model, ExperimentalVNBert)
    state = torch.randn(2, cfg.model.hidden)
    view, goal = torch.randn(2, cfg.model.visual_dim), torch.randn(2, cfg.model.goal_dim)
    # no step count can leak in: the recurrent state does not change the stop logits
    assert torch.equal(model.stop_logits(state, view, goal), model.stop_logits(-state, view, goal))
    assert not torch.equal(model.stop_logits(state, view, goal), model.stop_logits(state, -view, goal))

    result = train("cpu", tiny_root, tmp_path / "run", tiny(extra))
    assert result["step"] == 3 and all(np.isfinite(h["termination_far"]) for h in result["history"])
    from nolo.serving.policy import default_stop_threshold

    assert default_stop_threshold(cfg) == 0.5  # a view head cannot count steps: it may stop


def test_object_scale_finds_how_big_the_goal_object_looks():
    import cv2

    from nolo.experimental.object_match import OBJECT_SIDE, object_scale, object_templates

    rng = np.random.default_rng(0)
    wall = cv2.resize(rng.integers(60, 120, (8, 8, 3), dtype=np.uint8), (224, 224), interpolation=cv2.INTER_NEAREST)
    goal = wall.copy()
    cv2.circle(goal, (112, 120), 60, (20, 40, 230), -1)  # a blue ball filling the middle
    cv2.rectangle(goal, (90, 95), (130, 125), (240, 220, 30), -1)
    templates = object_templates(goal)
    assert templates and all(t.shape[1] <= OBJECT_SIDE for _, t in templates)
    assert object_scale(templates, goal)[:2] == (1.0, pytest.approx(1.0, abs=0.01))
    # the same scene from farther: the object at half its size, off the middle
    far = wall.copy()
    far[40:152, 100:212] = cv2.resize(goal, (112, 112), interpolation=cv2.INTER_AREA)
    scale, ncc, x = object_scale(templates, far)
    assert 0.45 <= scale <= 0.55 and ncc > 0.8 and x == pytest.approx(156 / 224, abs=0.05)
