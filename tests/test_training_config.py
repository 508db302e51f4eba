"""Config presets, key=value overrides and the JSON round trip."""

import pytest

from nolo.training.config import Config, config_differences, make_config


def test_presets():
    cpu = make_config("cpu")
    assert cpu.preset == "cpu" and cpu.model.hidden == 192 and cpu.train.batch_size == 8 and cpu.train.horizon == 5
    paper = make_config("paper")
    assert paper.train.lr == 1e-4 and paper.train.betas == (0.9, 0.95) and paper.train.weight_decay == 0.1
    assert paper.train.gamma == 0.99 and paper.train.bcq_beta == 0.5 and paper.train.tau == 0.005
    assert paper.train.horizon == 30 and paper.train.batch_size == 26
    with pytest.raises(ValueError, match="unknown preset"):
        make_config("huge")


def test_overrides_are_typed():
    cfg = make_config("cpu", "model.hidden=128 model.context_positional=true train.lr=3e-4 "
                             "train.family=none model.utility_hidden=64,16 train.labels=matching")
    assert cfg.model.hidden == 128 and cfg.model.context_positional is True
    assert cfg.train.lr == 3e-4 and cfg.train.family is None and cfg.model.utility_hidden == (64, 16)
    assert cfg.train.labels == "matching"
    cfg = make_config("cpu", ["train.steps=5", "model.visual_encoder=random"])
    assert cfg.train.steps == 5 and cfg.model.visual_feature_dim == 256  # output size follows the encoder


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.hiden=3", "unknown setting 'model.hiden'"),
        ("hidden=3", "must start with 'model.', 'train.' or 'experiment.'"),
        ("model.hidden", "not of the form"),
        ("model.hidden=big", "cannot read 'big' as int"),
        ("train.bc_only=maybe", "cannot read 'maybe' as bool"),
        ("model.hidden=90", "divisible"),
        ("train.batch_size=7", "multiple of train.scenes_per_batch"),
    ],
)
def test_bad_overrides_give_one_line_errors(override, message):
    with pytest.raises(ValueError, match=message) as info:
        make_config("cpu", override)
    assert "\n" not in str(info.value)


def test_json_round_trip_and_differences():
    cfg = make_config("cpu", "model.hidden=64 train.bc_only=true")
    d = cfg.to_dict()
    back = Config.from_dict(d)
    assert back.to_dict() == d
    other = make_config("cpu", "model.hidden=64 train.bc_only=true train.steps=99 train.progress=false")
    assert config_differences(d, other.to_dict()) == []  # run length and display may change on resume
    other = make_config("cpu", "model.hidden=128 train.bc_only=true")
    assert config_differences(d, other.to_dict()) == ["model.hidden: saved 64, given 128"]
    with pytest.raises(ValueError, match="unknown train settings: bogus"):
        Config.from_dict({"model": d["model"], "train": {**d["train"], "bogus": 1}})


def test_weight_decay_applies_to_weight_matrices_only():
    from nolo.model.vn_bert import VNBert
    from nolo.training.trainer import parameter_groups

    cfg = make_config("cpu", "model.hidden=32 model.n_heads=2 model.visual_encoder=random model.goal_encoder=random")
    model = VNBert(cfg.model)
    decay, no_decay = parameter_groups(model, 0.1)
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    names = {id(p): n for n, p in model.named_parameters()}
    d = {names[id(p)] for p in decay["params"]}
    nd = {names[id(p)] for p in no_decay["params"]}
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert d | nd == trainable and not d & nd  # every trainable tensor exactly once, the target Q head in neither
    assert not any(n.startswith("q_target") for n in d | nd)
    assert "q_head.0.weight" in d and "utility_head.net.0.parametrizations.weight.original" in d
    assert "action_embed.weight" in nd and "q_head.0.bias" in nd and "sa_ln.weight" in nd
    assert all(model.get_parameter(n).ndim >= 2 for n in d)
