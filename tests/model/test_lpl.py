"""Lifelong policy learning (METHOD.md §6): L_DER and the round objective on hand-computed values,
determinism, the variant flags and the expert mix."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from r2lpl.model import losses, lpl, planner
from r2lpl.pipeline import config as config_lib

import lpl_fixtures as fx


@pytest.fixture(scope="module")
def data():
    lib = fx.tiny_library()
    return (lib, fx.random_samples(12, lib, 1), fx.random_samples(8, lib, 2, width=5, prefix="m"),
            fx.random_samples(20, lib, 3, prefix="e"))


def _weights(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


FAST = dict(epochs=2, batch_size=5, lr=1e-3, min_lr=1e-4)


# ----------------------------------------------------------------------------- L_DER


def test_der_loss_matches_a_hand_computed_case() -> None:
    # u = [0.5, 0.25, (pad)], o = [1, 0, (pad 5)], eps_d = 1
    # p = softmax(u) = [e^.5, e^.25] / (e^.5 + e^.25);  q = softmax(o) = [e, 1] / (e + 1)
    # p = [sigmoid(0.25), 1 - .] = [0.56218, 0.43782], q = [sigmoid(1), 1 - .] = [0.73106, 0.26894]
    # KL(p || q) = 0.56218 ln(0.56218 / 0.73106) + 0.43782 ln(0.43782 / 0.26894)
    #            = 0.56218 (-0.26269) + 0.43782 (0.48730) = -0.14768 + 0.21335 = 0.0657
    zp = math.exp(0.5) + math.exp(0.25)
    p = [math.exp(0.5) / zp, math.exp(0.25) / zp]
    zq = math.e + 1.0
    q = [math.e / zq, 1.0 / zq]
    kl1 = sum(pi * (math.log(pi) - math.log(qi)) for pi, qi in zip(p, q))
    assert kl1 == pytest.approx(0.06569, abs=1e-4)
    # eps_d = 2 halves every value before the softmax
    zp2, zq2 = math.exp(0.25) + math.exp(0.125), math.exp(0.5) + 1.0
    p2, q2 = [math.exp(0.25) / zp2, math.exp(0.125) / zp2], [math.exp(0.5) / zq2, 1.0 / zq2]
    kl2 = sum(pi * (math.log(pi) - math.log(qi)) for pi, qi in zip(p2, q2))
    o = torch.tensor([[1.0, 0.0, 5.0], [3.0, 3.0, 3.0], [0.2, 0.1, 0.0]], dtype=torch.float64)
    u = torch.tensor([[0.5, 0.25, 9.0], [0.1, 0.7, 0.2], [0.2, 0.1, 0.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, False], [False, False, False], [True, True, True]])
    out = losses.der_loss(o, u, mask, eps_d=1.0)
    assert out[0].item() == pytest.approx(kl1, abs=1e-12)  # the padded dimension is ignored
    assert out[1].item() == 0.0  # no stored dimension: no loss
    assert out[2].item() == pytest.approx(0.0, abs=1e-12)  # same response: KL 0
    assert losses.der_loss(o, u, mask, eps_d=2.0)[0].item() == pytest.approx(kl2, abs=1e-12)
    g = o.clone().requires_grad_(True)
    losses.der_loss(g, u, mask).sum().backward()
    assert torch.isfinite(g.grad).all() and g.grad[1].abs().sum() == 0


def test_the_objective_weights_the_four_terms_as_method_6() -> None:
    # L = 1.0 + 1.0 * 2.0 + 0.25 * 0.4 + 0.25 * 3.0 = 3.85
    one = losses.lpl_objective(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(0.4), torch.tensor(3.0))
    assert one.item() == pytest.approx(3.85)
    assert losses.lpl_objective(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(0.4), torch.tensor(3.0),
                                lambda_rep=0.5, lambda_der=1.0, lambda_e=0.0).item() == pytest.approx(2.4)


@pytest.mark.parametrize("loss_form", [
    {"positive_margin": None, "teacher_target": "argmax"},  # METHOD.md §3 as written
    {"positive_margin": 0.05, "teacher_target": "soft", "label_smoothing": 0.2},  # ours (the defaults' form)
])
def test_the_first_step_loss_is_the_hand_assembled_replay_objective(data, loss_form) -> None:
    """With every sample in one step, every anchor a candidate (L_AS is then order-free) and lr 0,
    step 1's loss equals E_D L_AS + λ_rep E_M L_AS + λ_DER E_M L_DER + λ_E E_DE L_AS assembled
    here from full-K logits."""
    lib, new, mem, exp = data
    new, mem, exp = new.take(slice(0, 4)), mem.take(slice(0, 3)), exp.take(slice(0, 2))
    model = fx.tiny_model(lib)
    cfg = lpl.LPLConfig(epochs=1, batch_size=64, lr=0.0, min_lr=0.0, num_candidates=lib.size,
                        expert_mix_ratio=0.5, lambda_rep=0.7, lambda_der=0.3, lambda_e=0.4, eps_d=2.0, **loss_form)
    with torch.no_grad():
        model.eval()

        def l_as(s):
            z = model(s.features.to_torch())  # (B, K)
            y = losses.dense_candidate_targets(torch.arange(lib.size).expand(s.size, -1),
                                               torch.from_numpy(s.target_ids), torch.from_numpy(s.target_scores),
                                               lib.size)
            return losses.anchor_score_loss(z, y, torch.ones_like(y, dtype=torch.bool), 1.0, 0.1, cfg.positive_margin,
                                            cfg.teacher_target, cfg.label_smoothing)[0].mean(), z
        e_new, _ = l_as(new)
        e_exp, _ = l_as(exp)
        e_mem, z_mem = l_as(mem)
        ids = torch.from_numpy(mem.target_ids)
        der = losses.der_loss(z_mem.gather(1, ids), torch.from_numpy(mem.target_scores), ids >= 0, 2.0).mean()
    expected = e_new + 0.7 * e_mem + 0.3 * der + 0.4 * e_exp
    res = lpl.train_round(model, new, mem, None, exp, cfg)
    h = res.history[0]
    assert res.steps == 1 and res.num_expert == 2
    assert h["loss_new"] == pytest.approx(e_new.item(), rel=1e-5)
    assert h["loss_replay"] == pytest.approx(e_mem.item(), rel=1e-5)
    assert h["loss_der"] == pytest.approx(der.item(), rel=1e-5)
    assert h["loss_expert"] == pytest.approx(e_exp.item(), rel=1e-5)
    assert h["loss"] == pytest.approx(expected.item(), rel=1e-5)


def test_the_objective_adds_the_expert_anchor_term_only_when_weighted() -> None:
    # 3.85 as above, + 0.5 * 2.0 with λ_ED = 0.5; the default λ_ED = 0 leaves METHOD.md's sum
    args = (torch.tensor(1.0), torch.tensor(2.0), torch.tensor(0.4), torch.tensor(3.0))
    assert losses.lpl_objective(*args, loss_expert_der=torch.tensor(2.0)).item() == pytest.approx(3.85)
    assert losses.lpl_objective(*args, loss_expert_der=torch.tensor(2.0),
                                lambda_expert_der=0.5).item() == pytest.approx(4.85)


def test_the_expert_anchor_term_starts_at_zero_and_holds_the_expert_states_to_the_starting_policy(data) -> None:
    """λ_ED's term is KL(softmax(o_{r-1}) ‖ softmax(o_θ)) at the expert rows' target anchors:
    0 on the first step (the policy is still π_{r-1}; the tiny planner has no dropout), positive
    once it has moved, and a round weighting it heavily ends closer to π_{r-1} there than one
    without it."""
    lib, new, mem, exp = data
    start = fx.tiny_model(lib)

    def expert_kl(model) -> float:
        ids = torch.from_numpy(exp.target_ids)
        with torch.no_grad():
            model.eval()
            o0 = start(exp.features.to_torch(), ids.clamp(min=0))
            o = model(exp.features.to_torch(), ids.clamp(min=0))
        return float(losses.der_loss(o, o0, ids >= 0).mean())

    cfg = dict(epochs=30, batch_size=64, lr=3e-3, min_lr=3e-3, expert_mix_ratio=1.0, use_memory=False)  # 1 step/epoch
    anchored = lpl.train_round(fx.tiny_model(lib), new, None, None, exp, lpl.LPLConfig(lambda_expert_der=20.0, **cfg))
    free = lpl.train_round(fx.tiny_model(lib), new, None, None, exp, lpl.LPLConfig(**cfg))
    assert anchored.num_expert > 0
    assert anchored.history[0]["loss_expert"] > 0  # every row in every step's batch
    assert anchored.history[0]["loss_expert_der"] == pytest.approx(0.0, abs=1e-6)
    assert any(h["loss_expert_der"] > 1e-4 for h in anchored.history[1:])
    assert all(h["loss_expert_der"] == 0.0 for h in free.history)  # off: not computed
    assert expert_kl(anchored.model) < 0.5 * expert_kl(free.model)


def test_the_expert_anchor_term_holds_the_expert_states_to_the_given_reference_policy(data) -> None:
    """expert_reference replaces the starting policy as λ_ED's o: a copy of the starting policy
    trains exactly as none (same weights); another policy (π_0 of a later round) makes the term
    positive from the first step, and a heavily weighted round ends closer to that policy at the
    expert rows' target anchors than to its own start."""
    lib, new, mem, exp = data
    cfg = lpl.LPLConfig(lambda_expert_der=20.0, epochs=30, batch_size=64, lr=3e-3, min_lr=3e-3,
                        expert_mix_ratio=1.0, use_memory=False)
    own = lpl.train_round(fx.tiny_model(lib), new, None, None, exp, cfg)
    copy = lpl.train_round(fx.tiny_model(lib), new, None, None, exp, cfg, expert_reference=fx.tiny_model(lib))
    assert all(torch.equal(a, b) for a, b in zip(_weights(own.model).values(), _weights(copy.model).values()))
    base = fx.tiny_model(lib, seed=7)
    held = lpl.train_round(fx.tiny_model(lib), new, None, None, exp, cfg, expert_reference=base)
    assert held.history[0]["loss_expert_der"] > 1e-3

    def expert_kl(model, reference) -> float:
        ids = torch.from_numpy(exp.target_ids)
        with torch.no_grad():
            model.eval()
            reference.eval()
            o0 = reference(exp.features.to_torch(), ids.clamp(min=0))
            o = model(exp.features.to_torch(), ids.clamp(min=0))
        return float(losses.der_loss(o, o0, ids >= 0).mean())

    assert expert_kl(held.model, base) < 0.5 * expert_kl(own.model, base)


