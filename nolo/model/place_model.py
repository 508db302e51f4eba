"""The place model: how far apart two views are, learned from walk-through videos alone.

A siamese head over frozen frame features (nolo.model.encoders; EfficientNet-Lite0 at 128 px
by default). Each feature is centred on the mean feature of the video it is compared with
(raw CNN features of any two frames of one house are alike; what tells places apart is what
differs from the house's mean), embedded, and a pair (a, b) of embeddings gives:

    steps       a distribution over 0 .. max_steps - 1 primitive actions from view a to view b,
                and a last bin "max_steps or more" (far, or not the same house)
    same_place  the two views are the same place: within 2 steps and one turn of each other
    action      the first action of the way from a to b (MoveForward / TurnLeft / TurnRight)

Every target comes from pseudo-odometry (nolo.navigation.odometry): the moves the pseudo
labels of the training videos say the camera made, never a simulator pose. Training is in
nolo.training.place; the graph navigator (nolo.navigation) uses the model to find the goal and
the robot in a context video.

Embeddings of a video are computed once (`embed`), so scoring a view against every frame is
one small MLP over (N, 4 * embed_dim) pairs.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

FORMAT = "nolo-place-model/1"


@dataclass
class PlaceModelConfig:
    """Sizes of the place model and the features it reads."""

    encoder: str = "efficientnet_lite0"
    """Frozen frame encoder (a name of nolo.model.encoders)."""
    encoder_weights: str | None = None
    """Local weights file for the encoder (None: its offline default weights)."""
    image_size: int = 128
    """Side, pixels, frames are resized to before the encoder."""
    feature_dim: int = 1280
    """Output size of the encoder."""
    embed_dim: int = 256
    """Size of a view's embedding."""
    hidden: int = 256
    """Hidden width of the embedding and pair MLPs."""
    max_steps: int = 16
    """Distances are classified into 0 .. max_steps - 1 steps and one bin for 'max_steps or more'."""
    dropout: float = 0.1
    """Dropout in both MLPs while training."""
    turn_degrees: float = 30.0
    """The turn of one TurnLeft / TurnRight of the videos it was trained on (odometry)."""

    def __post_init__(self) -> None:
        if self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2, got {self.max_steps}")
        if min(self.embed_dim, self.hidden, self.feature_dim) < 1:
            raise ValueError("embed_dim, hidden and feature_dim must be positive")


@dataclass
class PairOutput:
    steps_logits: Tensor  # (..., max_steps + 1)
    same_logit: Tensor  # (...,)
    action_logits: Tensor  # (..., 3)

    def step_probs(self) -> Tensor:
        return self.steps_logits.softmax(-1)

    def expected_steps(self) -> Tensor:
        """Mean number of steps, the last bin counted as max_steps."""
        p = self.step_probs()
        return (p * torch.arange(p.shape[-1], dtype=p.dtype, device=p.device)).sum(-1)

    def within(self, k: int) -> Tensor:
        """P(at most k steps apart)."""
        return self.step_probs()[..., : k + 1].sum(-1)


class PlaceModel(nn.Module):
    def __init__(self, cfg: PlaceModelConfig):
        super().__init__()
        self.cfg = cfg
        self.embed_net = nn.Sequential(
            nn.LayerNorm(cfg.feature_dim),
            nn.Linear(cfg.feature_dim, cfg.hidden), nn.GELU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, cfg.embed_dim),
        )
        self.pair_net = nn.Sequential(
            nn.Linear(4 * cfg.embed_dim, cfg.hidden), nn.GELU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, cfg.hidden), nn.GELU(),
        )
        self.steps_head = nn.Linear(cfg.hidden, cfg.max_steps + 1)
        self.same_head = nn.Linear(cfg.hidden, 1)
        self.action_head = nn.Linear(cfg.hidden, 3)
        # the mean feature of the training videos: centres views when there is no video to centre on
        self.register_buffer("global_mean", torch.zeros(cfg.feature_dim))

    def embed(self, features: Tensor, mean: Tensor) -> Tensor:
        """(..., feature_dim) frozen features, centred on ``mean`` (their video's mean feature)."""
        return self.embed_net(features - mean)

    def pair(self, ea: Tensor, eb: Tensor) -> PairOutput:
        """Pairs of embeddings (broadcasting): view a (where the robot is) to view b (a target)."""
        ea, eb = torch.broadcast_tensors(ea, eb)
        h = self.pair_net(torch.cat([ea, eb, ea * eb, (ea - eb).abs()], -1))
        return PairOutput(self.steps_head(h), self.same_head(h).squeeze(-1), self.action_head(h))

    def same_logits(self, ea: Tensor, eb: Tensor) -> Tensor:
        """`pair(a_i, b_j).same_logit` for every i, j: (len(ea), len(eb)). The first layer's
        terms in a alone and in b alone are computed once per embedding, not once per pair:
        40 % fewer multiplications than `pair` on the broadcast grid."""
        first, d = self.pair_net[0], self.cfg.embed_dim
        w_a, w_b, w_ab, w_diff = first.weight.split(d, dim=1)
        h = ((ea @ w_a.T + first.bias)[:, None] + (eb @ w_b.T)[None]
             + (ea[:, None] * eb[None]) @ w_ab.T + (ea[:, None] - eb[None]).abs() @ w_diff.T)
        return self.same_head(self.pair_net[1:](h)).squeeze(-1)

    def forward(self, fa: Tensor, fb: Tensor, mean: Tensor) -> PairOutput:
        return self.pair(self.embed(fa, mean), self.embed(fb, mean))


# --------------------------------------------------------------------------- files


def save_place_model(model: PlaceModel, path: str | os.PathLike, extra: dict | None = None) -> None:
    """Weights as safetensors with the config (and ``extra``, e.g. training facts) as JSON metadata; atomic."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "config": json.dumps(asdict(model.cfg)), "extra": json.dumps(extra or {})}
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()}, str(tmp), metadata=meta)
    os.replace(tmp, path)


def load_place_model(path: str | os.PathLike) -> PlaceModel:
    """A place model from its safetensors file, in eval mode; one-line errors for anything else."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"place model not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file, said in one line
        raise ValueError(f"cannot read place model {path}: {type(exc).__name__}: {exc}") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a nolo place model (format {meta.get('format')!r}, expected {FORMAT!r})")
    try:
        cfg = PlaceModelConfig(**json.loads(meta["config"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"place model {path}: bad config metadata ({exc})") from None
    model = PlaceModel(cfg)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"place model {path}: weights do not fit its config ({str(exc).splitlines()[0]})") from None
    return model.eval()


def place_model_info(path: str | os.PathLike) -> dict:
    """The 'extra' metadata saved with a place model (training facts)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return json.loads((f.metadata() or {}).get("extra", "{}"))
