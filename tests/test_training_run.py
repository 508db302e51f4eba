"""End-to-end training on a tiny rendered dataset: samples, learning, exact resume, refusals."""

import json

import numpy as np
import pytest
import torch

from nolo.actions import to_semantic
from nolo.data.dataset import Dataset
from nolo.training import Trainer, load_policy, make_config, train
from nolo.training.data import Sampler, TrainingData, dedup_indices, moving_frames, select_context
from tests.helpers.tiny_runs import TINY_OVERRIDES, make_tiny_dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny") / "data", n_scenes=3, num_frames=48)


def tiny(extra: str = "") -> str:
    return TINY_OVERRIDES + " train.labels=ground_truth " + extra


def test_select_context_and_dedup():
    cand = np.arange(100)
    assert select_context(cand, 200, None).tolist() == cand.tolist()
    centre = select_context(cand, 10, None)
    assert centre.tolist() == [4, 14, 24, 34, 44, 54, 64, 74, 84, 94]
    rand = select_context(cand, 10, np.random.default_rng(0))
    assert len(rand) == 10 and all(10 * i <= r < 10 * (i + 1) for i, r in enumerate(rand))
    f = torch.tensor([[1.0, 0], [1.0, 0.01], [0, 1.0], [0, 1.0], [1.0, 1.0]])
    assert dedup_indices(f, 0.98).tolist() == [0, 2, 4]


def test_moving_frames_drop_the_second_frame_of_each_static_pair():
    static = np.array([False, True, True, False, True])
    assert moving_frames(static).tolist() == [0, 1, 4]
    assert moving_frames(np.zeros(3, bool)).tolist() == [0, 1, 2, 3]


def test_drop_blocked_needs_no_motion_flags(tiny_root, tmp_path):
    import shutil

    from nolo.data.dataset import Labels, write_labels

    root = tmp_path / "data"
    shutil.copytree(tiny_root, root, ignore=shutil.ignore_patterns(".nolo_cache"))
    for scene in Dataset(root).scenes():  # label files as an older labeler wrote them
        write_labels(scene.labels_path("old"), Labels("old", scene.actions, np.ones(len(scene.actions), np.float32), {}))
    with pytest.raises(ValueError, match="no-motion flags"):
        TrainingData(make_config("cpu", tiny("train.labels=old")), root, log=lambda m: None)
    TrainingData(make_config("cpu", tiny("train.labels=old train.drop_blocked=false")), root, log=lambda m: None)


def test_samples_are_hindsight_windows(tiny_root):
    cfg = make_config("cpu", tiny("train.context_aug=false"))
    data = TrainingData(cfg, tiny_root, log=lambda m: None)
    batch = Sampler(data, cfg, seed=0).sample()
    B, T = 4, 8
    assert batch["obs_inputs"].shape == (B, T, 256) and batch["actions"].shape == (B, T)
    assert batch["done"][:, -1].eq(1).all() and batch["done"][:, :-1].eq(0).all()
    assert torch.equal(batch["reward"], batch["done"])
    assert batch["ctx_inputs"].shape[:2] == batch["ctx_mask"].shape and batch["ctx_mask"].all()
    # every sample's actions are the semantic ground truth of the window that ends at its goal frame
    ds = Dataset(tiny_root)
    for b in range(B):
        g = int(batch["group"][b])
        found = False
        for scene in ds.scenes():
            sd = next(s for s in data.scenes if s.scene_id == scene.scene_id)
            moving = ~scene.collisions  # blocked moves are dropped before sampling
            sem = to_semantic(scene.actions[moving])
            assert sd.frames.tolist() == [0, *(np.flatnonzero(moving) + 1).tolist()]
            for idx in range(T, sd.num_frames):
                if torch.equal(batch["goal"][b], sd.goal[idx]) and np.array_equal(batch["actions"][b].numpy(), sem[idx - T: idx]):
                    found = torch.equal(batch["obs_inputs"][b], data.visual[scene.scene_id][idx - T: idx])
                    found &= torch.equal(batch["ctx_inputs"][g, 0], data.visual[scene.scene_id][select_context(sd.candidates, 24, None)[0]])
                    found &= int(batch["goal_index"][b]) == idx
                    found &= batch["ctx_index"][g].tolist() == select_context(sd.candidates, 24, None).tolist()
        assert found


