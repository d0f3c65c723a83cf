"""Plane geometry of the simulator: polylines by arc length, and oriented boxes.

Polylines are (P, 2) arrays of points [m] in driving order. Arc length, resampling by spacing
or by count and interpolation at arc lengths live here, once, for the maps, the paths, the
importers, the features and the synthetic world.

The box functions broadcast over any leading shape. A box is (x, y, heading, length, width):
centre [m], heading [rad] counter-clockwise from +x, full length along the heading and full
width across it [m]. Touching boxes overlap, as shapely's ``intersects`` (which the nuPlan
devkit's ``in_collision`` uses) says.
"""

from __future__ import annotations

import numpy as np

from r2lpl.sim import types

wrap_angle = types.wrap_angle

# Corner order of `box_corners` (front-left, front-right, rear-right, rear-left).
CORNER_SIGNS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])  # (4, [along, across])
TOUCH_TOL_M = 1e-9  # [m] slack so that exactly touching boxes count as overlapping


# ------------------------------------------------------------------ polylines
# Arc length is summed from segment lengths written two ways whose last bits differ: the
# Euclidean norm (sqrt of the summed squares, most of the package) and np.hypot (the importers,
# PDM's offset paths, the scenario-type checks). Each caller keeps the one it has always used,
# so that every output stays byte-identical.
def segment_lengths(points: np.ndarray) -> np.ndarray:
    """(P-1,) lengths [m] of the segments of a (P, 2) polyline (Euclidean norm)."""
    return np.linalg.norm(np.diff(points, axis=0), axis=1)


def arc_length(points: np.ndarray) -> np.ndarray:
    """(P,) cumulative arc length [m] of a (P, 2) polyline, 0 at its first point."""
    return np.r_[0.0, np.cumsum(segment_lengths(points))]


def arc_length_hypot(points: np.ndarray) -> np.ndarray:
    """`arc_length` with segment lengths from np.hypot (may differ from it in the last bit)."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])


def distinct_points(points: np.ndarray, min_step_m: float) -> np.ndarray:
    """(P,) mask keeping the first point and every point more than ``min_step_m`` from its predecessor."""
    return np.r_[True, segment_lengths(points) > min_step_m]


def interpolate_at_arc_length(s_query, s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of per-point ``values`` (P, D) at arc lengths ``s_query`` (...): (..., D).

    ``s`` (P,) is the arc length of each point (increasing); queries outside it take the end values.
    """
    return np.stack([np.interp(s_query, s, values[:, d]) for d in range(values.shape[1])], axis=-1)


