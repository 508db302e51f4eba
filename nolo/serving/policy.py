"""NoloPolicy: the one policy of a trained VN-Bert run, for serving and for evaluation.

`nolo eval -m x=nolo:run_dir=RUN` builds this class (nolo.evaluation.policies.make_policy) and
drives it through the episode protocol (nolo.evaluation.policies.EpisodePolicy); a robot
calls the same reset / act. It holds the episode (context memory, recurrent state, goal,
pending repeats, random generator) and applies the inference rule (`select_action`); the
network it drives is nolo.serving.network.NoloNetwork.

    policy = NoloPolicy("runs/nolo-cpu")
    policy.reset("scene/context.mp4", "scene/goals/o05_0.png")   # encodes the video once
    while True:
        action = policy.act(frame)          # primitive action code (nolo.actions.Action)
        if action == Action.STOP: break

The context video is encoded by the self-attention layers once per distinct video ("look
once"): a later reset with the same video (and labels) reuses the cached encoding and only
restarts the recurrent state. Inference follows the paper's appendix A.2 (`select_action`):
the allowed set A^beta = {a : pi(a) / max pi > beta} (beta = 0.5); with probability epsilon
(0.999) the allowed action with the highest Q (`rank_by="q"`; a BC run, whose Q head never
trained, ranks by its policy logits), otherwise a uniformly random allowed one; the chosen
semantic action runs for its repeat count; STOP as soon as the termination head's stop
probability exceeds `stop_threshold`. Frames of any resolution are resized to the model's.

`stop_threshold=None` (the default) lets the run decide: 0.5 when it was trained on samples
of random length (`train.horizon_min`) or its termination head sees only the goal and the view
(`experiment.termination_from=view`), never (1.0) when a state head saw one sample length.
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

`use_context=False` is NOLO-C as the paper defines it: the same trained run, evaluated without
its context video ("with other configurations unchanged"); the network attends to an empty
context (VNBert.empty_context) and the video and its labels are not read.

`state_reset_every=K` puts the recurrent state back to h_0 (the context's initial state) after
every K recurrent steps: training unrolls the state over `train.horizon` steps only (5 in the
`cpu` preset), an episode runs it for up to 500. None (the default) never resets it.

`runtime="onnx"` (the default) encodes the observation of every step with ONNX Runtime on the
CPU (nolo.model.runtime: 2-3x faster than PyTorch at one view); "torch" keeps PyTorch.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from nolo.actions import Action, from_semantic
from nolo.fileio import content_digest
from nolo.model.vn_bert import StepOutput, allowed_actions

CONTEXT_CACHE_SIZE = 4
RANK_BY = ("q", "policy")


def default_rank_by(bc_only: bool) -> str:
    """BC runs never trained their Q head: rank by the policy; every other run by Q."""
    return "policy" if bc_only else "q"


def action_scores(out: StepOutput, rank_by: str):
    """What the allowed actions are ranked by: the Q head (BCQ, eq. 4) or the policy logits."""
    if rank_by not in RANK_BY:
        raise ValueError(f"rank_by must be one of {RANK_BY}, got {rank_by!r}")
    return out.q if rank_by == "q" else out.logits


def select_action(out: StepOutput, rng: np.random.Generator, beta: float = 0.5, epsilon: float = 0.999,
                  stop_threshold: float = 0.5, rank_by: str = "q") -> tuple[int | None, float]:
    """The paper's inference rule (appendix "Policy Inference") for one step (batch 1).

    STOP (None) when the termination head's stop probability exceeds ``stop_threshold``;
    otherwise, with probability ``epsilon``, the action of A^beta (eq. 4) ranked highest by
    ``rank_by`` ("q": the Q head; "policy": the policy logits), else a uniformly random action
    of A^beta. The draws come from ``rng``: one uniform number per decision, and one choice
    when it explores; none on STOP. Returns (semantic class 0..8 or None, stop probability).
    """
    stop_probability = float(out.termination.softmax(-1)[0, 1])
    if stop_probability > stop_threshold:
        return None, stop_probability
    allowed = np.flatnonzero(allowed_actions(out.logits, beta)[0].cpu().numpy())
    if rng.random() < epsilon:
        score = action_scores(out, rank_by)[0].cpu().numpy()
        return int(allowed[np.argmax(score[allowed])]), stop_probability
    return int(rng.choice(allowed)), stop_probability


def default_stop_threshold(cfg) -> float:
    """A run's own STOP threshold: 0.5 if it learned from samples of random length or its
    termination head reads only the goal and the view, else never (1.0): with one fixed sample
    length a state termination head counts steps (module docstring)."""
    if cfg.experiment.termination_from == "view" or cfg.train.horizon_min is not None:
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
        from nolo.data.recordings import read_frames

        path = Path(video)
        if not path.exists():
            raise ValueError(f"context video not found: {path}")
        video = read_frames(path)  # a video file, a rosbag2 or a LeRobotDataset v3 (nolo/data/recordings.py)
    arr = check_frames(video)
    if len(arr) < 2:
        raise ValueError(f"a context video needs at least 2 frames, got {len(arr)}")
    return arr


class NoloPolicy:
    """The trained in-context policy; see the module docstring."""

    name = "nolo"

    @classmethod
    def from_pretrained(cls, name_or_path: str | os.PathLike, **kwargs) -> NoloPolicy:
        """A policy from a bundle, a run folder or a Hugging Face hub repo (nolo/training/bundle.py)."""
        from nolo.training.bundle import from_pretrained

        return from_pretrained(name_or_path, **kwargs)

    def __init__(self, run_dir: str | os.PathLike, device: str = "cpu", beta: float = 0.5, epsilon: float = 0.999,
                 stop_threshold: float | None = None, seed: int = 0, label_backend: str = "dis", num_threads: int | None = 1,
                 unstick: bool = True, update_every_frame: bool = True, rank_by: str | None = None,
                 use_context: bool = True, state_reset_every: int | None = None, runtime: str = "onnx"):
        from nolo.serving.network import NoloNetwork

        if not 0.0 <= beta < 1.0:
            raise ValueError(f"beta must be in [0, 1), got {beta}")
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if not isinstance(use_context, bool):
            raise ValueError(f"use_context must be true or false, got {use_context!r}")
        if state_reset_every is not None and (isinstance(state_reset_every, bool) or not isinstance(state_reset_every, int)
                                              or state_reset_every < 1):
            raise ValueError(f"state_reset_every must be a whole number >= 1 (or None: never), got {state_reset_every!r}")
        if num_threads:
            # one thread per process: evaluation runs several workers on few cores
            torch.set_num_threads(int(num_threads))
        self.network = NoloNetwork(run_dir, device=device, runtime=runtime)
        self.model, self.cfg, self.device = self.network.model, self.network.cfg, self.network.device
        if stop_threshold is None:
            stop_threshold = default_stop_threshold(self.cfg)
        self.beta, self.epsilon, self.stop_threshold = float(beta), float(epsilon), float(stop_threshold)
        self.use_context = use_context
        self.state_reset_every = state_reset_every
        self._steps = 0  # recurrent steps since the state was last h_0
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
        if not self.use_context:
            self._start(self._empty_memory(), goal, seed)
            return
        labels_key = "" if context_actions is None else content_digest(np.asarray(context_actions, dtype=np.int64))
        file_key = None
        if isinstance(context, (str, os.PathLike)) and Path(context).is_file():
            # a file seen before (same size and modification time) is not decoded again
            st = Path(context).stat()
            file_key = (str(Path(context).resolve()), st.st_size, st.st_mtime_ns, labels_key)
        key = self._file_keys.get(file_key) if file_key else None
        memory = self._cache.get(key) if key else None
        if memory is None:
            frames = load_video(context)
            key = content_digest(frames) + labels_key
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
            memory = self.network.encode_context(frames, actions)
            self.context_encodings += 1
            self._cache[key] = memory
            while len(self._cache) > CONTEXT_CACHE_SIZE:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        self._start(memory, goal, seed)

    def _empty_memory(self):
        """The context memory without a video (``use_context=False``), computed once."""
        if "empty" not in self._cache:
            self._cache["empty"] = self.network.empty_context()
            self.context_encodings += 1
        return self._cache["empty"]

    def _start(self, memory, goal: np.ndarray, seed: int | None) -> None:
        self.memory, self.state, self._steps = memory, memory.h0, 0
        self.goal = self.network.encode_goal(goal)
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

    def _step(self, obs: np.ndarray) -> StepOutput:
        """One recurrent step on an observation; updates the state, returns the model's output."""
        if self.state_reset_every and self._steps and self._steps % self.state_reset_every == 0:
            self.state = self.memory.h0
        out = self.network.step(self.memory, self.state, obs, self.goal)
        self.state = out.state
        self._steps += 1
        return out

    def _decide(self, obs: np.ndarray) -> int:
        out = self._step(obs)
        k, self.last_stop_probability = select_action(out, self.rng, self.beta, self.epsilon, self.stop_threshold,
                                                      self.rank_by)
        self.last_semantic = k
        if k is None:
            return int(Action.STOP)
        action, repeat = from_semantic(k)
        self._pending = [int(action)] * (repeat - 1)
        return int(action)
