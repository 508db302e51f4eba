"""VN-Bert shapes, masking, context order handling, the empty context (NOLO-C) and eq. (4)."""

import pytest
import torch

from nolo.model.vn_bert import NO_ACTION, VNBert, VNBertConfig, allowed_actions

torch.set_num_threads(1)


def tiny_cfg(**kw) -> VNBertConfig:
    base = dict(hidden=32, n_heads=4, n_sa_layers=2, n_ca_layers=2, action_dim=8, visual_dim=16, q_hidden=16,
                adapter_hidden=32, context_length=40, context_select="uniform", visual_encoder="random",
                goal_encoder="random", visual_mode="frozen", utility_hidden=(16, 8), dropout=0.0, q_dropout=0.0)
    base.update(kw)
    return VNBertConfig(**base).resolve()


def make_inputs(cfg, G=2, L=12, B=3, T=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    ctx_feat = torch.randn(G, L, cfg.visual_feature_dim, generator=g)
    ctx_act = torch.randint(0, NO_ACTION + 1, (G, L), generator=g)
    obs = torch.randn(B, T, cfg.visual_feature_dim, generator=g)
    goal = torch.randn(B, cfg.goal_dim, generator=g)
    return ctx_feat, ctx_act, obs, goal


def test_presets_follow_the_paper_and_fit_a_cpu():
    p = VNBertConfig.paper()
    assert (p.hidden, p.n_heads, p.n_sa_layers, p.n_ca_layers, p.action_dim, p.visual_dim) == (768, 12, 9, 4, 256, 512)
    assert (p.context_length, p.image_size, p.context_positional) == (900, 224, False)
    assert p.goal_dim == 1024 and p.visual_feature_dim == 512  # CLIP RN50 goal, ResNet18 visual
    c = VNBertConfig.cpu()
    assert c.hidden <= 256 and c.n_sa_layers == 2 and c.n_ca_layers == 2 and 100 <= c.context_length <= 150
    assert c.visual_mode == "frozen" and c.visual_feature_dim == 1280


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="divisible"):
        VNBertConfig(hidden=30, n_heads=4).resolve()
    with pytest.raises(ValueError, match="context_select"):
        VNBertConfig(context_select="random").resolve()
    with pytest.raises(ValueError, match="unknown encoder"):
        VNBertConfig(visual_encoder="vgg").resolve()


def test_shapes_of_encode_step_and_unroll():
    cfg = tiny_cfg()
    model = VNBert(cfg).eval()
    ctx_feat, ctx_act, obs, goal = make_inputs(cfg)
    mem = model.encode_context(model.embed_frames(ctx_feat), ctx_act)
    assert mem.tokens.shape == (2, 12, 32) and mem.h0.shape == (2, 32) and len(mem.kv) == 2
    mem_b = mem.select(torch.tensor([0, 1, 1]))
    out = model.step(mem_b, mem_b.h0, model.embed_frames(obs[:, 0]), goal)
    assert out.logits.shape == (3, 9) and out.q.shape == (3, 9) and out.termination.shape == (3, 2)
    assert out.state.shape == (3, 32)
    roll = model.unroll(mem_b, model.embed_frames(obs), goal)
    assert roll["logits"].shape == (3, 5, 9) and roll["states"].shape == (3, 5, 32)
    torch.testing.assert_close(roll["logits"][:, 0], out.logits)
    # the recurrent state carries information: step 2 depends on the observation at step 1
    obs2 = obs.clone()
    obs2[:, 0] = torch.randn(obs.shape[0], obs.shape[2], generator=torch.Generator().manual_seed(5))
    roll2 = model.unroll(mem_b, model.embed_frames(obs2), goal)
    assert not torch.allclose(roll["logits"][:, 1], roll2["logits"][:, 1])


def test_front_padded_steps_leave_the_state_at_h0():
    cfg = tiny_cfg()
    model = VNBert(cfg).eval()
    ctx_feat, ctx_act, obs, goal = make_inputs(cfg)
    mem = model.encode_context(model.embed_frames(ctx_feat), ctx_act).select(torch.tensor([0, 1, 1]))
    obs_e = model.embed_frames(obs)  # (3, 5, D)
    valid = torch.tensor([[True] * 5, [False, False, True, True, True], [False] * 4 + [True]])
    padded = model.unroll(mem, obs_e, goal, valid=valid)
    for b in range(3):
        n = int(valid[b].sum())  # the same sample, unpadded, from h_0
        short = model.unroll(mem.select(torch.tensor([b])), obs_e[b:b + 1, 5 - n:], goal[b:b + 1])
        for key in ("logits", "q", "termination", "states"):
            torch.testing.assert_close(padded[key][b, 5 - n:], short[key][0])


def test_padding_mask_hides_padded_tokens():
    cfg = tiny_cfg()
    model = VNBert(cfg).eval()
    ctx_feat, ctx_act, obs, goal = make_inputs(cfg, G=1, L=10, B=1)
    e = model.embed_frames(ctx_feat)
    short = model.encode_context(e, ctx_act)
    garbage = torch.randn(1, 6, cfg.visual_dim) * 10
    e_pad = torch.cat([e, garbage], 1)
    a_pad = torch.cat([ctx_act, torch.full((1, 6), NO_ACTION)], 1)
    mask = torch.cat([torch.ones(1, 10, dtype=torch.bool), torch.zeros(1, 6, dtype=torch.bool)], 1)
    padded = model.encode_context(e_pad, a_pad, mask)
    torch.testing.assert_close(padded.h0, short.h0, atol=1e-5, rtol=1e-5)
    o = model.embed_frames(obs[:, 0])
    torch.testing.assert_close(model.step(padded, padded.h0, o, goal).logits, model.step(short, short.h0, o, goal).logits,
                               atol=1e-5, rtol=1e-5)
    # without the mask the garbage tokens do change the result
    unmasked = model.encode_context(e_pad, a_pad)
    assert not torch.allclose(unmasked.h0, short.h0, atol=1e-4)


