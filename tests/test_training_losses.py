"""Each training loss on a small case worked out by hand."""

import math

import pytest
import torch

from nolo.training import losses as L


def test_action_loss_uniform_logits_is_log_num_classes():
    logits = torch.zeros(2, 3, 9)
    actions = torch.randint(0, 9, (2, 3))
    assert L.action_loss(logits, actions).item() == pytest.approx(math.log(9))


def test_action_loss_weights_select_steps():
    logits = torch.tensor([[2.0, 0.0], [0.0, 2.0]])
    actions = torch.tensor([0, 0])
    # step 1 has weight 0: only step 0 counts, -log softmax([2, 0])[0] = log(1 + e^-2)
    got = L.action_loss(logits, actions, weight=torch.tensor([1.0, 0.0]))
    assert got.item() == pytest.approx(math.log(1 + math.exp(-2)))


def test_termination_loss():
    logits = torch.tensor([[0.0, 0.0], [0.0, math.log(3.0)]])
    done = torch.tensor([1.0, 1.0])
    # -log(1/2) and -log(3/4), averaged
    assert L.termination_loss(logits, done).item() == pytest.approx((math.log(2) + math.log(4 / 3)) / 2)


def test_allowed_mask_ratio_to_max():
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.2], [0.25, 0.25, 0.5]]))
    mask = L.allowed_mask(logits, beta=0.5)
    # ratios: (1, 0.6, 0.4) and (0.5, 0.5, 1): "> beta" is strict
    assert mask.tolist() == [[True, True, False], [False, False, True]]


def test_bcq_target_uses_allowed_argmax_of_online_q_and_target_value():
    next_logits = torch.log(torch.tensor([[0.5, 0.3, 0.2], [0.5, 0.3, 0.2]]))
    next_q = torch.tensor([[1.0, 5.0, 10.0], [1.0, 5.0, 10.0]])  # a'=2 is best but not allowed -> a'=1
    next_q_target = torch.tensor([[2.0, 3.0, 7.0], [2.0, 3.0, 7.0]])
    reward = torch.tensor([0.0, 1.0])
    done = torch.tensor([0.0, 1.0])
    y = L.bcq_target(reward, done, next_logits, next_q, next_q_target, gamma=0.9, beta=0.5)
    assert y.tolist() == pytest.approx([0.9 * 3.0, 1.0])
    assert not y.requires_grad


def test_bcq_target_with_beta_zero_is_double_q_max():
    next_logits = torch.zeros(1, 3)
    y = L.bcq_target(torch.zeros(1), torch.zeros(1), next_logits, torch.tensor([[1.0, 5.0, 10.0]]),
                     torch.tensor([[2.0, 3.0, 7.0]]), gamma=0.5, beta=0.0)
    assert y.item() == pytest.approx(3.5)


def test_bcq_loss_is_huber_on_taken_action():
    q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], requires_grad=True)
    actions = torch.tensor([2, 0])
    target = torch.tensor([3.5, 2.0])
    # |diff| = 0.5 -> 0.5 * 0.5^2 = 0.125;  |diff| = 2 -> 2 - 0.5 = 1.5
    loss = L.bcq_loss(q, actions, target)
    assert loss.item() == pytest.approx((0.125 + 1.5) / 2)
    loss.backward()
    assert q.grad[0, :2].abs().sum() == 0 and q.grad[0, 2] != 0  # only Q(s, a_taken) is trained


def test_logit_regularisation():
    logits = torch.tensor([[1.0, 2.0], [3.0, 0.0]])
    assert L.logit_regularisation(logits).item() == pytest.approx(0.01 * 3.5)


def test_temporal_coherence_loss_prefers_later_frames():
    assert L.temporal_coherence_loss(torch.tensor([1.0]), torch.tensor([0.0])).item() == pytest.approx(
        math.log(1 + math.exp(-1))
    )
    right = L.temporal_coherence_loss(torch.tensor([2.0]), torch.tensor([-2.0]))
    wrong = L.temporal_coherence_loss(torch.tensor([-2.0]), torch.tensor([2.0]))
    assert right < math.log(2) < wrong


def test_sample_frame_pairs_are_ordered_and_in_range():
    g = torch.Generator().manual_seed(0)
    n = torch.tensor([2, 5, 30])
    rows, pos = L.sample_frame_pairs(n, 200, generator=g)
    assert rows.shape == (600,) and pos.shape == (600, 2)
    assert (pos[:, 0] < pos[:, 1]).all()
    assert (pos[:, 1] < n[rows]).all() and (pos >= 0).all()
    # with 2 frames the only pair is (0, 1)
    assert (pos[rows == 0] == torch.tensor([0, 1])).all()


def test_masked_losses_ignore_the_padded_steps():
    torch.manual_seed(0)
    logits, q, term = torch.randn(2, 4, 9), torch.randn(2, 4, 9), torch.randn(2, 4, 2)
    actions, done = torch.randint(0, 9, (2, 4)), torch.zeros(2, 4)
    done[:, -1] = 1
    target = torch.randn(2, 4)
    valid = torch.tensor([[True] * 4, [False, False, True, True]])
    real = valid.reshape(-1)
    flat = lambda x: x.reshape(8, *x.shape[2:])[real][None]  # noqa: E731 - only the real steps, as one row
    m = valid.float()
    assert L.action_loss(logits, actions, m).item() == pytest.approx(L.action_loss(flat(logits), flat(actions)).item())
    assert L.termination_loss(term, done, m).item() == pytest.approx(L.termination_loss(flat(term), flat(done)).item())
    assert L.bcq_loss(q, actions, target, m).item() == pytest.approx(L.bcq_loss(flat(q), flat(actions), flat(target)).item())
    assert L.logit_regularisation(logits, 1.0, m).item() == pytest.approx(L.logit_regularisation(flat(logits), 1.0).item())
    assert L.masked_mean(torch.arange(4.0), None).item() == 1.5
