"""The trajectory score Q (METRICS.md, last section) on hand-built candidates."""

from __future__ import annotations

import time

import numpy as np
import pytest

from r2lpl.sim import controller, maps, metrics, scorer, types

from test_metrics import DT, EGO_HALF_LENGTH, LANE_W, straight_road

V = types.ObjectCategory
R = types.EGO.rear_axle_to_center_m  # rear axle -> box centre [m]
STEPS = 40


@pytest.fixture(scope="module")
def road() -> maps.RoadMap:
    return straight_road(lanes=3, map_id="scorer-road")


@pytest.fixture(scope="module")
def route(road) -> maps.ReferencePath:
    return road.reference_path(["l0"])


def straight_candidates(speeds_mps: np.ndarray, y: float = 0.0, x0: float = 0.0, decel: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Rear-axle candidates along +x at dt .. 40 dt: constant speed, or braking at ``decel`` to a stop."""
    speeds_mps = np.asarray(speeds_mps, dtype=np.float64)
    t = DT * np.arange(1, STEPS + 1)
    decel = np.zeros_like(speeds_mps) if decel is None else np.asarray(decel, dtype=np.float64)
    speed = np.maximum(speeds_mps[:, None] - decel[:, None] * t, 0.0)
    x = x0 + np.cumsum(speed * DT, axis=1)
    poses = np.stack([x, np.full_like(x, y), np.zeros_like(x)], -1)
    return poses, speed


def stopped_car(x: float, y: float = 0.0) -> tuple[types.Trajectory, np.ndarray]:
    tr = types.Trajectory.zeros((1, STEPS))
    tr.x[:], tr.y[:], tr.length[:], tr.width[:], tr.valid[:] = x, y, 4.5, 2.0, True
    return tr, np.array([V.VEHICLE], dtype=np.int8)


def test_ramming_a_stopped_car_scores_zero_and_stopping_short_scores_above_zero(road, route) -> None:
    # car rear at x = 37.75. Candidate 0 keeps 10 m/s (front reaches 37.75 within 4 s); candidate 1
    # brakes at 3 m/s2 and stops after 16.7 m, its front at 1.46 + 16.7 + 2.59 = 20.7 m
    poses, speed = straight_candidates(np.array([10.0, 10.0]), decel=np.array([0.0, 3.0]))
    agents, cats = stopped_car(40.0)
    res = scorer.score_candidates(poses, speed, agents, cats, road, route)
    assert res.components["no_at_fault_collision"].tolist() == [0.0, 1.0]
    assert res.q[0] == 0.0
    assert res.q[1] > 0.0
    front_at_stop = poses[1, -1, 0] + R + EGO_HALF_LENGTH
    assert front_at_stop < 37.75


def test_the_best_progress_candidate_gets_full_progress_and_the_others_their_share(road, route) -> None:
    poses, speed = straight_candidates(np.array([2.0, 5.0, 10.0]))
    agents = types.Trajectory.zeros((0, STEPS))
    res = scorer.score_candidates(poses, speed, agents, np.zeros(0, np.int8), road, route)
    # progress from the first to the last pose: 39 steps of v * dt
    np.testing.assert_allclose(res.progress_m, 39 * DT * np.array([2.0, 5.0, 10.0]), atol=1e-6)
    np.testing.assert_allclose(res.components["progress"], [0.2, 0.5, 1.0], atol=1e-9)
    assert np.argmax(res.q) == 2


def test_progress_normalises_by_the_best_feasible_candidate_only(road, route) -> None:
    # the fastest candidate rams the car; the best feasible one (5 m/s) defines full progress
    poses, speed = straight_candidates(np.array([2.0, 5.0, 14.0]))
    agents, cats = stopped_car(60.0)
    res = scorer.score_candidates(poses, speed, agents, cats, road, route)
    assert res.components["no_at_fault_collision"][2] == 0.0
    np.testing.assert_allclose(res.components["progress"][:2], [0.4, 1.0], atol=1e-9)
    assert res.q[2] == 0.0


def test_when_no_feasible_candidate_moves_every_feasible_one_gets_full_progress() -> None:
    p = scorer.normalised_progress(np.array([0.05, 0.0, 3.0]), np.array([1.0, 1.0, 0.0]), 0.1)
    np.testing.assert_allclose(p, [1.0, 1.0, 0.0])


def test_q_is_the_multipliers_times_the_weighted_components(road, route) -> None:
    poses, speed = straight_candidates(np.linspace(0.0, 20.0, 9))  # 20 m/s exceeds the 15 m/s limit
    res = scorer.score_candidates(poses, speed, types.Trajectory.zeros((0, STEPS)), np.zeros(0, np.int8), road, route)
    c = res.components
    expected = (c["no_at_fault_collision"] * c["drivable_area"] * c["driving_direction"]
                * (5 * c["progress"] + 5 * c["ttc"] + 4 * c["speed_limit"] + 2 * c["comfort"]) / 16)
    np.testing.assert_allclose(res.q, expected)
    assert c["speed_limit"][-1] < 1.0 and c["speed_limit"][0] == 1.0
    assert ((res.q >= 0) & (res.q <= 1)).all()


def test_leaving_the_road_zeroes_q(road, route) -> None:
    poses, speed = straight_candidates(np.array([8.0, 8.0]))
    poses[1, :, 1] = np.linspace(0.0, -4.0, STEPS)  # drifts off the right edge (y = -1.75)
    poses[1, :, 2] = np.arctan2(-4.0 / (STEPS * DT), 8.0)
    res = scorer.score_candidates(poses, speed, types.Trajectory.zeros((0, STEPS)), np.zeros(0, np.int8), road, route)
    assert res.components["drivable_area"].tolist() == [1.0, 0.0]
    assert res.q[1] == 0.0


def _random_case(seed: int, num_cand: int = 24):
    rng = np.random.default_rng(seed)
    speeds = rng.uniform(0.0, 16.0, num_cand)
    poses, speed = straight_candidates(speeds, decel=rng.uniform(0.0, 4.0, num_cand))
    lateral = rng.uniform(-2.0, 2.0 * LANE_W + 2.0, num_cand)[:, None] * np.linspace(0.0, 1.0, STEPS)[None]
    poses[..., 1] = lateral
    poses[..., 2] = np.arctan2(np.gradient(lateral, DT, axis=1), np.maximum(speed, 0.5))
    n = 8
    t = DT * np.arange(1, STEPS + 1)
    agents = types.Trajectory.zeros((n, STEPS))
    for i in range(n):
        v, y = rng.uniform(0.0, 12.0), rng.choice([0.0, LANE_W, 2 * LANE_W])
        agents.x[i], agents.y[i] = rng.uniform(5.0, 60.0) + v * t, y
        agents.vx[i], agents.length[i], agents.width[i], agents.valid[i] = v, 4.5, 2.0, True
    cats = np.full(n, V.VEHICLE, dtype=np.int8)
    return poses, speed, agents, cats


def test_batched_q_components_equal_scoring_each_candidate_alone(road, route) -> None:
    poses, speed, agents, cats = _random_case(0)
    batch = scorer.score_candidates(poses, speed, agents, cats, road, route)
    assert 0 < (batch.q > 0).sum() < len(batch.q)  # feasible and infeasible candidates
    for c in range(len(poses)):
        alone = scorer.score_candidates(poses[c:c + 1], speed[c:c + 1], agents, cats, road, route)
        for name in ("no_at_fault_collision", "drivable_area", "driving_direction", "ttc", "speed_limit", "comfort"):
            assert alone.components[name][0] == batch.components[name][c], name
        assert alone.progress_m[0] == pytest.approx(batch.progress_m[c])
    multiplier = (batch.components["no_at_fault_collision"] * batch.components["drivable_area"]
                  * batch.components["driving_direction"])
    expected = scorer.normalised_progress(batch.progress_m, multiplier, 0.1)
    np.testing.assert_allclose(batch.components["progress"], expected)


def test_the_scorer_uses_the_episode_metrics_on_the_candidates(road, route) -> None:
    """Q's multipliers equal evaluate_episodes on the candidates as drives (same functions)."""
    poses, speed, agents, cats = _random_case(1, num_cand=6)
    res = scorer.score_candidates(poses, speed, agents, cats, road, route)
    c = len(poses)
    h = poses[..., 2]
    ego = types.Trajectory(*(a[:, None] for a in (
        poses[..., 0] + R * np.cos(h), poses[..., 1] + R * np.sin(h), h, speed * np.cos(h), speed * np.sin(h),
        np.full((c, STEPS), types.EGO.length_m), np.full((c, STEPS), types.EGO.width_m), np.ones((c, STEPS), bool))))
    slot = types.Trajectory.zeros((1, STEPS))
    objs = types.Trajectory(*(np.concatenate([getattr(slot, f), getattr(agents, f)])[None].repeat(c, 0)
                              for f in ("x", "y", "heading", "vx", "vy", "length", "width", "valid")))
    out = metrics.evaluate_episodes(metrics.EpisodeInputs(
        ego=ego, ego_speed=speed, ego_accel=None, agents=objs,
        categories=np.r_[V.EGO, cats][None].repeat(c, 0), expert=ego, maps=[road] * c, routes=[route] * c, dt=DT))
    for ours, theirs in (("no_at_fault_collision", "no_ego_at_fault_collisions"),
                         ("drivable_area", "drivable_area_compliance"),
                         ("driving_direction", "driving_direction_compliance"),
                         ("ttc", "time_to_collision_within_bound"), ("speed_limit", "speed_limit_compliance"),
                         ("comfort", "ego_is_comfortable")):
        np.testing.assert_array_equal(res.components[ours], out.values[theirs], err_msg=ours)


def test_rollout_without_controller_interpolates_the_plan() -> None:
    state = np.zeros(controller.NUM_STATES)
    state[controller.StateIndex.VELOCITY] = 10.0
    times = 0.2 * np.arange(1, 21)
    anchors = np.stack([10.0 * times, np.zeros(20), np.zeros(20)], -1)[None].repeat(3, 0)
    anchors[1, :, 0] *= 0.5  # 5 m/s
    out = scorer.rollout_candidates(state, anchors, times, STEPS, DT, controller="none")
    assert out.poses.shape == (3, STEPS, 3)
    np.testing.assert_allclose(out.poses[0, :, 0], 10.0 * DT * np.arange(1, STEPS + 1))
    np.testing.assert_allclose(out.speed[0], 10.0)
    np.testing.assert_allclose(out.speed[1, 1:], 5.0)  # the first step blends from the current pose


def test_rollout_with_the_lqr_tracks_a_straight_plan() -> None:
    state = np.zeros(controller.NUM_STATES)
    state[controller.StateIndex.VELOCITY] = 10.0
    times = 0.2 * np.arange(1, 21)
    anchors = np.stack([10.0 * times, np.zeros(20), np.zeros(20)], -1)[None].repeat(2, 0)
    out = scorer.rollout_candidates(state, anchors, times, STEPS, DT, controller="lqr")
    assert out.poses.shape == (2, STEPS, 3) and out.speed.shape == (2, STEPS)
    np.testing.assert_allclose(out.poses[:, :, 1], 0.0, atol=1e-6)
    # the plan ends at 4 s and holds its last pose: the tracker slows down for it towards the end
    np.testing.assert_allclose(out.speed[:, :25], 10.0, atol=0.1)
    assert out.speed[0, -1] < out.speed[0, 0]
    with pytest.raises(ValueError, match="controller"):
        scorer.rollout_candidates(state, anchors, times, STEPS, DT, controller="pid")


def test_score_candidates_timing_is_printed(road, route) -> None:
    """Not asserted: 1024 random candidates x 40 steps against 8 objects (run with -s)."""
    poses, speed, agents, cats = _random_case(2, num_cand=1024)
    scorer.score_candidates(poses, speed, agents, cats, road, route)
    t0 = time.perf_counter()
    scorer.score_candidates(poses, speed, agents, cats, road, route)
    print(f"\nscore_candidates C=1024 T=40 N=8: {1e3 * (time.perf_counter() - t0):.1f} ms")
