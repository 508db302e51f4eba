"""Train the place model (nolo.model.place_model) on context videos and their pseudo labels.

    from nolo.training.place import PlaceTrainConfig, train_place_model
    train_place_model(["data/apartments", "data/buildings"], "runs/place.safetensors", PlaceTrainConfig(seed=0))

or `nolo train-place -d data/apartments -d data/buildings -o runs/place.safetensors`.

A sample is a pair of frames (a, b) of one training video, with targets from the video's
pseudo-odometry (nolo.navigation.odometry.dead_reckon of its labels): the steps from a's pose
to b's (cut at max_steps: "far"), the first action of that way, and whether they are the
same place. Pairs are drawn three ways, so that near, revisited and far
pairs are all common:

    near       b within `window` frames of a along the walk
    revisit    b within `max_gap` frames whose odometry puts it within `revisit_radius` steps
               of a: the loop closures a graph of the walk needs, found from the moves alone
    any        b anywhere within `max_gap` frames (mostly far)

plus `foreign` pairs with b from another scene (always far, never the same place). Losses,
summed with weight 1 (logged under these names):

    loss/steps   cross-entropy of the step-distance classes
    loss/same    binary cross-entropy of same_place
    loss/action  cross-entropy of the first action, on pairs 1 .. max_steps - 1 steps apart

The pixel descriptor (`PixelDescriptor`; `pixel_steps` > 0, off by default) is trained after
the pair head, for `pixel_steps` updates, contrastively on the same odometry (InfoNCE, both ways):
a batch holds `pixel_frames` anchor frames of each of `pixel_videos` videos, each with a
positive (a frame of its video whose pose lies within `pixel_positive` steps and one turn);
every other frame of the batch is a negative, so most negatives show the same house, except
frames within twice that distance and two turns of the anchor, which count neither way:

    loss/pixel_nce   -log softmax_j(z_a . z_p_j / tau)[own positive], averaged over both directions

Features come from the dataset's feature cache (the one `nolo train` uses), so a dataset's
videos are encoded once for every run. Training on the cached features takes minutes on 2 cores.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from nolo.actions import Action
from nolo.model.place_model import FREE_BINS, PlaceModel, PlaceModelConfig, save_place_model
from nolo.navigation.odometry import ARRIVED, dead_reckon, plan_steps, same_place


@dataclass
class PlaceTrainConfig:
    """How the place model is trained."""

    model: PlaceModelConfig = field(default_factory=PlaceModelConfig)
    """Sizes and the frozen encoder."""
    labels: str = "dis"
    """Which label set of each scene gives the odometry (a labels/<name>.json)."""
    split: str = "train"
    """Scenes of this split of every dataset are used."""
    steps: int = 3000
    """Optimiser updates."""
    batch_size: int = 256
    """Pairs per update."""
    lr: float = 1e-3
    """AdamW learning rate (cosine decay to 10 % over the run)."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    window: int = 12
    """'near' pairs are at most this many frames apart along the walk."""
    revisit_radius: float = 3.0
    """'revisit' pairs are at most this many steps apart by odometry."""
    max_gap: int = 200
    """'revisit' and 'any' pairs are at most this many frames apart: a wrong label turns every
    later pose, so the odometry of frames far apart in time is less sure."""
    mix: tuple[float, float, float, float] = (0.4, 0.25, 0.25, 0.1)
    """Shares of near, revisit, any and foreign pairs."""
    pixel_steps: int = 0
    """Updates of the pixel descriptor after the pair head's `steps` (0: none). At 800 (about
    10 min on 2 cores) it places single views better than the frozen features, and NOLO-H's
    closed-loop SR with it is level (docs/results.md), so it is off by default."""
    pixel_videos: int = 8
    """Videos per pixel-descriptor batch ..."""
    pixel_frames: int = 32
    """... and anchor frames (each with its positive) per video."""
    pixel_lr: float = 1e-3
    """AdamW learning rate of the pixel descriptor (cosine decay to 5 %)."""
    pixel_temperature: float = 0.07
    """InfoNCE temperature tau."""
    pixel_positive: float = 2.0
    """A positive is within this many steps (and one turn) of its anchor by odometry."""
    free_steps: int = 1500
    """Updates of the free-space head after the pair head (0: no head). Each frame of a
    training video whose next move is MoveForward is labelled with the steps the walk went on
    before a forward move was refused (`free_steps_ahead`); frames whose run ends otherwise
    are left out."""
    free_lr: float = 1e-3
    """AdamW learning rate of the free-space head (cosine decay to 10 %)."""
    seed: int = 0
    """Seeds the model's initialisation and the pair draws."""
    threads: int | None = None
    """Torch threads (None: torch's default)."""

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = PlaceModelConfig(**self.model)
        if self.steps < 1 or self.batch_size < 8:
            raise ValueError(f"steps must be >= 1 and batch_size >= 8, got {self.steps} and {self.batch_size}")
        if self.free_steps < 0:
            raise ValueError(f"free_steps must be >= 0, got {self.free_steps}")
        if self.pixel_steps < 0 or self.pixel_videos < 1 or self.pixel_frames < 2 or self.pixel_temperature <= 0:
            raise ValueError(f"need pixel_steps >= 0, pixel_videos >= 1, pixel_frames >= 2 and pixel_temperature > 0, "
                             f"got {self.pixel_steps}, {self.pixel_videos}, {self.pixel_frames}, {self.pixel_temperature}")
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if len(self.mix) != 4 or min(self.mix) < 0 or not math.isclose(sum(self.mix), 1.0, abs_tol=1e-6):
            raise ValueError(f"mix must be 4 non-negative shares summing to 1, got {self.mix}")
        self.mix = tuple(float(m) for m in self.mix)


