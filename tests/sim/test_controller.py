"""Tests for r2lpl.sim.controller: the two-stage ego controller of METRICS.md."""

from __future__ import annotations

import numpy as np
import pytest

from r2lpl.sim import controller, types

S = controller.StateIndex
DT_S = 0.1  # [s] simulation step
WHEEL_BASE_M = types.EGO.wheel_base_m


def _log(duration_s: float = 25.0, v0_mps: float = 5.0, v1_mps: float = 12.0, accel_time_s: float = 15.0,
         max_curvature: float = 1.0 / 30.0, s_curve_s: float = 15.0, fine_dt_s: float = 1e-3):
    """A smooth rear-axle log at 0.1 s: speed 5 -> 12 m/s and an S-curve of radius >= 30 m.

    Returns poses (T, 3), speed (T,), acceleration (T,), curvature (T,).
    """
    t = np.arange(0.0, duration_s + 1e-9, fine_dt_s)
    ramp = np.clip(t / accel_time_s, 0.0, 1.0)
    speed = v0_mps + (v1_mps - v0_mps) * 0.5 * (1.0 - np.cos(np.pi * ramp))
    accel = np.where(t < accel_time_s, (v1_mps - v0_mps) * 0.5 * np.pi / accel_time_s * np.sin(np.pi * ramp), 0.0)
    curvature = np.where(t < s_curve_s, max_curvature * np.sin(2.0 * np.pi * t / s_curve_s), 0.0)
    heading = np.concatenate([[0.0], np.cumsum(speed * curvature)[:-1] * fine_dt_s])
    x = np.concatenate([[0.0], np.cumsum(speed * np.cos(heading))[:-1] * fine_dt_s])
    y = np.concatenate([[0.0], np.cumsum(speed * np.sin(heading))[:-1] * fine_dt_s])
    every = int(round(DT_S / fine_dt_s))
    poses = np.stack([x, y, heading], axis=-1)[::every]
    return poses, speed[::every], accel[::every], curvature[::every]


def _state(x=0.0, y=0.0, heading=0.0, speed=0.0, accel=0.0, steering=0.0, steering_rate=0.0):
    return np.array([[x, y, heading, speed, accel, steering, steering_rate]], dtype=np.float64)


def _straight_plan(state, speed_mps, times_s):
    """Poses (1, H, 3) straight ahead of the ego at a constant speed."""
    heading = state[0, S.HEADING]
    dist = speed_mps * times_s
    return np.stack([state[0, S.X] + dist * np.cos(heading), state[0, S.Y] + dist * np.sin(heading),
                     np.full_like(times_s, heading)], axis=-1)[None]


