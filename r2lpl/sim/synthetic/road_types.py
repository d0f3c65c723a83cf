"""Scenario types along roads: leads, long vehicles, speeds, curves, dense traffic, lane changes.

- stopping_with_lead: the lead brakes (gently to hard) to a stop; the ego stops behind it;
- following_lane_with_lead: a lead whose speed varies (and sometimes brakes) for the whole drive;
- behind_long_vehicle: a bus or truck ahead, sometimes stopping at a bus stop;
- low_magnitude_speed: stop-and-go creeping behind a slow queue, or the pick-up lay-by;
- high_lateral_acceleration: the curved road's bends, or a junction turn taken on green;
- high_magnitude_speed: the highway at 20-29 m/s among lane-changing traffic and cut-ins;
- near_multiple_vehicles: dense multi-lane traffic;
- changing_lane: `lane_change_types` (with the helpers here);
- traversing_pickup_dropoff: past the lay-by with stopped, arriving and leaving cars;
- traffic_jam: stationary_in_traffic's jam variant (a queue that starts moving, or not).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from r2lpl.sim import maps as maps_lib
from r2lpl.sim import types
from r2lpl.sim.synthetic import junction_types as jt
from r2lpl.sim.synthetic import scenario_types as st
from r2lpl.sim.synthetic import surroundings
from r2lpl.sim.synthetic import traffic as tr

STEPS = tr.NUM_STEPS
TIME_S = np.arange(STEPS) * tr.DT_S
LANE_MAPS = ("straight-0", "highway-0", "city-grid-0", "curves-0")
MULTI_LANE_MAPS = ("straight-0", "highway-0", "city-grid-0", "curves-0")


# ------------------------------------------------------------------------------ helpers


def pick_lane(rng, catalog, names: tuple[str, ...], need_neighbour: bool = False, fast_lane: bool = False):
    """(entry, lanes, key) of a forward lane chain (or a city through route) of one of the maps;
    ``fast_lane``: not the curb lane where there are others."""
    for _ in range(8):
        entry = catalog.pick(rng, names)
        road, layout = entry.road, entry.layout
        if entry.name == "city-grid-0":
            if need_neighbour:
                names_ = [n for n in layout.routes if n.endswith("_lane_change_left_start")]
                if not names_:
                    continue
                name = names_[int(rng.integers(len(names_)))]
                return entry, list(layout.routes[name]), name
            names_ = [n for n in layout.routes if n.endswith(("bound",))]
            name = names_[int(rng.integers(len(names_)))]
            return entry, st.extend(road, layout.routes[name], 900.0), name
        chains = st.lane_routes(road).chains
        keys = sorted(k for k in chains if k[1] == "f" and (not need_neighbour or (k[0], k[1], k[2] + 1) in chains
                                                                 or (k[0], k[1], k[2] - 1) in chains))
        keys = [k for k in keys if not k[0].startswith("ramp")]
        if fast_lane and len(keys) > 1:
            keys = [k for k in keys if k[2] > 0]
        if keys:
            key = keys[int(rng.integers(len(keys)))]
            return entry, list(chains[key]), key
    raise st.Redraw("no map with a suitable lane")


def limit_on(road: maps_lib.RoadMap, lanes: list[str]) -> float:
    lim = [road.lanes[road.lane_index[i]].speed_limit or 10.0 for i in lanes]
    return float(np.median(lim))


def ego_start(b: st.WorldBuilder, path: int, speed_mps: float, rng, lo_m: float = 5.0, margin_s: float = 17.5,
              extra_m: float = 40.0) -> float:
    """An arc with room for the whole drive ahead at speed_mps."""
    length = float(b.reference(path).length)
    hi = length - speed_mps * margin_s - extra_m
    if hi <= lo_m:
        raise st.Redraw("road too short for the drive")
    return float(rng.uniform(lo_m, hi))


def speed_profile(base: float, amplitude: float, period_s: float, phase: float) -> np.ndarray:
    return np.maximum(base + amplitude * np.sin(2 * math.pi * TIME_S / period_s + phase), 0.0)


def braking_cap(v0: float, start_s: float, decel: float, release_s: float = math.inf, resume: float | None = None
                ) -> np.ndarray:
    """Desired-speed cap: v0, then down to 0 at ``decel`` from start_s, back to ``resume`` at release_s."""
    cap = np.where(TIME_S < start_s, v0, np.maximum(v0 - decel * (TIME_S - start_s), 0.0))
    if math.isfinite(release_s):
        cap = np.where(TIME_S >= release_s, resume if resume is not None else v0, cap)
    return cap


def background(b: st.WorldBuilder, center: np.ndarray, rng, gap_mean: float, lights=None, mobil: bool = True,
               radius: float = 110.0, sources: float = 6.0) -> None:
    multi = b.entry.name not in jt.JUNCTION_MAPS
    surroundings.populate(b, center, radius, gap_mean_m=gap_mean, mobil=mobil and multi, lights=lights,
                          cyclist_fraction=0.02 if b.entry.name in ("straight-0", "city-grid-0") else 0.0)
    if sources > 0:
        surroundings.add_sources(b, center, 300.0, per_minute=sources, mobil=mobil and multi)
    if b.layout.meta.get("crosswalk_axes"):
        surroundings.crosswalk_pedestrians(b, center, 120.0, float(rng.uniform(0.2, 1.0)))


def road_lights(b: st.WorldBuilder, rng):
    return surroundings.lights_for(b.layout, rng)


def ego_on_lane(rng, catalog, names, speed_range: tuple[float, float], need_neighbour: bool = False,
                fast_lane: bool = False):
    entry, lanes, key = pick_lane(rng, catalog, names, need_neighbour, fast_lane)
    b = st.WorldBuilder(entry, rng)
    path = b.path(lanes)
    limit = limit_on(entry.road, lanes)
    v0 = float(rng.uniform(*speed_range)) * limit
    s0 = ego_start(b, path, v0, rng)
    return b, lanes, path, v0, s0, limit


def add_lead(b: st.WorldBuilder, path: int, s_ego: float, gap_m: float, speed_mps: float, driver: tr.Driver,
             size: tuple[float, float], **kw) -> tr.VehicleSpec:
    s = s_ego + types.EGO.length_m / 2 + gap_m + size[0] / 2
    v = b.add_vehicle(path, s, speed_mps, driver, size, force=True, **kw)
    return v


def plan(scenario_type, b, lanes, lights, meta, reference=None) -> st.Plan:
    """The Plan of a road type's builder ``b``: its world under ``lights``, the route ``lanes``."""
    return st.Plan(scenario_type, b.entry, b.world(lights), list(lanes), reference, meta)