@dataclass
class VideoOdometry:
    """One training video: frozen features, their mean, pseudo-odometry poses, revisit lists."""

    scene_id: str
    features: Tensor  # (N, D)
    mean: Tensor  # (D,)
    poses: np.ndarray  # (N, 3)
    revisits: list[np.ndarray]  # per frame: frames within revisit_radius steps
    house: str  # family and topology: videos of one house (other layouts) are never 'foreign'
    small: Tensor | None = None  # (N, 3, S, S) uint8 frames for the pixel descriptor
    free: np.ndarray | None = None  # (N,) `free_steps_ahead` of every frame (-1: unknown)


def free_steps_ahead(actions: np.ndarray, static: np.ndarray) -> np.ndarray:
    """Per frame of a video (N - 1 labelled pairs): how many forward moves the walk made from it
    before one was refused (a MoveForward pair flagged static), where its next move is
    MoveForward and that run ends in a refused move; -1 elsewhere (the next move is a turn, or
    the run ends in a turn or at the end of the video: how far it was free is not known)."""
    actions = np.asarray(actions, dtype=np.int64)
    static = np.asarray(static, dtype=bool)
    out = np.full(len(actions) + 1, -1, dtype=np.int64)
    ahead = -1  # free steps from the next frame on, -1 unknown
    for t in range(len(actions) - 1, -1, -1):
        if actions[t] != Action.MOVE_FORWARD:
            ahead = -1
        elif static[t]:
            ahead = 0
        elif ahead >= 0:
            ahead += 1
        out[t] = ahead
    return out


def scene_features(scene, cfg: PlaceModelConfig, cache_root: str | os.PathLike, encoder=None, log=print) -> Tensor:
    """(N, D) frozen features of every frame of a scene, through the dataset's feature cache."""
    from nolo.model.encoders import FeatureCache

    return FeatureCache(cache_root).get(scene, cfg.encoder, cfg.image_size, cfg.encoder_weights, encoder=encoder, log=log)


