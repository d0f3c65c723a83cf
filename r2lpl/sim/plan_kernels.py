"""Compiled inner loops (numba) over candidate plans, one scalar loop per plan: the LQR
tracker of fixed plans (`controller.track_fixed_plans`) and the scorer's unsafe-following
search (`scorer.following_penalty`). As in `kernels`, the arithmetic is the array code's,
operation for operation and in the same precision, so results are identical to the last bit.
No fast-math: numba does not fuse multiply-adds or reorder without it.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True)


@numba.njit(**_JIT)
def unsafe_following_m(ex, ey, eh, ev, elen, ewid, evalid, ox, oy, ovx, ovy, olen, owid, ovalid,
                       min_gap, headway, dt, out):
    """`scorer.following_penalty`'s metres of unsafe progress per candidate: ego (C, T) centres,
    heading, speed, size, valid; lead candidates (N, T) centres, velocity, size, valid. Per step,
    the lead is the nearest object whose centre is ahead along the ego heading and within the
    summed half widths sideways (gap bumper to bumper); where it is slower than the ego and the gap
    is below min_gap + headway x ego speed, the step adds (v_ego - v_lead) dt. Fills out (C,)."""
    for c in range(ex.shape[0]):
        total = 0.0
        for t in range(ex.shape[1]):
            if not evalid[c, t]:
                continue
            ch, sh = np.cos(eh[c, t]), np.sin(eh[c, t])
            best, lead_v = np.inf, 0.0
            for n in range(ox.shape[0]):
                if not ovalid[n, t]:
                    continue
                dx, dy = ox[n, t] - ex[c, t], oy[n, t] - ey[c, t]
                along = dx * ch + dy * sh
                if along <= 0.0 or abs(dy * ch - dx * sh) > 0.5 * (ewid[c, t] + owid[n, t]):
                    continue
                gap = along - 0.5 * (elen[c, t] + olen[n, t])
                if gap < best:
                    best, lead_v = gap, ovx[n, t] * ch + ovy[n, t] * sh
            v = ev[c, t]
            if best < min_gap + headway * v and lead_v < v:
                total += (v - lead_v) * dt
        out[c] = total


@numba.njit(**_JIT)
def _wrap_angle(a):
    """`types.wrap_angle` of a scalar: to (-pi, pi]."""
    out = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.pi if out == -np.pi else out


@numba.njit(**_JIT)
def _wrap_rint(a):
    """`controller._wrap` of a scalar: to [-pi, pi] by rounding turns."""
    two_pi = 2.0 * np.pi
    return a - two_pi * np.rint(a * (1.0 / two_pi))


@numba.njit(**_JIT)
def track_fixed_plans(state, ref, velocity, curvature, horizon, step, q_v, r_a, q_lat, r_s, wheel_base,
                      stop_speed, stop_gain, accel_tau, steering_tau, max_steering, dt, out):
    """`controller.track_fixed_plans`'s loop per row: at each of K steps the LQR law of
    `controller.lqr_law` on the plan's pose k, reference speed and curvature window (the fits
    velocity, curvature (B, K) sliced, held at the end), then `controller.bicycle_step`.
    state (B, 7); ref (B, K + 1, 3); q_lat (3,); fills out (B, K, 7). The horizon sums run in index
    order (the numpy path sums them with matrix products: equal to rounding, tested)."""
    num, steps = ref.shape[0], ref.shape[1] - 1
    lever = horizon * step
    vdt = np.empty(horizon)
    later = np.empty(horizon)
    for b in range(num):
        x, y, h, v, a, steer = state[b, 0], state[b, 1], state[b, 2], state[b, 3], state[b, 4], state[b, 5]
        for k in range(steps):
            # the LQR law
            ref_speed = velocity[b, min(k + horizon, steps - 1)]
            accel = -lever * q_v * (v - ref_speed) / (lever * q_v * lever + r_a)
            rx, ry, rh = ref[b, k, 0], ref[b, k, 1], ref[b, k, 2]
            dx, dy = x - rx, y - ry
            lateral = -dx * np.sin(rh) + dy * np.cos(rh)
            heading_err = _wrap_angle(h - rh)
            for j in range(horizon):
                vdt[j] = v * step + accel * (j * step * step)
            acc = 0.0
            for j in range(horizon - 1, -1, -1):  # later[j] = sum of vdt after j
                later[j] = acc
                acc += vdt[j]
            sum_vdt = 0.0
            sum_inc = 0.0
            sum_inc_later = 0.0
            b0 = 0.0
            b1 = 0.0
            for j in range(horizon):
                inc = vdt[j] * (steer / wheel_base - curvature[b, min(k + j, steps - 1)])
                b_inc = vdt[j] * (j * step / wheel_base)
                sum_vdt += vdt[j]
                sum_inc += inc
                sum_inc_later += inc * later[j]
                b0 += b_inc * later[j]
                b1 += b_inc
            z0 = lateral + heading_err * sum_vdt + sum_inc_later
            z1 = _wrap_rint(heading_err + sum_inc)
            z2 = _wrap_rint(steer)
            b2 = horizon * step
            num_ = q_lat[0] * b0 * z0 + q_lat[1] * b1 * z1 + q_lat[2] * b2 * z2
            den = q_lat[0] * b0 * b0 + q_lat[1] * b1 * b1 + q_lat[2] * b2 * b2 + r_s
            rate = -num_ / den
            if ref_speed <= stop_speed and v <= stop_speed:
                accel = -stop_gain * (v - ref_speed)
                rate = 0.0
            # the bicycle
            lagged_accel = a + dt / (dt + accel_tau) * (accel - a)
            ideal = steer + dt * rate
            lagged_steer = steer + dt / (dt + steering_tau) * (ideal - steer)
            lagged_rate = (lagged_steer - steer) / dt
            nx = x + v * np.cos(h) * dt
            ny = y + v * np.sin(h) * dt
            nh = _wrap_angle(h + v * np.tan(steer) / wheel_base * dt)
            nv = v + lagged_accel * dt
            ns = min(max(steer + lagged_rate * dt, -max_steering), max_steering)
            x, y, h, v, a, steer = nx, ny, nh, nv, lagged_accel, ns
            out[b, k, 0], out[b, k, 1], out[b, k, 2], out[b, k, 3] = x, y, h, v
            out[b, k, 4], out[b, k, 5], out[b, k, 6] = a, steer, lagged_rate