def test_context_is_a_set_unless_positional_embedding_is_on():
    ctx_feat, ctx_act, obs, goal = make_inputs(tiny_cfg(), G=1, L=10, B=1)
    perm = torch.randperm(10, generator=torch.Generator().manual_seed(1))
    for positional in (False, True):
        torch.manual_seed(0)
        model = VNBert(tiny_cfg(context_positional=positional)).eval()
        if positional:
            torch.nn.init.normal_(model.context_pos.weight, std=1.0)
        o = model.embed_frames(obs[:, 0])
        e = model.embed_frames(ctx_feat)
        m1 = model.encode_context(e, ctx_act)
        m2 = model.encode_context(e[:, perm], ctx_act[:, perm])
        same = torch.allclose(model.step(m1, m1.h0, o, goal).logits, model.step(m2, m2.h0, o, goal).logits, atol=1e-5)
        assert same is (not positional)


def test_no_context_ablation_ignores_the_video():
    cfg = tiny_cfg(use_context=False)
    model = VNBert(cfg).eval()
    ctx_feat, ctx_act, obs, goal = make_inputs(cfg, G=1, L=10, B=1)
    o = model.embed_frames(obs[:, 0])
    m1 = model.encode_context(model.embed_frames(ctx_feat), ctx_act)
    m2 = model.encode_context(model.embed_frames(ctx_feat * 3 + 1), ctx_act)
    torch.testing.assert_close(model.step(m1, m1.h0, o, goal).logits, model.step(m2, m2.h0, o, goal).logits)


def test_context_longer_than_config_is_refused():
    cfg = tiny_cfg(context_length=8)
    model = VNBert(cfg)
    ctx_feat, ctx_act, _, _ = make_inputs(cfg, G=1, L=10)
    with pytest.raises(ValueError, match="context_length"):
        model.encode_context(model.embed_frames(ctx_feat), ctx_act)


def test_gradients_reach_every_trainable_part():
    cfg = tiny_cfg()
    model = VNBert(cfg).train()
    ctx_feat, ctx_act, obs, goal = make_inputs(cfg)
    e = model.embed_frames(ctx_feat)
    mem = model.encode_context(e, ctx_act).select(torch.tensor([0, 1, 1]))
    out = model.unroll(mem, model.embed_frames(obs), goal)
    loss = out["logits"].square().mean() + out["q"].mean() + out["termination"].mean() + model.utility_head(e).mean()
    loss.backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert no_grad == []
    assert all(p.grad is None for p in model.q_target.parameters())


def test_polyak_update_and_target_stays_in_eval_mode():
    model = VNBert(tiny_cfg(q_dropout=0.5))
    model.train()
    assert not model.q_target.training and model.q_head.training
    with torch.no_grad():
        for p in model.q_head.parameters():
            p.add_(1.0)
    before = [p.clone() for p in model.q_target.parameters()]
    model.update_target(0.25)
    for b, t, o in zip(before, model.q_target.parameters(), model.q_head.parameters(), strict=True):
        torch.testing.assert_close(t, 0.75 * b + 0.25 * o)


def test_allowed_actions_is_eq_4():
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.2] + [1e-6] * 6]))
    assert allowed_actions(logits, 0.5)[0].tolist() == [True, True] + [False] * 7


def test_the_empty_context_runs_a_model_trained_with_a_video():
    """NOLO-C as the paper evaluates it: the trained model, no video. One empty-frame token in
    place of the context; a model trained without context keeps its learned null token."""
    cfg = tiny_cfg()
    model = VNBert(cfg).eval()
    ctx_feat, ctx_act, obs, goal = make_inputs(cfg, G=1, B=1)
    with torch.no_grad():
        empty = model.empty_context(2)
        full = model.encode_context(model.embed_frames(ctx_feat), ctx_act)
        out_empty = model.step(empty.select(torch.tensor([0])), empty.h0[:1], model.embed_frames(obs[:, 0]), goal)
        out_full = model.step(full, full.h0, model.embed_frames(obs[:, 0]), goal)
    assert empty.tokens.shape == (2, 1, cfg.hidden) and empty.mask.all() and torch.isfinite(out_empty.logits).all()
    assert not torch.allclose(out_empty.logits, out_full.logits)  # the video changes what it does
    blind = VNBert(tiny_cfg(use_context=False)).eval()
    with torch.no_grad():
        a = blind.empty_context(1)
        b = blind.encode_context(blind.embed_frames(ctx_feat), ctx_act)  # the video is ignored
    torch.testing.assert_close(a.h0, b.h0)
    torch.testing.assert_close(a.tokens, b.tokens)


def test_a_pretrained_visual_encoder_keeps_its_weights():
    from nolo.model.encoders import build_encoder

    torch.manual_seed(0)
    enc = build_encoder("random")
    enc.backbone.extra = torch.nn.Linear(4, 4)  # a Linear inside the encoder must not be re-initialised
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    model = VNBert(tiny_cfg(visual_mode="finetune"), enc)
    for k, v in model.encoder.state_dict().items():
        torch.testing.assert_close(v, before[k])
    feats = model.embed_frames(torch.rand(2, 3, 3, 16, 16))
    assert feats.shape == (2, 3, 16)
