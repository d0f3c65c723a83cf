"""AnchorPlanner: shapes, candidate subsets, chunking, masking, presets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from r2lpl.model import anchors, features, planner

import test_features as tf

TINY = planner.PlannerConfig.preset("tiny")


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
