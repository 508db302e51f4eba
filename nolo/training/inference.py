"""A trained policy ready to act: one context video in, one semantic action per step out.

    policy = NavigationPolicy("runs/nolo-cpu")
    policy.reset(context_frames, context_actions)       # once per episode / scene
    step = policy.act(observation, goal_image)           # every step
    step.action, step.repeat, step.stop                  # execute `action` `repeat` times, or stop

Frames are RGB uint8 (H, W, 3) at any size (resized to the model's resolution); context
actions are primitive codes (N-1,), e.g. a label file's actions.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from nolo.actions import Action, from_semantic, to_semantic
from nolo.model.encoders import build_goal_encoder, encode_frames, resize_frames
from nolo.model.vn_bert import NO_ACTION, default_rank_by, select_action
from nolo.training.data import dedup_indices, moving_frames, select_context
from nolo.training.trainer import load_policy


@dataclass
class PolicyStep:
    semantic: int  # class 0..8
    action: Action  # primitive action to execute
    repeat: int  # how many times
    stop: bool  # the termination head fired: execute STOP instead
    stop_probability: float


class NavigationPolicy:
    def __init__(self, run_dir: str | os.PathLike, device: str = "cpu", beta: float | None = None,
                 epsilon: float = 0.999, stop_threshold: float = 0.5, seed: int = 0):
        self.model, self.cfg = load_policy(run_dir, device)
        m = self.cfg.model
        self.device = torch.device(device)
        self.goal_encoder = build_goal_encoder(m.goal_encoder, m.goal_weights).to(self.device)
        self.feature_encoder = None
        if m.visual_mode == "frozen":
            same = (m.visual_encoder, m.visual_weights) == (m.goal_encoder, m.goal_weights)
            self.feature_encoder = self.goal_encoder if same else build_goal_encoder(m.visual_encoder, m.visual_weights).to(self.device)
        self.beta = self.cfg.train.bcq_beta if beta is None else beta
        self.rank_by = default_rank_by(self.cfg.train.bc_only)
        self.epsilon, self.stop_threshold = epsilon, stop_threshold
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.memory = None
        self.state = None

    def _visual_inputs(self, frames: np.ndarray) -> torch.Tensor:
        x = resize_frames(frames, self.cfg.model.image_size).to(self.device)
        return encode_frames(self.feature_encoder, x) if self.feature_encoder is not None else x

    @torch.no_grad()
    def reset(self, frames: np.ndarray, actions: np.ndarray) -> None:
        """Encode a context video (N, H, W, 3) and its actions (N-1,); start a new episode."""
        frames, actions = np.asarray(frames), np.asarray(actions)
        if frames.ndim != 4 or len(actions) != len(frames) - 1:
            raise ValueError(f"need frames (N, H, W, 3) and N-1 actions, got {frames.shape} and {actions.shape}")
        if self.cfg.train.drop_blocked:
            # the context as the policy was trained on it: blocked moves removed (see training/data.py)
            from nolo.labeling import static_pairs

            static = static_pairs(frames)
            if static.all():
                static[:] = False  # a video that never moves: keep it whole rather than empty
            frames, actions = frames[moving_frames(static)], actions[~static]
        m = self.cfg.model
        goal_feats = None
        if not m.use_context:
            idx = np.arange(min(len(frames), 1))
        elif m.context_select == "dedup":
            goal_feats = encode_frames(self.goal_encoder, resize_frames(frames, m.image_size).to(self.device))
            idx = select_context(dedup_indices(goal_feats.cpu(), m.dedup_threshold), m.context_length, None)
        elif m.context_select == "uniform" or len(frames) > m.context_length:
            idx = select_context(np.arange(len(frames)), m.context_length, None)
        else:
            idx = np.arange(len(frames))
        semantic = np.append(to_semantic(actions), NO_ACTION)[idx]
        if goal_feats is not None and self.feature_encoder is self.goal_encoder:
            vis = goal_feats[torch.from_numpy(idx).to(goal_feats.device)]  # already encoded for the selection
        else:
            vis = self._visual_inputs(frames[idx])
        ctx = self.model.embed_frames(vis.unsqueeze(0))
        self.memory = self.model.encode_context(ctx, torch.from_numpy(semantic).unsqueeze(0).to(self.device))
        self.state = self.memory.h0
        self._goal_key, self._goal = None, None

    @torch.no_grad()
    def act(self, observation: np.ndarray, goal_image: np.ndarray) -> PolicyStep:
        if self.memory is None:
            raise ValueError("call reset(context_frames, context_actions) before act()")
        key = hash(np.asarray(goal_image).tobytes())
        if key != self._goal_key:
            g = resize_frames(np.asarray(goal_image)[None], self.cfg.model.image_size).to(self.device)
            self._goal_key, self._goal = key, encode_frames(self.goal_encoder, g)
        obs = self.model.embed_frames(self._visual_inputs(np.asarray(observation)[None]))
        out = self.model.step(self.memory, self.state, obs, self._goal)
        self.state = out.state
        k, stop = select_action(out, self.beta, self.epsilon, self.stop_threshold, self.generator, self.rank_by)
        action, repeat = from_semantic(int(k))
        return PolicyStep(int(k), action, repeat, bool(stop), float(out.termination.softmax(-1)[0, 1]))
