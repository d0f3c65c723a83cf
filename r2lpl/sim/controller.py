"""Ego controller: nuPlan's two-stage controller (LQR tracker + kinematic bicycle), batched.

METRICS.md "Simulation protocol", ego controller. Follows the nuPlan devkit's ``LQRTracker``
(tracker/lqr.py, tracker_utils.py) and ``KinematicBicycleModel`` (motion_model/kinematic_bicycle.py).
All functions are pure numpy over a leading batch axis B (float64). Ego states are (B, 7) arrays
indexed by ``StateIndex`` with the rear axle as reference point.

Differences from the devkit, each for batching or for inputs the devkit rejects:
- the least-squares fits are solved in an equivalent reparametrisation (profile values instead of
  initial value + derivatives): a cached matrix for velocity, one tridiagonal LAPACK solve for
  curvature; the devkit's ``pinv`` equals this inverse because both systems are positive definite;
- a reference ending before ``(tracking_horizon + 1) * discretization_time`` (1.1 s) holds its
  last pose; the devkit clamps its reference speed to the last fitted one (and fails below 3
  poses). Plans of at least 1.1 s (METRICS.md) are tracked identically;
- a reference whose first time is after 0 starts from the ego's current pose (nuPlan planners
  prepend the current state to their trajectory);
- plans hold only poses, so ``perfect_track`` takes speed and steering from finite differences.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import numpy as np
from scipy.linalg import lapack

from r2lpl.sim import plan_kernels, types

_TIME_TOL_S = 1e-6  # [s] times closer than this are equal
LOG_DT_S = 0.1  # [s] nuPlan's log and simulation step (METRICS.md)
_TWO_PI = 2.0 * np.pi
# The devkit's INITIAL_CURVATURE_PENALTY: keeps the curvature fit definite at zero speed.
_INITIAL_CURVATURE_PENALTY = 1e-10
# OpenBLAS spreads a GEMM over threads above ~2.6e5 multiply-adds; on a small host the wake-ups
# cost up to milliseconds, so the velocity fit keeps each product below this size.
_SINGLE_THREAD_GEMM_MACS = 200_000
# Below this speed the yaw rate says nothing about steering; we report a straight wheel.
_MIN_SPEED_FOR_STEERING_MPS = 0.2  # [m/s]


class StateIndex(enum.IntEnum):
    """Columns of an ego state (B, 7); pose and speed refer to the rear axle."""

    X = 0  # [m] map frame
    Y = 1  # [m]
    HEADING = 2  # [rad]
    VELOCITY = 3  # [m/s] longitudinal speed of the rear axle
    ACCELERATION = 4  # [m/s^2] longitudinal
    STEERING_ANGLE = 5  # [rad] tyre angle
    STEERING_RATE = 6  # [rad/s]


NUM_STATES = len(StateIndex)


@dataclasses.dataclass(frozen=True)
class BicycleConfig:
    """Kinematic bicycle constants (METRICS.md; devkit KinematicBicycleModel defaults)."""

    wheel_base_m: float = types.EGO.wheel_base_m
    max_steering_angle_rad: float = types.EGO.max_steering_angle_rad
    accel_time_constant_s: float = 0.2
    steering_time_constant_s: float = 0.05


@dataclasses.dataclass(frozen=True)
class LQRConfig:
    """LQR tracker constants (METRICS.md; devkit lqr_tracker.yaml)."""

    q_longitudinal: tuple[float, ...] = (10.0,)  # velocity
    r_longitudinal: tuple[float, ...] = (1.0,)  # acceleration
    q_lateral: tuple[float, ...] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering
    r_lateral: tuple[float, ...] = (1.0,)  # steering rate
    discretization_time_s: float = 0.1
    tracking_horizon: int = 10  # [steps]
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_proportional_gain: float = 0.5  # [1/s]
    stopping_velocity_m_s: float = 0.2
    wheel_base_m: float = types.EGO.wheel_base_m

    @property
    def reference_lookahead_s(self) -> float:
        """[s] time of the reference speed; the devkit ties it to the horizon (1.0 s)."""
        return self.tracking_horizon * self.discretization_time_s


def center_to_rear_axle(x, y, heading):
    """Box centre (x, y) [m] -> rear-axle (x, y) [m]; heading is shared."""
    r = types.EGO.rear_axle_to_center_m
    return x - r * np.cos(heading), y - r * np.sin(heading)


def rear_axle_to_center(x, y, heading):
    """Rear-axle (x, y) [m] -> box centre (x, y) [m]; heading is shared."""
    r = types.EGO.rear_axle_to_center_m
    return x + r * np.cos(heading), y + r * np.sin(heading)


def _steering_from_yaw_rate(yaw_rate, speed, cfg: BicycleConfig):
    """Tyre angle [rad] of a kinematic bicycle with this yaw rate [rad/s] at this speed [m/s]."""
    moving = np.abs(speed) > _MIN_SPEED_FOR_STEERING_MPS
    safe_speed = np.where(moving, speed, 1.0)
    steering = np.where(moving, np.arctan(cfg.wheel_base_m * yaw_rate / safe_speed), 0.0)
    return np.clip(steering, -cfg.max_steering_angle_rad, cfg.max_steering_angle_rad)


def bicycle_step(state, accel_cmd, steering_rate_cmd, dt: float, cfg: BicycleConfig = BicycleConfig()):
    """One forward-Euler step of the devkit's kinematic bicycle (rear axle, no lateral slip).

    METRICS.md ego controller. Commands pass first-order lags (discretised as in the devkit:
    ``x += dt / (dt + tau) * (target - x)``); position and heading integrate the current speed
    and steering, speed the lagged acceleration; steering is clipped to the maximum.
    state (B, 7), accel_cmd [m/s^2] (B,), steering_rate_cmd [rad/s] (B,) -> next state (B, 7).
    """
    state = np.asarray(state, dtype=np.float64)
    heading = state[:, StateIndex.HEADING]
    speed = state[:, StateIndex.VELOCITY]
    accel = state[:, StateIndex.ACCELERATION]
    steering = state[:, StateIndex.STEERING_ANGLE]

    lagged_accel = accel + dt / (dt + cfg.accel_time_constant_s) * (accel_cmd - accel)
    ideal_steering = steering + dt * np.asarray(steering_rate_cmd)
    lagged_steering = steering + dt / (dt + cfg.steering_time_constant_s) * (ideal_steering - steering)
    lagged_steering_rate = (lagged_steering - steering) / dt

    out = np.empty_like(state)
    out[:, StateIndex.X] = state[:, StateIndex.X] + speed * np.cos(heading) * dt
    out[:, StateIndex.Y] = state[:, StateIndex.Y] + speed * np.sin(heading) * dt
    yaw_rate = speed * np.tan(steering) / cfg.wheel_base_m
    out[:, StateIndex.HEADING] = types.wrap_angle(heading + yaw_rate * dt)
    out[:, StateIndex.VELOCITY] = speed + lagged_accel * dt
    out[:, StateIndex.ACCELERATION] = lagged_accel
    out[:, StateIndex.STEERING_ANGLE] = np.clip(
        steering + lagged_steering_rate * dt, -cfg.max_steering_angle_rad, cfg.max_steering_angle_rad)
    out[:, StateIndex.STEERING_RATE] = lagged_steering_rate
    return out


def _wrap(angle):
    """Wrap radians to [-pi, pi]: types.wrap_angle without its slow np.mod, for (B, G) arrays."""
    return angle - _TWO_PI * np.rint(angle * (1.0 / _TWO_PI))


def _cos_sin(angle):
    """cos and sin from t = tan(angle / 2): numpy's float64 tan is SIMD, its sin and cos are
    several times slower and would dominate a (256, 80) call. In place to spare temporaries."""
    t = np.tan(np.multiply(angle, 0.5))
    inv = np.reciprocal(t * t + 1.0)  # 1 / (1 + t^2)
    np.multiply(t, inv, out=t)
    t *= 2.0  # sin = 2 t / (1 + t^2)
    inv *= 2.0
    inv -= 1.0  # cos = (1 - t^2) / (1 + t^2)
    return inv, t


def _reference_from_now(state, ref_poses, ref_times_s):
    """Reference with a pose at t = 0: the ego's pose is prepended where the plan starts later.

    Where some rows start at 0 and others later, the former get the ego pose at t = -1 s, which
    no query reaches. Returns times (H',) or (B, H') [s] and x, y, heading, each (B, H').
    """
    ref_poses = np.asarray(ref_poses, dtype=np.float64)
    times = np.asarray(ref_times_s, dtype=np.float64)
    assert ref_poses.ndim == 3 and ref_poses.shape[-1] == 3, "ref_poses must be (B, H, 3)"
    assert times.shape[-1] == ref_poses.shape[1], "ref_times_s must be (H,) or (B, H)"
    if times.ndim == 2 and np.all(times == times[:1]):
        times = times[0]  # one grid for all rows: the cheap interpolation path
    if times.ndim == 1 and times[0] <= _TIME_TOL_S:
        return times, *(np.ascontiguousarray(ref_poses[..., i]) for i in range(3))
    first = times[..., :1]
    times = np.concatenate([np.where(first > _TIME_TOL_S, 0.0, first - 1.0), times], axis=-1)
    x, y, heading = (np.concatenate([state[:, i, None], ref_poses[..., i]], axis=1)
                     for i in (StateIndex.X, StateIndex.Y, StateIndex.HEADING))
    return times, x, y, heading


def _interpolate_poses(times, x, y, heading, query_s):
    """Linear interpolation of poses at query times, held at both ends; heading on the circle.

    times (H,) or (B, H) ascending [s]; x, y, heading (B, H); query_s (Q,) or (B, Q).
    Returns x, y, heading (B, Q), heading not wrapped.
    """
    num = times.shape[-1]
    query = np.clip(query_s, times[..., :1], times[..., -1:])
    if num == 1:  # a single pose: hold it
        return tuple(np.repeat(v, query.shape[-1], axis=1) for v in (x, y, heading))
    if (times.ndim == 1 and query.ndim == 1 and query.shape == times.shape
            and np.all(np.abs(query - times) < _TIME_TOL_S)):
        return x, y, heading  # the plan is already on the grid
    if times.ndim == 1 and query.ndim == 1:
        idx = np.clip(np.searchsorted(times, query, side="right") - 1, 0, num - 2)
        t0, t1 = times[idx], times[idx + 1]

        def pick(values, i):
            return np.take(values, i, axis=1)
    else:  # per-row grids: one searchsorted over rows laid end to end
        batch = x.shape[0]
        times = np.broadcast_to(times, (batch, num))
        query = np.broadcast_to(query, (batch, query.shape[-1]))
        span = times.max() - times.min() + query.max() - query.min() + 1.0
        offset = np.arange(batch)[:, None] * span
        flat = np.searchsorted((times + offset).ravel(), (query + offset).ravel(), side="right")
        idx = np.clip(flat.reshape(query.shape) - 1 - np.arange(batch)[:, None] * num, 0, num - 2)
        t0 = np.take_along_axis(times, idx, axis=1)
        t1 = np.take_along_axis(times, idx + 1, axis=1)

        def pick(values, i):
            return np.take_along_axis(values, i, axis=1)
    weight = np.clip((query - t0) / np.maximum(t1 - t0, _TIME_TOL_S), 0.0, 1.0)
    out = []
    for values, step in ((x, np.subtract), (y, np.subtract), (heading, lambda a, b: _wrap(a - b))):
        v0 = pick(values, idx)
        out.append(v0 + weight * step(pick(values, idx + 1), v0))
    return tuple(out)


@functools.lru_cache(maxsize=64)
def _velocity_fit_matrix(num_displacements: int, step_s: float, jerk_penalty: float) -> np.ndarray:
    """(M, M) map P with velocity profile [m/s] = (along-heading displacements [m]) @ P.

    The devkit fits x = (v_0, a_0..a_{M-2}) to xy displacements d_k ~ u(h_k) dt v_k, with
    v_k = v_0 + dt sum_{j<k} a_j, penalising jerk_penalty * sum (a_{j+1} - a_j)^2. Since u(h_k) is
    a unit vector, A^T A = L^T L and A^T d = L^T p with p_k = u(h_k) . d_k, so the solution is a
    fixed linear map of p for a given grid; we cache it.
    """
    m = num_displacements
    cumulate = np.zeros((m, m))  # v = cumulate @ x
    cumulate[:, 0] = 1.0
    cumulate[:, 1:] = np.tril(np.ones((m, m - 1)), k=-1) * step_s
    design = step_s * cumulate  # p ~ design @ x
    jerk = np.zeros((max(m - 2, 0), m))  # (a_{j+1} - a_j) for j = 0..M-3
    jerk[:, 1:] = np.eye(m - 2, m - 1, k=1) - np.eye(m - 2, m - 1)
    normal = design.T @ design + jerk_penalty * jerk.T @ jerk
    fit = np.ascontiguousarray((cumulate @ np.linalg.solve(normal, design.T)).T)
    fit.setflags(write=False)
    return fit


def _fit_curvature(heading_displacements, velocity, step_s: float, curvature_rate_penalty: float):
    """Curvature profile [1/m] (B, M) fitted as the devkit's curvature least squares.

    The devkit fits (kappa_0, kappa rates) to dh_k ~ v_k dt kappa_k with penalty
    curvature_rate_penalty * sum rate^2 + 1e-10 kappa_0^2. In kappa itself this is
    sum (dh_k - v_k dt kappa_k)^2 + w sum (kappa_{k+1} - kappa_k)^2 + 1e-10 kappa_0^2,
    w = penalty / dt^2: a positive-definite tridiagonal system, all B solved in one LAPACK call.
    """
    batch, m = velocity.shape
    w = curvature_rate_penalty / step_s**2
    degree = np.full(m, 2.0)  # neighbours of each kappa_k in the difference penalty
    degree[[0, -1]] = 1.0
    vdt = velocity * step_s
    diag = vdt * vdt
    diag += w * degree
    diag[:, 0] += _INITIAL_CURVATURE_PENALTY
    off = np.full((batch, m), -w)
    off[:, -1] = 0.0  # no coupling between consecutive scenarios
    vdt *= heading_displacements  # right-hand side
    _, _, kappa, info = lapack.dptsv(diag.ravel(), off.ravel()[:-1], vdt.reshape(-1, 1),
                                     overwrite_d=True, overwrite_e=True, overwrite_b=True)
    assert info == 0, f"curvature fit is not positive definite (LAPACK info {info})"
    return kappa.reshape(batch, m)


def fit_velocity_curvature_profiles(x, y, heading, step_s: float, jerk_penalty: float,
                                    curvature_rate_penalty: float):
    """Velocity [m/s] and curvature [1/m] profiles, each (B, G-1), of poses (B, G) on a grid of step_s.

    As the devkit's get_velocity_curvature_profiles_with_derivatives_from_poses (METRICS.md:
    jerk penalty 1e-4, curvature-rate penalty 1e-2); value k belongs to grid time k * step_s.
    """
    assert heading.shape[1] >= 3, "the fit needs at least 3 poses"
    # In place: on some hosts each fresh (256, 80) temporary costs a round of page faults.
    cos_h, sin_h = _cos_sin(heading[:, :-1])
    along = np.diff(x, axis=1)
    along *= cos_h
    dy = np.diff(y, axis=1)
    dy *= sin_h
    along += dy  # (B, M) displacement along the heading [m]
    fit = _velocity_fit_matrix(along.shape[1], float(step_s), float(jerk_penalty))
    rows = max(1, _SINGLE_THREAD_GEMM_MACS // fit.size)
    velocity = np.concatenate([along[i:i + rows] @ fit for i in range(0, len(along), rows)])
    curvature = _fit_curvature(_wrap(np.diff(heading, axis=1)), velocity, step_s, curvature_rate_penalty)
    return velocity, curvature


def _lqr_on_grid(state, x, y, heading, cfg: LQRConfig):
    """LQR commands for reference poses x, y, heading (B, G) at k * discretization_time from now."""
    step = cfg.discretization_time_s
    horizon = cfg.tracking_horizon
    velocity, curvature = fit_velocity_curvature_profiles(
        x, y, heading, step, cfg.jerk_penalty, cfg.curvature_rate_penalty)
    # reference speed at t + horizon * step (the grid holds >= horizon + 1 values), curvature at
    # t + k * step, k < horizon
    return lqr_law(state, x[:, 0], y[:, 0], heading[:, 0], velocity[:, horizon], curvature[:, :horizon], cfg)


@functools.lru_cache(maxsize=8)
def _horizon_matrices(horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) ones and (N, N) ``later`` with later[k, j] = 1 for k > j: x @ later sums x after j."""
    later = np.tril(np.ones((horizon, horizon)), k=-1)
    for a in (ones := np.ones(horizon), later):
        a.setflags(write=False)
    return ones, later


