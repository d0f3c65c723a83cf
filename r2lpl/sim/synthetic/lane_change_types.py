"""Scenario type `changing_lane`: a blocked or slow lane (cones, a broken-down car, a truck), a
lane drop, or an on-ramp merge. Unlike the other road types the expert follows a reference
that is not a lane centreline: the target lanes' centreline, shifted onto the start lane and
blended across to the target (`lane_change_reference`). The road types' helpers (ego start,
leads, background traffic) are `road_types`'.
"""

from __future__ import annotations

import numpy as np

from r2lpl.sim import geometry
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import types
from r2lpl.sim.synthetic import behaviour, surroundings
from r2lpl.sim.synthetic import road_types as rt
from r2lpl.sim.synthetic import scenario_types as st


def lane_change_reference(road: maps_lib.RoadMap, start: list[str], target: list[str], s_from: float,
                          s_to: float) -> maps_lib.ReferencePath:
    """The target lanes' centreline shifted onto the start lanes before s_from, blended (quintic) to
    the target by s_to (arcs along the target)."""
    tgt = road.reference_path(target)
    src = road.reference_path(start)
    s_src, lat, _ = src.project(tgt.xy)
    _, lat_t, _ = tgt.project(src.interpolate(s_src)[0])
    h = tgt.heading
    normal = np.stack([-np.sin(h), np.cos(h)], -1)
    w = 1.0 - behaviour.quintic((tgt.s - s_from) / max(s_to - s_from, 1.0))[0]
    xy = tgt.xy + (w * lat_t)[:, None] * normal
    s = geometry.arc_length(xy)
    lane_src, _, _ = road.assign_lanes(xy, maps_lib.polyline_heading(xy))
    lane = np.where(w > 0.5, np.where(lane_src >= 0, lane_src, tgt.lane_index), tgt.lane_index)
    return maps_lib.ReferencePath(xy=xy, heading=maps_lib.polyline_heading(xy), s=s, lane_index=lane)


@st.register("changing_lane")
def changing_lane(rng, catalog) -> st.Plan:
    u = rng.random()
    if u < 0.15:
        return _merge(rng, catalog)
    if u < 0.3:
        return _lane_drop(rng, catalog)
    b, lanes, path, v0, s0, limit = rt.ego_on_lane(rng, catalog, rt.MULTI_LANE_MAPS, (0.5, 0.9), need_neighbour=True)
    road = b.road
    start_lanes = lanes
    if b.entry.name == "city-grid-0":
        name = next(n for n, r in b.layout.routes.items() if r == lanes and n.endswith("_start"))
        target = list(b.layout.routes[name.replace("_start", "")])
    else:
        key = st.lane_routes(road).chain_of[lanes[0]]
        chains = st.lane_routes(road).chains
        sides = [k for k in ((key[0], key[1], key[2] + 1), (key[0], key[1], key[2] - 1)) if k in chains]
        target = list(chains[sides[int(rng.integers(len(sides)))]])
    s0 = float(rng.uniform(5.0, max(6.0, 0.25 * b.reference(path).length)))
    v0 = max(v0, 5.0)
    x, y, _ = b.pose(path, s0)
    tgt_ref = road.reference_path(target)
    s0_t = float(tgt_ref.project(np.array([x, y]))[0])
    begin = s0_t + v0 * float(rng.uniform(3.0, 5.5))
    end = begin + max(25.0, v0 * float(rng.uniform(3.0, 5.0)))
    if end + v0 * 12.0 > tgt_ref.length:
        raise st.Redraw("target lane too short")
    reference = lane_change_reference(road, start_lanes, target, begin, end)
    ego_path = b.path(target, reference)
    s_ego = float(reference.project(np.array([x, y]))[0])
    b.set_ego(ego_path, s_ego, v0)
    # why change: something slow or stopped in the ego's lane ahead
    reason = str(rng.choice(["stopped", "cones", "slow"], p=[0.35, 0.35, 0.3]))
    s_block = s0 + (end - s0_t) + float(rng.uniform(10.0, 40.0))
    if reason == "slow":
        rt.add_lead(b, path, s0, s_block - s0, 0.45 * v0, st.long_vehicle_driver(rng, desired_speed_factor=0.5),
                 st.sample_size(rng, "truck"))
    else:
        size = st.sample_size(rng, "car")
        bx, by, bh = b.pose(path, s_block)
        b.add_static(bx, by, bh, size, int(types.ObjectCategory.VEHICLE), "parked")
        if reason == "cones":
            side = -1.0 if _target_on_left(road, start_lanes, target) else 1.0
            surroundings.cones_across(b, path, s_block - 25.0, s_block - 6.0, side)
    b.reserve(start_lanes, s0 - 10.0, s_block + 30.0)
    b.reserve(target, s0_t - 12.0, s0_t + 25.0)
    lights = rt.road_lights(b, rng)
    center = np.asarray(b.pose(path, s0 + 40.0)[:2])
    rt.background(b, center, rng, float(rng.uniform(25.0, 70.0)), lights)
    return rt.plan("changing_lane", b, target, lights, dict(variant=reason, change_from_m=round(begin - s0_t, 1)),
                 reference)