# ------------------------------------------------------------------------------ leads


@st.register("stopping_with_lead")
def stopping_with_lead(rng, catalog) -> st.Plan:
    b, lanes, path, v0, s0, limit = ego_on_lane(rng, catalog, LANE_MAPS, (0.6, 0.95))
    v0 = max(v0, 6.0)
    b.set_ego(path, s0, v0)
    gap = max(float(rng.uniform(12.0, 30.0)), 1.2 * v0)
    hard = rng.random() < 0.12  # an emergency stop; most leads brake as drivers do
    decel = float(rng.uniform(3.5, 5.0) if hard else rng.uniform(1.0, 2.8))
    start = float(rng.uniform(2.5, 6.0))
    release = float(rng.uniform(11.0, 16.0)) if rng.random() < 0.3 else math.inf
    lead_size = st.sample_size(rng, "car" if rng.random() < 0.85 else "van")
    add_lead(b, path, s0, gap, v0, st.sample_driver(rng, "normal", max_decel_mps2=8.0), lead_size,
             speed_cap_mps=braking_cap(v0, start, decel, release))
    b.reserve(lanes, s0 - 12.0, s0 + 160.0)
    lights = road_lights(b, rng)
    background(b, np.asarray(b.pose(path, s0 + 40.0)[:2]), rng, float(rng.uniform(20.0, 60.0)), lights)
    return plan("stopping_with_lead", b, lanes, lights,
                dict(lead_decel_mps2=round(decel, 2), brake_at_s=round(start, 2)))


