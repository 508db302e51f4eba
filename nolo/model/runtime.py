"""The frozen networks a policy runs at every step, run by ONNX Runtime instead of PyTorch:
NOLO-H's frame encoder and place model (nolo.navigation), NOLO's observation encoder
(nolo.serving.network).

At a few views a step, on the CPU, PyTorch's per-call cost outweighs the arithmetic: the frame
encoder (EfficientNet-Lite0, 128 px) takes 5.3-7.7 ms a view at batch 8-1 on one core and
2.2-2.6 ms under ONNX Runtime; the place model's view-against-64-nodes match 0.54 against
0.23 ms (benchmarks/speed/bench_batching.py). ONNX Runtime's outputs are also the same to the
bit whatever the batch size, so episodes stepped together (`HierarchicalNavigator.act_together`)
act exactly as one at a time. Each network is exported in memory (nothing is written) and
checked once on random inputs against PyTorch; where ONNX Runtime is missing, or the export
fails or differs, the PyTorch network is used, with a warning.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import Tensor, nn

from nolo.model.place_model import PairOutput, PlaceModel


def _session(module: nn.Module, example: tuple, inputs: list[str], outputs: list[str], dynamic: dict, num_threads: int):
    """An ONNX Runtime session of ``module`` (in eval mode) traced on ``example``."""
    import onnxruntime

    module.eval()  # traced in eval mode; the exporter leaves it in the mode it found
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's notes on traced shape checks
        torch.onnx.export(module, example, buf, input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic, dynamo=False, opset_version=17)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = max(1, int(num_threads))
    return onnxruntime.InferenceSession(buf.getvalue(), options, providers=["CPUExecutionProvider"])


def _run(session, **inputs: Tensor) -> list[Tensor]:
    feed = {k: np.ascontiguousarray(v.detach().float().numpy()) for k, v in inputs.items()}
    return [torch.from_numpy(x) for x in session.run(None, feed)]


def _close(ref: Tensor, out: Tensor) -> bool:
    return ref.shape == out.shape and torch.allclose(ref, out, rtol=1e-3, atol=1e-3 * float(ref.abs().max()) + 1e-6)


def _fallback(what: str, reason: str) -> None:
    warnings.warn(f"ONNX Runtime {what} not used ({reason}); running it with PyTorch", stacklevel=3)


def _reason(err: Exception) -> str:
    return f"{type(err).__name__}: {err}".splitlines()[0]


class OnnxRuntimeEncoder:
    """A frozen frame encoder under ONNX Runtime, called like the encoder it was exported from:
    float (B, 3, S, S) images in [0, 1] -> (B, D) float32 features, at the one size S."""

    training = False

    def __init__(self, encoder: nn.Module, size: int, num_threads: int = 1):
        self.session = _session(encoder, (torch.zeros(1, 3, size, size),), ["images"], ["features"],
                                {"images": {0: "batch"}}, num_threads)
        self.name, self.size = getattr(encoder, "name", "encoder"), size

    def __call__(self, images: Tensor) -> Tensor:
        if images.ndim != 4 or tuple(images.shape[1:]) != (3, self.size, self.size):
            raise ValueError(f"encoder {self.name} (ONNX Runtime) expects images (B, 3, {self.size}, {self.size}), "
                             f"got {tuple(images.shape)}")
        return _run(self.session, images=images)[0]

    def eval(self) -> OnnxRuntimeEncoder:
        return self

    def __deepcopy__(self, memo) -> OnnxRuntimeEncoder:
        return self  # read-only (a session runs calls from several threads): copies of a policy share it


def onnx_runtime_encoder(encoder: nn.Module, size: int, num_threads: int = 1) -> nn.Module | OnnxRuntimeEncoder:
    """`OnnxRuntimeEncoder` of ``encoder`` at ``size`` px, or ``encoder`` itself (see the module docstring)."""
    try:
        fast = OnnxRuntimeEncoder(encoder, size, num_threads)
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            probe = torch.rand(2, 3, size, size)
            ref, out = encoder(probe), fast(probe)
        if _close(ref, out):
            return fast
        reason = f"its features differ from PyTorch's by {float((ref - out).abs().max()):.3g}"
    except Exception as err:  # noqa: BLE001 - any failure falls back to PyTorch
        reason = _reason(err)
    _fallback("encoder", reason)
    return encoder


class _Traced(nn.Module):
    """``fn(model, *inputs)`` as a module the exporter can trace (the model's weights become the graph's)."""

    def __init__(self, model: PlaceModel, fn):
        super().__init__()
        self.model, self.fn = model, fn

    def forward(self, *inputs: Tensor):
        return self.fn(self.model, *inputs)


def _views(m: PlaceModel, features: Tensor, mean: Tensor) -> tuple[Tensor, ...]:
    emb = m.embed(features, mean)
    return (emb, m.free_logits(features, mean)) if m.free_net is not None else (emb,)


def _rows(m: PlaceModel, ea: Tensor, eb: Tensor, b_terms: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    out = m.pair_rows(ea, eb, b_terms)
    return out.steps_logits, out.same_logit, out.action_logits


class PlaceSteps:
    """What a navigator asks of its place model at every step: the views' embeddings and
    free-space logits (`views`), and one view against rows of nodes (`pair_rows`). Under
    ONNX Runtime when ``runtime`` is "onnx" and it works (see the module docstring), else
    PyTorch one view at a time, so that results never depend on how many views come together."""

    def __init__(self, model: PlaceModel, runtime: str = "onnx", num_threads: int = 1):
        self.model, self.views_session, self.rows_session = model, None, None
        if runtime != "onnx":
            return
        cfg = model.cfg
        try:
            views = _session(_Traced(model, _views), (torch.zeros(2, cfg.feature_dim), torch.zeros(cfg.feature_dim)),
                             ["features", "mean"], ["embedding", "free_logits"][: 1 + (model.free_net is not None)],
                             {"features": {0: "batch"}}, num_threads)
            rows = _session(_Traced(model, _rows), (torch.zeros(cfg.embed_dim), torch.zeros(3, cfg.embed_dim), torch.zeros(3, cfg.hidden)),
                            ["ea", "eb", "b_terms"], ["steps_logits", "same_logit", "action_logits"],
                            {"eb": {0: "rows"}, "b_terms": {0: "rows"}}, num_threads)
        except Exception as err:  # noqa: BLE001 - any failure falls back to PyTorch
            _fallback("place model", _reason(err))
            return
        self.views_session, self.rows_session = views, rows
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            f, mean, eb = torch.randn(3, cfg.feature_dim), torch.randn(cfg.feature_dim), torch.randn(5, cfg.embed_dim)
            got, want = self.views(f, mean), PlaceSteps(model, "torch").views(f, mean)
            ea, bt = got[0][0], model.pair_terms(eb)
            pair, ref = self.pair_rows(ea, eb, bt), model.pair(ea, eb)
            same = all(_close(a, b) for a, b in zip(got, want, strict=True) if a is not None) and all(
                _close(getattr(ref, k), getattr(pair, k)) for k in ("steps_logits", "same_logit", "action_logits"))
        if not same:
            self.views_session = self.rows_session = None
            _fallback("place model", "its outputs differ from PyTorch's")

    def __deepcopy__(self, memo) -> PlaceSteps:
        return self  # read-only, as OnnxRuntimeEncoder: copies of a navigator share it

    @property
    def onnx(self) -> bool:
        return self.views_session is not None

    @torch.no_grad()
    def views(self, features: Tensor, mean: Tensor) -> tuple[Tensor, Tensor | None]:
        """Embeddings (B, embed_dim) and free-space logits (B, len(FREE_BINS)) of views'
        frozen features (B, feature_dim) centred on ``mean``; logits None without the head."""
        if self.views_session is not None:
            out = _run(self.views_session, features=features, mean=mean)
        else:  # one view at a time: PyTorch's outputs depend on the batch size
            out = [torch.cat(part) for part in zip(*(_views(self.model, f[None], mean) for f in features), strict=True)]
        return out[0], (out[1] if len(out) > 1 else None)

    @torch.no_grad()
    def pair_rows(self, ea: Tensor, eb: Tensor, b_terms: Tensor) -> PairOutput:
        """`PlaceModel.pair_rows`."""
        if self.rows_session is None:
            return self.model.pair_rows(ea, eb, b_terms)
        return PairOutput(*_run(self.rows_session, ea=ea, eb=eb, b_terms=b_terms))
