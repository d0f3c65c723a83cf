"""Map queries: signed distance to the drivable edge, lane assignment, reference paths."""

from __future__ import annotations

import numpy as np
import shapely

from r2lpl.sim import maps, metric_maps, types

from scenes import straight_map


def _curve_map() -> types.MapData:
    """A 90° left arc of radius 20 m (one 3.5 m lane) plus a square drivable_area apart."""
    a = np.linspace(-np.pi / 2, 0.0, 60)
    r = 20.0
    c = np.stack([r * np.cos(a), r + r * np.sin(a)], 1)
    normal = np.stack([-np.cos(a), -np.sin(a)], 1)  # towards the arc centre = left
    lane = types.Lane("arc", "lane", "rb", c, c + 1.75 * normal, c - 1.75 * normal, 3.5, 10.0)
    square = types.MapArea("lot", "carpark", shapely.box(100, 100, 120, 120))
    return types.MapData("curve", [lane], [square])


def test_signed_distance_is_exact_near_the_edge_and_within_a_cell_elsewhere() -> None:
    data = _curve_map()
    road = maps.RoadMap(data)
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-10, 30, (3000, 2)), rng.uniform(95, 125, (1000, 2))])
    surface = road.drivable
    inside = shapely.contains_xy(surface, pts[:, 0], pts[:, 1])
    exact = shapely.distance(surface.boundary, shapely.points(pts))
    exact = np.where(inside, -exact, exact)
    err = np.abs(road.distance_to_drivable(pts) - exact)
    near_edge = np.abs(exact) < maps.SDF_EXACT_BAND_M - road._sdf_res
    assert err[near_edge].max() <= 0.02  # where the 0.3 m compliance threshold is decided
    assert err.max() <= road._sdf_res  # raster accuracy elsewhere


def test_distance_outside_the_raster_grows_with_the_distance() -> None:
    road = maps.RoadMap(straight_map())
    far = road.distance_to_drivable(np.array([[150.0, 500.0], [150.0, 1000.0]]))
    assert far[1] > far[0] > 400


def test_points_on_a_lane_are_assigned_to_it_with_arc_length_and_offset() -> None:
    road = maps.RoadMap(straight_map(lanes=2))
    lane, s, lat = road.assign_lanes(np.array([[12.0, 0.4], [80.0, 3.0], [80.0, 9.0]]))
    assert road.lane_ids[lane[0]] == "lane0" and road.lane_ids[lane[1]] == "lane1"
    assert lane[2] == maps.NO_LANE
    np.testing.assert_allclose(s[:2], [12.0, 80.0])
    np.testing.assert_allclose(lat[:2], [0.4, -0.5])


def test_heading_breaks_ties_between_overlapping_lanes() -> None:
    x = np.linspace(0, 50, 11)
    fwd = np.stack([x, np.zeros_like(x)], 1)
    back = fwd[::-1].copy()
    half = np.array([0, 1.75])
    lanes = [types.Lane("east", "lane", "a", fwd, fwd + half, fwd - half, 3.5),
             types.Lane("west", "lane", "b", back, back - half, back + half, 3.5)]
    road = maps.RoadMap(types.MapData("two-way", lanes))
    lane, _, _ = road.assign_lanes(np.array([[20.0, 0.0], [20.0, 0.0]]), np.array([0.0, np.pi]))
    assert [road.lane_ids[i] for i in lane] == ["east", "west"]


def test_lane_graph_links_are_symmetric() -> None:
    x = np.linspace(0, 20, 5)
    a = np.stack([x, np.zeros_like(x)], 1)
    b = a + [20, 0]
    lanes = [types.Lane("a", "lane", "ra", a, a + [0, 1.75], a - [0, 1.75], 3.5, successors=["b"]),
             types.Lane("b", "lane", "rb", b, b + [0, 1.75], b - [0, 1.75], 3.5)]
    road = maps.RoadMap(types.MapData("chain", lanes))
    assert road.predecessors[1] == [0]
    assert road.lanes_linked(np.array([0, 1, 0]), np.array([1, 0, 0])).all()


def test_reference_path_projection_recovers_arc_length_and_offset() -> None:
    road = maps.RoadMap(_curve_map())
    path = road.reference_path(["arc"])
    np.testing.assert_allclose(path.length, 20 * np.pi / 2, rtol=1e-3)
    xy, h = path.interpolate(np.array([10.0]))
    normal = np.array([-np.sin(h[0]), np.cos(h[0])])
    s, lat, _ = path.project(xy + 0.8 * normal)
    np.testing.assert_allclose(s, 10.0, atol=0.05)
    np.testing.assert_allclose(lat, 0.8, atol=0.02)


def test_speed_limits_are_per_lane_with_nan_for_unknown() -> None:
    road = maps.RoadMap(straight_map(speed_limit_mps=None))
    assert np.isnan(road.speed_limit).all()
    assert maps.RoadMap(straight_map()).speed_limit.tolist() == [15.0, 15.0]


