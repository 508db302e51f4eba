"""The training experiments: negative goals, hidden observed frames, far termination negatives.

* ``NegativeGoalSampler`` (``experiment.negative_goals = p``): with probability p a sample's
  goal is a far frame of the same video (at least ``train.horizon`` frames from the
  observation window): reward = done = 0 at every step, so Q would have to learn which goals
  the steps lead to rather than only how many steps are left.
* ``ExperimentHooks.context_memory`` (``experiment.hide_observed = W``): each sample's own
  observation frames, and the W frames before them, are masked out of its context, which then
  is encoded once per sample. In a hindsight sample the observations are frames of the
  context video, which they never are in closed loop.
* ``ExperimentHooks.extra_losses`` (``experiment.termination_negatives = k``): for a view
  termination head, the goal against k context frames far from it, as "do not stop" pairs.

The training loop calls these through nolo.training.trainer (``hooks``) and builds the
sampler from ``nolo.experimental.sampler_class``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from nolo.experimental.config import ExperimentConfig
from nolo.model.vn_bert import ContextMemory, VNBert
from nolo.training import losses as L
from nolo.training.data import Sampler, SceneData, batch_memory


class NegativeGoalSampler(Sampler):
    """The training sampler with ``experiment.negative_goals``: some goals are never reached."""

    def goal_frame(self, sd: SceneData, goal_index: int) -> int:
        p, horizon = self.cfg.experiment.negative_goals, self.cfg.train.horizon
        if p > 0 and self.rng.random() < p:
            return self._far_frame(sd.num_frames, goal_index - horizon, goal_index, horizon)
        return goal_index

    def _far_frame(self, n: int, start: int, end: int, gap: int) -> int:
        """A frame at least ``gap`` frames away from the window [start, end]; the farthest end of
        the video when no frame is that far."""
        before, after = max(0, start - gap), min(n, end + gap + 1)  # frames [0, before) and [after, n)
        count = before + n - after
        if count == 0:
            return 0 if start >= n - 1 - end else n - 1
        k = int(self.rng.integers(count))
        return k if k < before else after + k - before


def context_without_observed(batch: dict[str, Tensor], horizon: int, before: int) -> Tensor:
    """Per-sample context mask (B, L): the sample's context tokens minus the frames it observes
    (the ``horizon`` frames before its goal) and the ``before`` frames ahead of those. The goal
    frame and everything after it stay."""
    group, goal = batch["group"], batch["goal_index"][:, None]
    frame = batch["ctx_index"][group]
    observed = (frame >= goal - horizon - before) & (frame < goal)
    mask = batch["ctx_mask"][group] & ~observed
    empty = ~mask.any(1)  # (a context made only of observed frames keeps them rather than none)
    return torch.where(empty[:, None], batch["ctx_mask"][group], mask)


def hidden_observed_memory(model: VNBert, batch: dict[str, Tensor], ctx_e: Tensor, horizon: int,
                           before: int) -> ContextMemory:
    """One encoded context per sample (B rows), without the frames it observes."""
    g = batch["group"]
    return model.encode_context(ctx_e[g], batch["ctx_actions"][g], context_without_observed(batch, horizon, before))


def far_context_tokens(batch: dict[str, Tensor], gap: int, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """For each sample, ``k`` context tokens (drawn with replacement) of frames more than ``gap``
    frames from its goal frame: the "not there yet" views of ``experiment.termination_negatives``.
    Returns (B*k,) sample ids, (B*k,) token positions in the sample's context and (B*k,) weights
    (0 for a sample whose context has no frame that far)."""
    group, goal = batch["group"], batch["goal_index"][:, None]
    frame = batch["ctx_index"][group]  # (B, L)
    far = batch["ctx_mask"][group] & ((frame - goal).abs() > gap)
    has = far.any(1)
    pick = torch.where(has[:, None], far, batch["ctx_mask"][group]).float()
    tokens = torch.multinomial(pick, k, replacement=True).reshape(-1)
    rows = torch.arange(group.shape[0], device=group.device).repeat_interleave(k)
    return rows, tokens, has.float().repeat_interleave(k)


class ExperimentHooks:
    """What the training loop asks of the experiments (nolo.training.trainer.compute_losses)."""

    loss_names = ("termination_far",)

    def __init__(self, experiment: ExperimentConfig):
        self.experiment = experiment

    def context_memory(self, model: VNBert, batch: dict[str, Tensor], ctx_e: Tensor, horizon: int) -> ContextMemory:
        if self.experiment.hide_observed is None:
            return batch_memory(model, batch, ctx_e)
        return hidden_observed_memory(model, batch, ctx_e, horizon, self.experiment.hide_observed)

    def extra_losses(self, model: VNBert, batch: dict[str, Tensor], ctx_e: Tensor, cfg) -> dict[str, tuple[Tensor, float]]:
        """{name: (loss, weight)} added to the paper's losses."""
        k = self.experiment.termination_negatives
        if not k:
            return {}
        # the goal against far views of the same video: eq. (2)'s L_d with d = 0 off the trajectory's end
        rows, tokens, far_weight = far_context_tokens(batch, cfg.train.horizon, k)
        far_logits = model.termination_head(batch["goal"][rows], ctx_e[batch["group"][rows], tokens]).float()
        return {"termination_far": (L.termination_loss(far_logits, torch.zeros_like(far_weight), far_weight),
                                    cfg.train.termination_weight)}
