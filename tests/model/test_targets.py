"""Anchor scores Q and the expert-state targets of METHOD.md §3 on a hand-built straight road."""

from __future__ import annotations

import numpy as np
import pytest

import scenes
from r2lpl.model import anchors, targets
from r2lpl.sim import controller, maps, scorer

T = anchors.ANCHOR_TIMES_S  # (20,) [s]
CAR_X = 70.0  # [m] centre of the stopped car on lane0; its rear at 67.75 m


def straight_anchor(speed_mps: float, decel_mps2: float = 0.0, y_m: float = 0.0) -> np.ndarray:
    """(20, 3) ego-frame anchor along +x: constant speed, or braking to a stop; y offset ramps in."""
    stop_s = speed_mps / decel_mps2 if decel_mps2 > 0 else np.inf
    t = np.minimum(T, stop_s)
    x = speed_mps * t - 0.5 * decel_mps2 * t ** 2
    return np.stack([x, y_m * T / T[-1], np.zeros_like(T)], -1)


@pytest.fixture(scope="module")
def scene():
    sc = scenes.straight_scenario(speed_mps=10.0, others=[dict(x=CAR_X, y=0.0, speed=0.0)])
    road = maps.RoadMap(scenes.straight_map())
    t = sc.current_step
    state = controller.initial_state_from_track(sc.tracks.map(lambda a: a[:1, :t + 1]))[0]  # (7,)
    objects = sc.tracks.map(lambda a: a[1:, t:t + 81])  # others from now, 8 s
    return dict(road=road, route=road.reference_path(["lane0"]), state=state, objects=objects,
                categories=sc.categories[1:])


@pytest.fixture(scope="module")
def library() -> anchors.AnchorLibrary:
    # 0 stop, 1 keep 10 m/s (rams the car ahead), 2 brake at 3 m/s2 (stops 16.7 m on, front at
    # 38.54 + 16.7 + 4.05 = 59.3 m < 67.75 m), 3 keep 10 m/s into the left lane, 4 slow crawl
    poses = np.stack([np.zeros((20, 3)), straight_anchor(10.0), straight_anchor(10.0, 3.0),
                      straight_anchor(10.0, 0.0, 3.5), straight_anchor(1.0)])
    return anchors.AnchorLibrary.create(poses, 0, {"k": 5, "source": "test"})


def test_an_anchor_ramming_a_stopped_car_scores_zero_and_a_stopping_one_above_zero(scene, library) -> None:
    poses = anchors.to_map_frame(library.poses[None, 1:3], scene["state"][None, :3])[0]
    res = targets.score_anchors(scene["state"], poses, T, scene["objects"], scene["categories"], scene["road"],
                                scene["route"])
    assert res.components["no_at_fault_collision"].tolist() == [0.0, 1.0]
    assert res.q[0] == 0.0 and res.q[1] > 0.0
    # the plan as-is (no tracker) gives the same verdict
    res = targets.score_anchors(scene["state"], poses, T, scene["objects"], scene["categories"], scene["road"],
                                scene["route"], controller="none")
    assert res.q[0] == 0.0 and res.q[1] > 0.0


def test_objects_past_the_end_of_the_log_are_invalid_not_an_error(scene, library) -> None:
    short = scene["objects"].map(lambda a: a[:, :11])  # 1 s of log left
    poses = anchors.to_map_frame(library.poses[None, 1:3], scene["state"][None, :3])[0]
    res = targets.score_anchors(scene["state"], poses, T, short, scene["categories"], scene["road"], scene["route"])
    assert res.q.shape == (2,)


def test_rollout_many_equals_one_rollout_per_state(scene, library) -> None:
    states = np.stack([scene["state"], scene["state"] + np.array([5.0, 0.5, 0.02, -2.0, 0, 0, 0])])
    poses = anchors.to_map_frame(np.repeat(library.poses[None], 2, 0), states[:, :3])  # (2, 5, 20, 3)
    many = targets.rollout_many(states, poses, T, 40, 0.1)
    for i in range(2):
        one = scorer.rollout_candidates(states[i], poses[i], T, 40, 0.1)
        # A batch of one is the same computation on the same shapes: equal to the last bit.
        alone = targets.rollout_many(states[i:i + 1], poses[i:i + 1], T, 40, 0.1)
        for field in ("poses", "speed", "accel"):
            np.testing.assert_array_equal(getattr(alone, field)[0], getattr(one, field), err_msg=field)
            # Two states stack 10 rows instead of 5: numpy's vectorised loops may round the
            # longer arrays differently on some CPUs (4.4e-16 measured on an AVX2-only AMD
            # EPYC), so the batch agrees within 1e-12, not bit for bit.
            np.testing.assert_allclose(getattr(many, field)[i], getattr(one, field), rtol=1e-12, atol=1e-12,
                                       err_msg=field)


