"""Optical flow backends behind one small interface, and a registry to add more.

A backend turns two grayscale uint8 frames of the same size into a dense flow field
``(H, W, 2)`` float32 in pixels: ``next[y + v, x + u] ~ prev[y, x]`` for flow ``(u, v)``.

Built in: OpenCV DIS (default), OpenCV Farneback, torchvision RAFT (small / large).
Another method (GMFlow, UniMatch, ...) plugs in with::

    from nolo.labeling.flow import FlowBackend, register_backend

    class GMFlowBackend(FlowBackend):
        name = "gmflow"
        def __init__(self, weights: str): ...
        def flow(self, prev, next): ...   # (H, W) uint8 each -> (H, W, 2) float32

    register_backend("gmflow", GMFlowBackend)

after which ``label_video(..., backend="gmflow", backend_options={"weights": ...})`` uses it.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np


class FlowBackend:
    """Dense optical flow between two grayscale frames."""

    name = "base"
    # Working width the labeler resizes frames to for this backend unless told otherwise.
    preferred_width = 48

    def flow(self, prev: np.ndarray, next: np.ndarray) -> np.ndarray:  # noqa: A002 - mirrors the maths
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """What went into the labels (recorded in the label file's info)."""
        return {"backend": self.name}


def _check_pair(prev: np.ndarray, next: np.ndarray) -> None:  # noqa: A002
    if prev.shape != next.shape or prev.ndim != 2 or prev.dtype != np.uint8 or next.dtype != np.uint8:
        raise ValueError(
            f"flow needs two grayscale uint8 frames of one size, got {prev.shape}/{prev.dtype} and {next.shape}/{next.dtype}"
        )


DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


class DISBackend(FlowBackend):
    """OpenCV Dense Inverse Search (Kroeger et al. 2016): the fastest usable dense flow on a CPU."""

    name = "dis"

    def __init__(self, preset: str = "ultrafast", finest_scale: int | None = 1):
        if preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; choose from {', '.join(DIS_PRESETS)}")
        self.preset = preset
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
        # The presets stop at 1/4 resolution (finest scale 2); on the labeler's small frames that
        # is too coarse, and 1/2 (scale 1) measured about as accurate as full resolution at a third of the time.
        if finest_scale is not None:
            self._dis.setFinestScale(int(finest_scale))
        self.finest_scale = self._dis.getFinestScale()

    def flow(self, prev, next):  # noqa: A002
        _check_pair(prev, next)
        return self._dis.calc(prev, next, None)

    def describe(self):
        return {"backend": self.name, "preset": self.preset, "finest_scale": self.finest_scale}


class FarnebackBackend(FlowBackend):
    """OpenCV Farneback polynomial-expansion flow."""

    name = "farneback"

    def __init__(self, levels: int = 4, winsize: int = 9, iterations: int = 3, poly_n: int = 5, poly_sigma: float = 1.1):
        self.params = dict(levels=levels, winsize=winsize, iterations=iterations, poly_n=poly_n, poly_sigma=poly_sigma)

    def flow(self, prev, next):  # noqa: A002
        _check_pair(prev, next)
        p = self.params
        return cv2.calcOpticalFlowFarneback(
            prev, next, None, 0.5, p["levels"], p["winsize"], p["iterations"], p["poly_n"], p["poly_sigma"], 0
        )

    def describe(self):
        return {"backend": self.name, **self.params}


RAFT_MODELS = ("raft_small", "raft_large")


class UnsafeWeightsError(ValueError, pickle.UnpicklingError):
    """A weights file that holds pickled objects, refused by ``torch.load(weights_only=True)``."""


def load_state_dict(path: str | os.PathLike) -> dict[str, Any]:
    """Read a weights file without executing code from it (safetensors, or torch with weights_only)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        import torch

        # weights_only refuses pickled code objects: a downloaded checkpoint cannot run anything.
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "Unsupported global" not in str(exc):  # not a pickle of objects: garbage or another format
            reason = next((line.strip() for line in str(exc).splitlines() if line.strip() and "Weights only" not in line
                           and "weights_only" not in line), type(exc).__name__)
            raise ValueError(f"cannot read weights file {path} (.safetensors or a tensor-only .pt/.pth): {reason}") from None
        raise UnsafeWeightsError(f"weights file {path} holds more than tensors (pickled objects): refused, "
                                 "nothing in it was run") from None
    except Exception as exc:  # noqa: BLE001 - any failure means "not a readable tensor-only weights file"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot read weights file {path} (.safetensors or a tensor-only .pt/.pth): {first}") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    return state


class RAFTBackend(FlowBackend):
    """torchvision RAFT. Weights: a local file (.safetensors preferred, or .pt/.pth state dict) or a
    torchvision hub name such as "C_T_V2" (downloaded by torchvision when online)."""

    name = "raft"
    preferred_width = 128  # RAFT needs >= 128 px; smaller frames are padded up to it anyway

    def __init__(self, model: str = "raft_small", weights: str | os.PathLike | None = None, iterations: int = 12,
                 device: str = "cpu"):
        import torch
        import torchvision.models.optical_flow as of

        if model not in RAFT_MODELS:
            raise ValueError(f"unknown RAFT model {model!r}; choose from {', '.join(RAFT_MODELS)}")
        if weights is None:
            raise ValueError("RAFT needs weights: a local .safetensors/.pt file or a torchvision name like 'C_T_V2'")
        self.model_name, self.iterations, self.device = model, int(iterations), device
        builder = getattr(of, model)
        if Path(str(weights)).suffix in (".safetensors", ".pt", ".pth", ".bin") or Path(str(weights)).exists():
            net = builder(weights=None)
            try:
                net.load_state_dict(load_state_dict(weights))
            except RuntimeError as exc:  # keys or shapes of another model
                first = str(exc).strip().splitlines()[0]
                raise ValueError(f"weights file {weights} does not fit {model}: {first}") from None
            self.weights = str(Path(weights).name)
        else:
            enum = of.Raft_Small_Weights if model == "raft_small" else of.Raft_Large_Weights
            try:
                w = enum[str(weights)]
            except KeyError:
                raise ValueError(f"unknown {model} weights {weights!r}; choose a file or one of {[e.name for e in enum]}") from None
            net = builder(weights=w)  # torchvision downloads and checks the hash
            self.weights = w.name
        self.net = net.eval().to(device)
        self._torch = torch

    def flow(self, prev, next):  # noqa: A002
        _check_pair(prev, next)
        torch = self._torch
        h, w = prev.shape
        # RAFT works at 1/8 resolution: pad to a multiple of 8, and to at least 128 px, below which
        # its 4-level correlation pyramid has nothing left to sample.
        H, W = max(128, -(-h // 8) * 8), max(128, -(-w // 8) * 8)

        def prep(img):
            t = torch.from_numpy(np.ascontiguousarray(img)).float().div(127.5).sub(1.0)
            t = t[None, None].expand(1, 3, h, w)
            return torch.nn.functional.pad(t, (0, W - w, 0, H - h), mode="replicate")

        with torch.inference_mode():
            out = self.net(prep(prev).to(self.device), prep(next).to(self.device), num_flow_updates=self.iterations)[-1]
        return out[0, :, :h, :w].permute(1, 2, 0).cpu().numpy().astype(np.float32)

    def describe(self):
        return {"backend": self.name, "model": self.model_name, "weights": self.weights, "iterations": self.iterations}


_REGISTRY: dict[str, Callable[..., Any]] = {}


def register_backend(name: str, factory: Callable[..., Any]) -> None:
    """Make `name` usable as `backend=` everywhere; `factory(**options)` builds the backend."""
    _REGISTRY[name] = factory


def available_backends() -> list[str]:
    return sorted(_REGISTRY)


def get_backend(backend: str | Any = "dis", **options: Any) -> Any:
    """A backend instance from a registered name (or an instance, returned as is)."""
    if not isinstance(backend, str):
        return backend
    if backend not in _REGISTRY:
        raise ValueError(f"unknown labeling backend {backend!r}; choose from {', '.join(available_backends())}")
    return _REGISTRY[backend](**options)


register_backend("dis", DISBackend)
register_backend("farneback", FarnebackBackend)
register_backend("raft", RAFTBackend)
register_backend("raft_small", lambda **kw: RAFTBackend(model="raft_small", **kw))
register_backend("raft_large", lambda **kw: RAFTBackend(model="raft_large", **kw))
