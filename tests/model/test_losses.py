"""The anchor-score loss (METHOD.md §3) on hand-computed cases, and the candidate subsets."""

from __future__ import annotations

import math

import pytest
import torch

from r2lpl.model import losses


def test_loss_matches_a_hand_computed_case() -> None:
    # z = [1, 2, 0, -1], y = [0.5, 0.25, 0, 0], eps = 1, lambda_kl = 0.1
    # teacher i* = 0 (largest y); q^Y = [2/3, 1/3] over the positives {0, 1}
    # log-sum-exp(z) = log(e + e^2 + 1 + e^-1) = log(11.4752...) = 2.44019...
    # -log q^θ_0 = 2.44019 - 1 = 1.44019
    # KL = 2/3 (log 2/3 - (1 - 2.44019)) + 1/3 (log 1/3 - (2 - 2.44019))
    #    = 2/3 (-0.40547 + 1.44019) + 1/3 (-1.09861 + 0.44019) = 0.68981 - 0.21947 = 0.47034
    # L = 1.44019 + 0.1 * 0.47034 = 1.48722
    lse = math.log(math.e + math.e ** 2 + 1 + math.e ** -1)
    kl = 2 / 3 * (math.log(2 / 3) - (1 - lse)) + 1 / 3 * (math.log(1 / 3) - (2 - lse))
    expected = (lse - 1) + 0.1 * kl
    assert expected == pytest.approx(1.48722, abs=1e-5)
    z = torch.tensor([[1.0, 2.0, 0.0, -1.0]], dtype=torch.float64)
    y = torch.tensor([[0.5, 0.25, 0.0, 0.0]], dtype=torch.float64)
    loss, teacher = losses.anchor_score_loss(z, y, torch.ones(1, 4, dtype=torch.bool), eps=1.0, lambda_kl=0.1)
    assert teacher.tolist() == [0]
    assert loss.item() == pytest.approx(expected, abs=1e-9)


def test_temperature_and_mask_restrict_the_softmax() -> None:
    # eps = 0.5 doubles the logits; the masked last candidate (a huge logit) must not count:
    # L = -log softmax([2, 4, 0])_0 + 0 (a single positive: q^Y = q^Y_0 = 1, KL = -log q^θ_0 * 1)
    z = torch.tensor([[1.0, 2.0, 0.0, 50.0]], dtype=torch.float64)
    y = torch.tensor([[0.9, 0.0, 0.0, 0.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False]])
    loss, teacher = losses.anchor_score_loss(z, y, mask, eps=0.5, lambda_kl=0.1)
    nll = math.log(math.e ** 2 + math.e ** 4 + 1) - 2
    assert teacher.tolist() == [0]
    assert loss.item() == pytest.approx(nll * 1.1, abs=1e-9)


def test_samples_without_a_positive_carry_no_loss_and_leave_the_mean() -> None:
    z = torch.tensor([[1.0, 2.0, 0.0], [3.0, -1.0, 0.5]], requires_grad=True)
    y = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.7, 0.0]])
    loss, teacher = losses.anchor_score_loss(z, y, torch.ones(2, 3, dtype=torch.bool))
    assert teacher.tolist() == [-1, 1]
    assert loss[0].item() == 0.0 and loss[1].item() > 0.0
    mean = losses.mean_over_valid(loss, teacher >= 0)
    assert mean.item() == pytest.approx(loss[1].item())
    mean.backward()
    assert torch.all(z.grad[0] == 0) and torch.any(z.grad[1] != 0)
    assert losses.mean_over_valid(loss[:1], teacher[:1] >= 0).item() == 0.0


def test_a_fully_masked_row_stays_finite() -> None:
    z = torch.zeros(1, 3, requires_grad=True)
    loss, teacher = losses.anchor_score_loss(z, torch.ones(1, 3), torch.zeros(1, 3, dtype=torch.bool))
    losses.mean_over_valid(loss, teacher >= 0).backward()
    assert teacher.tolist() == [-1] and torch.isfinite(z.grad).all()


