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

Beside the head over frozen features, a small CNN reads the frames' pixels themselves
(`PixelDescriptor`, `pixel_size` px, no pretrained weights) and gives each view a unit-length
place descriptor; views of the same place have a high dot product. It is trained
contrastively on the same pseudo-odometry (nolo.training.place) and places a random view at
the right context frame more often than the frozen features do (55.3 against 45.4 % of the
reachable unseen-room views), though NOLO-H reaches no more goals with it (docs/results.md);
`nolo train-place --pixel-steps 800` trains it.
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
    pixel_size: int = 64
    """Side, pixels, of the frames the pixel descriptor reads (a multiple of 16; 0: no pixel
    descriptor, as in place models written before it existed, or trained with `pixel_steps` 0)."""
    pixel_dim: int = 256
    """Size of the pixel descriptor."""
    free_space: bool = True
    """A head that tells how many steps a view has free ahead of it (`FREE_BINS`), learned
    from where the videos' own forward moves were refused (False: none, as in place models
    written before it existed, or trained with `free_steps` 0)."""

    def __post_init__(self) -> None:
        if self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2, got {self.max_steps}")
        if min(self.embed_dim, self.hidden, self.feature_dim, self.pixel_dim) < 1:
            raise ValueError("embed_dim, hidden, feature_dim and pixel_dim must be positive")
        if self.pixel_size < 0 or self.pixel_size % 16 or 0 < self.pixel_size < 32:
            raise ValueError(f"pixel_size must be 0 or a multiple of 16 of at least 32, got {self.pixel_size}")


FREE_BINS = (0, 1, 3, 6)
"""Lower edges, in forward steps, of the free-space head's classes: 0 (the next step is
refused), 1-2, 3-5, 6 or more."""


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


def pixel_frames(frames, size: int) -> Tensor:
    """(N, H, W, 3) uint8 RGB frames -> (N, 3, size, size) uint8, area-resized: what the pixel descriptor reads."""
    import cv2
    import numpy as np

    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[None]
    small = np.stack([cv2.resize(np.ascontiguousarray(f), (size, size), interpolation=cv2.INTER_AREA) for f in frames])
    return torch.from_numpy(small).permute(0, 3, 1, 2).contiguous()


class PixelDescriptor(nn.Module):
    """A unit-length place descriptor of a frame's pixels, centred on its video's mean frame:
    four stride-2 3x3 convolutions with batch norm (32, 64, 128, 128 channels; 64 px -> 4 x 4),
    flattened, one linear layer. Small enough to run on every view: about 1 ms on one core."""

    def __init__(self, cfg: PlaceModelConfig):
        super().__init__()

        def block(i: int, o: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(i, o, 3, 2, 1), nn.BatchNorm2d(o), nn.ReLU())

        self.body = nn.Sequential(block(3, 32), block(32, 64), block(64, 128), block(128, 128))
        side = cfg.pixel_size // 16
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(128 * side * side, cfg.pixel_dim))

    def forward(self, frames: Tensor, mean: Tensor) -> Tensor:
        """(N, 3, S, S) uint8 frames and their video's (3, S, S) mean frame -> (N, pixel_dim) unit vectors."""
        return nn.functional.normalize(self.head(self.body((frames.float() - mean) / 64.0)), dim=-1)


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
        self.pixels = PixelDescriptor(cfg) if cfg.pixel_size else None
        self.free_net = nn.Sequential(
            nn.LayerNorm(cfg.feature_dim),
            nn.Linear(cfg.feature_dim, cfg.hidden), nn.GELU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, len(FREE_BINS)),
        ) if cfg.free_space else None

    def free_logits(self, features: Tensor, mean: Tensor) -> Tensor:
        """(..., len(FREE_BINS)) logits of how many steps are free ahead of each view (its
        frozen features, centred on ``mean`` as in `embed`)."""
        if self.free_net is None:
            raise ValueError("this place model has no free-space head: train it with `nolo train-place --free-steps 1500`")
        return self.free_net(features - mean)

    @torch.no_grad()
    def describe(self, small: Tensor, mean: Tensor, batch: int = 256) -> Tensor:
        """Pixel descriptors (N, pixel_dim) of `pixel_frames` output, centred on ``mean``
        (their video's mean small frame, float), in batches; eval mode."""
        if self.pixels is None:
            raise ValueError("this place model has no pixel descriptor (pixel_size 0): train it with `nolo train-place --pixel-steps 800`")
        return torch.cat([self.pixels(small[k: k + batch], mean) for k in range(0, len(small), batch)])

    def embed(self, features: Tensor, mean: Tensor) -> Tensor:
        """(..., feature_dim) frozen features, centred on ``mean`` (their video's mean feature)."""
        return self.embed_net(features - mean)

    def pair(self, ea: Tensor, eb: Tensor) -> PairOutput:
        """Pairs of embeddings (broadcasting): view a (where the robot is) to view b (a target)."""
        ea, eb = torch.broadcast_tensors(ea, eb)
        h = self.pair_net(torch.cat([ea, eb, ea * eb, (ea - eb).abs()], -1))
        return PairOutput(self.steps_head(h), self.same_head(h).squeeze(-1), self.action_head(h))

    def pair_terms(self, eb: Tensor) -> Tensor:
        """The first pair layer's term in view b alone, (N, hidden), for `pair_rows`: computed
        once for a map's nodes instead of once per step."""
        d = self.cfg.embed_dim
        return eb @ self.pair_net[0].weight[:, d: 2 * d].T

    def pair_rows(self, ea: Tensor, eb: Tensor, b_terms: Tensor) -> PairOutput:
        """`pair(ea, eb)` of one view a (embed_dim,) and rows b (N, embed_dim) whose
        `pair_terms` are ``b_terms``: the first layer split by its four inputs, the term in a
        computed once and the one in b ahead of time; a third fewer multiplications than
        `pair` (a localisation step against 64 nodes: 0.69 against 0.86 ms on one core)."""
        first, d = self.pair_net[0], self.cfg.embed_dim
        w_a, _, w_ab, w_diff = first.weight.split(d, dim=1)
        h = torch.addmm(torch.addmm(b_terms + (ea @ w_a.T + first.bias), ea * eb, w_ab.T), (ea - eb).abs(), w_diff.T)
        h = self.pair_net[1:](h)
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
        fields = json.loads(meta["config"])
        fields.setdefault("pixel_size", 0)  # written before the pixel descriptor: none
        fields.setdefault("free_space", False)  # written before the free-space head: none
        cfg = PlaceModelConfig(**fields)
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
