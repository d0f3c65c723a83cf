"""Procedural road layouts: lane geometry, lane graph, routes, signals, determinism, format."""

from __future__ import annotations

import functools
import math
import pathlib

import matplotlib
import numpy as np
import pytest
import shapely

from r2lpl.sim import format as fmt
from r2lpl.sim import geometry, maps, types
from r2lpl.sim import synthetic
from r2lpl.sim.synthetic import curves, intersections, layouts

matplotlib.use("Agg")

SEED = 0
SDF_RESOLUTION_M = 0.25  # coarser than the default to keep the suite fast; checks keep margins
MAX_JOINT_GAP_M = 0.01
MAX_JOINT_TURN_DEG = 2.0
MAX_STRAIGHT_SPACING_M = 5.0
MAX_CURVE_SPACING_M = 1.0
MAX_REFERENCE_GAP_M = 0.3
MAP_EDGE_M = 0.5


@functools.cache
def all_layouts() -> dict[str, layouts.Layout]:
    """The catalog plus variants that cover the parameter ranges the catalog does not."""
    out = dict(synthetic.layout_catalog(SEED))
    rng = np.random.default_rng(7)
    out["straight-1"] = synthetic.make_straight_road("straight-1", rng, lanes_per_direction=1)
    out["straight-4"] = synthetic.make_straight_road("straight-4", rng, lanes_per_direction=4)
    out["curves-2lane"] = synthetic.make_curved_road("curves-2lane", rng, min_radius_m=15.0, lanes_per_direction=2)
    out["four-way-protected"] = synthetic.make_four_way("four-way-protected", rng, lanes_ew=2, lanes_ns=2,
                                                        protected_left=True)
    out["four-way-permissive"] = synthetic.make_four_way("four-way-permissive", rng, lanes_ew=1, lanes_ns=3,
                                                         protected_left=False)
    out["t-protected"] = synthetic.make_t_junction("t-protected", rng, lanes_main=2, lanes_stem=1,
                                                   protected_left=True)
    out["merge-2lane"] = synthetic.make_merge("merge-2lane", rng, lanes=2)
    out["pickup-1lane"] = synthetic.make_pickup_dropoff("pickup-1lane", rng, lanes_per_direction=1)
    return out


NAMES = sorted(["city-grid-0", "four-way-0", "t-junction-0", "highway-0", "straight-0", "curves-0", "merge-0",
                "lane-drop-0", "pickup-0", "straight-1", "straight-4", "curves-2lane", "four-way-protected",
                "four-way-permissive", "t-protected", "merge-2lane", "pickup-1lane"])
SIGNALISED = [n for n in NAMES if n.startswith(("four-way", "t-", "city"))]


@functools.cache
def road_map(name: str) -> maps.RoadMap:
    return maps.RoadMap(all_layouts()[name].map, sdf_resolution_m=SDF_RESOLUTION_M)


def _lanes(layout: layouts.Layout) -> dict[str, types.Lane]:
    return {l.lane_id: l for l in layout.map.lanes}


