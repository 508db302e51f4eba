"""A trained run's network, ready for inference: VN-Bert, its frame encoders and the context
preparation the run was trained with. It decides nothing: the one policy is
nolo.serving.policy.NoloPolicy, which calls the public methods below.

    net = NoloNetwork("runs/nolo-cpu")
    memory = net.encode_context(frames, actions)     # once per context video
    goal = net.encode_goal(goal_image)               # once per episode
    state = memory.h0
    out = net.step(memory, state, frame, goal)       # every step: out.logits, out.q, out.termination
    state = out.state

Frames are RGB uint8 (H, W, 3) at any size (resized to the model's resolution); context
actions are primitive codes (N-1,), e.g. a label file's actions.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from nolo.actions import to_semantic
from nolo.model.encoders import build_goal_encoder, encode_frames, resize_frames
from nolo.model.vn_bert import NO_ACTION, ContextMemory, StepOutput
from nolo.training.data import dedup_indices, moving_frames, select_context
from nolo.training.trainer import load_policy


class NoloNetwork:
    """The model of a run folder with its encoders (eval mode, no gradients)."""

    def __init__(self, run_dir: str | os.PathLike, device: str = "cpu", runtime: str = "onnx"):
        """``runtime``: what encodes the observation at every step on the CPU, "onnx" (ONNX
        Runtime, 2-3x faster at one view; nolo.model.runtime) or "torch"; context videos and
        goal images, and every frame on another device, go through PyTorch."""
        if runtime not in ("onnx", "torch"):
            raise ValueError(f"runtime must be 'onnx' or 'torch', got {runtime!r}")
        self.model, self.cfg = load_policy(run_dir, device)
        m = self.cfg.model
        self.device = torch.device(device)
        self.goal_encoder = build_goal_encoder(m.goal_encoder, m.goal_weights).to(self.device)
        self.feature_encoder = None
        if m.visual_mode == "frozen":
            same = (m.visual_encoder, m.visual_weights) == (m.goal_encoder, m.goal_weights)
            self.feature_encoder = self.goal_encoder if same else build_goal_encoder(m.visual_encoder, m.visual_weights).to(self.device)
        self.view_encoder = self.feature_encoder  # the observation's, at every step
        if self.feature_encoder is not None and runtime == "onnx" and self.device.type == "cpu":
            from nolo.model.runtime import onnx_runtime_encoder

            self.view_encoder = onnx_runtime_encoder(self.feature_encoder, m.image_size, torch.get_num_threads())

    def _visual_inputs(self, frames: np.ndarray, views: bool = False) -> torch.Tensor:
        x = resize_frames(frames, self.cfg.model.image_size).to(self.device)
        if self.feature_encoder is None:
            return x
        return encode_frames(self.view_encoder if views else self.feature_encoder, x)

    @torch.no_grad()
    def embed_frames(self, frames: np.ndarray, views: bool = False) -> torch.Tensor:
        """Visual embeddings e^s (N, visual_dim) of RGB frames (N, H, W, 3); ``views``:
        observations met while navigating (encoded with `view_encoder`)."""
        return self.model.embed_frames(self._visual_inputs(np.asarray(frames), views))

    @torch.no_grad()
    def encode_goal(self, image: np.ndarray) -> torch.Tensor:
        """Goal features e^g (1, goal_dim) of one RGB image (H, W, 3)."""
        g = resize_frames(np.asarray(image)[None], self.cfg.model.image_size).to(self.device)
        return encode_frames(self.goal_encoder, g)

    @torch.no_grad()
    def encode_context(self, frames: np.ndarray, actions: np.ndarray) -> ContextMemory:
        """The encoded context (one row) of a video (N, H, W, 3) and its primitive actions (N-1,),
        prepared as the run was trained: blocked moves removed, frames selected."""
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
        return self.model.encode_context(ctx, torch.from_numpy(semantic).unsqueeze(0).to(self.device))

    @torch.no_grad()
    def empty_context(self) -> ContextMemory:
        """The memory of no context video (NOLO-C as the paper evaluates it; VNBert.empty_context)."""
        return self.model.empty_context(1)

    @torch.no_grad()
    def step(self, memory: ContextMemory, state: torch.Tensor, frame: np.ndarray, goal: torch.Tensor) -> StepOutput:
        """One recurrent step (eq. 1) on an RGB frame (H, W, 3) from state h_t (1, H)."""
        return self.model.step(memory, state, self.embed_frames(np.asarray(frame)[None], views=True), goal)