def test_samples_of_random_length_are_front_padded(tiny_root):
    fixed = Sampler(TrainingData(make_config("cpu", tiny()), tiny_root, log=lambda m: None), make_config("cpu", tiny()), seed=0)
    assert fixed.sample()["valid"].all()
    cfg = make_config("cpu", tiny("train.horizon_min=2"))
    batch = Sampler(TrainingData(cfg, tiny_root, log=lambda m: None), cfg, seed=0).sample(64)
    valid, T = batch["valid"], 8
    lengths = valid.sum(1)
    assert lengths.min() >= 2 and lengths.max() <= T and len(set(lengths.tolist())) > 3
    # the real steps are the last ones: padding only at the front, and the goal is reached on the last step
    assert torch.equal(valid, torch.arange(T).expand(64, T) >= (T - lengths)[:, None])
    assert batch["done"][:, -1].eq(1).all()
    with pytest.raises(ValueError, match="horizon_min"):
        make_config("cpu", tiny("train.horizon_min=9"))


def test_short_run_learns_and_writes_its_artifacts(tiny_root, tmp_path):
    run = tmp_path / "run"
    result = train("cpu", tiny_root, run, tiny("train.steps=80 train.lr=1e-3 train.checkpoint_every=40"))
    hist = result["history"]
    assert result["step"] == 80 and [h["step"] for h in hist] == list(range(1, 81))
    first = np.mean([h["action"] for h in hist[:10]])
    last = np.mean([h["action"] for h in hist[-20:]])
    assert first > 2.0 and last < first - 0.15, (first, last)  # seeds 0-2: drops of 0.23-0.33
    assert np.mean([h["temporal"] for h in hist[-20:]]) < np.mean([h["temporal"] for h in hist[:10]])
    for name in ("config.json", "metrics.jsonl", "loss_curves.png", "checkpoint/model.safetensors",
                 "checkpoint/optimizer.safetensors", "checkpoint/state.json"):
        assert (run / name).is_file(), name
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 80
    model, cfg = load_policy(run)
    assert not model.training and cfg.model.hidden == 32


def test_resume_after_a_kill_continues_exactly(tiny_root, tmp_path, monkeypatch):
    extra = "model.dropout=0.1 model.q_dropout=0.5 train.steps=6 train.checkpoint_every=3"
    ref = train("cpu", tiny_root, tmp_path / "a", tiny(extra))["history"]

    real_step = Trainer.train_step

    def dying_step(self):
        if self.step == 4:
            raise KeyboardInterrupt  # killed during update 5, after the checkpoint at update 3
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        train("cpu", tiny_root, tmp_path / "b", tiny(extra))
    monkeypatch.setattr(Trainer, "train_step", real_step)
    state = json.loads((tmp_path / "b" / "checkpoint" / "state.json").read_text())
    assert state["step"] == 3
    resumed = train("resume", tiny_root, tmp_path / "b")["history"]
    assert [h["step"] for h in resumed] == [4, 5, 6]
    for r, h in zip(ref[3:], resumed, strict=True):
        for k in ("total", "action", "q", "temporal", "termination"):
            assert r[k] == h[k], (k, r[k], h[k])
    steps = [json.loads(line)["step"] for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]  # the lines of the lost update 4 were dropped and relogged


def test_mismatched_config_is_refused(tiny_root, tmp_path):
    train("cpu", tiny_root, tmp_path / "r", tiny("train.steps=1"))
    with pytest.raises(ValueError, match=r"different config: model.hidden: saved 32, given 64") as info:
        train("cpu", tiny_root, tmp_path / "r", tiny("train.steps=2 model.hidden=64"))
    assert "\n" not in str(info.value)
    # only the run length changed: allowed, continues
    assert train("cpu", tiny_root, tmp_path / "r", tiny("train.steps=2"))["step"] == 2