@st.register("following_lane_with_lead")
def following_lane_with_lead(rng, catalog) -> st.Plan:
    b, lanes, path, v0, s0, limit = ego_on_lane(rng, catalog, LANE_MAPS, (0.55, 0.9))
    v0 = max(v0, 5.0)
    b.set_ego(path, s0, v0)
    base = v0 * float(rng.uniform(0.85, 1.0))
    cap = speed_profile(base, float(rng.uniform(0.0, 0.25)) * base, float(rng.uniform(6.0, 14.0)),
                        float(rng.uniform(0, 2 * math.pi)))
    if rng.random() < 0.25:  # one firm slow-down
        t_b = float(rng.uniform(3.0, 9.0))
        dip = (TIME_S >= t_b) & (TIME_S < t_b + float(rng.uniform(2.0, 4.0)))
        cap = np.where(dip, np.minimum(cap, 0.35 * base), cap)
    lead_size = st.sample_size(rng, "car" if rng.random() < 0.85 else "van")
    lead = st.sample_driver(rng, "normal", desired_speed_factor=1.2)  # its cap sets its speed
    add_lead(b, path, s0, float(rng.uniform(8.0, 28.0)), base, lead, lead_size, speed_cap_mps=cap)
    if rng.random() < 0.2:  # a cut-in between the ego and its lead
        _cut_in(b, path, s0, rng, v0)
    b.reserve(lanes, s0 - 12.0, s0 + 200.0)
    lights = road_lights(b, rng)
    background(b, np.asarray(b.pose(path, s0 + 50.0)[:2]), rng, float(rng.uniform(20.0, 60.0)), lights)
    return plan("following_lane_with_lead", b, lanes, lights, dict(lead_speed_mps=round(base, 2)))


@st.register("behind_long_vehicle")
def behind_long_vehicle(rng, catalog) -> st.Plan:
    b, lanes, path, v0, s0, limit = ego_on_lane(rng, catalog, LANE_MAPS, (0.5, 0.8))
    v0 = max(v0, 4.0)
    b.set_ego(path, s0, v0)
    kind = "bus" if rng.random() < 0.5 else "truck"
    size = st.sample_size(rng, kind)
    kw = {}
    if kind == "bus" and rng.random() < 0.35:  # a bus stop ahead
        stop_at = s0 + float(rng.uniform(50.0, 110.0))
        kw = dict(stop_s_m=stop_at, stop_release_step=int(rng.uniform(70, 130)))
    add_lead(b, path, s0, float(rng.uniform(6.0, 22.0)), v0, st.long_vehicle_driver(rng, desired_speed_factor=float(
        rng.uniform(0.6, 0.85))), size, **kw)
    b.reserve(lanes, s0 - 12.0, s0 + 160.0)
    lights = road_lights(b, rng)
    background(b, np.asarray(b.pose(path, s0 + 40.0)[:2]), rng, float(rng.uniform(20.0, 60.0)), lights)
    return plan("behind_long_vehicle", b, lanes, lights, dict(long_vehicle=kind, bus_stop=bool(kw)))


def _cut_in(b: st.WorldBuilder, path: int, s0: float, rng, v0: float) -> None:
    """A vehicle in the neighbour lane that cuts in ahead of the ego."""
    spec = b.paths[path]
    side = [p for p in (spec.left, spec.right) if p >= 0]
    if not side:
        lanes = b.paths[path].lanes
        key = st.lane_routes(b.road).chain_of.get(lanes[0])
        if key is None:
            return
        where = st.mobil_path(b, lanes[0])
        spec = b.paths[path]
        side = [p for p in (spec.left, spec.right) if p >= 0]
        if not side or where is None:
            return
    other = side[int(rng.integers(len(side)))]
    ref = b.reference(other)
    x, y, _ = b.pose(path, s0)
    s_other = float(ref.project(np.array([x, y]))[0])
    d = st.sample_driver(rng, "aggressive", lane_change_s=float(rng.uniform(2.0, 3.5)))
    lo = float(rng.uniform(4.0, 12.0))
    cut_in = tr.LaneChange(path, int(rng.integers(25, 90)), (lo, lo + 8.0))
    b.add_vehicle(other, s_other + float(rng.uniform(-5.0, 15.0)), v0 * float(rng.uniform(1.0, 1.15)), d,
                  st.sample_size(rng, "car"), lane_change=cut_in)


