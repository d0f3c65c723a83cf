"""Round diagnostics (model.diagnostics) on small inputs built in code: the stored response,
tie-aware top-1 and pick distance, entropies, and the deterministic scenario hold-out."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from r2lpl.model import diagnostics, losses

import lpl_fixtures as fx


class _FixedPolicy(torch.nn.Module):
    """Logits from a table (S, K) by sample: row i of a forward is the sample whose first
    ego-dynamics value is i (set by the test)."""

    def __init__(self, table: torch.Tensor, poses: np.ndarray) -> None:
        super().__init__()
        self.table = table
        self.register_buffer("anchor_poses", torch.as_tensor(poses, dtype=torch.float32))

    def forward(self, feats, candidates=None):
        z = self.table[torch.as_tensor(feats.ego_dynamics[:, 0]).long()]  # (B, K)
        return z if candidates is None else z.gather(1, candidates)


def _indexed(sample_set):
    dyn = np.array(sample_set.features.ego_dynamics, copy=True)
    dyn[:, 0] = np.arange(sample_set.size)
    return dataclasses.replace(sample_set, features=dataclasses.replace(sample_set.features, ego_dynamics=dyn))


def test_top1_counts_any_tied_best_anchor_and_pick_distance_is_to_the_expert_future() -> None:
    lib = fx.tiny_library()
    s = _indexed(fx.random_samples(3, lib, 0))
    ids = np.full((3, 6), -1, np.int64)
    ids[:, :3] = [[5, 6, 7], [5, 6, 7], [5, 6, 7]]
    scores = np.zeros((3, 6), np.float32)
    scores[:, :3] = [0.8, 0.8, 0.3]  # anchors 5 and 6 tie for y*
    future = np.repeat(lib.poses[5][None].astype(np.float32), 3, axis=0)
    s = dataclasses.replace(s, target_ids=ids, target_scores=scores, expert_future=future)
    table = torch.zeros(3, lib.size)
    table[0, 5] = table[1, 6] = table[2, 7] = 5.0  # picks: 5 (best), 6 (tied best), 7 (worse)
    f = diagnostics.pick_figures(_FixedPolicy(table, lib.poses), s, positive_margin=0.05)
    assert f.top1 == pytest.approx(2 / 3)
    expected = np.mean([np.linalg.norm(lib.poses[a, :, :2] - lib.poses[5, :, :2], axis=-1).mean() for a in (5, 6, 7)])
    assert f.pick_distance_m == pytest.approx(expected, rel=1e-5)
    got_ids, logits = diagnostics.policy_response(_FixedPolicy(table, lib.poses), s)
    assert got_ids.tolist() == ids.tolist()
    np.testing.assert_allclose(logits[:, :3], table.numpy()[:, [5, 6, 7]])
    assert (logits[:, 3:] == 0).all()
    # the stored response, replayed against the same policy, costs nothing
    z = torch.from_numpy(logits).double()
    assert losses.der_loss(z, z, torch.from_numpy(got_ids >= 0)).abs().max().item() < 1e-12


def test_pick_in_positives_counts_any_pick_within_the_margin_and_score_ratio_is_y_over_y_star() -> None:
    lib = fx.tiny_library()
    s = _indexed(fx.random_samples(4, lib, 2))
    ids = np.full((4, 5), -1, np.int64)
    ids[:, :3] = [3, 4, 8]
    scores = np.zeros((4, 5), np.float32)
    scores[:, :3] = [0.8, 0.7, 0.2]  # P with margin 0.15: {3, 4}; without a margin: {3, 4, 8}
    s = dataclasses.replace(s, target_ids=ids, target_scores=scores)
    table = torch.zeros(4, lib.size)
    table[0, 3] = table[1, 4] = table[2, 8] = table[3, 9] = 5.0  # best, in P, below the margin, not stored
    policy = _FixedPolicy(table, lib.poses)
    f = diagnostics.pick_figures(policy, s, positive_margin=0.15)
    assert f.top1 == pytest.approx(1 / 4)
    assert f.in_positives == pytest.approx(2 / 4)
    assert f.score_ratio == pytest.approx((1.0 + 0.7 / 0.8 + 0.2 / 0.8 + 0.0) / 4)
    assert diagnostics.pick_figures(policy, s, positive_margin=None).in_positives == pytest.approx(3 / 4)
    # a set without a positive gives no figures
    empty = dataclasses.replace(s, target_scores=np.zeros_like(scores))
    assert diagnostics.pick_figures(policy, empty, positive_margin=0.15) == diagnostics.PickFigures()


def test_entropies_are_log_of_the_tied_dimensions() -> None:
    lib = fx.tiny_library()
    s = fx.random_samples(2, lib, 1)
    ids = np.array([[1, 2, 3, -1], [4, 5, -1, -1]], np.int64)
    scores = np.array([[0.6, 0.6, 0.2, 0.0], [0.5, 0.1, 0.0, 0.0]], np.float32)
    s = dataclasses.replace(s, target_ids=ids, target_scores=scores)
    h, count = diagnostics.mean_target_entropy(s, positive_margin=0.05)
    assert h == pytest.approx(math.log(2) / 2) and count == 1.5  # {1, 2} and {4}
    assert diagnostics.mean_response_entropy(ids, np.zeros((2, 4)), eps_d=1.0) == pytest.approx(
        (math.log(3) + math.log(2)) / 2)


def test_the_hold_out_is_deterministic_about_the_share_and_salted_by_round() -> None:
    ids = np.array([f"scenario-{i}" for i in range(2000)])
    a = diagnostics.held_out_scenarios(ids, 0.1, "round=1")
    assert (a == diagnostics.held_out_scenarios(ids[::-1], 0.1, "round=1")[::-1]).all()  # order-free
    assert 0.08 < a.mean() < 0.12
    b = diagnostics.held_out_scenarios(ids, 0.1, "round=2")
    assert (a != b).any()
    assert not diagnostics.held_out_scenarios(ids, 0.0, "round=1").any()