def test_a_rounds_ego_state_dropout_replaces_the_planners_while_it_trains_only(data) -> None:
    """lpl.ego_state_dropout = 0 on a planner pretrained with dropout 1 trains exactly as a planner
    without dropout would (same weights), unlike leaving it unset; the planner keeps its own value."""
    lib, new, mem, exp = data

    def model(dropout: float):
        torch.manual_seed(0)
        cfg = dataclasses.replace(fx.tiny_planner_config(lib.size), ego_state_dropout=dropout)
        return planner.AnchorPlanner(cfg, torch.from_numpy(lib.poses))

    off = lpl.train_round(model(1.0), new, mem, None, exp, lpl.LPLConfig(ego_state_dropout=0.0, **FAST))
    plain = lpl.train_round(model(0.0), new, mem, None, exp, lpl.LPLConfig(**FAST))
    kept = lpl.train_round(model(1.0), new, mem, None, exp, lpl.LPLConfig(**FAST))
    w_off, w_plain, w_kept = _weights(off.model), _weights(plain.model), _weights(kept.model)
    assert all(torch.equal(w_off[k], w_plain[k]) for k in w_off)
    assert not all(torch.equal(w_off[k], w_kept[k]) for k in w_off)
    assert off.model.cfg.ego_state_dropout == 1.0


