"""Anchor library: expert futures, k-means, frames, storage."""

from __future__ import annotations

import numpy as np
import pytest

from r2lpl.model import anchors
from r2lpl.sim import types

import scenes


def clustered_futures(seed: int = 0, per: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Well-separated clusters: straight at 3 speeds, a left and a right curve; plus stops."""
    rng = np.random.default_rng(seed)
    t = anchors.ANCHOR_TIMES_S
    centres = []
    for v in (3.0, 8.0, 14.0):
        centres.append(np.stack([v * t, 0 * t, 0 * t], -1))
    for sign in (1.0, -1.0):
        yaw = sign * 0.2 * t  # [rad] at 0.2 rad/s
        centres.append(np.stack([8.0 * t, sign * 0.1 * 8.0 * t ** 2, yaw], -1))
    centres = np.stack(centres)  # (5, 20, 3)
    pts = [c + rng.normal(0, 0.05, (per,) + c.shape) for c in centres]
    pts.append(np.zeros((per, 20, 3)))  # standing still
    return np.concatenate(pts).astype(np.float32), centres


def test_kmeans_recovers_separated_clusters_and_keeps_stop_anchor() -> None:
    futures, centres = clustered_futures()
    lib = anchors.build_anchor_library(futures, k=6, seed=0)
    assert lib.poses.shape == (6, 20, 3) and lib.poses.dtype == np.float32
    assert not lib.poses[lib.stop_index].any()
    others = np.delete(lib.poses, lib.stop_index, axis=0)
    # each true centre is matched by exactly one anchor within the noise
    d = np.abs(others[:, None] - centres[None]).max(axis=(2, 3))  # (5, 5)
    assert (d.min(0) < 0.1).all() and len(set(d.argmin(0))) == 5
    assert lib.params == {"k": 6, "seed": 0, "iterations": 50, "source": "expert_futures",
                          "num_futures": len(futures), "max_futures": anchors.MAX_KMEANS_FUTURES}


def test_kmeans_over_more_futures_than_the_cap_clusters_a_seeded_subset() -> None:
    rng = np.random.default_rng(3)
    futures = np.zeros((400, anchors.ANCHOR_STEPS, 3))
    futures[:, :, 0] = rng.uniform(1.0, 40.0, 400)[:, None] * np.linspace(0.05, 1.0, anchors.ANCHOR_STEPS)
    a = anchors.build_anchor_library(futures, 8, seed=1, max_futures=100)
    b = anchors.build_anchor_library(futures, 8, seed=1, max_futures=100)
    assert a.id == b.id and a.params["num_futures"] == 100
    assert anchors.build_anchor_library(futures, 8, seed=2, max_futures=100).id != a.id


def test_kmeans_is_deterministic_given_seed() -> None:
    futures, _ = clustered_futures()
    a = anchors.build_anchor_library(futures, k=12, seed=3)
    b = anchors.build_anchor_library(futures, k=12, seed=3)
    assert np.array_equal(a.poses, b.poses) and a.id == b.id
    c = anchors.build_anchor_library(futures, k=12, seed=4)
    assert c.id != a.id


def test_too_few_distinct_futures_is_refused() -> None:
    futures, _ = clustered_futures(per=1)
    with pytest.raises(ValueError, match="distinct"):
        anchors.build_anchor_library(futures, k=20)


def test_expert_futures_of_straight_scenes() -> None:
    sset = scenes.straight_set(2)
    fut = anchors.expert_futures(sset, stride_steps=5, include_agents=True)
    ego_only = anchors.expert_futures(sset, stride_steps=5, include_agents=False)
    # 171 steps, windows of 40 steps starting every 5 steps with start + 40 < 171 -> 27 per track
    assert ego_only.shape == (2 * 27, 20, 3)
    assert fut.shape == (4 * 27, 20, 3)
    # constant speed straight ahead: x = v t in the ego frame, y = heading = 0
    np.testing.assert_allclose(ego_only[0, :, 0], 8.0 * anchors.ANCHOR_TIMES_S, atol=1e-4)
    np.testing.assert_allclose(ego_only[:, :, 1:], 0.0, atol=1e-4)


def test_expert_futures_skip_partly_invalid_windows() -> None:
    s = scenes.straight_scenario(num_steps=60)
    s.tracks.valid[0, 30] = False
    fut = anchors.scenario_futures(s, stride_steps=5, include_agents=False)
    # starts 0, 5, 10, 15 (start + 40 < 60) all span step 30, even where it is not sampled
    assert len(fut) == 0


def test_frames_round_trip_and_known_values() -> None:
    rng = np.random.default_rng(1)
    ego = np.array([[10.0, -5.0, np.pi / 2], [0.0, 3.0, -2.0]])
    poses = rng.normal(0, 10, (2, 7, 20, 3))
    poses[..., 2] = types.wrap_angle(poses[..., 2])
    back = anchors.to_ego_frame(anchors.to_map_frame(poses, ego), ego)
    np.testing.assert_allclose(back, poses, atol=1e-9)
    one = anchors.to_map_frame(np.array([[[1.0, 0.0, 0.0]]]), ego[:1])  # 1 m ahead, heading north
    np.testing.assert_allclose(one[0, 0], [10.0, -4.0, np.pi / 2], atol=1e-12)


def test_save_load_round_trip_and_refusals(tmp_path) -> None:
    futures, _ = clustered_futures()
    lib = anchors.build_anchor_library(futures, k=6)
    path = tmp_path / "lib.npz"
    anchors.save_library(lib, path)
    back = anchors.load_library(path)
    assert back.id == lib.id and np.array_equal(back.poses, lib.poses)
    assert back.params == lib.params and back.stop_index == lib.stop_index

    tampered = dict(np.load(path, allow_pickle=False))
    tampered["poses"] = tampered["poses"] + 1e-3
    tampered["poses"][0] = 0.0
    bad = tmp_path / "bad.npz"
    np.savez(bad, **tampered)
    with pytest.raises(ValueError, match="bad.npz.*does not match"):
        anchors.load_library(bad)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz.*not a readable"):
        anchors.load_library(junk)
    del tampered["id"]
    np.savez(bad, **tampered)
    with pytest.raises(ValueError, match="missing field"):
        anchors.load_library(bad)


def test_blocked_assignment_equals_one_block(monkeypatch) -> None:
    futures, _ = clustered_futures()
    whole = anchors.build_anchor_library(futures, k=8, seed=1)
    monkeypatch.setattr(anchors, "_DIST_BLOCK", 37)  # 4 rows per block
    # other block shapes may round the distances differently on some CPUs; the assignments, and
    # so the centres, are the same
    np.testing.assert_allclose(anchors.build_anchor_library(futures, k=8, seed=1).poses, whole.poses,
                               rtol=1e-12, atol=1e-12)