def test_nearest_anchors_orders_by_mean_position_distance(library) -> None:
    expert = straight_anchor(9.0)  # between the crawl and 10 m/s, closest to 10 m/s straight
    ids = targets.nearest_anchors(expert, library, 3)
    d = targets.anchor_distances(expert, library.poses)
    assert ids.tolist() == [1, 3, 2]
    assert d[1] == pytest.approx(np.mean(1.0 * T))  # 1 m/s slower: mean gap of t [m]
    assert len(targets.nearest_anchors(expert, library, 99)) == library.size


def _targets(scene, library, futures, cfg):
    n = len(futures)
    objects = scene["objects"].map(lambda a: np.repeat(a[None], n, 0))
    return targets.expert_targets(np.repeat(scene["state"][None], n, 0), futures, objects,
                                  np.repeat(scene["categories"][None], n, 0), [scene["road"]] * n,
                                  [scene["route"]] * n, library, cfg)


def test_scorer_targets_are_q_of_the_nearest_anchors(scene, library) -> None:
    cfg = targets.TargetConfig(num_nearest=3)
    ids, y = _targets(scene, library, straight_anchor(10.0, 2.5)[None], cfg)
    assert ids.shape == (1, 3) and ids.dtype == np.int64 and y.dtype == np.float32
    assert ids[0].tolist() == [2, 1, 3]  # mean distances 1.4, 7.2, 7.5 m (crawl 11.7, stop 13.8)
    poses = anchors.to_map_frame(library.poses[ids[0]][None], scene["state"][None, :3])[0]
    q = targets.score_anchors(scene["state"], poses, T, scene["objects"], scene["categories"], scene["road"],
                              scene["route"]).q
    np.testing.assert_allclose(y[0], q, rtol=1e-6)
    assert y[0][ids[0] == 1] == 0.0  # ramming the car
    assert ids[0, np.argmax(y[0])] == 2  # the teacher brakes


def test_a_standing_still_expert_is_taught_the_stop_anchor(scene, library) -> None:
    cfg = targets.TargetConfig(num_nearest=3)
    crawl = straight_anchor(0.4)  # 0.8 m in 2 s: stands still
    assert targets.stands_still(np.stack([crawl, straight_anchor(0.6)]), cfg).tolist() == [True, False]
    for strategy in targets.STRATEGIES:
        ids, y = _targets(scene, library, crawl[None], targets.TargetConfig(num_nearest=3, strategy=strategy))
        assert ids[0].tolist() == [library.stop_index, -1, -1]
        assert y[0].tolist() == [targets.STAND_STILL_SCORE, 0.0, 0.0]


def test_distance_strategy_scores_fall_with_distance(scene, library) -> None:
    cfg = targets.TargetConfig(num_nearest=5, strategy="distance", distance_temperature_m=2.0)
    expert = straight_anchor(9.0)
    ids, y = _targets(scene, library, expert[None], cfg)
    d = targets.anchor_distances(expert, library.poses)[ids[0]]
    np.testing.assert_allclose(y[0], np.exp(-d / 2.0), rtol=1e-6)
    assert ids[0, 0] == 1 and np.all(np.diff(y[0]) <= 0)


def test_gaussian_strategy_is_the_soft_imitation_kernel_of_the_squared_distance(scene, library) -> None:
    cfg = targets.TargetConfig(num_nearest=5, strategy="gaussian", gaussian_sigma_m2=0.5)
    expert = straight_anchor(9.0)
    ids, y = _targets(scene, library, expert[None], cfg)
    d = targets.anchor_distances(expert, library.poses)[ids[0]]
    np.testing.assert_allclose(y[0], np.exp(-d**2 / 0.5), rtol=1e-5, atol=1e-37)  # float32 underflows to 0
    assert ids[0, 0] == 1 and np.all(np.diff(y[0]) <= 0)
    # sharper than "distance" (exp(-d / 1 m)) beyond 0.5 m, flatter within it
    far, near = np.array([2.0]), np.array([0.25])
    dist_cfg = targets.TargetConfig(strategy="distance")
    assert targets.distance_kernel(far, cfg) < targets.distance_kernel(far, dist_cfg)
    assert targets.distance_kernel(near, cfg) > targets.distance_kernel(near, dist_cfg)


def test_bad_configs_are_refused() -> None:
    with pytest.raises(ValueError, match="strategy"):
        targets.TargetConfig(strategy="nearest")
    with pytest.raises(ValueError, match="num_nearest"):
        targets.TargetConfig(num_nearest=0)
    with pytest.raises(ValueError, match="gaussian_sigma_m2"):
        targets.TargetConfig(gaussian_sigma_m2=0.0)
