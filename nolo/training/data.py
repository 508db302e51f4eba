"""Training samples built the way the authors build them (hindsight goals from the context video).

A sample from scene i with goal index idx (horizon <= idx < N):

    goal          = frame idx of the context video (hindsight: the video's own future)
    observations  = frames idx-horizon .. idx-1
    actions       = labels of those steps as semantic classes (nolo.actions.to_semantic,
                    run lengths counted over the whole video)
    reward = done = 1 at the last step only (its action reaches the goal frame)
    terminal      = 1 at the last step (the sample ends there; Q does not bootstrap past it)
    context       = the whole video (shortened to model.context_length tokens if selected)

Experiments that change the samples (negative goals, hidden observed frames) subclass or
wrap this module in nolo.experimental.training.

With train.drop_blocked (default) the video is first shortened to its moving frames: a pair the
labeler flags as static (a blocked MoveForward) drops its second frame and its label, so every
remaining label is an action that changed the view.

Visual inputs are cached encoder features in "frozen" mode and resized uint8 frames in
"finetune" mode; indexing is the same for both, so the sampler does not care which.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from nolo.actions import to_semantic
from nolo.data.dataset import Dataset, SceneRecord
from nolo.model.encoders import FeatureCache, build_goal_encoder, resize_frames
from nolo.model.vn_bert import NO_ACTION, ContextMemory, VNBert
from nolo.training.config import Config


@dataclass
class SceneData:
    scene_id: str
    num_frames: int  # frames after blocked steps were removed
    frames: np.ndarray  # (num_frames,) index of each kept frame in the video
    semantic: np.ndarray  # (N-1,) int64 semantic class of each step's label
    confidence: np.ndarray  # (N-1,) float32
    goal: Tensor  # (N, goal_dim) frozen goal-encoder features of every frame
    candidates: np.ndarray  # frame indices the context may use (after near-duplicate removal)


def moving_frames(static: np.ndarray) -> np.ndarray:
    """Indices of the frames kept when every static pair (t, t+1) drops frame t+1: the video as
    if blocked moves had never been tried. Frame 0 is always kept."""
    static = np.asarray(static, dtype=bool)
    return np.concatenate([[0], np.flatnonzero(~static) + 1]).astype(np.int64)


def scene_semantic_labels(scene: SceneRecord, source: str, drop_blocked: bool = True
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels ``source`` of a scene as semantic classes (M-1,), their confidences (M-1,) and the
    kept frame indices (M,): all frames, or only the moving ones with ``drop_blocked``."""
    labels = scene.labels(source)
    actions, confidence = labels.actions, labels.confidence.astype(np.float32)
    frames = np.arange(len(actions) + 1)
    if drop_blocked:
        if labels.static is None:
            raise ValueError(f"scene {scene.scene_id}: labels {source!r} have no no-motion flags (written by an "
                             f"older labeler); run `nolo label` again, or set train.drop_blocked=false")
        frames = moving_frames(labels.static)
        actions, confidence = actions[~labels.static], confidence[~labels.static]
    try:
        semantic = to_semantic(actions)
    except ValueError as exc:
        raise ValueError(f"scene {scene.scene_id}, labels {source!r}: {exc}") from None
    return semantic, confidence, frames


def dedup_indices(features: Tensor, threshold: float) -> np.ndarray:
    """Greedy near-duplicate removal: keep a frame when its cosine similarity to the last kept
    frame is at most ``threshold``. The last frame is always kept (it may be the final goal view)."""
    f = torch.nn.functional.normalize(features.float(), dim=-1)
    keep = [0]
    for t in range(1, len(f)):
        if float(f[t] @ f[keep[-1]]) <= threshold:
            keep.append(t)
    if keep[-1] != len(f) - 1:
        keep.append(len(f) - 1)
    return np.asarray(keep, dtype=np.int64)


def batch_memory(model: VNBert, batch: dict[str, Tensor], ctx_e: Tensor) -> ContextMemory:
    """The encoded context of every sample (B rows): each video encoded once and shared by its samples."""
    return model.encode_context(ctx_e, batch["ctx_actions"], batch["ctx_mask"]).select(batch["group"])


def select_context(candidates: np.ndarray, length: int, rng: np.random.Generator | None) -> np.ndarray:
    """At most ``length`` of ``candidates`` (sorted frame indices), one per equal-width bin: a random
    member of each bin when ``rng`` is given (augmentation), else the bin centre."""
    n = len(candidates)
    if n <= length:
        return candidates
    edges = np.linspace(0, n, length + 1)
    lo = np.ceil(edges[:-1]).astype(np.int64)
    hi = np.maximum(np.ceil(edges[1:]).astype(np.int64), lo + 1)
    pos = rng.integers(lo, hi) if rng is not None else (lo + hi - 1) // 2
    return candidates[pos]