def lqr_law(state, ref_x, ref_y, ref_heading, reference_speed, curvature, cfg: LQRConfig = LQRConfig()):
    """The devkit's LQR law: acceleration [m/s^2] (B,) and steering rate [rad/s] (B,) commands.

    state (B, 7); ref_x, ref_y [m], ref_heading [rad] (B,): the reference pose now;
    reference_speed (B,) [m/s] at t + tracking_horizon * discretization_time; curvature
    (B, tracking_horizon) [1/m] at t + k * discretization_time. `lqr_commands` fits both from
    the plan at every call; a caller tracking one fixed plan over many steps may fit once and
    slice (tuplan_garage's BatchLQRTracker does).
    """
    step = cfg.discretization_time_s
    horizon = cfg.tracking_horizon
    speed = state[:, StateIndex.VELOCITY]
    # Longitudinal one-step LQR: acceleration held over the horizon, v_N = v_0 + (N dt) a.
    lever = horizon * step
    (q_v,), (r_a,) = cfg.q_longitudinal, cfg.r_longitudinal
    accel = -lever * q_v * (speed - reference_speed) / (lever * q_v * lever + r_a)

    # Lateral error state at t: the ego against the reference pose now, in the reference frame.
    dx = state[:, StateIndex.X] - ref_x
    dy = state[:, StateIndex.Y] - ref_y
    lateral = -dx * np.sin(ref_heading) + dy * np.cos(ref_heading)
    heading_err = types.wrap_angle(state[:, StateIndex.HEADING] - ref_heading)
    steering = state[:, StateIndex.STEERING_ANGLE]
    # Roll the linear time-varying lateral dynamics over the horizon at speeds v_k = v_0 + k dt a:
    #   lateral_{k+1} = lateral_k + v_k dt heading_k
    #   heading_{k+1} = heading_k + v_k dt (steering_k / L - curvature_k)
    #   steering_{k+1} = steering_k + dt u
    # so that e_N = z + b u with zero-input response z = A e_0 + g and input response b.
    # With heading_k = heading_0 + sum_{j<k} inc_j, sum_k vdt_k heading_k = heading_0 sum_k vdt_k
    # + sum_j inc_j later_j, later_j = sum_{k>j} vdt_k. Sums over the short horizon axis are
    # products with fixed matrices: numpy's axis-1 cumsum/sum on (B, 10) arrays are ~5x slower.
    k = np.arange(horizon)
    ones, later = _horizon_matrices(horizon)
    vdt = speed[:, None] * step + accel[:, None] * (k * step * step)  # (B, N) [m], v_k dt
    later_vdt = vdt @ later  # (B, N) [m]
    heading_inc = vdt * (steering[:, None] / cfg.wheel_base_m - curvature)  # (B, N) [rad]
    z = (lateral + heading_err * (vdt @ ones) + (heading_inc * later_vdt) @ ones,
         _wrap(heading_err + heading_inc @ ones),
         _wrap(steering))
    b_heading_inc = vdt * (k * step / cfg.wheel_base_m)  # steering after k steps is k dt u
    b = ((b_heading_inc * later_vdt) @ ones, b_heading_inc @ ones, horizon * step)
    q = cfg.q_lateral
    (r_s,) = cfg.r_lateral
    steering_rate = -sum(q[i] * b[i] * z[i] for i in range(3)) / (sum(q[i] * b[i] ** 2 for i in range(3)) + r_s)

    # Stopping P-controller when both reference and current speed are low.
    stop = (reference_speed <= cfg.stopping_velocity_m_s) & (speed <= cfg.stopping_velocity_m_s)
    accel = np.where(stop, -cfg.stopping_proportional_gain * (speed - reference_speed), accel)
    steering_rate = np.where(stop, 0.0, steering_rate)
    return accel, steering_rate