# ------------------------------------------------------------------------------ speeds


@st.register("low_magnitude_speed")
def low_magnitude_speed(rng, catalog) -> st.Plan:
    b, lanes, path, _, _, limit = ego_on_lane(rng, catalog, ("straight-0", "city-grid-0", "highway-0"), (0.3, 0.3))
    s0 = ego_start(b, path, 6.0, rng)
    v0 = float(rng.uniform(0.8, 2.5))
    b.set_ego(path, s0, v0)
    front = s0 + types.EGO.length_m / 2 + float(rng.uniform(3.0, 7.0))
    n = int(rng.integers(1, 4))
    for k in range(n):
        size = st.sample_size(rng, "car")
        s = front + size[0] / 2
        if k == n - 1:  # the head of the queue creeps stop-and-go
            cap = speed_profile(float(rng.uniform(1.0, 2.2)), float(rng.uniform(1.0, 2.2)),
                                float(rng.uniform(5.0, 10.0)), float(rng.uniform(0, 2 * math.pi)))
        else:
            cap = None
        b.add_vehicle(path, s, v0, st.sample_driver(rng, "normal"), size, force=True, speed_cap_mps=cap)
        front = s + size[0] / 2 + float(rng.uniform(2.5, 6.0))
    b.reserve(lanes, s0 - 12.0, s0 + 200.0)
    lights = road_lights(b, rng)
    center = np.asarray(b.pose(path, s0 + 20.0)[:2])
    surroundings.populate(b, center, 90.0, gap_mean_m=float(rng.uniform(3.0, 10.0)), gap_min_m=6.0, time_gap_s=0.1,
                          lights=lights, style="hesitant", mobil=False)
    return plan("low_magnitude_speed", b, lanes, lights, dict(queue=n))


@st.register("high_magnitude_speed")
def high_magnitude_speed(rng, catalog) -> st.Plan:
    b, lanes, path, v0, s0, limit = ego_on_lane(rng, catalog, ("highway-0",), (0.8, 0.97), fast_lane=True)
    b.set_ego(path, s0, v0)
    if rng.random() < 0.35:
        _cut_in(b, path, s0, rng, v0)
    if rng.random() < 0.3:  # a slower truck ahead in the ego's lane
        truck = st.long_vehicle_driver(rng, desired_speed_factor=float(rng.uniform(0.76, 0.85)))
        add_lead(b, path, s0, float(rng.uniform(60.0, 140.0)), 0.78 * limit, truck, st.sample_size(rng, "truck"))
    b.reserve(lanes, s0 - 15.0, s0 + 60.0)
    background(b, np.asarray(b.pose(path, s0 + 80.0)[:2]), rng, float(rng.uniform(30.0, 80.0)), radius=170.0,
               sources=10.0)
    return plan("high_magnitude_speed", b, lanes, {}, dict(speed_limit_mps=limit))


@st.register("near_multiple_vehicles")
def near_multiple_vehicles(rng, catalog) -> st.Plan:
    b, lanes, path, v0, s0, limit = ego_on_lane(rng, catalog, ("highway-0", "straight-0", "city-grid-0"), (0.25, 0.6))
    b.set_ego(path, s0, v0)
    lights = road_lights(b, rng)
    b.reserve(lanes, s0 - 8.0, s0 + 10.0)
    center = np.asarray(b.pose(path, s0 + 10.0)[:2])
    slow = float(rng.uniform(0.35, 0.75))
    surroundings.populate(b, center, 85.0, gap_mean_m=float(rng.uniform(2.0, 8.0)), gap_min_m=6.0,
                          time_gap_s=float(rng.uniform(0.2, 0.6)) * slow, lights=lights, mobil=b.entry.name != "city-grid-0")
    for v in b.vehicles:  # dense traffic flows slowly
        v.driver = dataclasses.replace(v.driver, desired_speed_factor=v.driver.desired_speed_factor * slow)
    surroundings.settle_speeds(b, b.vehicles, lights)
    if rng.random() < 0.3:
        _cut_in(b, path, s0, rng, v0)
    return plan("near_multiple_vehicles", b, lanes, lights, dict(flow_factor=round(slow, 3)))