class TrainingData:
    """Every training scene's labels and goal features, plus the visual inputs on demand."""

    def __init__(self, cfg: Config, dataset_root: str | os.PathLike, log=print):
        m, t = cfg.model, cfg.train
        self.cfg = cfg
        self.log = log
        self.dataset = Dataset(dataset_root)
        scenes = self.dataset.scenes(t.family, t.split)
        if not scenes:
            raise ValueError(f"no scenes with split={t.split!r} family={t.family!r} in {dataset_root}")
        cache_dir = t.cache_dir or str(Path(dataset_root) / ".nolo_cache" / "features")
        self.cache = FeatureCache(cache_dir)
        self._goal_encoder = None
        self._visual_encoder = None
        self._frames: OrderedDict[str, Tensor] = OrderedDict()
        self.records: dict[str, SceneRecord] = {}
        self.visual: dict[str, Tensor] = {}
        self.scenes: list[SceneData] = []
        self.frames_kept: dict[str, np.ndarray] = {}
        self._encode_missing(scenes)
        for scene in scenes:
            semantic, confidence, kept = scene_semantic_labels(scene, t.labels, t.drop_blocked)
            if len(kept) <= t.horizon:
                log(f"skipping scene {scene.scene_id}: {len(kept)} frames, horizon {t.horizon} needs more")
                continue
            self.frames_kept[scene.scene_id] = kept
            index = torch.from_numpy(kept)
            goal = self._features(scene, m.goal_encoder, m.goal_weights)[index]
            if m.visual_mode == "frozen":
                same = (m.visual_encoder, m.visual_weights) == (m.goal_encoder, m.goal_weights)
                self.visual[scene.scene_id] = goal if same else self._features(scene, m.visual_encoder, m.visual_weights)[index]
            if m.context_select == "dedup":
                candidates = dedup_indices(goal, m.dedup_threshold)
            else:
                candidates = np.arange(len(kept))
                if m.context_select == "all" and len(kept) > m.context_length:
                    raise ValueError(
                        f"scene {scene.scene_id} has {len(kept)} frames but model.context_length is "
                        f"{m.context_length}; raise it or set model.context_select=uniform"
                    )
            self.records[scene.scene_id] = scene
            self.scenes.append(SceneData(scene.scene_id, len(kept), kept, semantic, confidence, goal, candidates))
        if not self.scenes:
            raise ValueError(f"no scene in {dataset_root} is longer than train.horizon={t.horizon} frames")
        self._goal_encoder = None  # free it: features are cached

    def _features(self, scene: SceneRecord, name: str, weights: str | None, blocking: bool = True) -> Tensor | None:
        m = self.cfg.model
        encoder = None  # built (and kept for the next scenes) only when this scene must be encoded
        if not self.cache.path(scene.scene_id, name, m.image_size, weights).is_file():
            if self._goal_encoder is None or self._goal_encoder.name != name:
                self._goal_encoder = build_goal_encoder(name, weights)
            encoder = self._goal_encoder
        return self.cache.get(scene, name, m.image_size, weights, encoder=encoder, blocking=blocking,
                              frames=lambda: self._scene_frames(scene), log=self.log)

    def _encode_missing(self, scenes: list[SceneRecord]) -> None:
        """Encode every scene whose features are not cached and that no other process is
        encoding right now; the caller then waits for the rest (runs side by side share the work)."""
        m = self.cfg.model
        encoders = {(m.goal_encoder, m.goal_weights)}
        if m.visual_mode == "frozen":
            encoders.add((m.visual_encoder, m.visual_weights))
        for scene in scenes:
            for name, weights in sorted(encoders, key=str):
                if not self.cache.path(scene.scene_id, name, m.image_size, weights).is_file():
                    self._features(scene, name, weights, blocking=False)

    def _scene_frames(self, scene: SceneRecord) -> Tensor:
        """Resized uint8 frames (N, 3, S, S), a few scenes kept in memory."""
        if scene.scene_id in self._frames:
            self._frames.move_to_end(scene.scene_id)
            return self._frames[scene.scene_id]
        frames = resize_frames(scene.frames(), self.cfg.model.image_size)
        self._frames[scene.scene_id] = frames
        while len(self._frames) > 4:
            self._frames.popitem(last=False)
        return frames

    def visual_inputs(self, scene_id: str) -> Tensor:
        if self.cfg.model.visual_mode == "frozen":
            return self.visual[scene_id]
        return self._scene_frames(self.records[scene_id])[torch.from_numpy(self.frames_kept[scene_id])]