def lqr_commands(state, ref_poses, ref_times_s, dt: float, cfg: LQRConfig = LQRConfig()):
    """Acceleration [m/s^2] (B,) and steering-rate [rad/s] (B,) commands of the devkit's LQRTracker.

    METRICS.md ego controller. state (B, 7); ref_poses (B, H, 3) planned rear-axle poses in the map
    frame at ref_times_s (H,) or (B, H) [s] from now. The reference is resampled every
    discretization_time from now to its end (held to at least 1.1 s), velocity and curvature are
    fitted by regularised least squares, then a one-step LQR on speed at t + 1 s and a lateral LQR
    on (lateral error, heading error, steering) over 10 steps; below 0.2 m/s of reference and
    current speed a P-controller stops the ego. ``dt`` is the simulation step; the devkit's law
    does not depend on it.
    """
    assert dt > 0.0, "dt must be positive"
    state = np.asarray(state, dtype=np.float64)
    if state.shape[0] == 0:
        return np.zeros(0), np.zeros(0)
    step = cfg.discretization_time_s
    times, x, y, heading = _reference_from_now(state, ref_poses, ref_times_s)
    min_end_s = (cfg.tracking_horizon + 1) * step
    num_grid = np.floor(np.maximum(times[..., -1], min_end_s) / step + _TIME_TOL_S).astype(int) + 1
    if num_grid.ndim == 0:  # one time grid for the batch
        grid = np.arange(int(num_grid)) * step
        return _lqr_on_grid(state, *_interpolate_poses(times, x, y, heading, grid), cfg)
    out = np.empty((2, state.shape[0]))
    for n in np.unique(num_grid):  # rows whose plans span the same number of grid steps
        rows = np.flatnonzero(num_grid == n)
        grid_poses = _interpolate_poses(times[rows], x[rows], y[rows], heading[rows], np.arange(n) * step)
        out[:, rows] = _lqr_on_grid(state[rows], *grid_poses, cfg)
    return out[0], out[1]