def test_candidate_subsets_hold_every_target_and_the_teacher_and_are_deterministic() -> None:
    ids = torch.tensor([[5, 17, 3, -1], [40, -1, -1, -1], [-1, -1, -1, -1]])
    scores = torch.tensor([[0.2, 0.9, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    a = losses.candidate_subset(ids, 64, 8, torch.Generator().manual_seed(3), scores)
    b = losses.candidate_subset(ids, 64, 8, torch.Generator().manual_seed(3), scores)
    c = losses.candidate_subset(ids, 64, 8, torch.Generator().manual_seed(4), scores)
    assert a.shape == (3, 8) and torch.equal(a, b) and not torch.equal(a, c)
    assert a[0, 0].item() == 17 and a[1, 0].item() == 40  # the teacher first
    assert {5, 17, 3} <= set(a[0].tolist()) and 40 in a[1].tolist()
    for row in a:
        assert len(set(row.tolist())) == 8 and row.min() >= 0 and row.max() < 64
    y = losses.dense_candidate_targets(a, ids, scores, 64)
    assert y[0].sum().item() == pytest.approx(1.1) and y[2].sum().item() == 0.0
    assert y[0, 0].item() == pytest.approx(0.9)


def test_a_small_budget_keeps_positives_before_supervised_zeros() -> None:
    ids = torch.tensor([[1, 2, 3, 4, 5, 6]])
    scores = torch.tensor([[0.0, 0.0, 0.3, 0.0, 0.8, 0.1]])
    for seed in range(5):
        cand = losses.candidate_subset(ids, 10, 3, torch.Generator().manual_seed(seed), scores)
        assert cand[0, 0].item() == 5 and set(cand[0].tolist()) == {5, 3, 6}
    # fewer anchors than the budget: every anchor once
    cand = losses.candidate_subset(ids, 6 + 1, 256, torch.Generator().manual_seed(0), scores)
    assert sorted(cand[0].tolist()) == list(range(7))


def test_a_subset_full_of_positives_keeps_room_for_random_negatives() -> None:
    # a retrieved sample with 256 positives, C = 256 of K = 1024: without reserved room every
    # candidate is a positive and the policy never sees an anchor it should not drive
    ids = torch.arange(256)[None] * 4  # anchors 0, 4, ..., 1020
    scores = torch.linspace(0.1, 0.9, 256)[None].flip(1)  # anchor 0 best, y falling with the id
    plain = losses.candidate_subset(ids, 1024, 256, torch.Generator().manual_seed(0), scores)
    assert set(plain[0].tolist()) == set(ids[0].tolist())
    cand = losses.candidate_subset(ids, 1024, 256, torch.Generator().manual_seed(0), scores, num_negatives=128)
    row = cand[0].tolist()
    assert len(set(row)) == 256 and row[0] == 0  # the teacher first
    assert set(row[:128]) == set(ids[0, :128].tolist())  # the 128 best positives by y
    others = [a for a in row[128:] if a % 4 != 0]
    assert len(others) >= 0.7 * 128  # mostly unsupervised anchors (3 of 4 anchors are)
    y = losses.dense_candidate_targets(cand, ids, scores, 1024)
    assert torch.all(y[0, :128] > 0)
    assert torch.equal(y[0, 128:] > 0, torch.tensor([a % 4 == 0 for a in row[128:]]))  # drawn positives keep y
    # the reserve never exceeds half of C, and a C that covers every anchor is left whole
    half = losses.candidate_subset(ids, 1024, 256, torch.Generator().manual_seed(0), scores, num_negatives=500)
    assert set(half[0, :128].tolist()) == set(ids[0, :128].tolist())
    whole = losses.candidate_subset(ids[:, :8], 8 * 4, 64, torch.Generator().manual_seed(0), scores[:, :8], 128)
    assert sorted(whole[0].tolist()) == list(range(32))


# ----------------------------------------------------------------------------- margin and soft teacher


def test_the_margin_keeps_exactly_the_anchors_within_it_of_the_best() -> None:
    y = torch.tensor([[0.90, 0.86, 0.85, 0.849, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[0, 1] = False  # padding never counts, whatever its score
    pos = losses.loss_positives(y, mask, positive_margin=0.05)
    assert pos[0].tolist() == [True, False, True, False, False, False]  # 0.85 >= 0.90 - 0.05 > 0.849
    assert not pos[1].any()
    assert losses.loss_positives(y, mask, None)[0].tolist() == [True, False, True, True, False, True]


def test_tied_positives_get_equal_target_mass_and_the_smoothing_is_spread_over_them() -> None:
    y = torch.tensor([[0.8, 0.8, 0.4, 0.0]], dtype=torch.float64)
    pos = losses.loss_positives(y, torch.ones(1, 4, dtype=torch.bool), None)
    t = losses.positive_target(y, pos, label_smoothing=0.1)
    # (1 - 0.1) * [0.4, 0.4, 0.2] + 0.1 / 3
    assert t[0].tolist() == pytest.approx([0.9 * 0.4 + 0.1 / 3, 0.9 * 0.4 + 0.1 / 3, 0.9 * 0.2 + 0.1 / 3, 0.0])
    assert t.sum().item() == pytest.approx(1.0)
    # a policy that prefers either tied anchor pays the same soft loss; argmax CE does not
    z_a, z_b = torch.tensor([[3.0, 0.0, 0.0, 0.0]]), torch.tensor([[0.0, 3.0, 0.0, 0.0]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    soft = [losses.anchor_score_loss(z, y.float(), mask, teacher_target="soft", label_smoothing=0.1)[0].item()
            for z in (z_a, z_b)]
    hard = [losses.anchor_score_loss(z, y.float(), mask, teacher_target="argmax")[0].item() for z in (z_a, z_b)]
    assert soft[0] == pytest.approx(soft[1], abs=1e-6)
    assert hard[0] < hard[1] - 1.0


def test_the_soft_loss_matches_a_hand_computed_case() -> None:
    # z = [1, 2, 0], y = [0.5, 0.48, 0.1], margin 0.05 -> P = {0, 1}; ls = 0.2
    # q^Y = [0.5, 0.48] / 0.98; t = 0.8 q^Y + 0.1; CE = -sum t log q^θ; KL(q^Y || q^θ) over P
    z = torch.tensor([[1.0, 2.0, 0.0]], dtype=torch.float64)
    y = torch.tensor([[0.5, 0.48, 0.1]], dtype=torch.float64)
    lse = math.log(math.e + math.e ** 2 + 1)
    log_q = [1 - lse, 2 - lse]
    q_y = [0.5 / 0.98, 0.48 / 0.98]
    t = [0.8 * q + 0.1 for q in q_y]
    expected = -sum(a * b for a, b in zip(t, log_q)) + 0.1 * sum(q * (math.log(q) - lq) for q, lq in zip(q_y, log_q))
    loss, teacher = losses.anchor_score_loss(z, y, torch.ones(1, 3, dtype=torch.bool), 1.0, 0.1, 0.05, "soft", 0.2)
    assert teacher.tolist() == [0]
    assert loss.item() == pytest.approx(expected, abs=1e-9)


def test_target_entropy_is_log_of_the_positives_when_they_tie_and_nan_without_one() -> None:
    y = torch.tensor([[0.7, 0.7, 0.7, 0.1], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    h = losses.target_entropy(y, torch.ones(2, 4, dtype=torch.bool), positive_margin=0.05)
    assert h[0].item() == pytest.approx(math.log(3))
    assert math.isnan(h[1].item())


def test_a_policy_that_reproduces_the_stored_logits_has_zero_der_loss() -> None:
    u = torch.tensor([[2.0, -1.0, 0.5, 0.0]], dtype=torch.float64)  # stored logits, last dim padding
    mask = torch.tensor([[True, True, True, False]])
    assert losses.der_loss(u, u, mask).item() == pytest.approx(0.0, abs=1e-12)
    assert losses.der_loss(u + 3.0, u, mask).item() == pytest.approx(0.0, abs=1e-12)  # a shift changes nothing
    assert losses.der_loss(torch.zeros_like(u), u, mask).item() > 0.1


def test_a_positive_whose_target_share_underflows_adds_nothing_and_the_loss_stays_finite() -> None:
    logits = torch.tensor([[2.0, 0.5, -1.0, 0.0]], requires_grad=True)
    tiny = torch.tensor([[1.0, 1e-45, 0.0, 0.5]])  # 1e-45: a float32 subnormal, y / sum y underflows to 0
    mask = torch.ones_like(tiny, dtype=torch.bool)
    for target in ("argmax", "soft"):
        loss, teacher = losses.anchor_score_loss(logits, tiny, mask, teacher_target=target)
        assert torch.isfinite(loss).all() and teacher.tolist() == [0]
        without, _ = losses.anchor_score_loss(logits, torch.tensor([[1.0, 0.0, 0.0, 0.5]]), mask, teacher_target=target)
        torch.testing.assert_close(loss, without)
        (g,) = torch.autograd.grad(loss.sum(), logits)
        assert torch.isfinite(g).all()


def test_a_per_row_margin_gives_each_row_its_own_positives() -> None:
    y = torch.tensor([[0.9, 0.87, 0.5, 0.0], [0.9, 0.87, 0.5, 0.0]])
    mask = torch.ones_like(y, dtype=torch.bool)
    per_row = losses.loss_positives(y, mask, torch.tensor([[0.05], [float("inf")]]))
    assert per_row.tolist() == [[True, True, False, False], [True, True, True, False]]
    assert per_row[0].tolist() == losses.loss_positives(y[:1], mask[:1], 0.05)[0].tolist()
    assert per_row[1].tolist() == losses.loss_positives(y[1:], mask[1:], None)[0].tolist()
