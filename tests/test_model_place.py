"""The place model's pair head: the split first layer gives the pairs `pair` gives."""

import torch

from nolo.model.place_model import PlaceModel, PlaceModelConfig

torch.set_num_threads(1)


def test_pair_rows_with_the_nodes_terms_ahead_of_time_gives_every_output_of_pair():
    torch.manual_seed(0)
    model = PlaceModel(PlaceModelConfig(feature_dim=32, embed_dim=16, hidden=24, pixel_size=0)).eval()
    view, nodes = torch.randn(16), torch.randn(40, 16)
    with torch.no_grad():
        ref = model.pair(view, nodes)
        terms = model.pair_terms(nodes)
        out = model.pair_rows(view, nodes[5:12], terms[5:12])  # a subset of candidate nodes
    torch.testing.assert_close(out.steps_logits, ref.steps_logits[5:12], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.same_logit, ref.same_logit[5:12], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.action_logits, ref.action_logits[5:12], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.within(3), ref.within(3)[5:12], rtol=1e-5, atol=1e-6)


def test_place_steps_under_onnx_runtime_give_pytorchs_outputs_the_same_at_every_batch_size(monkeypatch):
    import sys

    import pytest

    from nolo.model.runtime import PlaceSteps

    torch.manual_seed(0)
    model = PlaceModel(PlaceModelConfig(feature_dim=32, embed_dim=16, hidden=24, pixel_size=0)).eval()
    fast, plain = PlaceSteps(model, "onnx"), PlaceSteps(model, "torch")
    assert fast.onnx and not plain.onnx
    feats, mean, nodes = torch.randn(6, 32), torch.randn(32), torch.randn(9, 16)
    emb, free = fast.views(feats, mean)
    ref_emb, ref_free = plain.views(feats, mean)
    torch.testing.assert_close(emb, ref_emb, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(free, ref_free, rtol=1e-4, atol=1e-5)
    alone = torch.cat([fast.views(feats[i:i + 1], mean)[0] for i in range(6)])
    assert torch.equal(alone, emb)  # episodes stepped together act as one at a time
    with torch.no_grad():
        pair, ref = fast.pair_rows(emb[0], nodes, model.pair_terms(nodes)), model.pair(emb[0], nodes)
    torch.testing.assert_close(pair.within(2), ref.within(2), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(pair.action_logits, ref.action_logits, rtol=1e-4, atol=1e-5)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    with pytest.warns(UserWarning, match="ONNX Runtime place model not used"):
        assert not PlaceSteps(model, "onnx").onnx