def track(state, ref_poses, ref_times_s, dt: float, lqr_cfg: LQRConfig = LQRConfig(),
          bicycle_cfg: BicycleConfig = BicycleConfig()):
    """Two-stage controller step (METRICS.md): LQR commands, then the bicycle over dt [s]."""
    accel, steering_rate = lqr_commands(state, ref_poses, ref_times_s, dt, lqr_cfg)
    return bicycle_step(state, accel, steering_rate, dt, bicycle_cfg)


def track_fixed_plans(state, grid_poses, dt: float, lqr_cfg: LQRConfig = LQRConfig(),
                      bicycle_cfg: BicycleConfig = BicycleConfig(), compiled: bool = True) -> np.ndarray:
    """(B, K, 7) states after each of K steps of dt tracking fixed plans, fitted once.

    grid_poses (B, K + 1, 3): each plan's rear-axle poses at 0, dt, ..., K dt from now (the
    current pose first). As tuplan_garage's BatchLQRTracker (what PDM scores proposals with):
    velocity and curvature are fitted once over the whole plan and sliced at every step (the
    windows held at the plan's end), instead of `track`'s refit of the remaining plan per step.
    Needs dt = the LQR discretisation (0.1 s). ``compiled``: the step loop as one compiled pass
    (`plan_kernels.track_fixed_plans`, ~10x faster); False: `lqr_law` and `bicycle_step` over the batch.
    The two agree to rounding (sums in another order): within 1e-9 m over 4 s (tested).
    """
    assert abs(lqr_cfg.discretization_time_s - dt) < 1e-9, "the one-fit tracker needs dt = LQR discretisation"
    state = np.asarray(state, dtype=np.float64)
    ref = np.asarray(grid_poses, dtype=np.float64)
    num, steps = ref.shape[0], ref.shape[1] - 1
    out = np.empty((num, steps, NUM_STATES))
    velocity, curvature = fit_velocity_curvature_profiles(
        ref[..., 0], ref[..., 1], ref[..., 2], dt, lqr_cfg.jerk_penalty, lqr_cfg.curvature_rate_penalty)  # (B, K)
    horizon = lqr_cfg.tracking_horizon
    if compiled:
        (q_v,), (r_a,), (r_s,) = lqr_cfg.q_longitudinal, lqr_cfg.r_longitudinal, lqr_cfg.r_lateral
        plan_kernels.track_fixed_plans(
            np.ascontiguousarray(state), np.ascontiguousarray(ref), np.ascontiguousarray(velocity),
            np.ascontiguousarray(curvature), horizon, lqr_cfg.discretization_time_s, q_v, r_a,
            np.asarray(lqr_cfg.q_lateral, dtype=np.float64), r_s, lqr_cfg.wheel_base_m, lqr_cfg.stopping_velocity_m_s,
            lqr_cfg.stopping_proportional_gain, bicycle_cfg.accel_time_constant_s,
            bicycle_cfg.steering_time_constant_s, bicycle_cfg.max_steering_angle_rad, float(dt), out)
        return out
    window = np.minimum(np.arange(steps)[:, None] + np.arange(horizon), steps - 1)  # (K, N)
    for k in range(steps):
        accel, rate = lqr_law(state, ref[:, k, 0], ref[:, k, 1], ref[:, k, 2],
                              velocity[:, min(k + horizon, steps - 1)], curvature[:, window[k]], lqr_cfg)
        out[:, k] = state = bicycle_step(state, accel, rate, dt, bicycle_cfg)
    return out


