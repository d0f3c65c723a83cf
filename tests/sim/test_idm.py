"""IDM policy: hand-computed accelerations, the Euler step and path following."""

from __future__ import annotations

import math

import numpy as np

from r2lpl.sim import idm, paths

from test_agents import junction_road

CFG = idm.IDMConfig()


def _scalar_idm(v: float, gap: float, v_lead: float, v0: float) -> float:
    """The formula written out once more, one number at a time."""
    s_star = 1.0 + max(0.0, v * 1.5 + v * (v - v_lead) / (2.0 * math.sqrt(1.0 * 2.0)))
    interaction = 0.0 if math.isinf(gap) else (s_star / max(gap, 1.0)) ** 2
    return 1.0 * (1.0 - (v / v0) ** 4 - interaction)


def test_free_road_acceleration_is_a_max_times_one_minus_speed_ratio_to_the_fourth() -> None:
    v = np.array([0.0, 5.0, 10.0, 15.0, 20.0])
    a = idm.idm_acceleration(v, np.full(5, np.inf), np.zeros(5), np.full(5, 15.0))
    np.testing.assert_allclose(a, 1.0 * (1.0 - (v / 15.0) ** 4))


def test_acceleration_is_zero_at_the_equilibrium_gap() -> None:
    v = np.array([2.0, 8.0, 12.0])
    v0 = 15.0
    gap = idm.desired_gap(v, v) / np.sqrt(1.0 - (v / v0) ** 4)  # s* (v, v) = s0 + v T
    np.testing.assert_allclose(idm.desired_gap(v, v), 1.0 + 1.5 * v)
    np.testing.assert_allclose(idm.idm_acceleration(v, gap, v, np.full(3, v0)), 0.0, atol=1e-12)


def test_hand_computed_values() -> None:
    # v 10, gap 20, leader 5, v0 15: s* = 1 + 15 + 50 / (2 sqrt 2) = 33.678
    a = idm.idm_acceleration(10.0, 20.0, 5.0, 15.0)
    np.testing.assert_allclose(a, 1.0 - (10 / 15) ** 4 - (33.67767 / 20.0) ** 2, rtol=1e-6)
    # the gap is clamped at s0; behind a much faster leader s* stays s0 (standard IDM)
    np.testing.assert_allclose(idm.idm_acceleration(4.0, 0.2, 0.0, 10.0),
                               idm.idm_acceleration(4.0, 1.0, 0.0, 10.0))
    np.testing.assert_allclose(idm.desired_gap(10.0, 30.0), 1.0)


def test_vectorised_acceleration_equals_a_scalar_loop_on_random_inputs() -> None:
    rng = np.random.default_rng(0)
    v, v_lead, v0 = rng.uniform(0, 20, 500), rng.uniform(-5, 25, 500), rng.uniform(3, 20, 500)
    gap = np.where(rng.random(500) < 0.2, np.inf, rng.uniform(0, 120, 500))
    expect = [_scalar_idm(*args) for args in zip(v, gap, v_lead, v0)]
    np.testing.assert_allclose(idm.idm_acceleration(v, gap, v_lead, v0), expect, rtol=1e-12)


def test_target_speed_is_the_limit_or_ten_where_unknown() -> None:
    np.testing.assert_allclose(idm.target_speed(np.array([np.nan, 0.0, 12.0])), [10.0, 10.0, 12.0])


def test_euler_step_clips_acceleration_and_never_reverses() -> None:
    s, v = idm.longitudinal_step(np.zeros(3), np.array([10.0, 0.1, 5.0]), np.array([-10.0, -2.0, 3.0]), 0.1)
    np.testing.assert_allclose(v, [10.0 - 0.2, 0.0, 5.1])  # clip to [-2, 1] m/s^2, v >= 0
    np.testing.assert_allclose(s, [1.0, 0.01, 0.5])  # the devkit: s moves by the old speed
    s, v = idm.longitudinal_step(np.zeros(1), np.array([5.0]), np.array([3.0]), 0.1, semi_implicit=True)
    np.testing.assert_allclose(s, [0.51])


def test_lookahead_grows_with_speed_within_bounds() -> None:
    look = idm.lookahead_distance(np.linspace(0, 30, 31))
    assert (np.diff(look) >= 0).all()
    assert look[0] == idm.LOOKAHEAD_MIN_M and look[-1] == idm.LOOKAHEAD_MAX_M
    np.testing.assert_allclose(idm.lookahead_distance(np.array([8.0])),
                               2.0 * (1.0 + 12.0 + 64.0 / (2 * np.sqrt(2.0))))


def test_follow_path_advances_by_speed_times_dt_with_the_path_heading() -> None:
    road = junction_road()
    chains = [paths.lane_chain(road, road.lane_index["left"], 60.0)]  # r 20 arc, then north
    path = paths.paths_on_chains(chains, np.array([0, 0]), np.array([0.0, 30.0]), np.array([40.0, 40.0]))
    rows = np.array([0, 1])
    progress, speed, pose = idm.follow_path(path, rows, np.array([10.0, 39.5]), np.array([5.0, 8.0]),
                                            np.zeros(2), 0.1)
    np.testing.assert_allclose(progress, [10.5, 40.0])  # the second stops at its path's end
    np.testing.assert_allclose(speed, [5.0, 8.0])
    ang = 10.5 / 20.0 - np.pi / 2
    np.testing.assert_allclose(pose[0, :2], [100 + 20 * np.cos(ang), 20 + 20 * np.sin(ang)], atol=0.02)
    np.testing.assert_allclose(pose[0, 2], 10.5 / 20.0, atol=0.01)  # tangent of the arc
    np.testing.assert_allclose(pose[1], [120.0, 20.0 + 70.0 - 10 * np.pi, np.pi / 2], atol=0.02)
