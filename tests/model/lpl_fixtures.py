"""Tiny inputs for the LPL tests, built in code: an anchor library, a planner, random samples."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from r2lpl.model import anchors, features, planner, samples

NUM_ANCHORS = 24


def tiny_library(k: int = NUM_ANCHORS, seed: int = 0) -> anchors.AnchorLibrary:
    """The stop anchor plus k - 1 straight anchors at different speeds and lateral offsets."""
    t = anchors.ANCHOR_TIMES_S
    poses = [np.zeros((20, 3))]
    for i in range(1, k):
        v, y = 1.0 + (i % 8) * 1.5, 0.5 * (i // 8)
        poses.append(np.stack([v * t, y * t / t[-1], np.zeros_like(t)], -1))
    return anchors.AnchorLibrary.create(np.stack(poses), 0, {"k": k, "source": "test", "seed": seed})


def tiny_planner_config(k: int = NUM_ANCHORS) -> planner.PlannerConfig:
    base = planner.PlannerConfig.preset("tiny")
    feats = features.FeatureConfig(history_frames=3, max_agents=2, max_lanes=3, points_per_lane=4, max_static=1)
    return dataclasses.replace(base, num_anchors=k, hidden=16, features=feats)


def tiny_model(library: anchors.AnchorLibrary, seed: int = 0) -> planner.AnchorPlanner:
    torch.manual_seed(seed)
    return planner.AnchorPlanner(tiny_planner_config(library.size), torch.from_numpy(library.poses))


def random_samples(num: int, library: anchors.AnchorLibrary, seed: int, width: int = 6, prefix: str = "s",
                   scenario_types: tuple[str, ...] = ("a", "b")) -> samples.SampleSet:
    """``num`` samples with random features (tiny config) and ``width`` random positive targets each."""
    rng = np.random.default_rng(seed)
    fc = tiny_planner_config(library.size).features
    b, t, a, l_, p, s = num, fc.history_frames, fc.max_agents, fc.max_lanes, fc.points_per_lane, fc.max_static

    def f(*shape):
        return rng.normal(size=shape).astype(np.float32)
    feats = features.SceneFeatures(
        ego_history=f(b, t, 6), ego_history_mask=np.ones((b, t), bool), ego_dynamics=f(b, 3),
        agents=f(b, a, t, 6), agents_mask=rng.random((b, a, t)) < 0.8, agent_type=rng.integers(0, 3, (b, a)),
        agent_size=np.abs(f(b, a, 2)) + 1, agent_valid=rng.random((b, a)) < 0.8,
        lanes=f(b, l_, p, 4), lane_valid=np.ones((b, l_), bool), lane_route=rng.random((b, l_)) < 0.5,
        lane_speed_limit=np.abs(f(b, l_)) * 10, lane_speed_limit_valid=np.ones((b, l_), bool),
        lane_light=rng.integers(0, 5, (b, l_)), lane_connector=np.zeros((b, l_), bool),
        static=f(b, s, 4), static_size=np.abs(f(b, s, 2)), static_type=rng.integers(0, 4, (b, s)),
        static_valid=np.zeros((b, s), bool))
    ids = np.stack([rng.choice(library.size, width, replace=False) for _ in range(b)]).astype(np.int64)
    scores = rng.uniform(0.1, 1.0, (b, width)).astype(np.float32)
    return samples.SampleSet(
        feats, ids, scores, np.array([f"{prefix}{i // 3}" for i in range(b)]),
        np.array([scenario_types[i % len(scenario_types)] for i in range(b)]), np.arange(b, dtype=np.int64) % 3 * 10,
        rng.normal(size=(b, 7)), np.zeros((b, 20, 3), np.float32), library_id=library.id)