def _segment_headings(points: np.ndarray) -> np.ndarray:
    d = np.diff(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _turn_deg(a: float, b: float) -> float:
    return abs(math.degrees(float(types.wrap_angle(b - a))))


def test_catalog_has_every_map_in_order_each_named_by_its_map_id() -> None:
    """(Its build time, goal < 2 s, is bench/micro.py's ``layout_catalog_first_s``.)"""
    cat = synthetic.layout_catalog(SEED)
    assert list(cat) == list(synthetic.CATALOG_MAP_IDS)
    assert all(layout.map_id == name for name, layout in cat.items())


@pytest.mark.parametrize("name", NAMES)
def test_lane_polygons_are_valid_and_boundaries_match_centrelines(name: str) -> None:
    layout = all_layouts()[name]
    ids = [l.lane_id for l in layout.map.lanes]
    assert len(ids) == len(set(ids)), "lane ids must be unique per map"
    for lane in layout.map.lanes:
        c = lane.centerline
        assert lane.kind in ("lane", "lane_connector")
        assert len(c) >= 2 and np.all(np.isfinite(c))
        assert lane.left_boundary.shape == c.shape and lane.right_boundary.shape == c.shape
        np.testing.assert_allclose(np.linalg.norm(lane.left_boundary - lane.right_boundary, axis=1), lane.width,
                                   atol=1e-9, err_msg=lane.lane_id)
        assert maps.lane_polygon(lane).is_valid, lane.lane_id
        assert shapely.Polygon(np.concatenate([lane.left_boundary, lane.right_boundary[::-1]])).is_valid, lane.lane_id
        spacing = np.linalg.norm(np.diff(c, axis=0), axis=1)
        assert spacing.max() <= MAX_STRAIGHT_SPACING_M, lane.lane_id
        h = _segment_headings(c)
        bends = np.abs(types.wrap_angle(np.diff(h))) > 1e-6
        curved = np.r_[bends, False] | np.r_[False, bends]  # segments next to a bend
        if curved.any():
            assert spacing[curved].max() <= MAX_CURVE_SPACING_M, lane.lane_id
        assert lane.speed_limit is not None and 0 < lane.speed_limit <= 30.0


@pytest.mark.parametrize("name", NAMES)
def test_connected_lanes_meet_end_to_start_with_continuous_heading(name: str) -> None:
    lanes = _lanes(all_layouts()[name])
    for lane in lanes.values():
        for sid in lane.successors:
            nxt = lanes[sid]
            assert lane.lane_id in nxt.predecessors, f"{sid} lacks predecessor {lane.lane_id}"
            gap = np.linalg.norm(lane.centerline[-1] - nxt.centerline[0])
            assert gap < MAX_JOINT_GAP_M, f"{lane.lane_id} -> {sid}: gap {gap:.4f} m"
            for a, b in ((lane.left_boundary, nxt.left_boundary), (lane.right_boundary, nxt.right_boundary)):
                assert np.linalg.norm(a[-1] - b[0]) < MAX_JOINT_GAP_M, f"{lane.lane_id} -> {sid}: boundaries"
            turn = _turn_deg(_segment_headings(lane.centerline)[-1], _segment_headings(nxt.centerline)[0])
            assert turn < MAX_JOINT_TURN_DEG, f"{lane.lane_id} -> {sid}: heading jumps {turn:.2f} deg"
        for pid in lane.predecessors:
            assert lane.lane_id in lanes[pid].successors
        for side, back in (("left_neighbor", "right_neighbor"), ("right_neighbor", "left_neighbor")):
            other = getattr(lane, side)
            if other is not None:
                assert getattr(lanes[other], back) == lane.lane_id
                assert lanes[other].roadblock_id == lane.roadblock_id, "side-by-side lanes share a roadblock"
                mid = len(lane.centerline) // 2
                h_self = _segment_headings(lane.centerline)[min(mid, len(lane.centerline) - 2)]
                h_other = _segment_headings(lanes[other].centerline)
                assert np.min(np.abs(types.wrap_angle(h_other - h_self))) < math.radians(20), "same direction"


@pytest.mark.parametrize("name", NAMES)
def test_routes_follow_successors_and_stay_on_the_drivable_surface(name: str) -> None:
    layout = all_layouts()[name]
    lanes = _lanes(layout)
    rm = road_map(name)
    assert layout.routes
    for route_name, route in layout.routes.items():
        assert route, route_name
        for a, b in zip(route[:-1], route[1:]):
            assert b in lanes[a].successors, f"{route_name}: {b} does not follow {a}"
        ref = rm.reference_path(route)
        gaps = np.linalg.norm(np.diff(ref.xy, axis=0), axis=1)
        assert gaps.max() <= MAX_REFERENCE_GAP_M, route_name
        expected = sum(float(np.linalg.norm(np.diff(lanes[l].centerline, axis=0), axis=1).sum()) for l in route)
        assert ref.length == pytest.approx(expected, rel=1e-3), f"{route_name}: reference path skips a lane"
        inner = (ref.s > MAP_EDGE_M) & (ref.s < ref.length - MAP_EDGE_M)  # routes end on the map's edge
        assert np.all(rm.distance_to_drivable(ref.xy[inner]) < 0.0), f"{route_name} leaves the drivable surface"
        surface = shapely.union_all([maps.lane_polygon(lanes[l]) for l in route]).buffer(1e-3)
        assert surface.geom_type == "Polygon", f"{route_name}: its lanes' surface is not connected"


@pytest.mark.parametrize("name", ["curves-0", "curves-2lane"])
def test_tight_curve_route_reaches_the_minimum_radius(name: str) -> None:
    layout = all_layouts()[name]
    radius = layout.meta["min_lane_radius_m"]
    assert radius == 15.0
    for route_name in ("tight_curve", "tight_curve_backward"):
        ref = road_map(name).reference_path(layout.routes[route_name])
        step = 4  # Menger curvature through points 1 m apart along the 0.25 m reference
        a, b, c = ref.xy[:-2 * step], ref.xy[step:-step], ref.xy[2 * step:]
        cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
        kappa = 2 * cross / (np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1))
        assert kappa.max() == pytest.approx(1.0 / radius, rel=0.03), route_name
    # the lanes off the inside are gentler: every other forward lane stays below 1 / radius
    for k in range(1, layout.meta["lanes_per_direction"]):
        lanes = _lanes(layout)
        peak = max(curves.max_curvature(curves.Curve(lanes[l].centerline, maps.polyline_heading(
            lanes[l].centerline))) for l in layout.routes[f"forward_lane{k}"])
        assert peak < 1.0 / radius