def _target_on_left(road: maps_lib.RoadMap, start: list[str], target: list[str]) -> bool:
    ref = road.reference_path(start)
    c = road.lanes[road.lane_index[target[0]]].centerline
    _, lat, _ = ref.project(c[:1])
    return bool(lat[0] > 0)


def _lane_drop(rng, catalog) -> st.Plan:
    entry = catalog.pick(rng, ("lane-drop-0",))
    b = st.WorldBuilder(entry, rng)
    road, layout = entry.road, entry.layout
    start = list(layout.routes["lane_change_left_start"])
    target = list(layout.routes["main_straight"])
    path = b.path(start)
    limit = rt.limit_on(road, target)
    v0 = float(rng.uniform(0.55, 0.9)) * limit
    taper_s = float(layout.meta["taper_start_m"])
    s0 = float(rng.uniform(max(5.0, taper_s - v0 * 9.0), max(6.0, taper_s - v0 * 5.0)))
    tgt_ref = road.reference_path(target)
    x, y, _ = b.pose(path, s0)
    s0_t = float(tgt_ref.project(np.array([x, y]))[0])
    begin = s0_t + v0 * float(rng.uniform(2.5, 4.0))
    end = min(begin + max(25.0, v0 * 3.5), taper_s + 20.0)
    reference = lane_change_reference(road, start, target, begin, end)
    ego_path = b.path(target, reference)
    b.set_ego(ego_path, float(reference.project(np.array([x, y]))[0]), v0)
    b.reserve(start, s0 - 10.0, s0 + 200.0)
    b.reserve(target, s0_t - 12.0, s0_t + 20.0)
    rt.background(b, np.asarray([x + 60.0, y]), rng, float(rng.uniform(20.0, 60.0)))
    return rt.plan("changing_lane", b, target, {}, dict(variant="lane_drop"), reference)


def _merge(rng, catalog) -> st.Plan:
    entry = catalog.pick(rng, ("merge-0",))
    b = st.WorldBuilder(entry, rng)
    road, layout = entry.road, entry.layout
    route = st.extend(road, list(layout.routes["merge"]), 900.0)
    path = b.path(route)
    starts = st.lane_starts(road, route)
    accel = starts[layout.meta["accel_lane"]]
    limit = rt.limit_on(road, [layout.meta["accel_lane"]])
    v0 = float(rng.uniform(0.55, 0.85)) * limit
    s0 = accel - float(rng.uniform(5.0, 30.0))
    b.set_ego(path, s0, v0)
    b.reserve(route, s0 - 15.0, s0 + 40.0)
    x, y, _ = b.pose(path, accel + 40.0)
    rt.background(b, np.asarray([x, y]), rng, float(rng.uniform(20.0, 50.0)), sources=10.0)
    return rt.plan("changing_lane", b, route, {}, dict(variant="merge"))