# ------------------------------------------------------------------------------ curves


@st.register("high_lateral_acceleration")
def high_lateral_acceleration(rng, catalog) -> st.Plan:
    if rng.random() < 0.35:
        return _fast_turn(rng, catalog)
    entry = catalog.pick(rng, ("curves-0",))
    b = st.WorldBuilder(entry, rng)
    chains = st.lane_routes(entry.road).chains
    keys = sorted(k for k in chains if k[1] == "f")
    lanes = list(chains[keys[int(rng.integers(len(keys)))]])
    path = b.path(lanes)
    limit = limit_on(entry.road, lanes[:1])
    s0 = float(rng.uniform(0.0, 45.0))
    v0 = float(rng.uniform(0.8, 1.0)) * limit
    b.set_ego(path, s0, v0)
    b.reserve(lanes, s0 - 10.0, s0 + 200.0)
    if rng.random() < 0.2:
        add_lead(b, path, s0, float(rng.uniform(35.0, 60.0)), v0, st.sample_driver(rng, "aggressive"),
                 st.sample_size(rng, "car"))
    background(b, np.asarray(b.pose(path, s0 + 60.0)[:2]), rng, float(rng.uniform(25.0, 60.0)), sources=4.0)
    return plan("high_lateral_acceleration", b, lanes, {}, dict(variant="curve"))


def _fast_turn(rng, catalog) -> st.Plan:
    entry = catalog.pick(rng, jt.JUNCTION_MAPS)
    b = st.WorldBuilder(entry, rng)
    routes = jt.movement_routes(entry.layout, ("right_turn", "left_turn"))
    routes = [r for r in routes if "left" not in r[0] or entry.layout.meta["junctions"][r[1]]["protected_left"]]
    if not routes:
        raise st.Redraw("no protected turn")
    setup = jt.JunctionSetup(b, *routes[int(rng.integers(len(routes)))])
    lights = surroundings.lights_for(entry.layout, rng, setup.group, -float(rng.uniform(0.0, 2.0)))
    v0 = float(rng.uniform(7.0, 11.0))
    s0 = setup.stop_s - types.EGO.length_m / 2 - float(rng.uniform(15.0, 35.0))
    b.set_ego(setup.path, max(s0, 3.0), v0)
    b.reserve(setup.lanes, 0.0, setup.stop_s + 60.0)
    surroundings.populate(b, setup.center, 90.0, gap_mean_m=float(rng.uniform(30.0, 60.0)), lights=lights)
    return plan("high_lateral_acceleration", b, setup.lanes, lights, dict(variant="junction_turn"))


# ------------------------------------------------------------------------------ pick-up zone