def test_speed_limits_drop_on_tight_curves_and_turns() -> None:
    layout = all_layouts()["curves-0"]
    limits = [layout.lane(l).speed_limit for l in layout.routes["tight_curve"]]
    assert min(limits) == pytest.approx(math.sqrt(curves.CURVE_LATERAL_ACCEL_MPS2 * 15.0), abs=0.1)
    assert max(limits) == layout.meta["speed_limit_mps"]
    four = all_layouts()["four-way-0"]
    right = four.lane(four.routes["south_to_east_right_turn"][len(four.routes["south_to_east_right_turn"]) // 2])
    assert right.kind == "lane_connector" and right.speed_limit < four.meta["speed_limit_mps"]


@pytest.mark.parametrize("name", ["four-way-0", "four-way-protected", "four-way-permissive", "t-junction-0"])
def test_junction_routes_turn_the_way_their_names_say(name: str) -> None:
    layout = all_layouts()[name]
    lanes = _lanes(layout)
    expected = {"straight": 0.0, "left_turn": 90.0, "right_turn": -90.0}
    arms = set(layout.meta["junctions"]["j0"]["arms"])
    movements = [r for r in layout.routes if "_to_" in r and "_lane" not in r]
    assert len(movements) == len(arms) * (len(arms) - 1)  # every arm to every other arm
    for route_name in movements:
        route = layout.routes[route_name]
        conn = [l for l in route if lanes[l].kind == "lane_connector"]
        assert len(conn) == 1, route_name
        c = lanes[conn[0]].centerline
        h = _segment_headings(c)
        turn = math.degrees(float(types.wrap_angle(h[-1] - h[0])))
        movement = next(m for m in expected if route_name.endswith(m))
        assert turn == pytest.approx(expected[movement], abs=3.0), route_name
        assert lanes[route[0]].kind == "lane" and lanes[route[-1]].kind == "lane"


@pytest.mark.parametrize("name", SIGNALISED)
def test_junction_areas_cover_connectors_and_name_crosswalks_and_stop_lines(name: str) -> None:
    layout = all_layouts()[name]
    kinds = {a.area_id: a.kind for a in layout.map.areas}
    assert set(layout.crosswalks) <= {k for k, v in kinds.items() if v == "crosswalk"}
    assert set(layout.stop_lines) == {k for k, v in kinds.items() if v == "stop_line"}
    boxes = [a.geometry for a in layout.map.areas if a.kind == "intersection"]
    lanes = _lanes(layout)
    for jid, info in layout.meta["junctions"].items():
        box = next(a.geometry for a in layout.map.areas if a.area_id == f"intersection_{jid}")
        for arm in info["arms"].values():
            cw = layout.crosswalks[arm["crosswalk"]]
            assert cw.is_valid and cw.area > 5.0
            assert cw.intersects(box)
            if "stop_line" in arm:
                sl = layout.stop_lines[arm["stop_line"]]
                for lid in arm["incoming"]:  # each approach lane ends on its stop line
                    assert sl.distance(shapely.Point(lanes[lid].centerline[-1])) < 1e-6
    conn = [maps.lane_polygon(l) for l in layout.map.lanes if l.kind == "lane_connector"]
    assert shapely.union_all(boxes).buffer(1e-6).contains(shapely.union_all(conn))
    walk = shapely.union_all(list(layout.walkways.values()))
    drivable = road_map(name).drivable
    assert walk.intersection(drivable).area < 1e-3 * walk.area, "walkways lie beside the road"


@pytest.mark.parametrize("name", SIGNALISED)
def test_traffic_light_cycle_never_greens_conflicting_groups(name: str) -> None:
    layout = all_layouts()[name]
    lanes = _lanes(layout)
    owners = [c for ids in layout.signals.values() for c in ids]
    assert len(owners) == len(set(owners)), "a connector belongs to one group"
    assert all(lanes[c].kind == "lane_connector" for c in owners)
    conflicts = intersections.conflicting_groups(layout)
    assert conflicts, "a junction has crossing movements"
    dt = 0.1
    plans = layout.meta["signal_plans"]
    longest = max(len(p) for p in plans.values()) * (intersections.DEFAULT_GREEN_S + intersections.DEFAULT_YELLOW_S
                                                      + intersections.DEFAULT_ALL_RED_S)
    num_steps = int(2 * longest / dt)
    lights = synthetic.traffic_light_cycle(layout, num_steps, dt, np.random.default_rng(3))
    assert set(lights) == set(owners)
    state = {g: lights[ids[0]] for g, ids in layout.signals.items()}
    for g, ids in layout.signals.items():
        for c in ids:
            np.testing.assert_array_equal(lights[c], state[g])  # controlled together
        assert np.any(state[g] == types.TrafficLight.GREEN), f"{g} never turns green"
        assert lights[ids[0]].dtype == np.int8 and lights[ids[0]].shape == (num_steps,)
    for g1, g2 in conflicts:
        both = (state[g1] != types.TrafficLight.RED) & (state[g2] != types.TrafficLight.RED)
        assert not both.any(), f"{g1} and {g2} conflict but are open together"


@pytest.mark.parametrize("name", ["four-way-protected", "t-protected"])
def test_protected_left_groups_hold_no_crossing_movements(name: str) -> None:
    layout = all_layouts()[name]
    lanes = _lanes(layout)
    for g, ids in layout.signals.items():
        for a in ids:
            for c in ids:
                if a < c:
                    assert not intersections.connectors_conflict(lanes[a], lanes[c]), f"{g}: {a} x {c}"


def test_green_phase_offset_opens_the_group_at_the_requested_time() -> None:
    layout = all_layouts()["city-grid-0"]
    dt, at = 0.1, 2.0
    group = layout.meta["signal_plans"]["j10"][-1]
    offsets = synthetic.green_phase_offset(layout, group, at_time_s=at, green_elapsed_s=-1.0)
    lights = synthetic.traffic_light_cycle(layout, 60, dt, np.random.default_rng(0), phase_offset_s=offsets)
    s = lights[layout.signals[group][0]]
    assert s[int(round(at / dt)) - 1] == types.TrafficLight.RED
    assert s[int(round((at + 1.0) / dt)) + 1] == types.TrafficLight.GREEN


def _assert_layouts_equal(a: layouts.Layout, b: layouts.Layout) -> None:
    assert [l.lane_id for l in a.map.lanes] == [l.lane_id for l in b.map.lanes]
    for la, lb in zip(a.map.lanes, b.map.lanes):
        for f in ("centerline", "left_boundary", "right_boundary"):
            np.testing.assert_array_equal(getattr(la, f), getattr(lb, f))
        assert (la.successors, la.predecessors, la.speed_limit, la.width) == (
            lb.successors, lb.predecessors, lb.speed_limit, lb.width)
    assert [shapely.to_wkb(x.geometry) for x in a.map.areas] == [shapely.to_wkb(x.geometry) for x in b.map.areas]
    assert a.routes == b.routes and a.signals == b.signals and a.meta == b.meta


def test_same_seed_gives_identical_layouts_and_another_seed_differs() -> None:
    first, again = synthetic.layout_catalog(11), synthetic.layout_catalog(11)
    for name in first:
        _assert_layouts_equal(first[name], again[name])
    other = synthetic.layout_catalog(12)
    assert any(first[n].meta != other[n].meta for n in first)
    # a map does not depend on which other maps were built
    alone = synthetic.layout_catalog(11, names=["pickup-0"])["pickup-0"]
    _assert_layouts_equal(alone, first["pickup-0"])


@pytest.mark.parametrize("lanes", [1, 2, 3, 4])
def test_straight_road_has_neighbours_shared_roadblocks_and_drawn_parameters(lanes: int) -> None:
    layout = synthetic.make_straight_road("s", np.random.default_rng(lanes), lanes_per_direction=lanes)
    w, limit = layout.meta["lane_width_m"], layout.meta["speed_limit_mps"]
    assert layouts.LANE_WIDTH_RANGE_M[0] <= w <= layouts.LANE_WIDTH_RANGE_M[1]
    assert layouts.SPEED_LIMIT_RANGE_MPS[0] <= limit <= layouts.SPEED_LIMIT_RANGE_MPS[1]
    lanes_by_id = _lanes(layout)
    first = [lanes_by_id[r[0]] for n, r in layout.routes.items() if n.startswith("forward_lane")]
    assert len(first) == lanes and len({l.roadblock_id for l in first}) == 1
    for k, lane in enumerate(first):  # lane 0 is the curb lane, neighbours counted inwards
        assert lane.right_neighbor == (first[k - 1].lane_id if k > 0 else None)
        assert lane.left_neighbor == (first[k + 1].lane_id if k + 1 < lanes else None)
        assert lane.centerline[0, 1] == pytest.approx(-(lanes - k - 0.5) * w)
    assert ("lane_change_left" in layout.routes) == (lanes >= 2)


def test_lane_drop_and_merge_end_in_their_neighbour_lane() -> None:
    drop = all_layouts()["lane-drop-0"]
    taper = drop.lane(drop.meta["taper_lane"])
    (succ,) = taper.successors
    assert taper.left_neighbor is not None and drop.lane(taper.left_neighbor).successors == [succ]
    assert drop.routes["lane_drop"][-1] == drop.routes["main_straight"][-1]
    merge = all_layouts()["merge-2lane"]
    taper = merge.lane(merge.meta["taper_lane"])
    assert taper.successors == [merge.routes["main_straight"][merge.routes["main_straight"].index(
        taper.left_neighbor) + 1]]
    accel = merge.lane(merge.meta["accel_lane"])
    assert accel.left_neighbor in merge.routes["main_straight"]
    assert merge.routes["merge"][-1] == merge.routes["main_straight"][-1]


def test_pickup_layout_has_a_carpark_beside_its_layby() -> None:
    layout = all_layouts()["pickup-0"]
    carpark = next(a.geometry for a in layout.map.areas if a.kind == "carpark")
    bay = maps.lane_polygon(layout.lane("layby_bay"))
    assert carpark.distance(bay) < 1e-6 and carpark.intersection(bay).area < 1e-6
    assert all(carpark.contains(shapely.Point(s["x"], s["y"])) for s in layout.meta["parking_stalls"])
    assert all(bay.contains(shapely.Point(s["x"], s["y"])) for s in layout.meta["pickup_spots"])
    assert "layby_bay" in layout.routes["pickup_dropoff"]
    assert layout.meta["crosswalk"] in layout.crosswalks


def _scenario_along(layout: layouts.Layout, route_name: str, speed_mps: float = 5.0, num_steps: int = 60,
                    dt: float = 0.1) -> types.Scenario:
    lanes = _lanes(layout)
    route = layout.routes[route_name]
    path = geometry.resample_by_spacing(np.concatenate([lanes[l].centerline for l in route]), 0.25)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    t = np.arange(num_steps) * dt
    x, y = np.interp(speed_mps * t, s, path[:, 0]), np.interp(speed_mps * t, s, path[:, 1])
    tr = types.Trajectory.zeros((1, num_steps))
    tr.x[0], tr.y[0] = x, y
    tr.heading[0] = np.interp(speed_mps * t, s, np.unwrap(maps.polyline_heading(path)))
    tr.vx[0], tr.vy[0] = np.gradient(x, dt), np.gradient(y, dt)
    tr.length[0], tr.width[0], tr.valid[0] = types.EGO.length_m, types.EGO.width_m, True
    tr.heading[0] = types.wrap_angle(tr.heading[0])
    lights = synthetic.traffic_light_cycle(layout, num_steps, dt, np.random.default_rng(0))
    return types.Scenario(
        scenario_id=f"{layout.map_id}-0", scenario_type="following_lane_with_lead", map_id=layout.map_id, dt=dt,
        num_steps=num_steps, current_step=20, route_lane_ids=list(route), track_ids=["ego"],
        categories=np.array([types.ObjectCategory.EGO], np.int8), tracks=tr, traffic_lights=lights,
        source="synthetic", split="test", seed=SEED, metadata={"route": route_name, "layout": layout.meta})


def test_layouts_round_trip_through_the_scenario_format(tmp_path: pathlib.Path) -> None:
    cat = synthetic.layout_catalog(SEED)
    scen = [_scenario_along(layout, next(iter(layout.routes))) for layout in cat.values()]
    out = fmt.write_scenario_set(types.ScenarioSet(scen, {n: l.map for n, l in cat.items()}), tmp_path / "set")
    back, skipped = fmt.read_scenario_set(out)
    assert skipped == [] and sorted(back.maps) == sorted(cat)
    for name, layout in cat.items():
        got = {l.lane_id: l for l in back.maps[name].lanes}
        assert sorted(got) == sorted(l.lane_id for l in layout.map.lanes)
        for lane in layout.map.lanes:
            np.testing.assert_array_equal(got[lane.lane_id].left_boundary, lane.left_boundary)
            assert got[lane.lane_id].successors == lane.successors
            assert got[lane.lane_id].kind == lane.kind
        areas = {a.area_id: a for a in back.maps[name].areas}
        assert sorted(areas) == sorted(a.area_id for a in layout.map.areas)
        assert all(a.geometry.equals(areas[a.area_id].geometry) for a in layout.map.areas)
        s = back.by_id(f"{name}-0")
        assert s.metadata["layout"]["layout"] == layout.meta["layout"]  # meta is plain JSON
        assert sorted(s.traffic_lights) == sorted(c for ids in layout.signals.values() for c in ids)


def test_plot_layout_draws_every_element(tmp_path: pathlib.Path) -> None:
    import matplotlib.pyplot as plt

    layout = all_layouts()["pickup-0"]
    fig, ax = plt.subplots()
    synthetic.plot_layout(layout, ax)
    assert len(ax.patches) >= len(layout.map.lanes) + len(layout.map.areas)
    fig.savefig(tmp_path / "pickup.png")
    plt.close(fig)