class Sampler:
    """Draws batches; its only state is a numpy Generator, saved with every checkpoint."""

    def __init__(self, data: TrainingData, cfg: Config, seed: int):
        self.data, self.cfg = data, cfg
        self.rng = np.random.default_rng(seed)

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state

    def goal_frame(self, sd: SceneData, goal_index: int) -> int:
        """The frame shown as the goal of a sample whose observations end before ``goal_index``:
        that frame itself (hindsight). A subclass may show another, never-reached one."""
        return goal_index

    def sample(self, batch_size: int | None = None, augment: bool | None = None) -> dict[str, Tensor]:
        m, t = self.cfg.model, self.cfg.train
        B = batch_size or t.batch_size
        augment = t.context_aug if augment is None else augment
        G = min(t.scenes_per_batch, B)
        n_scenes = len(self.data.scenes)
        scene_ids = self.rng.choice(n_scenes, size=G, replace=G > n_scenes)
        per = [B // G + (1 if g < B % G else 0) for g in range(G)]
        L = min(m.context_length, max(len(self.data.scenes[s].candidates) for s in scene_ids))
        ctx_inputs, ctx_actions, ctx_mask, ctx_len, ctx_index = [], [], [], [], []
        obs, goal, actions, conf, group, valid, goal_index, reached = [], [], [], [], [], [], [], []
        for g, s in enumerate(scene_ids):
            sd = self.data.scenes[s]
            vis = self.data.visual_inputs(sd.scene_id)
            idx = select_context(sd.candidates, m.context_length, self.rng if augment else None)
            n = len(idx)
            acts = np.full(n, NO_ACTION, dtype=np.int64)
            has_action = idx < sd.num_frames - 1
            acts[has_action] = sd.semantic[idx[has_action]]
            pad = L - n
            ci = vis[torch.from_numpy(idx)]
            if pad:
                ci = torch.cat([ci, ci.new_zeros(pad, *ci.shape[1:])])
            mask = np.concatenate([np.ones(n, bool), np.zeros(pad, bool)])
            if augment and t.token_drop > 0 and n > 1:
                drop = self.rng.random(n) < t.token_drop
                if drop.all():
                    drop[self.rng.integers(n)] = False
                mask[:n] &= ~drop
            ctx_inputs.append(ci)
            ctx_actions.append(np.concatenate([acts, np.full(pad, NO_ACTION)]))
            ctx_mask.append(mask)
            ctx_len.append(n)
            ctx_index.append(np.concatenate([idx, np.full(pad, -1)]))
            goals = self.rng.integers(t.horizon, sd.num_frames, size=per[g])
            if t.horizon_min is not None and t.horizon_min < t.horizon:
                lengths = self.rng.integers(t.horizon_min, t.horizon + 1, size=per[g])
            else:
                lengths = np.full(per[g], t.horizon)
            for gi, length in zip(goals, lengths, strict=True):
                steps = np.arange(gi - t.horizon, gi)
                valid.append(steps >= gi - length)  # a shorter sample is front-padded
                obs.append(vis[torch.from_numpy(steps)])
                shown = self.goal_frame(sd, int(gi))
                reached.append(shown == gi)
                goal.append(sd.goal[shown])
                actions.append(sd.semantic[steps])
                conf.append(sd.confidence[steps])
                group.append(g)
                goal_index.append(gi)
        terminal = torch.zeros(B, t.horizon)
        terminal[:, -1] = 1.0
        done = terminal * torch.tensor(reached, dtype=torch.float32)[:, None]  # a goal shown elsewhere is never reached
        return {
            "ctx_inputs": torch.stack(ctx_inputs),
            "ctx_actions": torch.from_numpy(np.stack(ctx_actions)),
            "ctx_mask": torch.from_numpy(np.stack(ctx_mask)),
            "ctx_len": torch.tensor(ctx_len),
            "ctx_index": torch.from_numpy(np.stack(ctx_index).astype(np.int64)),  # frame of each token, -1: padding
            "goal_index": torch.tensor(goal_index),  # the frame after each observation window (its goal, unless shown elsewhere)
            "group": torch.tensor(group),
            "scene_index": torch.from_numpy(np.asarray(scene_ids, dtype=np.int64)),  # (G,) into TrainingData.scenes
            "obs_inputs": torch.stack(obs),
            "goal": torch.stack(goal).float(),
            "actions": torch.from_numpy(np.stack(actions)),
            "confidence": torch.from_numpy(np.stack(conf)),
            "reward": done.clone(),
            "done": done,
            "terminal": terminal,
            "valid": torch.from_numpy(np.stack(valid)),
        }