@st.register("traversing_pickup_dropoff")
def traversing_pickup_dropoff(rng, catalog) -> st.Plan:
    entry = catalog.pick(rng, ("pickup-0",))
    b = st.WorldBuilder(entry, rng)
    layout, road = entry.layout, entry.road
    name = "forward_lane1" if ("forward_lane1" in layout.routes and rng.random() < 0.35) else "main_straight"
    lanes = list(layout.routes[name])
    path = b.path(lanes)
    v0 = float(rng.uniform(4.0, 9.0))
    s0 = float(rng.uniform(20.0, 75.0))
    b.set_ego(path, s0, v0)
    spots = layout.meta["pickup_spots"]
    pick = rng.permutation(len(spots))
    n_stopped = int(rng.integers(1, min(4, len(spots)) + 1))
    for k in pick[:n_stopped]:
        sp = spots[k]
        b.add_static(sp["x"], sp["y"], sp["heading"], st.sample_size(rng, "car"), int(types.ObjectCategory.VEHICLE),
                     "stopped")
    layby = layout.routes["pickup_dropoff"]
    lay_path = b.path(st.extend(road, layby, 900.0))
    lay_ref = b.reference(lay_path)
    free_spots = [spots[k] for k in pick[n_stopped:]]
    if free_spots and rng.random() < 0.5:  # a car ahead of the ego pulls into the lay-by
        sp = free_spots[0]
        stop_s = float(lay_ref.project(np.array([sp["x"], sp["y"]]))[0])
        x, y, _ = b.pose(path, s0)
        s_here = float(lay_ref.project(np.array([x, y]))[0]) + float(rng.uniform(12.0, 30.0))
        b.add_vehicle(lay_path, s_here, v0, st.sample_driver(rng, "normal"), st.sample_size(rng, "car"), force=True,
                      stop_s_m=stop_s, stop_release_step=10**6)
    if len(free_spots) > 1 and rng.random() < 0.5:  # a car leaving the lay-by
        sp = free_spots[-1]
        s_here = float(lay_ref.project(np.array([sp["x"], sp["y"]]))[0])
        b.add_vehicle(lay_path, s_here, 0.0, st.sample_driver(rng), st.sample_size(rng, "car"),
                      stop_s_m=s_here + 3.0, stop_release_step=int(rng.integers(10, 90)))
    jt._park_pickup(b, rng, float(rng.uniform(0.3, 0.8)))
    b.reserve(lanes, s0 - 10.0, s0 + 25.0)
    center = np.asarray(b.pose(path, s0 + 60.0)[:2])
    surroundings.populate(b, center, 120.0, gap_mean_m=float(rng.uniform(25.0, 60.0)),
                          lane_filter=lambda lane: not lane.lane_id.startswith("layby"))
    surroundings.crosswalk_pedestrians(b, center, 150.0, float(rng.uniform(0.3, 1.5)))
    return plan("traversing_pickup_dropoff", b, lanes, {}, dict(stopped_in_bay=n_stopped))


# ------------------------------------------------------------------------------ jams


@st.register("stationary_in_traffic")
def stationary_in_traffic(rng, catalog) -> st.Plan:
    """A stopped queue on a road (`traffic_jam`), or at a red light (`junction_types.red_light_queue`)."""
    if rng.random() < 0.45:
        return traffic_jam(rng, catalog)
    return jt.red_light_queue(rng, catalog)


def traffic_jam(rng, catalog) -> st.Plan:
    """stationary_in_traffic on a road: a stopped queue ahead of the ego that may start moving."""
    b, lanes, path, _, _, limit = ego_on_lane(rng, catalog, ("straight-0", "highway-0", "city-grid-0"), (0.3, 0.3))
    s0 = ego_start(b, path, 8.0, rng)
    b.set_ego(path, s0, 0.0)
    front = s0 + types.EGO.length_m / 2 + float(rng.uniform(1.7, 2.5))
    n = int(rng.integers(2, 6))
    release = int(rng.uniform(40, 130)) if rng.random() < 0.8 else 10**6
    drivers = [st.sample_driver(rng) for _ in range(n)]
    for k in range(n):
        size = st.sample_size(rng, "car" if rng.random() < 0.9 else "van")
        s = front + size[0] / 2
        head = k == n - 1
        b.add_vehicle(path, s, 0.0, drivers[k], size, force=True,
                      stop_s_m=s + size[0] / 2 + 0.5 if head else math.inf,
                      stop_release_step=release + int(rng.integers(0, 10)) if head else 10**9)
        # the next one stops at its driver's minimum gap, as IDM leaves a queue at rest
        front = s + size[0] / 2 + (drivers[k + 1].min_gap_m * float(rng.uniform(0.8, 1.0)) if not head else 0.0)
    b.reserve(lanes, s0 - 12.0, front + 80.0)
    lights = road_lights(b, rng)
    center = np.asarray(b.pose(path, s0 + 20.0)[:2])
    surroundings.populate(b, center, 110.0, gap_mean_m=float(rng.uniform(4.0, 20.0)), gap_min_m=6.0, time_gap_s=0.2,
                          lights=lights, mobil=b.entry.name != "city-grid-0")
    return plan("stationary_in_traffic", b, lanes, lights, dict(variant="jam", queue=n))