def _distance_to_path(point, path_xy):
    """[m] distance from a point (2,) to the polyline path_xy (P, 2)."""
    a, b = path_xy[:-1], path_xy[1:]
    ab = b - a
    w = np.clip(np.sum((point - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    return float(np.min(np.hypot(*(a + w[:, None] * ab - point).T)))


def test_controller_round_trip_stays_on_the_logs_path():
    """Closed loop on a log (5 -> 12 m/s, S-curve of radius 30 m), the reference being the log's
    pose now and its next 8 s, as the devkit's log-future planner gives it.

    The devkit's longitudinal LQR tracks speed only (one step, q 10, r 1): in steady acceleration a
    the ego's speed lags by 0.1 a, so it drifts behind the log by about 0.1 * (12 - 5) = 0.7 m over
    the drive and nothing pulls it back. We hold it to the devkit's behaviour: within 0.5 m of the
    log's path at every step, behind in time by that speed lag (< 1 m), heading within 0.05 rad
    of the log's at the same time (the lag on a 30 m radius alone accounts for 0.03 rad).
    """
    poses, speed, accel, curvature = _log()
    times = np.arange(81) * DT_S
    state = _state(*poses[0], speed=speed[0], accel=accel[0], steering=np.arctan(WHEEL_BASE_M * curvature[0]))
    cross, position, heading = [], [], []
    for k in range(150):
        state = controller.track(state, poses[None, k:k + 81], times, DT_S)
        cross.append(_distance_to_path(state[0, :2], poses[:, :2]))
        position.append(np.hypot(*(state[0, :2] - poses[k + 1, :2])))
        heading.append(abs(types.wrap_angle(state[0, S.HEADING] - poses[k + 1, 2])))
    print(f"round trip: max distance to the log's path {max(cross):.3f} m, max distance to the log's "
          f"pose at the same time {max(position):.3f} m, max heading error {max(heading):.4f} rad")
    assert max(cross) < 0.5
    assert max(position) < 0.1 * (12.0 - 5.0) + 0.3
    assert max(heading) < 0.05
    assert abs(state[0, S.VELOCITY] - speed[150]) < 0.1


def test_controller_round_trip_at_constant_speed_stays_within_half_a_metre_of_the_log():
    """Without acceleration the speed lag vanishes: the ego stays within 0.5 m of the log's pose."""
    poses, speed, _, curvature = _log(v0_mps=8.0, v1_mps=8.0)
    times = np.arange(81) * DT_S
    state = _state(*poses[0], speed=speed[0], steering=np.arctan(WHEEL_BASE_M * curvature[0]))
    position = []
    for k in range(150):
        state = controller.track(state, poses[None, k:k + 81], times, DT_S)
        position.append(np.hypot(*(state[0, :2] - poses[k + 1, :2])))
    assert max(position) < 0.5


def test_stationary_reference_brings_the_ego_to_rest_without_reversing():
    for replan in (False, True):
        state = _state(x=3.0, y=-2.0, heading=0.7, speed=6.0)
        stop_pose = np.array([3.0 + 20 * np.cos(0.7), -2.0 + 20 * np.sin(0.7), 0.7])
        speeds = []
        for _ in range(150):
            if replan:  # "stop here": every planned pose is the ego's current pose
                ref, times = np.broadcast_to(state[:, None, :3], (1, 40, 3)), np.arange(1, 41) * 0.1
            else:  # one pose to stand at, from now on
                ref, times = np.broadcast_to(stop_pose, (1, 41, 3)), np.arange(41) * 0.1
            state = controller.track(state, ref, times, DT_S)
            speeds.append(state[0, S.VELOCITY])
        assert min(speeds) >= 0.0
        assert speeds[-1] < 1e-3
        assert abs(types.wrap_angle(state[0, S.HEADING] - 0.7)) < 1e-6


def test_ego_at_rest_with_a_stationary_reference_stays_put():
    state = _state(x=1.0, y=2.0, heading=-3.1)
    ref = np.broadcast_to(state[0, :3], (1, 40, 3))
    for _ in range(50):
        state = controller.track(state, ref, np.arange(1, 41) * 0.1, DT_S)
    np.testing.assert_allclose(state[0, :3], [1.0, 2.0, -3.1], atol=1e-12)
    assert state[0, S.VELOCITY] == 0.0


def test_straight_line_at_constant_speed_holds_speed_within_a_tenth():
    state = _state(x=10.0, y=5.0, heading=2.5, speed=10.0)
    times = np.arange(1, 41) * 0.1
    speeds = []
    for _ in range(150):  # re-planned from the ego every step, as a planner does
        state = controller.track(state, _straight_plan(state, 10.0, times), times, DT_S)
        speeds.append(state[0, S.VELOCITY])
    assert np.max(np.abs(np.array(speeds) - 10.0)) < 0.1
    assert abs(types.wrap_angle(state[0, S.HEADING] - 2.5)) < 1e-6


def _five_cases():
    """Five different (state, plan) pairs on a shared 0.1 s .. 4.0 s time grid."""
    times = np.arange(1, 41) * 0.1
    poses, speed, _, _ = _log()
    states = np.array([
        [0.0, 0.0, 0.0, 8.0, 0.5, 0.02, 0.0],
        [5.0, -3.0, np.pi - 0.01, 3.0, -0.5, -0.05, 0.1],  # plan heading wraps across +-pi
        [0.0, 0.0, 1.0, 0.1, 0.0, 0.0, 0.0],  # slow: stopping controller
        [*poses[30], speed[30], 0.0, 0.03, 0.0],
        [1.0, 1.0, -2.0, 15.0, 0.0, 0.0, 0.0],
    ])
    plans = np.empty((5, 40, 3))
    plans[0] = _straight_plan(states[:1], 9.0, times)[0]
    plans[0, :, 1] += 0.3  # lateral offset
    arc = 3.0 * times
    plans[1] = np.stack([5.0 - arc, -3.0 + 0.01 * arc, types.wrap_angle(np.pi - 0.01 + 0.02 * arc)], axis=-1)
    plans[2] = np.broadcast_to(states[2, :3], (40, 3))
    plans[3] = poses[31:71]
    plans[4] = _straight_plan(states[4:], 12.0, times)[0]
    return states, plans, times


def test_batched_equals_per_sample():
    states, plans, times = _five_cases()
    batched = controller.track(states, plans, times, DT_S)
    single = np.concatenate([controller.track(states[i:i + 1], plans[i:i + 1], times, DT_S) for i in range(5)])
    np.testing.assert_allclose(batched, single, rtol=1e-12, atol=1e-12)
    perfect = controller.perfect_track(states, plans, times, DT_S)
    np.testing.assert_allclose(
        perfect, np.concatenate([controller.perfect_track(states[i:i + 1], plans[i:i + 1], times, DT_S)
                                 for i in range(5)]), rtol=1e-12, atol=1e-12)


def test_one_fit_tracking_of_fixed_plans_starts_like_the_refitting_tracker_and_follows_the_plan():
    states, plans, times = _five_cases()
    grid = np.concatenate([states[:, None, :3], plans], 1)  # (5, 41, 3) at 0, 0.1, ..., 4.0 s
    once = controller.track_fixed_plans(states, grid, DT_S)
    assert once.shape == (5, 40, 7)
    refit, state = [], states
    for k in range(40):
        state = controller.track(state, plans, times - k * DT_S, DT_S)
        refit.append(state)
    refit = np.stack(refit, 1)
    # the first step fits the same plan from the same state: the same commands
    np.testing.assert_allclose(once[:, 0], refit[:, 0], atol=1e-9)
    # then both follow the plan; the one fit never drifts from it by more than the refit does + 0.2 m
    err_once = np.hypot(*(once[:, :, :2] - plans[:, :, :2]).transpose(2, 0, 1)).max(1)
    err_refit = np.hypot(*(refit[:, :, :2] - plans[:, :, :2]).transpose(2, 0, 1)).max(1)
    assert np.all(err_once <= err_refit + 0.2), (err_once, err_refit)
    with pytest.raises(AssertionError, match="discretisation"):
        controller.track_fixed_plans(states, grid, 0.05)


def test_batched_per_row_time_grids_equal_per_sample():
    states, plans, times = _five_cases()
    # Rows with their own grids: 0.2 s anchors, a plan starting now, a short one held at its end.
    row_times = np.stack([times, 2 * times, times - 0.1, 0.25 * times, times])
    batched = controller.lqr_commands(states, plans, row_times, DT_S)
    single = [controller.lqr_commands(states[i:i + 1], plans[i:i + 1], row_times[i], DT_S) for i in range(5)]
    for j in range(2):
        np.testing.assert_allclose(batched[j], np.concatenate([s[j] for s in single]), rtol=1e-10, atol=1e-12)


def test_bicycle_step_matches_hand_computed_values():
    steering = 0.1
    state = _state(x=1.0, y=2.0, heading=0.3, speed=10.0, accel=0.0, steering=steering)
    out = controller.bicycle_step(state, np.array([1.0]), np.array([0.5]), DT_S)[0]
    assert out[S.X] == pytest.approx(1.0 + 10.0 * np.cos(0.3) * DT_S)
    assert out[S.Y] == pytest.approx(2.0 + 10.0 * np.sin(0.3) * DT_S)
    assert out[S.HEADING] == pytest.approx(0.3 + 10.0 * np.tan(steering) / WHEEL_BASE_M * DT_S)
    # First-order lags after one step: dt / (dt + tau) of the way to the command.
    assert out[S.ACCELERATION] == pytest.approx(1.0 * 0.1 / 0.3)
    assert out[S.VELOCITY] == pytest.approx(10.0 + 0.1 / 0.3 * DT_S)
    assert out[S.STEERING_RATE] == pytest.approx(0.5 * 0.1 / 0.15)
    assert out[S.STEERING_ANGLE] == pytest.approx(steering + 0.5 * 0.1 / 0.15 * DT_S)


def test_bicycle_constant_steering_turns_at_v_tan_delta_over_wheel_base():
    state = _state(speed=8.0, steering=0.05)
    for _ in range(20):
        state = controller.bicycle_step(state, np.zeros(1), np.zeros(1), DT_S)
    assert state[0, S.HEADING] == pytest.approx(20 * DT_S * 8.0 * np.tan(0.05) / WHEEL_BASE_M)
    assert state[0, S.STEERING_ANGLE] == pytest.approx(0.05)


def test_bicycle_clips_steering_and_wraps_heading():
    state = _state(heading=np.pi - 0.01, speed=10.0, steering=1.0)
    out = controller.bicycle_step(state, np.zeros(1), np.array([10.0]), DT_S)[0]
    assert out[S.STEERING_ANGLE] == pytest.approx(np.pi / 3)
    assert -np.pi < out[S.HEADING] < 0.0


def test_perfect_track_places_the_ego_on_the_trajectory():
    state = _state(x=0.0, y=0.0, heading=np.pi - 0.02, speed=10.0)
    times = np.arange(1, 21) * 0.2  # 0.2 s anchors: the ego's pose now is the plan at t = 0
    arc = 10.0 * times
    heading = types.wrap_angle(np.pi - 0.02 + 0.01 * times / 0.2)  # crosses +-pi
    plan = np.stack([-arc, 0.0 * arc, heading], axis=-1)[None]
    out = controller.perfect_track(state, plan, times, DT_S)[0]
    assert out[S.X] == pytest.approx(-1.0)
    assert out[S.Y] == pytest.approx(0.0)
    assert types.wrap_angle(out[S.HEADING] - (np.pi - 0.015)) == pytest.approx(0.0, abs=1e-12)
    assert out[S.VELOCITY] == pytest.approx(10.0, rel=1e-3)  # the plan's heading is 1 deg off its motion
    assert out[S.ACCELERATION] == pytest.approx(0.0, abs=0.02)


def test_perfect_track_replays_a_log_exactly():
    poses, speed, _, _ = _log()
    state = _state(*poses[0], speed=speed[0])
    for k in range(100):
        state = controller.perfect_track(state, poses[None, k + 1:k + 41], np.arange(1, 41) * DT_S, DT_S)
        np.testing.assert_allclose(state[0, :3], poses[k + 1], atol=1e-9)
        # The speed of the step just taken: half a step behind the log's, a * dt / 2 <= 0.04 m/s.
        assert state[0, S.VELOCITY] == pytest.approx(speed[k + 1], abs=0.04)
    # At the end of a plan (held last pose) the ego keeps the speed of its last step.
    held = np.broadcast_to(poses[101], (1, 40, 3))
    last = controller.perfect_track(state, held, np.arange(1, 41) * DT_S, DT_S)
    assert last[0, S.VELOCITY] == pytest.approx(np.hypot(*(poses[101, :2] - poses[100, :2])) / DT_S, rel=1e-3)


def _devkit_dense_fit(poses, step, jerk_penalty, curvature_rate_penalty):
    """The devkit's two least-squares problems written densely (its formulation, our code)."""
    disp = np.diff(poses, axis=0)
    dh = types.wrap_angle(disp[:, 2])
    m = len(disp)
    a = np.zeros((2 * m, m))
    for k, h in enumerate(poses[:-1, 2]):
        u = np.array([np.cos(h), np.sin(h)])
        a[2 * k:2 * k + 2, 0] = u * step
        a[2 * k:2 * k + 2, 1:k + 1] = u[:, None] * step**2
    r = np.zeros((m - 2, m))
    for j in range(m - 2):
        r[j, j + 1], r[j, j + 2] = -1.0, 1.0
    sol = np.linalg.pinv(a.T @ a + jerk_penalty * r.T @ r) @ a.T @ disp[:, :2].ravel()
    velocity = sol[0] + np.concatenate([[0.0], np.cumsum(sol[1:] * step)])
    a2 = np.tri(m) * velocity[:, None] * step**2
    a2[:, 0] = velocity * step
    q = curvature_rate_penalty * np.eye(m)
    q[0, 0] = 1e-10
    sol2 = np.linalg.pinv(a2.T @ a2 + q) @ a2.T @ dh
    curvature = sol2[0] + np.concatenate([[0.0], np.cumsum(sol2[1:] * step)])
    return velocity, curvature


def test_profile_fit_equals_the_devkits_dense_least_squares():
    rng = np.random.default_rng(3)
    poses, _, _, _ = _log()
    cases = [poses[40:81], poses[100:181], np.broadcast_to(poses[5], (41, 3))]
    noisy = poses[:41].copy()
    noisy[:, :2] += rng.normal(scale=0.05, size=(41, 2))
    noisy[:, 2] = types.wrap_angle(noisy[:, 2] + np.pi - 0.05 + rng.normal(scale=0.02, size=41))
    cases.append(noisy)
    for case in cases:
        v, k = controller.fit_velocity_curvature_profiles(*(case[None, :, i] for i in range(3)), 0.1, 1e-4, 1e-2)
        v_ref, k_ref = _devkit_dense_fit(case, 0.1, 1e-4, 1e-2)
        np.testing.assert_allclose(v[0], v_ref, atol=1e-8)
        np.testing.assert_allclose(k[0], k_ref, atol=1e-8)


def _devkit_style_commands(state, grid_poses):
    """One sample of the devkit's LQRTracker as it reads (matrix recursion, np.interp), our code.

    state (7,), grid_poses (G, 3) at k * 0.1 s from now.
    """
    step, horizon = 0.1, 10
    velocity, curvature = _devkit_dense_fit(grid_poses, step, 1e-4, 1e-2)
    grid_s = np.arange(len(grid_poses) - 1) * step
    v_ref = np.interp(horizon * step, grid_s, velocity)
    kappa = np.interp(np.arange(horizon) * step, grid_s, curvature)
    v0 = state[S.VELOCITY]
    if v_ref <= 0.2 and v0 <= 0.2:
        return -0.5 * (v0 - v_ref), 0.0
    lever = np.array([[horizon * step]])
    accel = float((-np.linalg.inv(lever.T @ [[10.0]] @ lever + [[1.0]]) @ lever.T @ [[10.0]] @ [v0 - v_ref])[0])
    speeds = v0 + np.arange(horizon) * step * accel
    ref = grid_poses[0]
    dx, dy = state[S.X] - ref[0], state[S.Y] - ref[1]
    e0 = np.array([-dx * np.sin(ref[2]) + dy * np.cos(ref[2]), types.wrap_angle(state[S.HEADING] - ref[2]),
                   state[S.STEERING_ANGLE]])
    a, b, g = np.eye(3), np.zeros((3, 1)), np.zeros(3)
    for v, k in zip(speeds, kappa):
        phi = np.eye(3)
        phi[0, 1], phi[1, 2] = v * step, v * step / WHEEL_BASE_M
        a, b, g = phi @ a, phi @ b + [[0.0], [0.0], [step]], phi @ g + [0.0, -v * k * step, 0.0]
    err = a @ e0 + g
    err[1:] = types.wrap_angle(err[1:])
    q = np.diag([1.0, 10.0, 0.0])
    return accel, float((-np.linalg.inv(b.T @ q @ b + [[1.0]]) @ b.T @ q @ err)[0])


def test_lqr_commands_equal_the_devkits_per_sample_formulation():
    states, plans, times = _five_cases()
    on_grid = np.concatenate([states[:, None, :3], plans], axis=1)  # the plan's pose now is the ego's
    accel, steering_rate = controller.lqr_commands(states, plans, times, DT_S)
    for i in range(5):
        ref_accel, ref_rate = _devkit_style_commands(states[i], on_grid[i])
        assert accel[i] == pytest.approx(ref_accel, abs=1e-9)
        assert steering_rate[i] == pytest.approx(ref_rate, abs=1e-9)
    # A plan that starts now with an offset from the ego exercises the lateral error state.
    poses, speed, _, _ = _log()
    state = _state(poses[60, 0] + 0.3, poses[60, 1] - 0.2, poses[60, 2] + 0.02, speed[60] - 0.5, 0.1, 0.04)
    got = controller.lqr_commands(state, poses[None, 60:101], np.arange(41) * DT_S, DT_S)
    want = _devkit_style_commands(state[0], poses[60:101])
    np.testing.assert_allclose(np.concatenate(got), want, atol=1e-9)


def test_reference_shorter_than_the_lookahead_holds_its_last_pose():
    state = _state(speed=2.0)
    times = np.array([0.1, 0.2, 0.3])  # 0.3 s plan, held at its end
    plan = _straight_plan(state, 2.0, times)
    accel, steering_rate = controller.lqr_commands(state, plan, times, DT_S)
    assert np.isfinite(accel).all() and accel[0] < 0.0  # a held pose means slowing down
    assert steering_rate[0] == pytest.approx(0.0, abs=1e-9)
    single = controller.lqr_commands(state, plan[:, :1], times[:1], DT_S)
    assert np.isfinite(single[0]).all()


def test_initial_state_from_track_recovers_the_logs_kinematics():
    poses, speed, accel, curvature = _log()
    cx, cy = controller.rear_axle_to_center(poses[:, 0], poses[:, 1], poses[:, 2])
    # Box-centre velocity of a rigid body: rear-axle velocity plus yaw rate x offset.
    yaw_rate = speed * curvature
    r = types.EGO.rear_axle_to_center_m
    vx = speed * np.cos(poses[:, 2]) - yaw_rate * r * np.sin(poses[:, 2])
    vy = speed * np.sin(poses[:, 2]) + yaw_rate * r * np.cos(poses[:, 2])
    k = 42
    hist = [a[None, k - 20:k + 1] for a in (cx, cy, poses[:, 2], vx, vy)]
    state = controller.initial_state_from_track(*hist, dt=DT_S)[0]
    np.testing.assert_allclose(state[:3], poses[k], atol=1e-9)
    assert state[S.VELOCITY] == pytest.approx(speed[k], abs=1e-9)
    assert state[S.ACCELERATION] == pytest.approx(accel[k], abs=0.05)
    assert state[S.STEERING_ANGLE] == pytest.approx(np.arctan(WHEEL_BASE_M * curvature[k]), abs=5e-3)
    np.testing.assert_allclose(controller.center_to_rear_axle(cx, cy, poses[:, 2]), poses[:, :2].T, atol=1e-9)
    # The runner's form: a (B, T) Trajectory, whose valid mask gates the differences.
    size = np.ones_like(hist[0])
    track = types.Trajectory(*hist, size, size, np.ones(hist[0].shape, dtype=bool))
    np.testing.assert_array_equal(controller.initial_state_from_track(track), state[None])
    track.valid[0, -2] = False
    gated = controller.initial_state_from_track(track)[0]
    np.testing.assert_array_equal(gated[:4], state[:4])
    assert (gated[S.ACCELERATION], gated[S.STEERING_ANGLE], gated[S.STEERING_RATE]) == (0.0, 0.0, 0.0)
    single = controller.initial_state_from_track(*(a[:, -1] for a in hist))[0]
    np.testing.assert_array_equal(single[:4], state[:4])
    assert not single[S.ACCELERATION:].any()


def test_the_compiled_fixed_plan_tracker_matches_the_array_code() -> None:
    """plan_kernels.track_fixed_plans against lqr_law + bicycle_step over the batch: random curved plans
    (some stopping, some from standstill), 40 steps; equal to rounding (1e-9 m, rad, m/s)."""
    rng = np.random.default_rng(3)
    num, steps, dt = 64, 40, 0.1
    state = np.zeros((num, controller.NUM_STATES))
    state[:, controller.StateIndex.VELOCITY] = rng.uniform(0.0, 15.0, num)
    state[:, controller.StateIndex.HEADING] = rng.uniform(-np.pi, np.pi, num)
    state[:, controller.StateIndex.STEERING_ANGLE] = rng.uniform(-0.1, 0.1, num)
    t = dt * np.arange(steps + 1)
    speed = np.maximum(rng.uniform(0.0, 15.0, num)[:, None] + rng.uniform(-4.0, 2.0, num)[:, None] * t, 0.0)
    heading = state[:, None, controller.StateIndex.HEADING] + rng.uniform(-0.4, 0.4, num)[:, None] * t
    dist = np.concatenate([np.zeros((num, 1)), np.cumsum(speed[:, 1:] * dt, 1)], 1)
    step_xy = np.diff(dist, axis=1, prepend=0.0)
    grid = np.stack([np.cumsum(step_xy * np.cos(heading), 1), np.cumsum(step_xy * np.sin(heading), 1), heading], -1)
    state[:, 0], state[:, 1] = grid[:, 0, 0], grid[:, 0, 1]
    fast = controller.track_fixed_plans(state, grid, dt)
    slow = controller.track_fixed_plans(state, grid, dt, compiled=False)
    assert np.abs(fast - slow).max() < 1e-9
    assert np.abs(np.diff(slow[..., controller.StateIndex.VELOCITY], axis=1)).max() > 0.1  # not a trivial case