def perfect_track(state, ref_poses, ref_times_s, dt: float, cfg: BicycleConfig = BicycleConfig()):
    """The devkit's perfect tracking controller: the ego is placed on the plan at t + dt.

    METRICS.md ego controller. Poses are interpolated linearly (heading on the circle). The plan
    holds only poses, so speed and yaw rate are those of the step just taken, from t to t + dt,
    acceleration and steering rate their change from the current state: backward differences never
    read the plan past t + dt, where a plan that has run out holds its last pose.
    """
    state = np.asarray(state, dtype=np.float64)
    times, x, y, heading = _reference_from_now(state, ref_poses, ref_times_s)
    x, y, heading = _interpolate_poses(times, x, y, heading, np.array([0.0, dt]))  # (B, 2) each
    turn = _wrap(heading[:, 1] - heading[:, 0])  # [rad]
    mid_heading = heading[:, 0] + 0.5 * turn  # the chord's direction
    speed = (np.cos(mid_heading) * (x[:, 1] - x[:, 0]) + np.sin(mid_heading) * (y[:, 1] - y[:, 0])) / dt
    steering = _steering_from_yaw_rate(turn / dt, speed, cfg)
    accel = (speed - state[:, StateIndex.VELOCITY]) / dt
    steering_rate = (steering - state[:, StateIndex.STEERING_ANGLE]) / dt
    columns = (x[:, 1], y[:, 1], types.wrap_angle(heading[:, 1]), speed, accel, steering, steering_rate)
    return np.stack(columns, axis=1)  # in StateIndex order