def load_videos(datasets: list[str | os.PathLike], cfg: PlaceTrainConfig, log=print) -> list[VideoOdometry]:
    from scipy.spatial import cKDTree

    from nolo.data.dataset import Dataset
    from nolo.model.encoders import build_goal_encoder

    videos: list[VideoOdometry] = []
    encoder = None
    for root in datasets:
        ds = Dataset(root)
        scenes = ds.scenes(split=cfg.split)
        missing = [s.scene_id for s in scenes if cfg.labels != "ground_truth" and not s.has_labels(cfg.labels)]
        if missing:
            raise ValueError(f"{len(missing)} {cfg.split} scenes of {root} have no {cfg.labels!r} labels "
                             f"(e.g. {missing[0]}); run `nolo label {root}` first")
        cache = Path(root) / ".nolo_cache" / "features"
        for scene in scenes:
            from nolo.model.encoders import FeatureCache

            if FeatureCache(cache).cached(scene, cfg.model.encoder, cfg.model.image_size, cfg.model.encoder_weights) is None and encoder is None:
                encoder = build_goal_encoder(cfg.model.encoder, cfg.model.encoder_weights)
            feats = scene_features(scene, cfg.model, cache, encoder=encoder, log=log)
            labels = scene.labels(cfg.labels)
            poses = dead_reckon(labels.actions, labels.static, cfg.model.turn_degrees)
            tree = cKDTree(poses[:, :2])
            revisits = [np.asarray([j for j in r if abs(j - i) <= cfg.max_gap], dtype=np.int64)
                        for i, r in enumerate(tree.query_ball_point(poses[:, :2], cfg.revisit_radius))]
            house = f"{scene.family}-{scene.meta.get('topology', scene.scene_id)}"
            small = None
            if cfg.model.pixel_size and cfg.pixel_steps:
                from nolo.model.place_model import pixel_frames

                small = pixel_frames(scene.frames(), cfg.model.pixel_size)
            free = free_steps_ahead(labels.actions, labels.static)
            videos.append(VideoOdometry(scene.scene_id, feats, feats.mean(0), poses, revisits, house, small, free))
    if not videos:
        raise ValueError(f"no {cfg.split} videos to train a place model in {', '.join(map(str, datasets))}")
    return videos


class PairSampler:
    """Draws batches of (a, b) frame pairs with their odometry targets; its only state is a
    numpy Generator. Every video's frames are indexed in one table, so a batch is drawn with
    array operations."""

    def __init__(self, videos: list[VideoOdometry], cfg: PlaceTrainConfig, seed: int):
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        lengths = np.array([len(v.poses) for v in videos])
        self.offset = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.length = lengths
        self.features = torch.cat([v.features for v in videos])
        self.means = torch.stack([v.mean for v in videos])
        houses = sorted({v.house for v in videos})
        self.house = np.array([houses.index(v.house) for v in videos])
        self.poses = np.concatenate([v.poses for v in videos])
        counts = np.array([len(r) for v in videos for r in v.revisits])
        self.rev_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.rev_count = counts
        self.rev_index = np.concatenate([r for v in videos for r in v.revisits])  # frame indices within their video

    def _uniform(self, n: np.ndarray) -> np.ndarray:
        return np.minimum((self.rng.random(len(n)) * n).astype(np.int64), n - 1)

    def sample(self, batch_size: int) -> dict[str, Tensor]:
        cfg, rng = self.cfg, self.rng
        m = cfg.model
        kind = rng.choice(4, size=batch_size, p=cfg.mix)
        v = rng.integers(len(self.length), size=batch_size)
        n = self.length[v]
        i = self._uniform(n)
        a = self.offset[v] + i
        near = np.clip(i + rng.integers(-cfg.window, cfg.window + 1, size=batch_size), 0, n - 1)
        revisit = self.rev_index[self.rev_start[a] + self._uniform(self.rev_count[a])]
        lo = np.maximum(i - cfg.max_gap, 0)
        anywhere = lo + self._uniform(np.minimum(i + cfg.max_gap, n - 1) - lo + 1)
        w = rng.integers(len(self.length), size=batch_size)  # a video of another house
        for _ in range(100 if len(set(self.house.tolist())) > 1 else 0):  # one house only: no foreign pairs
            again = self.house[w] == self.house[v]
            if not again.any():
                break
            w[again] = rng.integers(len(self.length), size=int(again.sum()))
        kind = np.where(self.house[w] == self.house[v], 2, kind)  # (never left: 'any' instead)
        foreign_frame = self._uniform(self.length[w])
        b = np.select([kind == 0, kind == 1, kind == 2], [self.offset[v] + near, self.offset[v] + revisit,
                                                           self.offset[v] + anywhere], self.offset[w] + foreign_frame)
        foreign = kind == 3
        pa, pb = self.poses[a], self.poses[b]
        steps, first = plan_steps(pa, pb, m.turn_degrees)
        same = same_place(pa, pb, m.turn_degrees) & ~foreign
        steps = np.where(foreign, m.max_steps, np.minimum(steps, m.max_steps))
        return {
            "fa": self.features[torch.from_numpy(a)], "fb": self.features[torch.from_numpy(b)],
            "mean": self.means[torch.from_numpy(v)],
            "steps": torch.from_numpy(steps),
            "same": torch.from_numpy(same.astype(np.float32)),
            "action": torch.from_numpy(np.where((first == ARRIVED) | (steps >= m.max_steps), -100, first)),
        }


