"""Compiled pair loops (numba) of `collisions.py`: the swept broad phase, the narrow phase of
collisions and the TTC test, one pass of scalar code per (row, object, step) pair.

The array code spent its time in dozens of numpy passes over pair-sized temporaries. Here the
arithmetic is the array code's, operation for operation and in the same precision (float32 in
the broad phase), and every transcendental (cos, sin of the headings) comes in precomputed by
numpy on the same values, so the results are identical to the last bit (`collisions` keeps the
array code as the reference, ``compiled=False``; tests/sim/test_contact_kernels.py compares
both on random scenes). No fast-math: numba neither fuses multiply-adds nor reorders without it.
``hypot`` is the C library's in both.

- `swept_broad_phase`: `collisions.candidate_pairs` with ``swept=True``, the keep mask;
- `boxes_in_contact`: `collisions.find_collisions`' bounding circles, then separating axes;
- `ttc_hits`: `collisions.time_to_collision` steps 1-3 and the "ahead" test of step 4.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True)


@numba.njit(**_JIT)
def swept_broad_phase(ego_valid, ego_two_r, ego_tr_x, ego_tr_y, ego_pos2_x, ego_pos2_y,
                      obj_valid, obj_two_r, obj_tr_x, obj_tr_y, obj_pos2_x, obj_pos2_y, keep):
    """Fills keep (B, N, T): both valid and, on each axis, |2 d + tr| <= 2 R + |tr| in float32,
    tr the relative travel over the horizon (`collisions.candidate_pairs`, swept). Ego arrays
    (B, T): valid, 2 (radius + margin), travel per axis, 2 x position per axis + travel;
    object arrays (B|1, N, T) (two_r (B|1, N)) the same for the objects, all float32."""
    num_rows, num_steps = ego_valid.shape
    shared = obj_valid.shape[0] == 1
    for b in range(num_rows):
        ob = 0 if shared else b
        for n in range(obj_valid.shape[1]):
            orad = obj_two_r[ob, n]
            for t in range(num_steps):
                if not (obj_valid[ob, n, t] and ego_valid[b, t]):
                    keep[b, n, t] = False
                    continue
                two_r = ego_two_r[b, t] + orad
                tr = abs(obj_tr_x[ob, n, t] - ego_tr_x[b, t]) + two_r
                ok = abs(obj_pos2_x[ob, n, t] - ego_pos2_x[b, t]) <= tr
                if ok:
                    tr = abs(obj_tr_y[ob, n, t] - ego_tr_y[b, t]) + two_r
                    ok = abs(obj_pos2_y[ob, n, t] - ego_pos2_y[b, t]) <= tr
                keep[b, n, t] = ok


@numba.njit(**_JIT)
def _box_axes_overlap(dx, dy, ca, sa, hla, hwa, cb, sb, hlb, hwb, tol):
    """`geometry.boxes_overlap` of box a at the origin and box b at (dx, dy), given the cos and
    sin of both headings and the half sizes; the same expressions in the same order."""
    cos_rel = abs(ca * cb + sa * sb)
    sin_rel = abs(sa * cb - ca * sb)
    return ((abs(dx * ca + dy * sa) <= hla + hlb * cos_rel + hwb * sin_rel + tol)
            and (abs(-dx * sa + dy * ca) <= hwa + hlb * sin_rel + hwb * cos_rel + tol)
            and (abs(dx * cb + dy * sb) <= hlb + hla * cos_rel + hwa * sin_rel + tol)
            and (abs(-dx * sb + dy * cb) <= hwb + hla * sin_rel + hwa * cos_rel + tol))


@numba.njit(**_JIT)
def boxes_in_contact(ef, of, on, dx, dy, ego_radius, ego_cos, ego_sin, ego_length, ego_width,
                     obj_max_radius, obj_cos, obj_sin, obj_length, obj_width, tol, out):
    """Fills out (P,) for pairs (flat ego / object / per-object indices, offsets dx, dy [m]): the
    bounding circles (ego radius + the object's largest) meet and the boxes overlap
    (`geometry.circles_overlap`, then `geometry.boxes_overlap` with the ego at the origin)."""
    for p in range(ef.shape[0]):
        e, o = ef[p], of[p]
        radius = ego_radius[e] + obj_max_radius[on[p]]
        if not (dx[p] * dx[p] + dy[p] * dy[p] <= radius * radius):
            out[p] = False
            continue
        out[p] = _box_axes_overlap(dx[p] - 0.0, dy[p] - 0.0, ego_cos[e], ego_sin[e], 0.5 * ego_length[e],
                                   0.5 * ego_width[e], obj_cos[o], obj_sin[o], 0.5 * obj_length[o],
                                   0.5 * obj_width[o], tol)


@numba.njit(**_JIT)
def _first_overlap_time(dx, dy, vx, vy, ca, sa, hla, hwa, cb, sb, hlb, hwb, t_min, t_max, tol):
    """`geometry.first_overlap_time` of one pair: (lo, hi), (inf, -inf) where they never overlap."""
    cos_rel = abs(ca * cb + sa * sb)
    sin_rel = abs(sa * cb - ca * sb)
    lo, hi = t_min, t_max
    for axis in range(4):
        if axis == 0:
            ux, uy, extent = ca, sa, hla + hlb * cos_rel + hwb * sin_rel
        elif axis == 1:
            ux, uy, extent = -sa, ca, hwa + hlb * sin_rel + hwb * cos_rel
        elif axis == 2:
            ux, uy, extent = cb, sb, hlb + hla * cos_rel + hwa * sin_rel
        else:
            ux, uy, extent = -sb, cb, hwb + hla * sin_rel + hwa * cos_rel
        p0 = dx * ux + dy * uy
        v = vx * ux + vy * uy
        extent = extent + tol
        if abs(v) < 1e-12:
            enter = -np.inf if abs(p0) <= extent else np.inf
            lo = np.maximum(lo, enter)
        else:
            t1, t2 = (-extent - p0) / v, (extent - p0) / v
            lo = np.maximum(lo, np.minimum(t1, t2))
            hi = np.minimum(hi, np.maximum(t1, t2))
    if lo > hi:
        return np.inf, -np.inf
    return lo, hi


@numba.njit(**_JIT)
def ttc_hits(ef, of, on, flat, dx, dy, num_steps, ego_speed, ego_cos, ego_sin, ego_radius, ego_length, ego_width,
             at_fault_step, first_contact, obj_speed, obj_cos, obj_sin, obj_max_radius, obj_length, obj_width,
             rear_axle_m, cos_behind, cos_ahead, stopped_mps, step_s, horizon_s, cap_s, tol,
             out_pair, out_ttc, out_ahead):
    """`collisions.time_to_collision` steps 1-3 and the ahead test of step 4, per pair: a moving
    ego, no new at-fault collision at the step and no earlier contact with the object; not
    behind (from the rear axle); bounding circles that meet under constant velocity within the
    horizon; the exact first overlap rounded up to a projection step. Writes, for each pair that
    hits, its index, the TTC [s] (k x step) and whether the object is ahead (within 30 deg);
    returns how many."""
    count = 0
    for p in range(ef.shape[0]):
        e, o = ef[p], of[p]
        speed = ego_speed[e]
        if not abs(speed) > stopped_mps or at_fault_step[e] or not (e % num_steps < first_contact[flat[p] // num_steps]):
            continue
        # 1. not behind
        cos_h, sin_h = ego_cos[e], ego_sin[e]
        rx, ry = dx[p] + rear_axle_m * cos_h, dy[p] + rear_axle_m * sin_h
        along, dist = rx * cos_h + ry * sin_h, np.hypot(rx, ry)
        if along < cos_behind * dist:
            continue
        # 2. bounding circles meet within the horizon
        es, os_ = abs(speed), obj_speed[o]
        vx = os_ * obj_cos[o] - es * cos_h
        vy = os_ * obj_sin[o] - es * sin_h
        tau = -(dx[p] * vx + dy[p] * vy) / np.maximum(vx * vx + vy * vy, 1e-12)
        tau = np.minimum(np.maximum(tau, step_s), horizon_s)
        radius = ego_radius[e] + obj_max_radius[on[p]]
        cx, cy = dx[p] + vx * tau, dy[p] + vy * tau
        if not (cx * cx + cy * cy <= radius * radius):
            continue
        # 3. exact first overlap, rounded up to the next projection step
        lo, hi = _first_overlap_time(dx[p], dy[p], vx, vy, cos_h, sin_h, 0.5 * ego_length[e], 0.5 * ego_width[e],
                                     obj_cos[o], obj_sin[o], 0.5 * obj_length[o], 0.5 * obj_width[o],
                                     step_s, horizon_s, tol)
        k = np.ceil(np.minimum(lo, cap_s) / step_s - 1e-6)
        if not (np.isfinite(lo) and k * step_s <= hi + 1e-6):
            continue
        out_pair[count] = p
        out_ttc[count] = k * step_s
        out_ahead[count] = along > cos_ahead * dist
        count += 1
    return count
