"""NoloPolicy: a trained VN-Bert run folder behind the evaluation policy protocol.

    policy = NoloPolicy("runs/nolo-cpu")
    policy.reset("scene/context.mp4", "scene/goals/o05_0.png")   # encodes the video once
    while True:
        action = policy.act(frame)          # primitive action code (nolo.actions.Action)
        if action == Action.STOP: break

The context video is encoded by the self-attention layers once per distinct video ("look
once"): a later reset with the same video (and labels) reuses the cached encoding and only
restarts the recurrent state. Inference follows the paper's appendix A.2: the allowed set
A^beta = {a : pi(a) / max pi > beta} (beta = 0.5); with probability epsilon (0.999) the
allowed action with the highest Q, otherwise a uniformly random allowed one; the chosen
semantic action runs for its repeat count; STOP as soon as the termination head's stop
probability exceeds `stop_threshold`. Frames of any resolution are resized to the model's.

`stop_threshold=None` (the default) lets the run decide: 0.5 when it was trained on samples
of random length (`train.horizon_min`) or its termination head sees only the goal and the view
(`model.termination_from=view`), never (1.0) when a state head saw one sample length.
Then each sample reaches its goal the same number of steps after the recurrent state starts,
and the termination head learns to count steps instead of recognising the goal (measured:
trained with `train.horizon=5` it fires on the 5th step whatever the goal). Under the paper's
success rule (the episode ends as soon as the goal is visible within 1 m) STOP is never needed;
under the Habitat rule (success needs a STOP) pass a threshold.

`unstick` (on by default) is the authors' RoboTHOR evaluation rule, not in the paper: when a
MoveForward left the frame unchanged (blocked) and would be repeated, a random turn is taken
instead. The policy is trained without blocked moves (train.drop_blocked), so it has never
seen one; a body stuck on a corner that the camera cannot see would otherwise push forever.

While a semantic action's repeats run, every observation still goes through one recurrent step
(its decision unused), because training updated the state on every frame of a video; a state
that skipped the frames in between would see a motion it never saw in training.
`update_every_frame=False` gives the authors' behaviour (one step per decision).
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from nolo.actions import Action, from_semantic
from nolo.model.vn_bert import RANK_BY, default_rank_by

CONTEXT_CACHE_SIZE = 4


def default_stop_threshold(cfg) -> float:
    """A run's own STOP threshold: 0.5 if it learned from samples of random length or its
    termination head reads only the goal and the view, else never (1.0): with one fixed sample
    length a state termination head counts steps (module docstring)."""
    if cfg.model.termination_from == "view" or cfg.train.horizon_min is not None:
        return 0.5
    return 1.0


def load_image(image) -> np.ndarray:
    """An RGB uint8 (H, W, 3) array from a path or an array (grey and RGBA accepted); a file that
    is not an image, or an image without pixels, is one ValueError (nolo.validation.read_image)."""
    from nolo.validation import read_image

    return read_image(image, "goal image" if isinstance(image, (str, os.PathLike)) else "an image")


def load_video(video) -> np.ndarray:
    """(N, H, W, 3) uint8 frames from a video path, an array or a list of frames of one size."""
    from nolo.validation import check_frames

    if isinstance(video, (str, os.PathLike)):
        from nolo.data.video import read_video

        path = Path(video)
        if not path.is_file():
            raise ValueError(f"context video not found: {path}")
        video = read_video(path)
    arr = check_frames(video)
    if len(arr) < 2:
        raise ValueError(f"a context video needs at least 2 frames, got {len(arr)}")
    return arr


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.data)
    return h.hexdigest()


class NoloPolicy:
    """The trained in-context policy; see the module docstring."""

    name = "nolo"

    def __init__(self, run_dir: str | os.PathLike, device: str = "cpu", beta: float = 0.5, epsilon: float = 0.999,
                 stop_threshold: float | None = None, seed: int = 0, label_backend: str = "dis", num_threads: int | None = 1,
                 unstick: bool = True, update_every_frame: bool = True, rank_by: str | None = None):
        from nolo.training.inference import NavigationPolicy

        if not 0.0 <= beta < 1.0:
            raise ValueError(f"beta must be in [0, 1), got {beta}")
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if num_threads:
            # one thread per process: evaluation runs several workers on few cores
            torch.set_num_threads(int(num_threads))
        self._net = NavigationPolicy(run_dir, device=device, beta=beta, epsilon=epsilon, seed=seed)
        self.model, self.cfg, self.device = self._net.model, self._net.cfg, self._net.device
        if stop_threshold is None:
            stop_threshold = default_stop_threshold(self.cfg)
        self._net.stop_threshold = float(stop_threshold)
        self.beta, self.epsilon, self.stop_threshold = float(beta), float(epsilon), float(stop_threshold)
        # the allowed actions are ranked by Q (BCQ); a BC run, whose Q head never trained, by its policy
        self.rank_by = default_rank_by(self.cfg.train.bc_only) if rank_by is None else rank_by
        if self.rank_by not in RANK_BY:
            raise ValueError(f"rank_by must be one of {RANK_BY}, got {rank_by!r}")
        self.label_backend = label_backend
        self.unstick = bool(unstick)
        self.update_every_frame = bool(update_every_frame)
        self._last_obs, self._last_action = None, None
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self._cache: OrderedDict[str, object] = OrderedDict()
        self._file_keys: dict[tuple, str] = {}
        self.context_encodings = 0  # how many times a context video went through the SA layers
        self.memory = None
        self.state = None
        self.goal = None
        self._pending: list[int] = []
        self.last_stop_probability = float("nan")
        self.last_semantic: int | None = None  # the semantic class of the last decision (None: STOP)

    # ------------------------------------------------------------------ episode
    @torch.no_grad()
    def reset(self, context, goal_image, context_actions=None, seed: int | None = None) -> None:
        """Start an episode: a context video (path or (N, H, W, 3) frames), a goal image (path or
        array), optionally the context's primitive actions (N-1,) (else pseudo-labelled from the
        pixels with `label_backend`), optionally a seed for the exploration draws."""
        goal = load_image(goal_image)
        labels_key = "" if context_actions is None else _digest(np.asarray(context_actions, dtype=np.int64))
        file_key = None
        if isinstance(context, (str, os.PathLike)) and Path(context).is_file():
            # a file seen before (same size and modification time) is not decoded again
            st = Path(context).stat()
            file_key = (str(Path(context).resolve()), st.st_size, st.st_mtime_ns, labels_key)
        key = self._file_keys.get(file_key) if file_key else None
        memory = self._cache.get(key) if key else None
        if memory is None:
            frames = load_video(context)
            key = _digest(frames) + labels_key
            if file_key:
                self._file_keys[file_key] = key
            memory = self._cache.get(key)
        if memory is None:
            if context_actions is None:
                from nolo.labeling import label_video

                context_actions = label_video(frames, backend=self.label_backend).actions
            actions = np.asarray(context_actions, dtype=np.int64)
            if actions.shape != (len(frames) - 1,):
                raise ValueError(f"need N-1 = {len(frames) - 1} context actions, got shape {actions.shape}")
            self._net.reset(frames, actions)
            memory = self._net.memory
            self.context_encodings += 1
            self._cache[key] = memory
            while len(self._cache) > CONTEXT_CACHE_SIZE:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        self.memory, self.state = memory, memory.h0
        from nolo.model.encoders import encode_frames, resize_frames

        g = resize_frames(goal[None], self.cfg.model.image_size).to(self.device)
        self.goal = encode_frames(self._net.goal_encoder, g)
        self._pending = []
        self._last_obs, self._last_action = None, None
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, observation) -> int:
        """The next primitive action for an RGB observation (any resolution)."""
        if self.memory is None:
            raise ValueError("call reset(context, goal_image) before act()")
        obs = load_image(observation)
        blocked = (self.unstick and self._last_action == Action.MOVE_FORWARD and self._last_obs is not None
                   and self._last_obs.shape == obs.shape
                   and float(np.abs(self._last_obs.astype(np.int16) - obs).mean()) < 1.0)
        if self._pending:
            action = self._pending.pop()
            if self.update_every_frame:
                self._step(obs)
        else:
            action = self._decide(obs)
        if blocked and action == Action.MOVE_FORWARD:
            # the authors' rule: a failed move that would repeat becomes a random other action
            self._pending = []
            action = int(Action.TURN_LEFT if self.rng.random() < 0.5 else Action.TURN_RIGHT)
        self._last_obs, self._last_action = obs, action
        return action

    @torch.no_grad()
    def _step(self, obs: np.ndarray):
        """One recurrent step on an observation; updates the state, returns the model's output."""
        emb = self.model.embed_frames(self._net._visual_inputs(obs[None]))
        out = self.model.step(self.memory, self.state, emb, self.goal)
        self.state = out.state
        return out

    def _decide(self, obs: np.ndarray) -> int:
        from nolo.model.vn_bert import action_scores, allowed_actions

        out = self._step(obs)
        self.last_stop_probability = float(out.termination.softmax(-1)[0, 1])
        if self.last_stop_probability > self.stop_threshold:
            self.last_semantic = None
            return int(Action.STOP)
        allowed = np.flatnonzero(allowed_actions(out.logits, self.beta)[0].cpu().numpy())
        if self.rng.random() < self.epsilon:
            score = action_scores(out, self.rank_by)[0].cpu().numpy()
            k = int(allowed[np.argmax(score[allowed])])
        else:
            k = int(self.rng.choice(allowed))
        self.last_semantic = k
        action, repeat = from_semantic(k)
        self._pending = [int(action)] * (repeat - 1)
        return int(action)