def test_expert_positives_all_drops_the_margin_for_the_expert_mix_only(data) -> None:
    """With expert_positives "all", step 1's expert term is the one without a margin and the new
    samples' term the one with it (lr 0, every sample in the step)."""
    lib, new, mem, exp = data

    def first_step(**over) -> dict:
        cfg = lpl.LPLConfig(epochs=1, batch_size=64, lr=0.0, min_lr=0.0, expert_mix_ratio=1.0, use_memory=False,
                            teacher_target="soft", **over)
        return lpl.train_round(fx.tiny_model(lib), new, None, None, exp, cfg).history[0]

    both = first_step(positive_margin=0.05, expert_positives="all")
    with_margin, without = first_step(positive_margin=0.05), first_step(positive_margin=None)
    assert both["loss_expert"] == pytest.approx(without["loss_expert"], rel=1e-6)
    assert both["loss_new"] == pytest.approx(with_margin["loss_new"], rel=1e-6)
    assert with_margin["loss_expert"] != pytest.approx(without["loss_expert"], rel=1e-3)  # the margin matters here


# ----------------------------------------------------------------------------- determinism and h(x)


def test_the_same_seed_gives_identical_weights_and_difficulty_and_another_seed_does_not(data) -> None:
    lib, new, mem, exp = data
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        res = lpl.train_round(fx.tiny_model(lib), new, mem, None, exp, lpl.LPLConfig(seed=seed, **FAST))
        runs[name] = (_weights(res.model), res.difficulty)
    for k, v in runs["a"][0].items():
        assert torch.equal(v, runs["b"][0][k]), k
    np.testing.assert_array_equal(runs["a"][1], runs["b"][1])
    assert any(not torch.equal(v, runs["c"][0][k]) for k, v in runs["a"][0].items())


