"""AnchorPlanner: shapes, candidate subsets, chunking, masking, presets."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import pytest
import torch

from r2lpl.model import anchors, checkpoint, features, planner

import test_features as tf

TINY = planner.PlannerConfig.preset("tiny")
KEPT_BASE = pathlib.Path(planner.__file__).parents[1] / "pipeline" / "bases" / "cpu-base.pt"


def tiny_library(k: int = TINY.num_anchors, seed: int = 0) -> anchors.AnchorLibrary:
    """Anchors from synthetic futures: constant speed and yaw rate, plus standing still."""
    rng = np.random.default_rng(seed)
    t = anchors.ANCHOR_TIMES_S
    v = rng.uniform(0.5, 15.0, 400)[:, None]  # [m/s]
    w = rng.uniform(-0.3, 0.3, 400)[:, None]  # [rad/s]
    yaw = w * t
    x = np.where(np.abs(w) > 1e-6, v * np.sin(yaw) / np.where(w == 0, 1, w), v * t)
    y = np.where(np.abs(w) > 1e-6, v * (1 - np.cos(yaw)) / np.where(w == 0, 1, w), 0.0)
    fut = np.concatenate([np.stack([x, y, yaw], -1), np.zeros((20, 20, 3))])
    return anchors.build_anchor_library(fut, k=k, seed=seed, iterations=10)


def tiny_model(seed: int = 0, cfg: planner.PlannerConfig = TINY, lib=None) -> planner.AnchorPlanner:
    lib = lib or tiny_library(cfg.num_anchors)
    torch.manual_seed(seed)
    return planner.AnchorPlanner(cfg, torch.from_numpy(lib.poses)).eval()


def scene_features(cfg: planner.PlannerConfig = TINY, n: int = 3) -> features.SceneFeatures:
    obs = tf.first_observation([tf.rich_scenario(f"r{i}", seed=i) for i in range(n)], {"rich": tf.rich_map()})
    return features.build_features(obs, cfg.features)


@pytest.fixture(scope="module")
def feats() -> features.SceneFeatures:
    return scene_features()


def test_logits_shape_and_determinism(feats) -> None:
    a, b = tiny_model(0), tiny_model(0)
    with torch.no_grad():
        za, zb = a(feats.to_torch()), b(feats.to_torch())
    assert za.shape == (3, TINY.num_anchors) and za.dtype == torch.float32
    assert torch.equal(za, zb) and torch.isfinite(za).all()
    assert not torch.allclose(za[0], za[0, :1].expand_as(za[0]))  # anchors are told apart


def test_candidates_equal_gathered_full_logits(feats) -> None:
    m = tiny_model()
    gen = torch.Generator().manual_seed(0)
    cand = torch.randint(0, TINY.num_anchors, (3, 17), generator=gen)
    with torch.no_grad():
        full = m(feats.to_torch())
        sub = m(feats.to_torch(), candidates=cand)
    assert sub.shape == (3, 17)
    torch.testing.assert_close(sub, full.gather(1, cand), rtol=0, atol=1e-5)


def test_query_chunks_are_exact(feats) -> None:
    m = tiny_model()
    chunked = planner.AnchorPlanner(dataclasses.replace(TINY, query_chunk=3 * 10), m.anchor_poses).eval()
    chunked.load_state_dict(m.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(chunked(feats.to_torch()), m(feats.to_torch()), rtol=0, atol=1e-5)


def test_masked_entries_do_not_matter(feats) -> None:
    m = tiny_model()
    noisy = feats.to_numpy_dict()
    for key, mask in (("agents", "agents_mask"), ("lanes", "lane_valid"), ("static", "static_valid")):
        arr = noisy[key].copy()
        valid = noisy[mask]
        garbage = np.random.default_rng(0).normal(0, 100, arr.shape).astype(np.float32)
        m_b = valid.reshape(valid.shape + (1,) * (arr.ndim - valid.ndim))
        noisy[key] = np.where(m_b, arr, garbage)
    noisy = features.SceneFeatures.from_numpy_dict(noisy)
    with torch.no_grad():
        torch.testing.assert_close(m(noisy.to_torch()), m(feats.to_torch()), rtol=0, atol=1e-5)


def test_valid_tokens_first_keeps_the_valid_tokens_in_order_and_cuts_the_padding() -> None:
    memory = torch.arange(2 * 5, dtype=torch.float32).view(2, 5, 1).expand(2, 5, 3)
    valid = torch.tensor([[True, False, True, False, False], [False, True, True, True, False]])
    out, out_valid = planner.valid_tokens_first(memory, valid)
    assert out_valid.tolist() == [[True, True, False], [True, True, True]]
    assert out[..., 0].tolist() == [[0.0, 2.0, 1.0], [6.0, 7.0, 8.0]]


def test_occupied_slots_cut_only_the_slots_empty_in_every_scene(feats) -> None:
    f = feats.to_torch()
    cut = planner.occupied_slots(f)
    for valid_name, names in (("agent_valid", ("agents", "agent_type")), ("lane_valid", ("lanes", "lane_light")),
                              ("static_valid", ("static",))):
        valid, kept = getattr(f, valid_name), getattr(cut, valid_name)
        n = kept.shape[1]
        assert torch.equal(kept, valid[:, :n]) and not valid[:, n:].any()
        assert n == 0 or valid[:, n - 1].any()
        assert all(torch.equal(getattr(cut, k), getattr(f, k)[:, :n]) for k in names)
    assert cut.lane_valid.shape[1] < f.lane_valid.shape[1]  # the rich scenes leave lane slots empty
    assert torch.equal(cut.ego_history, f.ego_history)


@pytest.mark.parametrize("which", ["kept-cpu-base", "random-tiny"])
def test_inference_logits_equal_the_autograd_path_and_pick_the_same_anchors(which) -> None:
    """Without autograd the planner drops invalid tokens and decodes in cache-sized chunks; its
    logits match the autograd path (every token, one pass) within 1e-5, on the kept base and on a
    random planner, with noisy inputs, and the argmax picks are the same."""
    if which == "kept-cpu-base":
        m, _, _ = checkpoint.load_checkpoint(KEPT_BASE)
    else:
        m = tiny_model(3)
    m.eval()
    f = scene_features(m.cfg, n=4).to_numpy_dict()
    rng = np.random.default_rng(1)
    for key in ("agents", "lanes", "static", "ego_history"):
        f[key] = f[key] + rng.normal(0.0, 0.5, f[key].shape).astype(np.float32)
    f = features.SceneFeatures.from_numpy_dict(f).to_torch()
    cand = torch.randint(0, m.cfg.num_anchors, (4, 50), generator=torch.Generator().manual_seed(0))
    with torch.enable_grad():
        ref, ref_cand = m(f).detach(), m(f, cand).detach()
    with torch.inference_mode():
        fast, fast_cand = m(f), m(f, cand)
        _, compact_valid = m.encode_scene(f)
    full_tokens = 1 + m.cfg.features.max_agents + m.cfg.features.max_lanes + m.cfg.features.max_static
    assert compact_valid.shape[1] < full_tokens  # the scenes leave slots empty: tokens were dropped
    torch.testing.assert_close(fast, ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(fast_cand, ref_cand, rtol=0, atol=1e-5)
    assert torch.equal(fast.argmax(1), ref.argmax(1))


def test_kept_anchor_embeddings_follow_a_parameter_update(feats) -> None:
    m = tiny_model(2)
    f = feats.to_torch()
    with torch.no_grad():
        before = m(f)
        m.anchor_mlp.fc.weight.mul_(1.5)  # in place, as an optimiser step
        after = m(f)
    with torch.enable_grad():
        ref = m(f).detach()
    assert not torch.allclose(before, after, atol=1e-3)
    torch.testing.assert_close(after, ref, rtol=0, atol=1e-5)


def test_backward_on_candidates(feats) -> None:
    m = tiny_model().train()
    cand = torch.arange(8).repeat(3, 1)
    z = m(feats.to_torch(), candidates=cand)
    z.logsumexp(1).sum().backward()
    grads = [p.grad for p in m.parameters() if p.requires_grad]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_presets_and_config_errors() -> None:
    assert planner.PlannerConfig.preset("cpu").num_anchors == anchors.PRESET_K["cpu"]
    paper = planner.PlannerConfig.preset("paper")
    assert (paper.num_anchors, paper.hidden, paper.encoder_depth, paper.decoder_depth) == (4096, 256, 4, 8)
    with torch.device("meta"):  # size only: no memory, no init cost
        n = planner.AnchorPlanner(paper, torch.zeros(4096, 20, 3)).num_params()
    assert 12e6 < n < 25e6
    with pytest.raises(ValueError, match="unknown planner preset"):
        planner.PlannerConfig.preset("huge")
    with pytest.raises(ValueError, match="divisible"):
        planner.PlannerConfig(hidden=30, heads=4)
    with pytest.raises(ValueError, match="anchor poses"):
        planner.AnchorPlanner(TINY, torch.zeros(5, 20, 3))
    assert planner.PlannerConfig.from_dict(TINY.to_dict()) == TINY
