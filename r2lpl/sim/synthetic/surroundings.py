"""The world around the ego that every scenario-type generator fills the same way: background
traffic (vehicles along the lanes near a point, `populate`; arrivals at the map edges,
`add_sources`; start speeds consistent with the gaps and lights, `settle_speeds`), traffic
lights, pedestrians on crosswalks, and cones closing a lane. Each takes the generator's
`scenario_types.WorldBuilder` and adds to it.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Callable

import numpy as np

from r2lpl.sim import geometry
from r2lpl.sim import metric_maps
from r2lpl.sim import types
from r2lpl.sim.synthetic import intersections, layouts
from r2lpl.sim.synthetic import scenario_types as st
from r2lpl.sim.synthetic import traffic as tr


def populate(b: st.WorldBuilder, center: np.ndarray, radius_m: float, gap_mean_m: float, gap_min_m: float = 7.0,
             time_gap_s: float = 1.0, long_fraction: float = 0.04, cyclist_fraction: float = 0.0,
             mobil: bool = False, lane_filter: Callable[[types.Lane], bool] | None = None,
             turn_weights: dict | None = None, style: str | None = None,
             lights: dict[str, np.ndarray] | None = None) -> list[tr.VehicleSpec]:
    """Vehicles on every plain lane within radius_m of ``center``, spaced
    gap_min + time_gap x the lane's limit + Exp(gap_mean) apart.

    Each drives a random walk through the lane graph (or, with ``mobil``, its lane's full
    chain with lane changes allowed; the curb lane's drivers are slower); its speed starts
    consistent with the gap ahead and the lights.
    """
    rng, road = b.rng, b.road
    need = st.max_travel_m(road)
    placed = []
    for li, lane in enumerate(road.lanes):
        if lane.kind != "lane" or (lane_filter is not None and not lane_filter(lane)):
            continue
        c = lane.centerline
        if np.min(np.linalg.norm(c - center, axis=1)) > radius_m:
            continue
        length = float(road.lane_length[li])
        spacing = gap_min_m + time_gap_s * float(lane.speed_limit or 10.0)
        curb = mobil and lane.right_neighbor is None and lane.left_neighbor is not None
        s = float(rng.uniform(0.0, spacing + gap_mean_m))
        while s < length:
            xy, _ = _lane_point(lane, s)
            if np.linalg.norm(xy - center) <= radius_m and not b.is_reserved(lane.lane_id, s):
                v = _background_vehicle(b, lane.lane_id, s, need, long_fraction, cyclist_fraction, mobil,
                                        turn_weights, style, slower=0.9 if curb else 1.0)
                if v is not None:
                    placed.append(v)
            s += spacing + float(rng.exponential(gap_mean_m))
    settle_speeds(b, placed, lights)
    return placed


def _lane_point(lane: types.Lane, s: float) -> tuple[np.ndarray, float]:
    c = lane.centerline
    arc = geometry.arc_length(c)
    i = int(np.clip(np.searchsorted(arc, s) - 1, 0, len(c) - 2))
    f = (s - arc[i]) / max(arc[i + 1] - arc[i], 1e-9)
    d = c[i + 1] - c[i]
    return c[i] + f * d, math.atan2(d[1], d[0])


def _background_vehicle(b: st.WorldBuilder, lane_id: str, s: float, need: float, long_fraction: float,
                        cyclist_fraction: float, mobil: bool, turn_weights, style, slower: float = 1.0
                        ) -> tr.VehicleSpec | None:
    rng = b.rng
    u = rng.random()
    kind = "cyclist" if u < cyclist_fraction else ("truck" if u < cyclist_fraction + long_fraction else
                                                  ("van" if rng.random() < 0.15 else "car"))
    where = st.mobil_path(b, lane_id) if (mobil and kind != "cyclist") else None
    if where is not None:
        path, s0 = where
        s_path = s0 + s
    else:
        path, s_path = b.path(st.extend(b.road, [lane_id], need + s, rng, turn_weights)), s
    if kind == "cyclist":
        width = float(b.road.lanes[b.road.lane_index[lane_id]].width or 3.5)
        return b.add_vehicle(path, s_path, 4.0, st.cyclist_driver(rng), (1.8, 0.7), prefix="cyc",
                             category=int(types.ObjectCategory.BICYCLE), lateral_m=-(0.5 * width - 0.7))
    if kind == "truck":
        return b.add_vehicle(path, s_path, 8.0, st.long_vehicle_driver(rng, mobil=where is not None),
                             st.sample_size(rng, "truck"))
    d = st.sample_driver(rng, style, mobil=where is not None)
    if slower != 1.0:
        d = dataclasses.replace(d, desired_speed_factor=d.desired_speed_factor * slower)
    return b.add_vehicle(path, s_path, 8.0, d, st.sample_size(rng, kind))


def settle_speeds(b: st.WorldBuilder, vehicles: list[tr.VehicleSpec], lights: dict[str, np.ndarray] | None = None
                  ) -> None:
    """Start speeds: the desired speed, capped by the gap to the next vehicle ahead on the path
    (IDM equilibrium) and by the distance to a red connector ahead (comfortable stop)."""
    every = ([b.ego] if b.ego is not None else []) + list(b.vehicles)
    if not every or not vehicles:
        return
    xy = np.array([b.pose(o.path, o.s_m)[:2] for o in every])
    half = np.array([0.5 * o.length_m for o in every])
    for v in vehicles:
        ref = b.reference(v.path)
        limit = _limit_at(b, v.path, v.s_m)
        want = min(v.driver.desired_speed_factor * limit, v.driver.max_speed_mps)
        so, lat, _ = ref.project(xy)
        ahead = (np.abs(lat) < 1.6) & (so - v.s_m > 0.0) & (so - v.s_m < 120.0)
        ahead &= np.array([o is not v for o in every])
        if ahead.any():
            best = float(np.min(so[ahead] - v.s_m - half[ahead])) - 0.5 * v.length_m
            want = min(want, max(0.0, (best - v.driver.min_gap_m) / v.driver.headway_s))
        if lights:
            starts = st.lane_starts(b.road, b.paths[v.path].lanes) if b.paths[v.path].reference is None else {}
            for lid, s0 in starts.items():
                state = lights.get(lid)
                if state is not None and state[0] != types.TrafficLight.GREEN and s0 > v.s_m:
                    d = s0 - v.s_m - 0.5 * v.length_m - 1.0
                    want = min(want, math.sqrt(2.0 * 1.5 * max(d, 0.0)))
                    break
        v.speed_mps = float(max(0.0, want))


def _limit_at(b: st.WorldBuilder, path: int, s: float) -> float:
    ref = b.reference(path)
    i = int(np.clip(np.searchsorted(ref.s, s), 0, len(ref.s) - 1))
    lim = metric_maps.metric_speed_limit(b.road)[ref.lane_index[i]]
    return float(lim) if np.isfinite(lim) and lim > 0 else 10.0


def add_sources(b: st.WorldBuilder, center: np.ndarray, reach_m: float, per_minute: float, mobil: bool = False,
                turn_weights: dict | None = None) -> None:
    """Vehicles entering at map edges (lanes with no predecessor) within reach_m, Poisson arrivals."""
    rng, road = b.rng, b.road
    need = st.max_travel_m(road)
    for li, lane in enumerate(road.lanes):
        if lane.kind != "lane" or road.predecessors[li] or np.linalg.norm(lane.centerline[0] - center) > reach_m:
            continue
        t = float(rng.exponential(60.0 / per_minute))
        while t < st.SCENARIO_LENGTH_S - 2.0:
            where = st.mobil_path(b, lane.lane_id) if mobil else None
            path, s0 = where if where is not None else (b.path(st.extend(road, [lane.lane_id], need, rng,
                                                                        turn_weights)), 0.0)
            limit = _limit_at(b, path, s0 + 1.0)
            d = st.sample_driver(rng, mobil=where is not None)
            v = tr.VehicleSpec(b.new_id("veh"), path, s0 + 1.0, d.desired_speed_factor * limit * 0.9,
                               *st.sample_size(rng, "car"), driver=d, spawn_step=int(round(t / tr.DT_S)))
            b.vehicles.append(v)
            t += float(rng.exponential(60.0 / per_minute))


# ------------------------------------------------------------------------------ signals and people


def signal_group_of(layout: layouts.Layout, connector_id: str) -> str | None:
    for group, ids in layout.signals.items():
        if connector_id in ids:
            return group
    return None


def walk_group(layout: layouts.Layout, crosswalk_id: str) -> str | None:
    """The signal group under which people cross ``crosswalk_{junction}_{arm}``: a through group
    of the other axis (the one parallel to the crosswalk). None for an unsignalised crosswalk."""
    m = re.match(r"^crosswalk_(?P<j>.+)_(?P<arm>east|west|north|south)$", crosswalk_id)
    if m is None or m["j"] not in layout.meta.get("signal_plans", {}):
        return None
    for group in layout.meta["signal_plans"][m["j"]]:
        axis, kind = group[len(m["j"]) + 1:].split("_", 1)
        if m["arm"][0] not in axis and kind in ("straight_right", "all"):
            return group
    return None


def lights_for(layout: layouts.Layout, rng: np.random.Generator, group: str | None = None,
               green_at_s: float | None = None) -> dict[str, np.ndarray]:
    """Connector -> (T,) light states; ``group`` turns green at green_at_s (negative: green since)."""
    if not layout.signals:
        return {}
    offsets = None
    if group is not None and green_at_s is not None:
        offsets = intersections.green_phase_offset(layout, group, at_time_s=max(green_at_s, 0.0),
                                                   green_elapsed_s=max(-green_at_s, 0.0))
    return intersections.traffic_light_cycle(layout, tr.NUM_STEPS, tr.DT_S, rng, phase_offset_s=offsets)


def crossing_pedestrian(b: st.WorldBuilder, crosswalk_id: str, reverse: bool = False, approach_m: float = 0.0,
                        start_step: int = 0, trigger_m: float = math.nan, signal: bool = True,
                        speed_mps: float | None = None, spread_m: float | None = None,
                        wait_for_gap: bool = True) -> tr.PedestrianSpec:
    """A person walking across ``crosswalk_id`` curb to curb (waiting at the first curb)."""
    rng = b.rng
    a, c = (np.asarray(p, np.float64) for p in b.layout.meta["crosswalk_axes"][crosswalk_id])
    if reverse:
        a, c = c, a
    u = (c - a) / max(np.linalg.norm(c - a), 1e-9)
    n = np.array([-u[1], u[0]])
    off = (float(rng.uniform(-1.2, 1.2)) if spread_m is None else spread_m) * n
    wp = np.stack([a - (0.5 + approach_m) * u, a - 0.5 * u, c + 0.5 * u, c + float(rng.uniform(1.5, 4.0)) * u]) + off
    group = walk_group(b.layout, crosswalk_id) if signal else None
    ped = tr.PedestrianSpec(b.new_id("ped"), wp, float(rng.uniform(1.0, 1.6)) if speed_mps is None else speed_mps,
                            gate=1, start_step=start_step, signal_group=group, wait_for_gap=wait_for_gap,
                            ego_trigger_m=trigger_m, crossing_point=0.5 * (a + c) + off,
                            length_m=float(rng.uniform(0.45, 0.7)), width_m=float(rng.uniform(0.45, 0.7)))
    b.pedestrians.append(ped)
    return ped


def crosswalk_pedestrians(b: st.WorldBuilder, center: np.ndarray, radius_m: float, mean_per_crosswalk: float) -> None:
    """A few people on or at every crosswalk within radius_m, crossing when their signal allows."""
    rng = b.rng
    for cw_id in sorted(b.layout.meta.get("crosswalk_axes", {})):
        a, c = (np.asarray(p) for p in b.layout.meta["crosswalk_axes"][cw_id])
        if np.linalg.norm(0.5 * (a + c) - center) > radius_m:
            continue
        for _ in range(int(rng.poisson(mean_per_crosswalk))):
            crossing_pedestrian(b, cw_id, reverse=bool(rng.random() < 0.5), approach_m=float(rng.uniform(0.0, 12.0)),
                                start_step=int(rng.integers(0, 120)))


def cones_across(b: st.WorldBuilder, path: int, s_lo: float, s_hi: float, side: float, count: int = 6) -> None:
    """A lane closure: cones on a taper from the lane's edge to across it, a barrier at the end."""
    for i in range(count):
        frac = i / max(count - 1, 1)
        s = s_lo + frac * (s_hi - s_lo)
        x, y, h = b.pose(path, s)
        off = side * (1.6 - 2.0 * frac)  # from the lane's edge inwards (side: +1 left edge, -1 right)
        b.add_static(x - off * math.sin(h), y + off * math.cos(h), h, (0.4, 0.4),
                     int(types.ObjectCategory.TRAFFIC_CONE), "cone")
    x, y, h = b.pose(path, s_hi + 2.0)
    b.add_static(x, y, h + math.pi / 2, (0.4, 2.4), int(types.ObjectCategory.BARRIER), "barrier")