def test_loading_weights_into_another_config_is_refused(tiny_root, tmp_path):
    from nolo.training.checkpoint import load_model_weights
    from nolo.training.trainer import build_model

    train("cpu", tiny_root, tmp_path / "r", tiny("train.steps=1"))
    other = build_model(make_config("cpu", tiny("model.visual_dim=24")))
    with pytest.raises(ValueError, match="do not fit this model config") as info:
        load_model_weights(other, tmp_path / "r" / "checkpoint" / "model.safetensors")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "extra, absent",
    [
        ("train.bc_only=true", "q"),
        ("train.temporal=false", "temporal"),
        ("model.use_context=false", None),
        ("train.labels=dis train.confidence_weighting=true", None),
        ("model.context_positional=true model.context_select=dedup", None),
        ("model.visual_mode=finetune model.image_size=32", None),
        ("train.horizon_min=1", None),
    ],
)
def test_ablation_switches_train(tiny_root, tmp_path, extra, absent):
    hist = train("cpu", tiny_root, tmp_path / "r", tiny("train.steps=2 " + extra))["history"]
    assert len(hist) == 2 and all(np.isfinite(h["total"]) for h in hist)
    if absent:
        assert absent not in hist[0]
    else:
        assert "q" in hist[0] and "temporal" in hist[0]


def test_missing_labels_and_short_videos_are_reported(tiny_root, tmp_path):
    with pytest.raises(ValueError, match="has no labels 'matching'"):
        train("cpu", tiny_root, tmp_path / "r", TINY_OVERRIDES + " train.labels=matching train.steps=1")
    with pytest.raises(ValueError, match="longer than train.horizon"):
        train("cpu", tiny_root, tmp_path / "r2", tiny("train.steps=1 train.horizon=60"))


@pytest.mark.parametrize("extra", ["", "model.visual_mode=finetune model.context_select=dedup"])
def test_the_policy_acts_from_a_run_folder(tiny_root, tmp_path, extra):
    from nolo.actions import Action
    from nolo.serving import NoloNetwork, NoloPolicy

    train("cpu", tiny_root, tmp_path / "r", tiny("train.steps=1 " + extra))
    scene = Dataset(tiny_root).scenes()[0]
    frames = scene.frames()
    policy = NoloPolicy(tmp_path / "r", epsilon=1.0, stop_threshold=1.0, update_every_frame=False, unstick=False)
    with pytest.raises(ValueError, match="reset"):
        policy.act(frames[0])
    policy.reset(frames, frames[-1], scene.actions)
    steps = []
    for t in range(3):
        policy._pending = []  # one decision per frame
        steps.append((policy.act(frames[t]), policy.last_semantic, policy.last_stop_probability))
    for action, semantic, p_stop in steps:
        assert 0 <= semantic < 9 and action in (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT)
        assert action == semantic // 3 and 0 <= p_stop <= 1
    policy.reset(frames, frames[-1], scene.actions)  # a new episode starts from h_0 again: same decisions
    again = []
    for t in range(3):
        policy._pending = []
        policy.act(frames[t])
        again.append(policy.last_semantic)
    assert again == [s for _, s, _ in steps]
    with pytest.raises(ValueError, match="N-1 actions"):
        NoloNetwork(tmp_path / "r").encode_context(frames, scene.actions[:-2])


def test_held_out_evaluation_is_logged_and_does_not_disturb_training(tiny_root, tmp_path):
    val_root = tmp_path / "data"
    import shutil

    shutil.copytree(tiny_root, val_root, ignore=shutil.ignore_patterns(".nolo_cache"))
    make_tiny_dataset(val_root, n_scenes=1, num_frames=40, split="val", seed=7)
    plain = train("cpu", val_root, tmp_path / "a", tiny("train.steps=4"))["history"]
    with_eval = train("cpu", val_root, tmp_path / "b", tiny("train.steps=4 train.eval_split=val train.eval_every=2"))["history"]
    assert [h["total"] for h in plain] == [h["total"] for h in with_eval]
    evals = [h["eval"] for h in with_eval if "eval" in h]
    assert len(evals) == 2 and 0 <= evals[0]["action_acc"] <= 1 and evals[0]["action"] > 0
    lines = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert sum("eval" in x for x in lines) == 2