def initial_state_from_track(x, y=None, heading=None, vx=None, vy=None, dt: float = LOG_DT_S,
                             cfg: BicycleConfig = BicycleConfig(), valid=None):
    """Ego state (B, 7) at the last step of a logged box-centre history.

    Either a types.Trajectory of shape (B, T) as ``x`` (its ``valid`` used), or arrays x, y [m],
    heading [rad], vx, vy [m/s] (map frame), each (B, T) or (B,), with an optional ``valid``.
    Speed is the centre velocity along the heading (the rear axle's too, for a rigid body without
    slip); acceleration, yaw rate and steering rate are backward differences over dt [s], zero
    where the steps they need are missing; steering is the bicycle's tyre angle for that yaw rate
    (METRICS.md, wheel base 3.089 m).
    """
    if isinstance(x, types.Trajectory):
        x, y, heading, vx, vy, valid = x.x, x.y, x.heading, x.vx, x.vy, x.valid
    x, y, heading, vx, vy = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (x, y, heading, vx, vy))
    valid = np.ones(x.shape, dtype=bool) if valid is None else np.atleast_1d(np.asarray(valid, dtype=bool))
    if x.ndim == 1:
        x, y, heading, vx, vy, valid = (a[:, None] for a in (x, y, heading, vx, vy, valid))
    pad = max(0, 3 - x.shape[1])  # three steps make every difference defined; missing ones are invalid
    x, y, heading, vx, vy, valid = (np.pad(a[:, -3:], ((0, 0), (pad, 0))) for a in (x, y, heading, vx, vy, valid))
    speed = np.cos(heading) * vx + np.sin(heading) * vy  # (B, 3)
    pair = valid[:, 1:] & valid[:, :-1]  # (B, 2) both ends of a backward difference observed
    yaw_rate = types.wrap_angle(np.diff(heading, axis=1)) / dt
    steering = np.where(pair, _steering_from_yaw_rate(yaw_rate, speed[:, 1:], cfg), 0.0)

    out = np.zeros((x.shape[0], NUM_STATES))
    out[:, StateIndex.X], out[:, StateIndex.Y] = center_to_rear_axle(x[:, -1], y[:, -1], heading[:, -1])
    out[:, StateIndex.HEADING] = types.wrap_angle(heading[:, -1])
    out[:, StateIndex.VELOCITY] = speed[:, -1]
    out[:, StateIndex.ACCELERATION] = np.where(pair[:, -1], (speed[:, -1] - speed[:, -2]) / dt, 0.0)
    out[:, StateIndex.STEERING_ANGLE] = steering[:, -1]
    out[:, StateIndex.STEERING_RATE] = np.where(pair.all(axis=1), (steering[:, -1] - steering[:, -2]) / dt, 0.0)
    return out