def test_difficulty_is_the_mean_l_as_seen_during_the_round(data) -> None:
    lib, new, mem, exp = data
    res = lpl.train_round(fx.tiny_model(lib), new, mem, None, exp, lpl.LPLConfig(**{**FAST, "epochs": 3}))
    sl = res.sample_losses
    assert np.all(res.visits == 3) and np.all(np.isfinite(res.difficulty))
    for i in range(new.size):
        rows = (sl.source == "new") & (sl.index == i)
        assert rows.sum() == 3 and np.all(sl.visits[rows] == 1)
        assert res.difficulty[i] == pytest.approx(sl.loss_as[rows].mean())
    # memory: replayed with a batch of 5 per step (3 steps an epoch over 8 samples): seen every epoch
    assert np.all(res.memory_visits == 3)
    m0 = (sl.source == "memory") & (sl.index == 0)
    assert res.memory_difficulty[0] == pytest.approx(sl.loss_as[m0].mean())
    assert np.all(np.isfinite(sl.loss_der[sl.source == "memory"]))
    assert np.all(np.isnan(sl.loss_der[sl.source != "memory"]))
    # a step budget that stops early leaves unseen new samples NaN
    short = lpl.train_round(fx.tiny_model(lib), new, None, None, None, lpl.LPLConfig(**{**FAST, "max_steps": 1}))
    assert int(np.isfinite(short.difficulty).sum()) == 5 and short.steps == 1


# ----------------------------------------------------------------------------- variants