def resample_by_spacing(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """A (P, 2) polyline resampled evenly at about ``spacing_m`` (never more) by arc length, ends kept."""
    points = points[distinct_points(points, 1e-9)]
    if len(points) < 2:
        return np.repeat(points[:1], 2, axis=0)
    s = arc_length(points)
    n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    return interpolate_at_arc_length(np.linspace(0.0, s[-1], n), s, points)


def resample_by_count(points: np.ndarray, num: int) -> np.ndarray:
    """(num, 2) points evenly spaced by arc length along ``points`` (P, 2), ends kept (np.hypot arcs)."""
    s = arc_length_hypot(points)
    if s[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    return interpolate_at_arc_length(np.linspace(0.0, s[-1], num), s, points)


# ------------------------------------------------------------------ oriented boxes


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes: front-left, front-right, rear-right, rear-left."""
    x, y, heading, length, width = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in
                                                         (x, y, heading, length, width)))
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    along = 0.5 * length[..., None] * CORNER_SIGNS[:, 0]  # (..., 4)
    across = 0.5 * width[..., None] * CORNER_SIGNS[:, 1]
    return np.stack([x[..., None] + c * along - s * across,
                     y[..., None] + s * along + c * across], axis=-1)


def bounding_radius(length, width) -> np.ndarray:
    """Radius [m] of the circle around a box's centre that contains the box."""
    return 0.5 * np.hypot(length, width)


def circles_overlap(dx, dy, radius_sum) -> np.ndarray:
    """Cheap prefilter: centres (dx, dy) apart [m] are within the summed bounding radii."""
    return dx * dx + dy * dy <= radius_sum * radius_sum


def boxes_overlap(ax, ay, ah, al, aw, bx, by, bh, bl, bw) -> np.ndarray:
    """True where box a and box b intersect (separating-axis theorem on the 4 box axes).

    Two rectangles are disjoint iff some axis among their 4 edge normals separates them; on
    each axis the centre offset is compared with the sum of the two projected half-extents.
    """
    dx, dy = np.subtract(bx, ax), np.subtract(by, ay)
    ca, sa = np.cos(ah), np.sin(ah)
    cb, sb = np.cos(bh), np.sin(bh)
    cos_rel = np.abs(ca * cb + sa * sb)  # |u_a . u_b| = |v_a . v_b|
    sin_rel = np.abs(sa * cb - ca * sb)  # |u_a . v_b| = |v_a . u_b|
    hla, hwa, hlb, hwb = 0.5 * np.asarray(al), 0.5 * np.asarray(aw), 0.5 * np.asarray(bl), 0.5 * np.asarray(bw)
    tol = TOUCH_TOL_M
    ok = np.abs(dx * ca + dy * sa) <= hla + hlb * cos_rel + hwb * sin_rel + tol  # a's length axis
    ok &= np.abs(-dx * sa + dy * ca) <= hwa + hlb * sin_rel + hwb * cos_rel + tol  # a's width axis
    ok &= np.abs(dx * cb + dy * sb) <= hlb + hla * cos_rel + hwa * sin_rel + tol  # b's length axis
    ok &= np.abs(-dx * sb + dy * cb) <= hwb + hla * sin_rel + hwa * cos_rel + tol  # b's width axis
    return ok


def segment_intersects_box(p0x, p0y, p1x, p1y, bx, by, bh, bl, bw) -> np.ndarray:
    """True where the segment p0-p1 touches box b (separating axes: b's 2 axes + the segment normal)."""
    cb, sb = np.cos(bh), np.sin(bh)
    # segment endpoints in b's frame
    ux0, uy0 = np.subtract(p0x, bx), np.subtract(p0y, by)
    ux1, uy1 = np.subtract(p1x, bx), np.subtract(p1y, by)
    a0, c0 = ux0 * cb + uy0 * sb, -ux0 * sb + uy0 * cb
    a1, c1 = ux1 * cb + uy1 * sb, -ux1 * sb + uy1 * cb
    hl, hw = 0.5 * np.asarray(bl), 0.5 * np.asarray(bw)
    tol = TOUCH_TOL_M
    ok = (np.minimum(a0, a1) <= hl + tol) & (np.maximum(a0, a1) >= -hl - tol)
    ok &= (np.minimum(c0, c1) <= hw + tol) & (np.maximum(c0, c1) >= -hw - tol)
    # segment normal (not normalised: both sides scale alike)
    nx, ny = -(c1 - c0), a1 - a0
    ok &= np.abs(nx * a0 + ny * c0) <= hl * np.abs(nx) + hw * np.abs(ny) + tol * np.hypot(nx, ny)
    return ok


def relative_angle(x, y, heading, px, py) -> np.ndarray:
    """Angle [rad] in [0, pi] between a pose's heading and the direction to the point (px, py).

    The devkit's ``get_agent_relative_angle``; NaN where the point is the pose itself.
    """
    dx, dy = np.subtract(px, x), np.subtract(py, y)
    norm = np.hypot(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_angle = (dx * np.cos(heading) + dy * np.sin(heading)) / norm
    return np.arccos(np.clip(cos_angle, -1.0, 1.0))


def first_overlap_time(dx, dy, vx, vy, ah, al, aw, bh, bl, bw, t_min, t_max):
    """Earliest time in [t_min, t_max] at which box a (at the origin) and box b (centre offset
    (dx, dy), moving at (vx, vy) relative to a; headings fixed) overlap, with the latest time of
    that overlap interval; (inf, -inf) where they do not.

    Exact: on each of the 4 separating axes the projected offset is linear in time, so the
    axis overlaps on one time interval, and the boxes overlap on the intersection of the four.
    """
    ca, sa = np.cos(ah), np.sin(ah)
    cb, sb = np.cos(bh), np.sin(bh)
    cos_rel = np.abs(ca * cb + sa * sb)
    sin_rel = np.abs(sa * cb - ca * sb)
    hla, hwa, hlb, hwb = 0.5 * np.asarray(al), 0.5 * np.asarray(aw), 0.5 * np.asarray(bl), 0.5 * np.asarray(bw)
    lo = np.full(np.broadcast(dx, ah, bh).shape, float(t_min))
    hi = np.full(lo.shape, float(t_max))
    for ux, uy, extent in ((ca, sa, hla + hlb * cos_rel + hwb * sin_rel),
                           (-sa, ca, hwa + hlb * sin_rel + hwb * cos_rel),
                           (cb, sb, hlb + hla * cos_rel + hwa * sin_rel),
                           (-sb, cb, hwb + hla * sin_rel + hwa * cos_rel)):
        p0 = dx * ux + dy * uy  # projected offset at time 0
        v = vx * ux + vy * uy  # and its rate
        extent = extent + TOUCH_TOL_M
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-extent - p0) / v, (extent - p0) / v
        still = np.abs(v) < 1e-12
        lo = np.maximum(lo, np.where(still, np.where(np.abs(p0) <= extent, -np.inf, np.inf), np.minimum(t1, t2)))
        hi = np.minimum(hi, np.where(still, np.inf, np.maximum(t1, t2)))
    empty = lo > hi
    return np.where(empty, np.inf, lo), np.where(empty, -np.inf, hi)