def place_losses(model: PlaceModel, batch: dict[str, Tensor]) -> dict[str, Tensor]:
    out = model(batch["fa"], batch["fb"], batch["mean"])
    losses = {
        "loss/steps": F.cross_entropy(out.steps_logits, batch["steps"]),
        "loss/same": F.binary_cross_entropy_with_logits(out.same_logit, batch["same"]),
        "loss/action": F.cross_entropy(out.action_logits, batch["action"], ignore_index=-100)
        if (batch["action"] >= 0).any() else out.action_logits.sum() * 0.0,
    }
    with torch.no_grad():
        losses["metric/steps_within1"] = ((out.steps_logits.argmax(-1) - batch["steps"]).abs() <= 1).float().mean()
        valid = batch["action"] >= 0
        losses["metric/action_acc"] = ((out.action_logits.argmax(-1) == batch["action"])[valid].float().mean()
                                       if valid.any() else torch.tensor(float("nan")))
    return losses


def near_poses(poses: np.ndarray, radius: float, turns: int, turn_degrees: float, max_gap: int) -> np.ndarray:
    """(N, N) bool: odometry poses within ``radius`` steps and ``turns`` turns of each other, at most ``max_gap`` frames apart."""
    from nolo.navigation.odometry import wrap

    d = np.hypot(poses[:, None, 0] - poses[None, :, 0], poses[:, None, 1] - poses[None, :, 1])
    dh = np.abs(wrap(poses[:, None, 2] - poses[None, :, 2]))
    gap = np.abs(np.arange(len(poses))[:, None] - np.arange(len(poses))[None])
    return (d <= radius) & (dh <= turns * math.radians(turn_degrees) + 1e-6) & (gap <= max_gap)


class FrameSampler:
    """Batches of (anchor, positive) frames for the pixel descriptor's InfoNCE, with the mask of
    pairs too near to be negatives; its only state is a numpy Generator."""

    def __init__(self, videos: list[VideoOdometry], cfg: PlaceTrainConfig, seed: int):
        self.cfg, self.rng = cfg, np.random.default_rng(seed)
        self.videos = [v for v in videos if v.small is not None]
        deg = cfg.model.turn_degrees
        self.positive, self.ignored, self.anchors = [], [], []
        for v in self.videos:
            pos = near_poses(v.poses, cfg.pixel_positive, 1, deg, cfg.max_gap)
            np.fill_diagonal(pos, False)
            self.positive.append(pos)
            self.ignored.append(near_poses(v.poses, 2 * cfg.pixel_positive, 2, deg, cfg.max_gap))
            self.anchors.append(np.flatnonzero(pos.any(1)))
        keep = [k for k, a in enumerate(self.anchors) if len(a)]
        if not keep:
            raise ValueError("no training video has two frames within pixel_positive steps of each other")
        self.videos, self.positive, self.ignored, self.anchors = ([x[k] for k in keep] for x in
                                                                  (self.videos, self.positive, self.ignored, self.anchors))
        self.means = [v.small.float().mean(0) for v in self.videos]

    def sample(self) -> dict[str, Tensor]:
        cfg, rng = self.cfg, self.rng
        vids = rng.choice(len(self.videos), size=min(cfg.pixel_videos, len(self.videos)), replace=False)
        anchor, positive, mean, rows = [], [], [], []
        for v in vids:
            a = rng.choice(self.anchors[v], size=min(cfg.pixel_frames, len(self.anchors[v])), replace=False)
            p = np.array([rng.choice(np.flatnonzero(self.positive[v][i])) for i in a])
            anchor.append(self.videos[v].small[a])
            positive.append(self.videos[v].small[p])
            mean.append(self.means[v][None].expand(len(a), -1, -1, -1))
            rows.append((v, a, p))
        n = sum(len(a) for _, a, _ in rows)
        skip = np.zeros((n, n), dtype=bool)  # near the anchor but not its positive: not a negative
        start = 0
        for v, a, p in rows:
            skip[start: start + len(a), start: start + len(a)] = self.ignored[v][np.ix_(a, p)]
            start += len(a)
        np.fill_diagonal(skip, False)
        return {"anchor": torch.cat(anchor), "positive": torch.cat(positive), "mean": torch.cat(mean),
                "skip": torch.from_numpy(skip)}