def test_metric_lane_hits_and_best_lane_agree_with_lane_candidates_and_assign_lanes() -> None:
    """The metrics' lane grid (`MetricLaneGrid.hits`, `LaneHits.best`) answers `lane_candidates`'
    and `assign_lanes`' questions: the same lanes contain each point, the same one is best."""
    from r2lpl.sim.synthetic import world

    road = world.map_entry(0, "four-way-0").road  # overlapping connectors in the junction
    rng = np.random.default_rng(3)
    lo, hi = road.seg_start.min(0), road.seg_start.max(0)
    xy = rng.uniform(lo, hi, (20000, 2))
    heading = rng.uniform(-np.pi, np.pi, len(xy))
    hits = metric_maps.metric_lane_grid(road).hits(xy)
    cand = road.lane_candidates(xy)
    for k in range(len(xy)):
        ours = set(hits.lane[k][hits.lane[k] >= 0].tolist())
        theirs = set(cand["lane"][k][cand["inside"][k]].tolist())
        assert ours == theirs, (k, xy[k])
    several = np.array([len(set(h[h >= 0].tolist())) > 1 for h in hits.lane])
    assert several.sum() > 100  # the junction's overlaps are exercised
    lane, s, _, _ = hits.best(heading)
    ref_lane, ref_s, _ = road.assign_lanes(xy, heading)
    np.testing.assert_array_equal(lane, ref_lane)
    # the same arc up to the joint overlap: both accept a point 0.5 m past an inner joint of a
    # lane's polyline; the grid then clips it to that segment's end, lane_candidates does not
    np.testing.assert_allclose(s, ref_s, atol=0.5)
    assert np.mean(np.abs(s - ref_s)[lane >= 0] < 1e-3) > 0.95
    assert np.isnan(s[lane < 0]).all() and (lane >= 0).sum() > 1000


def test_the_compiled_distance_transform_gives_scipys_bits_on_random_masks() -> None:
    import scipy.ndimage

    rng = np.random.default_rng(0)
    for _ in range(60):
        nx, ny = rng.integers(1, 40, 2)
        feature = rng.random((nx, ny)) < rng.choice([0.01, 0.05, 0.3, 0.9])
        feature[rng.integers(nx), rng.integers(ny)] = True
        want = scipy.ndimage.distance_transform_edt(~feature) * 0.1
        assert maps._distance_to(feature, 0.1).tobytes() == want.tobytes()
    empty = np.zeros((3, 4), bool)  # nothing to be near: scipy's answer, whatever it is
    assert maps._distance_to(empty, 0.1).tobytes() == (scipy.ndimage.distance_transform_edt(~empty) * 0.1).tobytes()


def test_the_gridded_nearest_segment_search_gives_shapelys_bits() -> None:
    rng = np.random.default_rng(1)
    a = rng.uniform(-20, 20, (300, 2))
    segs = np.concatenate([a, a + rng.normal(0, 3, (300, 2))], 1)
    segs[:5, 2:] = segs[:5, :2]  # degenerate segments (repeated ring points)
    segs[5] = [-30.0, -30.0, 30.0, 25.0]  # one long diagonal
    x, y = rng.uniform(-40, 40, 2000), rng.uniform(-40, 40, 2000)  # inside the grid and beyond it
    _, want = shapely.STRtree(shapely.linestrings(segs.reshape(-1, 2, 2))).query_nearest(
        shapely.points(x, y), return_distance=True, all_matches=False)
    for cell_m in (0.5, 2.0, 50.0):
        assert maps._nearest_segment_distance(x, y, segs, cell_m).tobytes() == want.tobytes()


def test_the_compiled_drivable_distance_equals_the_array_code_bit_for_bit() -> None:
    road = maps.RoadMap(_curve_map())
    rng = np.random.default_rng(0)
    lo, hi = road._sdf_lo - 30.0, road._sdf_lo + np.array(road._sdf.shape) * road._sdf_res + 30.0
    pts = rng.uniform(lo, hi, (5000, 2))  # inside the raster and beyond every edge
    np.testing.assert_array_equal(road.distance_to_drivable(pts), road.distance_to_drivable_array(pts))
    assert road.distance_to_drivable(pts.reshape(50, 100, 2)).shape == (50, 100)


def test_the_grid_nearest_path_point_is_as_near_as_the_kd_trees() -> None:
    road = maps.RoadMap(_curve_map())
    path = road.reference_path([road.data.lanes[0].lane_id])
    rng = np.random.default_rng(1)
    lo, hi = path.xy.min(0) - 80.0, path.xy.max(0) + 80.0
    pts = np.concatenate([rng.uniform(lo, hi, (3000, 2)),  # far and near
                          path.xy[::7] + rng.normal(0.0, 1.0, (len(path.xy[::7]), 2))])  # on the path
    grid, tree = path.nearest_point(pts), path.nearest_point(pts, compiled=False)
    d = lambda i: np.hypot(*(path.xy[i] - pts).T)  # noqa: E731
    np.testing.assert_array_equal(d(grid), d(tree))
    assert (grid == tree).mean() > 0.99  # only exact ties may differ
