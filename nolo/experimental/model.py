"""VN-Bert with the network experiments: a retrieval cue and a termination head on the view.

Both were measured and did not help (the experiment pages of the docs); both are off unless a
run's ``experiment`` settings turn them on (nolo.experimental.config). The parameter names are
those older run folders saved, so their checkpoints load as before.

* ``context_cue``: each step is told what the video did at the frames most like the observation
  and the goal (``retrieval_cue``), added to the state token and to every candidate token.
* ``termination_from="view"``: the termination logits come from the goal and the current view
  alone (``ViewTermination``), not from the recurrent state, so the head cannot count steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nolo.experimental.config import ExperimentConfig
from nolo.model.vn_bert import ACTION_VOCAB, ContextMemory, VNBert, VNBertConfig

# retrieval cue: action at the observation's match, actions on the way to the goal's match
# (ACTION_VOCAB each), goal ahead/behind, best observation and goal similarity
CUE_DIM = 2 * ACTION_VOCAB + 3


@dataclass
class CueMemory(ContextMemory):
    """The encoded context plus what the retrieval cue matches against."""

    cue_keys: Tensor | None = None  # (G, L, visual_dim) unit-norm e^s of the context frames
    cue_actions: Tensor | None = None  # (G, L, ACTION_VOCAB) one-hot pseudo action of each frame
    cue_position: Tensor | None = None  # (G, L) place of each frame in the video, 0 (first) .. 1 (last)

    def select(self, index: Tensor) -> CueMemory:
        base = super().select(index)
        return CueMemory(base.tokens, base.mask, base.h0, base.kv,
                         self.cue_keys[index], self.cue_actions[index], self.cue_position[index])


class ViewTermination(nn.Module):
    """Termination logits from the goal and the current view alone: MLP(concat(g, v, g * v))
    with g = Linear(LN(e^g)), v = e^s_t. No recurrent state goes in, so the head has no step
    count to fall back on; the product term makes "view matches goal" easy to express."""

    def __init__(self, goal_dim: int, visual_dim: int, hidden: int):
        super().__init__()
        self.goal_proj = nn.Sequential(nn.LayerNorm(goal_dim), nn.Linear(goal_dim, visual_dim))
        self.mlp = nn.Sequential(nn.Linear(3 * visual_dim, hidden), nn.ReLU(), nn.Linear(hidden, 2))

    def forward(self, goal: Tensor, view: Tensor) -> Tensor:
        """goal (..., goal_dim) raw goal features, view (..., visual_dim) e^s; returns (..., 2)."""
        g = self.goal_proj(goal)
        return self.mlp(torch.cat([g, view, g * view], -1))


class ExperimentalVNBert(VNBert):
    """VN-Bert with ``experiment.context_cue`` and / or ``experiment.termination_from="view"``."""

    def __init__(self, cfg: VNBertConfig, experiment: ExperimentConfig, visual_encoder: nn.Module | None = None):
        experiment.validate(cfg)
        super().__init__(cfg, visual_encoder)
        self.experiment = experiment
        added: list[nn.Module] = []
        if experiment.termination_from == "view":
            self.termination_head = ViewTermination(cfg.goal_dim, cfg.visual_dim, cfg.q_hidden)
            added.append(self.termination_head)
        if experiment.context_cue:
            # softmax temperature of the frame matching, learned (log-parametrised, starts at 0.05)
            self.cue_log_temperature = nn.Parameter(torch.tensor(math.log(0.05)))
            self.cue_to_state = nn.Linear(CUE_DIM, cfg.hidden)
            self.cue_to_candidate = nn.Linear(2, cfg.hidden)
            added += [self.cue_to_state, self.cue_to_candidate]
        for module in added:
            module.apply(self._init_weights)

    def encode_context(self, ctx_visual: Tensor, ctx_actions: Tensor, ctx_mask: Tensor | None = None) -> ContextMemory:
        memory = super().encode_context(ctx_visual, ctx_actions, ctx_mask)
        if not self.experiment.context_cue:
            return memory
        mask = memory.mask
        rank = (mask.cumsum(1) - 1).clamp_min(0).to(ctx_visual.dtype)  # kept frames stay in video order
        return CueMemory(memory.tokens, mask, memory.h0, memory.kv,
                         F.normalize(ctx_visual, dim=-1),
                         F.one_hot(ctx_actions, ACTION_VOCAB).to(ctx_visual.dtype),
                         rank / (mask.sum(1, keepdim=True) - 1).clamp_min(1))

    def retrieval_cue(self, memory: CueMemory, obs_visual: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        """Soft-match the observation e^s_t and the goal (raw goal features, same encoder) to the
        context frames. Returns the state cue (B, CUE_DIM) and the per-candidate cue (B, A, 2)."""
        temperature = self.cue_log_temperature.exp()
        invalid = ~memory.mask

        def match(e: Tensor) -> tuple[Tensor, Tensor]:
            sim = torch.einsum("bd,bld->bl", F.normalize(e, dim=-1), memory.cue_keys)
            p = (sim / temperature).masked_fill(invalid, float("-inf")).softmax(-1)
            return p, sim.masked_fill(invalid, -1.0).amax(-1)

        p_obs, best_obs = match(obs_visual)
        p_goal, best_goal = match(self.adapter(goal))
        # the pseudo action the video took at the frame most like the observation
        here = torch.einsum("bl,blk->bk", p_obs, memory.cue_actions)
        # frames between the two matches: P(obs index <= i) * P(goal index > i)
        between = p_obs.cumsum(-1) * (1.0 - p_goal.cumsum(-1))
        path = torch.einsum("bl,blk->bk", between, memory.cue_actions) / between.sum(-1, keepdim=True).clamp_min(1e-6)
        ahead = ((p_goal - p_obs) * memory.cue_position).sum(-1)  # > 0: the goal comes later in the video
        state_cue = torch.cat([here, path, ahead[:, None], best_obs[:, None], best_goal[:, None]], -1)
        A = self.cfg.num_actions
        return state_cue, torch.stack([here[:, :A], path[:, :A]], -1)

    def step_tokens(self, memory: ContextMemory, state: Tensor, obs_visual: Tensor, goal: Tensor) -> Tensor:
        x = super().step_tokens(memory, state, obs_visual, goal)
        if not self.experiment.context_cue:
            return x
        state_cue, candidate_cue = self.retrieval_cue(memory, obs_visual, goal)
        return torch.cat([x[:, :1] + self.cue_to_state(state_cue).unsqueeze(1),
                          x[:, 1:] + self.cue_to_candidate(candidate_cue)], 1)

    def stop_logits(self, state: Tensor, obs_visual: Tensor, goal: Tensor) -> Tensor:
        if self.experiment.termination_from == "view":
            return self.termination_head(goal, obs_visual)
        return super().stop_logits(state, obs_visual, goal)