def pixel_losses(model: PlaceModel, batch: dict[str, Tensor], temperature: float) -> dict[str, Tensor]:
    """InfoNCE of the pixel descriptor: each anchor's own positive against every other frame of the batch."""
    za = model.pixels(batch["anchor"], batch["mean"])
    zp = model.pixels(batch["positive"], batch["mean"])
    logits = (za @ zp.T / temperature).masked_fill(batch["skip"], -1e4)
    target = torch.arange(len(za))
    loss = 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))
    with torch.no_grad():
        top1 = (logits.argmax(1) == target).float().mean()
    return {"loss/pixel_nce": loss, "metric/pixel_top1": top1}


def _train_part(module: torch.nn.Module, steps: int, lr: float, lr_floor: float, cfg: PlaceTrainConfig,
                next_losses, loss_key: str, desc: str, progress: bool) -> dict[str, float]:
    """`steps` AdamW updates of one part of the place model on ``next_losses()`` (a dict of
    tensors, ``loss_key`` the one minimised), learning rate cosine-decayed to ``lr_floor`` of
    ``lr``; returns the running means of every logged value. The rest of the model is left as it is."""
    from tqdm import tqdm

    opt = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_floor + (1 - lr_floor) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
    module.train()
    running: dict[str, float] = {}
    bar = tqdm(range(steps), desc=desc, disable=not progress, mininterval=2.0)
    for step in bar:
        losses = next_losses()
        opt.zero_grad(set_to_none=True)
        losses[loss_key].backward()
        opt.step()
        sched.step()
        for k, v in losses.items():
            v = float(v.detach())
            running[k] = 0.98 * running.get(k, v) + 0.02 * v
        if step % 20 == 0:
            bar.set_postfix({k.split("/")[-1]: f"{v:.3f}" for k, v in running.items()})
    module.eval()
    return running


def train_pixel_descriptor(model: PlaceModel, videos: list[VideoOdometry], cfg: PlaceTrainConfig, progress: bool) -> dict[str, float]:
    """`pixel_steps` InfoNCE updates of ``model.pixels``; the pair head is left as it is."""
    sampler = FrameSampler(videos, cfg, cfg.seed + 1)
    return _train_part(model.pixels, cfg.pixel_steps, cfg.pixel_lr, 0.05, cfg,
                       lambda: pixel_losses(model, sampler.sample(), cfg.pixel_temperature),
                       "loss/pixel_nce", "train-place pixels", progress)


def free_space_losses(model: PlaceModel, features: Tensor, mean: Tensor, target: Tensor, weight: Tensor) -> dict[str, Tensor]:
    """Cross-entropy of the free-space head over `FREE_BINS`, each class weighted by the inverse
    of its share of the training frames (most labelled frames are right at a wall)."""
    logits = model.free_logits(features, mean)
    loss = F.cross_entropy(logits, target, weight=weight)
    with torch.no_grad():
        acc = (logits.argmax(-1) == target).float().mean()
    return {"loss/free_space": loss, "metric/free_space_acc": acc}