def test_variant_flags_switch_their_terms_off(data) -> None:
    lib, new, mem, exp = data

    def run(**flags):
        return lpl.train_round(fx.tiny_model(lib), new, mem, None, exp, lpl.LPLConfig(**FAST, **flags))
    full = run()
    assert all(h["loss_der"] > 0 and h["loss_replay"] > 0 for h in full.history)
    assert any(h["loss_expert"] > 0 for h in full.history)  # 3 expert samples among 15: not in every batch
    no_mem = run(use_memory=False)  # neither memory term: λ_DER's term is zero too
    assert all(h["loss_der"] == 0 and h["loss_replay"] == 0 for h in no_mem.history)
    assert "memory" not in set(no_mem.sample_losses.source) and no_mem.num_memory == 0
    no_der = run(use_der=False)
    assert all(h["loss_der"] == 0 and h["loss_replay"] > 0 for h in no_der.history)
    assert np.all(np.isnan(no_der.sample_losses.loss_der))
    no_exp = run(use_expert_mix=False)
    assert len(no_exp.expert_index) == 0 and all(h["loss_expert"] == 0 for h in no_exp.history)
    # R²-style SFT with memory and expert given trains exactly as with neither given
    sft = lpl.train_round(fx.tiny_model(lib), new, mem, None, exp, lpl.LPLConfig(**config_lib.variant_values("r2-sft")["lpl"], **FAST))
    bare = lpl.train_round(fx.tiny_model(lib), new, None, None, None, lpl.LPLConfig(**FAST))
    for k, v in _weights(sft.model).items():
        assert torch.equal(v, _weights(bare.model)[k]), k
    with pytest.raises(ValueError, match="unknown variant"):
        config_lib.variant_values("nope")


def test_expert_log_sft_trains_on_the_expert_samples_only(data) -> None:
    lib, new, mem, exp = data
    cfg = lpl.LPLConfig(**config_lib.variant_values("expert-sft")["lpl"], **FAST, expert_cap=7)
    res = lpl.train_round(fx.tiny_model(lib), None, mem, None, exp, cfg)
    assert set(res.sample_losses.source) == {"expert"} and res.num_new == 7 and res.num_memory == 0
    assert len(res.difficulty) == exp.size and int(np.isfinite(res.difficulty).sum()) == 7
    assert all(h["loss_expert"] == 0 and h["loss_new"] > 0 for h in res.history)  # D itself: weight 1
    with pytest.raises(ValueError, match="expert_only"):
        lpl.train_round(fx.tiny_model(lib), new, None, None, None, cfg)


def test_expert_mix_honours_ratio_and_cap(data) -> None:
    lib, new, mem, exp = data
    cfg = lpl.LPLConfig()
    assert lpl.expert_mix_size(10, 100, cfg) == 3  # 0.25 x 10 = 2.5, half up
    assert lpl.expert_mix_size(1000, 100, cfg) == 100  # no more than available
    assert lpl.expert_mix_size(100_000, 50_000, cfg) == 20_000  # the paper's cap
    assert lpl.expert_mix_size(10, 100, dataclasses.replace(cfg, expert_cap=2)) == 2
    assert lpl.expert_mix_size(10, 100, dataclasses.replace(cfg, use_expert_mix=False)) == 0
    # 12 new samples x 0.25 = 3 expert samples, the same draw for the same seed, positives only
    gone = dataclasses.replace(exp, target_scores=np.where(np.arange(exp.size)[:, None] < 10, 0.0,
                                                           exp.target_scores).astype(np.float32))
    pick = lpl.expert_subsample(gone, new.size, cfg)
    assert len(pick) == 3 and np.all(pick >= 10) and np.all(np.diff(pick) > 0)
    np.testing.assert_array_equal(pick, lpl.expert_subsample(gone, new.size, cfg))
    res = lpl.train_round(fx.tiny_model(lib), new, None, None, exp, lpl.LPLConfig(**FAST, expert_cap=2))
    assert res.num_expert == 2 and len(res.expert_index) == 2
    seen = set(res.sample_losses.index[res.sample_losses.source == "expert"].tolist())
    assert seen == set(res.expert_index.tolist())


def test_a_round_without_a_positive_target_is_refused(data) -> None:
    lib, new, _, _ = data
    empty = dataclasses.replace(new, target_scores=np.zeros_like(new.target_scores))
    with pytest.raises(ValueError, match="no new sample has a positive target"):
        lpl.train_round(fx.tiny_model(lib), empty, None, None, None, lpl.LPLConfig(**FAST))
