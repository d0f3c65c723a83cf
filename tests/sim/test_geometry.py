"""Plane geometry: polylines by arc length; oriented boxes (corners, separating-axis overlap,
front-edge test, first overlap time)."""

from __future__ import annotations

import numpy as np
import shapely

from r2lpl.sim import geometry


def _polygon(x, y, h, length, width) -> shapely.Polygon:
    return shapely.Polygon(geometry.box_corners(x, y, h, length, width))


def _random_boxes(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [rng.uniform(-4, 4, n), rng.uniform(-4, 4, n), rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0.5, 6, n), rng.uniform(0.5, 3, n)]


def test_corners_are_front_left_front_right_rear_right_rear_left() -> None:
    c = geometry.box_corners(1.0, 2.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c, [[3, 3], [3, 1], [-1, 1], [-1, 3]])
    turned = geometry.box_corners(0.0, 0.0, np.pi / 2, 4.0, 2.0)  # facing +y: front-left is at -x
    np.testing.assert_allclose(turned[0], [-1, 2], atol=1e-12)
    assert geometry.box_corners(np.zeros((3, 5)), 0, 0, 1, 1).shape == (3, 5, 4, 2)


def test_overlap_matches_shapely_on_random_boxes() -> None:
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 3000), _random_boxes(rng, 3000)
    ours = geometry.boxes_overlap(*a, *b)
    ref = shapely.intersects(shapely.polygons(geometry.box_corners(*a)), shapely.polygons(geometry.box_corners(*b)))
    assert 0.1 < ours.mean() < 0.9  # both outcomes are exercised
    np.testing.assert_array_equal(ours, ref)


def test_touching_boxes_overlap_and_a_gap_does_not() -> None:
    # two 2 x 2 squares side by side: touching at x = 1, then 1 mm apart
    assert geometry.boxes_overlap(0, 0, 0, 2, 2, 2.0, 0, 0, 2, 2)
    assert not geometry.boxes_overlap(0, 0, 0, 2, 2, 2.001, 0, 0, 2, 2)
    # a diamond whose corner is 1 mm short of the square's edge
    assert not geometry.boxes_overlap(0, 0, 0, 2, 2, 1.0 + np.sqrt(2) + 0.001, 0, np.pi / 4, 2, 2)


def test_overlap_broadcasts_over_leading_shapes() -> None:
    out = geometry.boxes_overlap(np.zeros((4, 1)), 0, 0, 2, 2, np.linspace(0, 6, 5)[None, :], 0, 0, 2, 2)
    assert out.shape == (4, 5)
    np.testing.assert_array_equal(out[0], [True, True, False, False, False])


def test_segment_box_test_matches_shapely() -> None:
    rng = np.random.default_rng(1)
    p0, p1 = rng.uniform(-4, 4, (2, 2000, 2))
    box = _random_boxes(rng, 2000)
    ours = geometry.segment_intersects_box(p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1], *box)
    ref = shapely.intersects(shapely.linestrings(np.stack([p0, p1], 1)), shapely.polygons(geometry.box_corners(*box)))
    assert 0.1 < ours.mean() < 0.9
    np.testing.assert_array_equal(ours, ref)


def test_relative_angle_is_zero_ahead_and_pi_behind() -> None:
    a = geometry.relative_angle(0.0, 0.0, 0.0, np.array([5.0, 0.0, -3.0]), np.array([0.0, 2.0, 0.0]))
    np.testing.assert_allclose(a, [0.0, np.pi / 2, np.pi], atol=1e-12)


def test_first_overlap_time_equals_stepping_the_boxes() -> None:
    rng = np.random.default_rng(2)
    n = 2000
    a, b = _random_boxes(rng, n), _random_boxes(rng, n)
    b[0] = b[0] * 4  # start further apart, then move
    b[1] = b[1] * 4
    v = rng.uniform(-8, 8, (2, n))
    steps = 0.1 * np.arange(1, 30)
    stepped = geometry.boxes_overlap(a[0][:, None], a[1][:, None], a[2][:, None], a[3][:, None], a[4][:, None],
                                     b[0][:, None] + v[0][:, None] * steps, b[1][:, None] + v[1][:, None] * steps,
                                     b[2][:, None], b[3][:, None], b[4][:, None])  # (n, 29)
    first_step = np.where(stepped.any(1), 0.1 * (1 + np.argmax(stepped, 1)), np.inf)
    lo, hi = geometry.first_overlap_time(b[0] - a[0], b[1] - a[1], v[0], v[1], a[2], a[3], a[4], b[2], b[3], b[4],
                                         0.1, 2.9)
    k = np.ceil(np.minimum(lo, 10.0) / 0.1 - 1e-6)
    analytic = np.where(np.isfinite(lo) & (k * 0.1 <= hi + 1e-6), k * 0.1, np.inf)
    assert np.isfinite(first_step).mean() > 0.1
    np.testing.assert_allclose(analytic, first_step)


# ------------------------------------------------------------------ polylines
def test_arc_length_both_ways_agrees_with_a_plain_loop() -> None:
    rng = np.random.default_rng(3)
    pts = np.cumsum(rng.normal(size=(40, 2)), 0)
    loop = [0.0]
    for a, b in zip(pts[:-1], pts[1:]):
        loop.append(loop[-1] + float(np.sqrt(((b - a) ** 2).sum())))
    np.testing.assert_allclose(geometry.arc_length(pts), loop, rtol=1e-12)
    np.testing.assert_allclose(geometry.arc_length_hypot(pts), loop, rtol=1e-12)


def test_resample_by_spacing_keeps_the_ends_and_spaces_points_evenly() -> None:
    pts = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # a repeated point, 7 m long
    out = geometry.resample_by_spacing(pts, 0.5)
    assert len(out) == 15
    np.testing.assert_allclose(out[[0, -1]], [[0, 0], [3, 4]])
    np.testing.assert_allclose(np.diff(geometry.arc_length(out)), 0.5, atol=1e-12)
    assert geometry.resample_by_spacing(np.array([[1.0, 2.0]]), 0.5).shape == (2, 2)


def test_resample_by_count_gives_that_many_points_at_equal_arcs() -> None:
    out = geometry.resample_by_count(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 5)
    np.testing.assert_allclose(out, [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]], atol=1e-12)
    np.testing.assert_allclose(geometry.resample_by_count(np.ones((3, 2)), 4), np.ones((4, 2)))


def test_interpolate_at_arc_length_takes_any_query_shape_and_clamps() -> None:
    values = np.array([[0.0, 0.0, 1.0], [2.0, 4.0, 1.0]])  # (P, D) = (2, 3)
    out = geometry.interpolate_at_arc_length(np.array([[-1.0, 0.5], [1.0, 9.0]]), np.array([0.0, 1.0]), values)
    assert out.shape == (2, 2, 3)
    np.testing.assert_allclose(out[0, 1], [1.0, 2.0, 1.0])
    np.testing.assert_allclose(out[[0, 1], [0, 1]], values)