def train_free_space(model: PlaceModel, videos: list[VideoOdometry], cfg: PlaceTrainConfig, progress: bool) -> dict[str, float]:
    """`free_steps` updates of ``model.free_net`` on every labelled frame of the videos; the
    rest of the model is left as it is."""
    feats, video, target = [], [], []
    for i, v in enumerate(videos):
        keep = np.flatnonzero(v.free >= 0)
        feats.append(v.features[torch.from_numpy(keep)])
        video.append(np.full(len(keep), i))
        target.append(np.searchsorted(FREE_BINS, v.free[keep], side="right") - 1)
    feats, means = torch.cat(feats), torch.stack([v.mean for v in videos])
    video, target = torch.from_numpy(np.concatenate(video)), torch.from_numpy(np.concatenate(target))
    if len(target) == 0:
        raise ValueError("no frame of the training videos has a known free space ahead (no refused forward move)")
    counts = torch.bincount(target, minlength=len(FREE_BINS)).float()
    weight = torch.where(counts > 0, counts.sum() / (len(FREE_BINS) * counts.clamp(min=1)), torch.zeros(()))
    gen = torch.Generator().manual_seed(cfg.seed + 2)

    def next_losses():
        idx = torch.randint(len(target), (cfg.batch_size,), generator=gen)
        return free_space_losses(model, feats[idx], means[video[idx]], target[idx], weight)

    return _train_part(model.free_net, cfg.free_steps, cfg.free_lr, 0.1, cfg, next_losses,
                       "loss/free_space", "train-place free space", progress)


def train_place_model(datasets: list[str | os.PathLike], out: str | os.PathLike, cfg: PlaceTrainConfig | None = None,
                      log=print, progress: bool = True) -> dict:
    """Train on the `cfg.split` scenes of every dataset; write the model to ``out`` (safetensors,
    atomically) and return the last logged losses."""
    cfg = cfg or PlaceTrainConfig()
    out = Path(out)
    if out.exists() and not out.is_file():
        raise ValueError(f"--out must be a file path, {out} is a folder")
    if out.suffix != ".safetensors":
        raise ValueError(f"a place model is written as .safetensors, got {out.name}")
    for root in datasets:
        if not Path(root).is_dir():
            raise ValueError(f"dataset folder not found: {root}")
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    videos = load_videos(datasets, cfg, log=log)
    log(f"place model: {len(videos)} videos, {sum(len(v.poses) for v in videos)} frames ({time.time() - t0:.0f} s to load)")
    model_cfg = cfg.model if cfg.pixel_steps else replace(cfg.model, pixel_size=0)  # untrained parts are not written
    free = cfg.free_steps > 0 and any((v.free >= 0).any() for v in videos)
    if cfg.free_steps and not free:
        log("place model: no forward move of the videos was refused, so no free-space head is trained")
    model = PlaceModel(model_cfg if free else replace(model_cfg, free_space=False))
    with torch.no_grad():
        model.global_mean.copy_(torch.stack([v.mean for v in videos]).mean(0))
    head = [p for name, p in model.named_parameters() if not name.startswith(("pixels.", "free_net."))]
    opt = torch.optim.AdamW(head, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps)))
    sampler = PairSampler(videos, cfg, cfg.seed)
    model.train()
    from tqdm import tqdm

    bar = tqdm(range(cfg.steps), desc="train-place", disable=not progress, mininterval=2.0)
    running: dict[str, float] = {}
    for step in bar:
        losses = place_losses(model, sampler.sample(cfg.batch_size))
        total = sum(v for k, v in losses.items() if k.startswith("loss/"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sched.step()
        for k, v in losses.items():
            v = float(v.detach())
            if math.isfinite(v):
                running[k] = 0.98 * running.get(k, v) + 0.02 * v
        if step % 50 == 0:
            bar.set_postfix(steps=f"{running['loss/steps']:.3f}", within1=f"{running['metric/steps_within1']:.3f}",
                            act=f"{running['metric/action_acc']:.3f}")
    model.eval()
    if model.pixels is not None and cfg.pixel_steps:
        running.update(train_pixel_descriptor(model, videos, cfg, progress))
    if model.free_net is not None:
        running.update(train_free_space(model, videos, cfg, progress))
    summary = {k: round(v, 4) for k, v in running.items()}
    extra = {"train": asdict(cfg), "datasets": [str(d) for d in datasets], "videos": len(videos),
             "seconds": round(time.time() - t0, 1), "final": summary}
    save_place_model(model, out, extra=extra)
    log(f"place model written to {out} in {time.time() - t0:.0f} s: {summary}")
    return summary
