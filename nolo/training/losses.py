"""NOLO's training losses, one small function each, next to the equation it implements.

Equation numbers follow the paper's numbered equations: (2) action and termination
likelihood, (3) the BCQ Bellman target, (4) the allowed action set A^beta, (5) temporal
coherence. Shapes: B samples, T steps, A = 9 semantic actions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of x over the entries where mask (same shape, bool or float weights) is set; all of them if None."""
    if mask is None:
        return x.mean()
    m = mask.reshape(x.shape).to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1e-8)


def action_loss(logits: Tensor, actions: Tensor, weight: Tensor | None = None) -> Tensor:
    """Eq. (2), L_a = -E log pi(a_t | g, o_t, T): cross-entropy over semantic actions.

    logits (..., A), actions (...) int64; optional per-step weight (...) (e.g. label confidence).
    """
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1), reduction="none")
    return masked_mean(ce, weight)


def termination_loss(term_logits: Tensor, done: Tensor, mask: Tensor | None = None) -> Tensor:
    """Eq. (2), L_d = -E log delta(d_t | g, o_t, T) with d_t = 1 at the goal step: 2-way cross-entropy
    (over the real steps given by ``mask``)."""
    ce = F.cross_entropy(term_logits.reshape(-1, 2), done.reshape(-1).long(), reduction="none")
    return masked_mean(ce, mask)


def allowed_mask(logits: Tensor, beta: float) -> Tensor:
    """Eq. (4), A^beta = {a : pi(a|s) / max_a' pi(a'|s) > beta}, as a bool mask (..., A)."""
    probs = logits.softmax(-1)
    return probs / probs.max(-1, keepdim=True).values > beta


def bcq_target(
    reward: Tensor,
    done: Tensor,
    next_logits: Tensor,
    next_q: Tensor,
    next_q_target: Tensor,
    gamma: float = 0.99,
    beta: float = 0.5,
) -> Tensor:
    """Eq. (3), y_t = r_t + gamma * (1 - done_t) * Q_target(s_{t+1}, a'), no gradient.

    a' = argmax_{a in A^beta(s_{t+1})} Q_online(s_{t+1}, a) (eq. 4, double-Q selection as in
    discrete BCQ); the value is read from the target network. All inputs (..., A) or (...).
    """
    with torch.no_grad():
        allowed = allowed_mask(next_logits, beta)
        a_next = next_q.masked_fill(~allowed, float("-inf")).argmax(-1, keepdim=True)
        bootstrap = next_q_target.gather(-1, a_next).squeeze(-1)
        return reward + gamma * (1.0 - done.float()) * bootstrap


def bcq_loss(q: Tensor, actions: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Eq. (3), L_q: Huber (smooth L1) TD error between Q(s_t, a_t) and y_t (over the real steps).

    The paper writes a squared error; the authors and discrete BCQ use Huber, which bounds the
    gradient of the early, badly scaled targets.
    """
    q_taken = q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    return masked_mean(F.smooth_l1_loss(q_taken, target.detach(), reduction="none"), mask)


def logit_regularisation(logits: Tensor, weight: float = 0.01, mask: Tensor | None = None) -> Tensor:
    """Discrete BCQ's penalty 0.01 * mean(logits^2): keeps the imitation logits (hence A^beta) from saturating."""
    return weight * masked_mean(logits.pow(2).mean(-1), mask)


def temporal_coherence_loss(u_later: Tensor, u_earlier: Tensor) -> Tensor:
    """Eq. (5), L_t = -E log sigmoid(u(e_{t+}) - u(e_{t-})) with t+ > t-: later frames score higher.

    u_later, u_earlier (P,) utility scores of P frame pairs. (The authors' code instead applies
    independent sigmoids to each score; this is the Bradley-Terry form the paper states.)
    """
    return -F.logsigmoid(u_later - u_earlier).mean()


def sample_frame_pairs(num_frames: Tensor, num_pairs: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """For each row g with num_frames[g] >= 2 valid tokens, ``num_pairs`` index pairs (earlier, later)
    with earlier < later. Returns (G*P,) row ids and (G*P, 2) positions."""
    G = num_frames.shape[0]
    n = num_frames.clamp_min(2).float().repeat_interleave(num_pairs)
    a = (torch.rand(G * num_pairs, generator=generator) * n).long()
    b = (torch.rand(G * num_pairs, generator=generator) * (n - 1)).long()
    b = b + (b >= a).long()  # a uniform pair of distinct positions
    rows = torch.arange(G).repeat_interleave(num_pairs)
    return rows, torch.stack([torch.minimum(a, b), torch.maximum(a, b)], -1)
