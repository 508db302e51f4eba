"""Training configuration: presets, key=value overrides, JSON round trip, resume compatibility."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any

from nolo.experimental.config import LEGACY_KEYS, ExperimentConfig, split_legacy
from nolo.model.vn_bert import VNBertConfig

PRESETS = ("paper", "cpu")
SECTIONS = ("model", "train", "experiment")


@dataclass
class TrainConfig:
    """Optimisation, data and ablation settings of a training run."""

    steps: int = 100_000
    """Optimizer updates in the run (a resumed run continues up to this number)."""
    batch_size: int = 26
    """Samples per update, summed over all processes' shares (paper table: 26)."""
    scenes_per_batch: int = 1
    """Context videos per update; the batch's samples are split evenly among them and each
    context is encoded once (authors: one scene at a time)."""
    horizon: int = 30
    """Steps per sample: observations are the ``horizon`` frames before the goal frame (the
    authors: 30; the ``cpu`` preset: 5, near goals that tell the next action). How SR depends
    on it: docs/evaluation.md."""
    horizon_min: int | None = None
    """Shortest sample: each sample's length is drawn uniformly from [horizon_min, horizon]
    (front-padded to ``horizon`` and masked). None: every sample is ``horizon`` steps, as the
    authors train. With one fixed length the goal step is always the same step after h_0, so
    the termination head can learn to count steps instead of recognising the goal (measured:
    docs/evaluation.md)."""
    labels: str = "dis"
    """Label source read through SceneRecord.labels: a pseudo-label name ("dis", "matching", ...)
    or "ground_truth" for the oracle-action upper bound."""
    drop_blocked: bool = True
    """Remove the steps whose two frames are the same picture (blocked MoveForwards, flagged from
    the pixels by the labeler) from every video before sampling, as the authors' RoboTHOR data
    does. Kept, they teach "facing a wall: MoveForward" and the policy pushes into walls."""
    family: str | None = None
    """Train on scenes of this family only (None: all families)."""
    split: str = "train"
    """Dataset split to train on."""

    lr: float = 1e-4
    """AdamW learning rate."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    weight_decay: float = 0.1
    """AdamW weight decay, applied to weight matrices / kernels only (not biases, norms, embeddings)."""
    grad_clip: float = 1.0
    """Max global gradient norm (0 disables clipping)."""
    warmup_steps: int = 100
    """Linear learning-rate warm-up at the start of a run."""
    gamma: float = 0.99
    """Discount of the BCQ target (eq. 3)."""
    bcq_beta: float = 0.5
    """Threshold of the allowed set A^beta (eq. 4)."""
    tau: float = 0.005
    """Polyak rate of the target Q head, applied after every update."""

    action_weight: float = 1.0
    """Weight of the action cross-entropy (eq. 2)."""
    termination_weight: float = 1.0
    """Weight of the termination cross-entropy (eq. 2)."""
    q_weight: float = 1.0
    """Weight of the BCQ TD loss (eq. 3)."""
    logit_reg_weight: float = 0.01
    """Weight of mean(logits^2) (discrete BCQ)."""
    temporal_weight: float = 1.0
    """Weight of the temporal coherence loss (eq. 5)."""
    temporal_pairs: int = 64
    """Frame pairs per context for the temporal loss."""
    confidence_weighting: bool = False
    """Weight each step's action loss by the label confidence."""

    temporal: bool = True
    """False gives the NOLO-T ablation (no temporal coherence loss)."""
    bc_only: bool = False
    """True trains imitation only (no Q-learning): the BC ablation."""

    context_aug: bool = True
    """Augment the context: new frame subsample per update, token dropout, and in finetune mode
    RandomResizedCrop(scale 0.9-1, ratio 0.8-1.2) + ColorJitter(0.1) as the authors do."""
    token_drop: float = 0.1
    """Fraction of context tokens masked out per update when ``context_aug`` is on."""

    seed: int = 0
    """Seed of the model initialisation, the data order and every random augmentation."""
    device: str = "auto"
    """"auto" (cuda if available), "cpu" or "cuda[:i]"."""
    amp: bool = True
    """Mixed-precision autocast on GPU (bfloat16 where supported, else float16 with a scaler)."""
    num_threads: int = 0
    """torch CPU threads (0: leave torch's default)."""
    log_every: int = 10
    """Log losses to TensorBoard and metrics.jsonl every this many updates."""
    checkpoint_every: int = 200
    """Write a resumable checkpoint every this many updates (and at the end)."""
    cache_dir: str | None = None
    """Where frozen-encoder features are cached (None: <dataset_root>/.nolo_cache/features)."""
    progress: bool = True
    """Show a tqdm progress bar."""
    eval_split: str | None = None
    """Also measure the losses and action accuracy on this split's scenes (e.g. a held-out split),
    on fixed samples without augmentation, logged as eval/*. None: no evaluation."""
    eval_every: int = 100
    """Evaluate every this many updates (and at the end)."""
    eval_batches: int = 4
    """Batches of ``batch_size`` samples per evaluation."""

    @classmethod
    def paper(cls, **overrides: Any) -> TrainConfig:
        return cls(**overrides)

    @classmethod
    def cpu(cls, **overrides: Any) -> TrainConfig:
        # One thread: on a shared 2-core machine two OpenMP threads per process were measured up
        # to 25x slower than one (spin-waiting on a busy core); use 2 on an idle machine.
        # horizon 5: near goals, which tell the next action (see ``horizon``)
        base = dict(steps=1500, batch_size=8, scenes_per_batch=2, horizon=5, num_threads=1, checkpoint_every=250)
        base.update(overrides)
        return cls(**base)

    def validate(self) -> None:
        for name in ("steps", "batch_size", "scenes_per_batch", "horizon", "log_every", "checkpoint_every",
                     "eval_every", "eval_batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if self.horizon_min is not None and not 1 <= self.horizon_min <= self.horizon:
            raise ValueError(f"train.horizon_min must be in [1, train.horizon={self.horizon}], got {self.horizon_min}")
        if self.batch_size % self.scenes_per_batch:
            raise ValueError(f"train.batch_size ({self.batch_size}) must be a multiple of train.scenes_per_batch ({self.scenes_per_batch})")
        if not 0 <= self.token_drop < 1:
            raise ValueError(f"train.token_drop must be in [0, 1), got {self.token_drop}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"train.tau must be in (0, 1], got {self.tau}")
        self.betas = tuple(float(b) for b in self.betas)


@dataclass
class Config:
    """A whole run: the model, the training settings and the experiments (all off: the paper)."""

    model: VNBertConfig = field(default_factory=VNBertConfig.paper)
    train: TrainConfig = field(default_factory=TrainConfig)
    preset: str = "paper"
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def to_dict(self) -> dict[str, Any]:
        t = dataclasses.asdict(self.train)
        t["betas"] = list(self.train.betas)
        return {"preset": self.preset, "model": self.model.to_dict(), "train": t,
                "experiment": dataclasses.asdict(self.experiment)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        d = upgrade_dict(d)
        try:
            model = _from_fields(VNBertConfig, d["model"], "model")
            train = _from_fields(TrainConfig, d["train"], "train")
        except KeyError as exc:
            raise ValueError(f"config is missing section {exc}") from None
        experiment = _from_fields(ExperimentConfig, d["experiment"], "experiment")
        cfg = cls(model=model, train=train, preset=d.get("preset", "custom"), experiment=experiment)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        self.model.validate()
        self.train.validate()
        self.experiment.validate(self.model)


def upgrade_dict(d: dict[str, Any]) -> dict[str, Any]:
    """A config dict with the experiment settings of older run folders (``model.context_cue``,
    ``train.negative_goals``, ...) moved to its ``experiment`` section, every one present."""
    d = dict(d)
    experiment = dataclasses.asdict(ExperimentConfig())
    for section in ("model", "train"):
        if isinstance(d.get(section), dict):
            d[section], moved = split_legacy(section, d[section])
            experiment.update(moved)
    experiment.update(d.get("experiment") or {})
    d["experiment"] = experiment
    return d


def _from_fields(cls, values: dict[str, Any], section: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"unknown {section} settings: {', '.join(sorted(unknown))}")
    values = dict(values)
    for k, v in values.items():
        if isinstance(v, list):
            values[k] = tuple(v)
    return cls(**values)


def make_config(preset: str = "cpu", overrides: str | list[str] | tuple[str, ...] | None = None) -> Config:
    """A preset ("paper" or "cpu") with key=value overrides, e.g. "model.hidden=128 train.steps=500"."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    cfg = Config(model=getattr(VNBertConfig, preset)(), train=getattr(TrainConfig, preset)(), preset=preset)
    return apply_overrides(cfg, overrides)


def apply_overrides(cfg: Config, overrides: str | list[str] | tuple[str, ...] | None) -> Config:
    """Apply "section.key=value" strings (space separated, or a list) to ``cfg``; returns it."""
    if overrides is None:
        return cfg
    items = overrides.split() if isinstance(overrides, str) else [s for o in overrides for s in o.split()]
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not of the form section.key=value")
        if key in LEGACY_KEYS:  # the old name of an experiment setting
            key = f"experiment.{LEGACY_KEYS[key]}"
        section, _, name = key.partition(".")
        if section not in SECTIONS or not name:
            raise ValueError(f"override {item!r}: the key must start with 'model.', 'train.' or 'experiment.'")
        target = getattr(cfg, section)
        hints = typing.get_type_hints(type(target))
        if name not in hints or name not in {f.name for f in dataclasses.fields(target)}:
            valid = ", ".join(f.name for f in dataclasses.fields(target))
            raise ValueError(f"unknown setting {key!r}; {section} settings are: {valid}")
        setattr(target, name, _parse_value(raw, hints[name], key))
    if any(i.startswith("model.") for i in items):
        cfg.model.resolve()
    cfg.validate()
    return cfg


def _parse_value(raw: str, tp, key: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if raw.lower() in ("none", "null", ""):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _parse_value(raw, inner[0], key)
    if origin is tuple:
        parts = [p for p in raw.strip("()[]").split(",") if p.strip()]
        return tuple(_parse_value(p.strip(), args[0], key) for p in parts)
    try:
        if tp is bool:
            low = raw.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if tp is int:
            return int(raw)
        if tp is float:
            return float(raw)
    except ValueError:
        raise ValueError(f"setting {key}: cannot read {raw!r} as {tp.__name__}") from None
    return raw


# Settings that may change when a run is resumed: they do not change what is computed.
RESUMABLE_KEYS = frozenset(
    {"train.steps", "train.log_every", "train.checkpoint_every", "train.num_threads", "train.device",
     "train.cache_dir", "train.progress", "train.eval_split", "train.eval_every", "train.eval_batches"}
)


def config_differences(saved: dict[str, Any], given: dict[str, Any]) -> list[str]:
    """Keys whose values differ between two config dicts, ignoring RESUMABLE_KEYS."""
    saved, given = upgrade_dict(saved), upgrade_dict(given)
    diffs = []
    for section in SECTIONS:
        a, b = saved.get(section, {}), given.get(section, {})
        for k in sorted(set(a) | set(b)):
            key = f"{section}.{k}"
            if key not in RESUMABLE_KEYS and a.get(k) != b.get(k):
                diffs.append(f"{key}: saved {a.get(k)!r}, given {b.get(k)!r}")
    return diffs
