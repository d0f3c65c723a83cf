"""Does a scenario show its type? Each of the 14 types as a test on the tracks and the map.

Nothing here reads a label or a generator parameter: `check(scenario, road)` looks at the
ego's drive from the current step on, the other tracks and the map (lanes, intersections,
crosswalks, car parks), so the same functions can vet any scenario set. Thresholds are
named constants; "ahead in the ego's lane" is measured along the ego's route centreline
(arc ahead, lateral offset within LANE_HALF_WIDTH_M of the ego's, heading along the route).
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from r2lpl.sim import geometry
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import metric_maps
from r2lpl.sim import types

LANE_HALF_WIDTH_M = 1.8  # [m] lateral offset from the ego's along the route: same lane
ALIGNED_RAD = math.radians(45.0)  # heading within this of the route: same direction
STOPPED_MPS = 0.3
SLOW_START_MPS = 4.0  # starting_*: ego at most this fast at the current step
JUNCTION_AHEAD_M = 45.0  # starting_*: ego reaches the intersection within this drive
TURN_RANGE_DEG = (55.0, 125.0)  # |net heading change| of a turn
STRAIGHT_MAX_DEG = 25.0
LEAD_GAP_M = 40.0  # [m] bumper gap of a lead vehicle
LONG_VEHICLE_M = 10.0
LONG_LEAD_GAP_M = 30.0
LATERAL_ACCEL_MPS2 = 1.5
HIGH_SPEED_MPS = 20.0
LOW_SPEED_MPS = 3.0
NEAR_RADIUS_M = 25.0
NEAR_COUNT = 6
CROSSWALK_AHEAD_M = 30.0
WAITING_MPS = 0.8  # [m/s] waiting: at most creeping
MOST = 0.5  # fraction of the drive for "for much of the drive"
MOSTLY = 0.7


# ------------------------------------------------------------------------------ signals


class Drive:
    """The ego from the current step on and the other tracks, in the ego's route frame."""

    def __init__(self, scenario: types.Scenario, road: maps_lib.RoadMap):
        self.scenario, self.road = scenario, road
        t0 = self.t0 = scenario.current_step
        tr = scenario.tracks
        self.x, self.y = tr.x[0, t0:], tr.y[0, t0:]
        self.heading = np.unwrap(tr.heading[0, t0:])
        self.speed = tr.vx[0, t0:] * np.cos(tr.heading[0, t0:]) + tr.vy[0, t0:] * np.sin(tr.heading[0, t0:])
        self.xy = np.stack([self.x, self.y], -1)
        self.route = road.reference_path(scenario.route_lane_ids) if scenario.route_lane_ids else None
        self.cat = scenario.categories
        self.obj = tr.map(lambda a: a[1:, t0:])
        self.obj_cat = scenario.categories[1:]
        self.obj_speed = np.hypot(self.obj.vx, self.obj.vy)

    def route_frame(self):
        """Ego (s, lat) (T,) and objects' (s, lat, aligned) (N, T) on the route centreline."""
        s_e, lat_e, _ = self.route.project(self.xy)
        s_o, lat_o, h_r = self.route.project(self.obj.xy)
        aligned = np.abs(types.wrap_angle(self.obj.heading - h_r)) < ALIGNED_RAD
        return s_e, lat_e, s_o, lat_o, aligned

    def leads(self, max_gap_m: float, vehicles_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(T,) index (into objects, -1 none) and bumper gap [m] of the nearest object ahead in lane."""
        s_e, lat_e, s_o, lat_o, aligned = self.route_frame()
        gap = s_o - s_e[None] - 0.5 * (self.obj.length + types.EGO.length_m)
        ok = self.obj.valid & aligned & (np.abs(lat_o - lat_e[None]) < LANE_HALF_WIDTH_M) & (s_o > s_e[None])
        ok &= (gap < max_gap_m)
        if vehicles_only:
            ok &= (self.obj_cat == types.ObjectCategory.VEHICLE)[:, None]
        g = np.where(ok, gap, np.inf)
        idx = np.argmin(g, axis=0) if len(g) else np.zeros(len(s_e), np.int64)
        best = g[idx, np.arange(g.shape[1])] if len(g) else np.full(len(s_e), np.inf)
        return np.where(np.isfinite(best), idx, -1), best

    def lateral_accel(self) -> np.ndarray:
        dt = self.scenario.dt
        yaw_rate = np.gradient(self.heading, dt)
        k = np.ones(5) / 5.0
        return np.convolve(self.speed * yaw_rate, k, mode="same")[2:-2] if len(self.speed) > 5 else np.zeros(1)

    def in_junction(self) -> np.ndarray:
        return metric_maps.in_intersection(self.road, self.xy)


# ------------------------------------------------------------------------------ the 14 types


def _starting(d: Drive, turn: str) -> tuple[bool, str]:
    if d.speed[0] > SLOW_START_MPS:
        return False, f"ego at {d.speed[0]:.1f} m/s at the current step"
    inside = d.in_junction()
    if inside[0]:
        return False, "ego starts inside the intersection"
    if not inside.any():
        return False, "ego never enters an intersection"
    enter = int(np.argmax(inside))
    travel = geometry.arc_length_hypot(np.stack([d.x, d.y], -1))
    if travel[enter] > JUNCTION_AHEAD_M:
        return False, f"intersection {travel[enter]:.0f} m ahead"
    change = math.degrees(d.heading[-1] - d.heading[0])
    lo, hi = TURN_RANGE_DEG
    if turn == "left" and not lo <= change <= hi:
        return False, f"heading change {change:.0f} deg, not a left turn"
    if turn == "right" and not -hi <= change <= -lo:
        return False, f"heading change {change:.0f} deg, not a right turn"
    if turn == "straight":
        if abs(change) > STRAIGHT_MAX_DEG:
            return False, f"heading change {change:.0f} deg, not straight"
        if inside[-1] or not (~inside[enter:]).any():
            return False, "ego does not traverse the intersection"
        lane, _, _ = d.road.assign_lanes(d.xy[inside], d.heading[inside])
        used = {d.road.lane_ids[i] for i in lane[lane >= 0] if d.road.is_connector[i]}
        if not used & set(d.scenario.traffic_lights):
            return False, "no traffic light on the connectors the ego drives"
    return True, ""


def starting_left_turn(d: Drive) -> tuple[bool, str]:
    return _starting(d, "left")


def starting_right_turn(d: Drive) -> tuple[bool, str]:
    return _starting(d, "right")


def starting_straight_traffic_light_intersection_traversal(d: Drive) -> tuple[bool, str]:
    return _starting(d, "straight")


def stopping_with_lead(d: Drive) -> tuple[bool, str]:
    if d.speed[0] < 3.0:
        return False, "ego not moving at the start"
    lead, gap = d.leads(LEAD_GAP_M)
    for t3 in np.flatnonzero((d.speed < STOPPED_MPS) & (lead >= 0) & (gap < 15.0)):
        j = lead[t3]
        v = d.obj_speed[j]
        before = np.flatnonzero((lead[:t3] == j) & (v[:t3] > 3.0))
        stopped = np.flatnonzero(v[:t3 + 1] < STOPPED_MPS)
        if len(before) and len(stopped) and stopped[-1] > before[0]:
            return True, ""
    return False, "no lead vehicle stopping with the ego stopping behind it"


def high_lateral_acceleration(d: Drive) -> tuple[bool, str]:
    peak = float(np.max(np.abs(d.lateral_accel())))
    return (peak >= LATERAL_ACCEL_MPS2), f"peak lateral acceleration {peak:.2f} m/s^2"


def high_magnitude_speed(d: Drive) -> tuple[bool, str]:
    frac = float(np.mean(d.speed >= HIGH_SPEED_MPS))
    return frac >= MOST, f"{100 * frac:.0f}% of the drive at >= {HIGH_SPEED_MPS} m/s"


def low_magnitude_speed(d: Drive) -> tuple[bool, str]:
    travel = float(np.sum(np.hypot(np.diff(d.x), np.diff(d.y))))
    slow = float(np.mean(d.speed <= LOW_SPEED_MPS))
    ok = slow >= 0.75 and travel >= 3.0 and float(np.mean(d.speed)) >= STOPPED_MPS
    return ok, f"{100 * slow:.0f}% slow, {travel:.1f} m travelled"


def traversing_pickup_dropoff(d: Drive) -> tuple[bool, str]:
    parks = [a.geometry for a in d.road.data.areas if a.kind == "carpark"]
    if not parks:
        return False, "no car park on the map"
    zone = shapely.union_all(parks)
    vehicles = np.flatnonzero(d.obj_cat == types.ObjectCategory.VEHICLE)
    for j in vehicles:
        still = d.obj.valid[j] & (d.obj_speed[j] < STOPPED_MPS)
        if still.sum() < 20:
            continue
        t = np.flatnonzero(still)
        near_zone = shapely.distance(shapely.points(d.obj.x[j, t], d.obj.y[j, t]), zone) < 6.0
        if not near_zone.any():
            continue
        gap = np.hypot(d.x - d.obj.x[j], d.y - d.obj.y[j])
        if np.any((gap < 15.0) & (d.speed > 1.0) & d.obj.valid[j]):
            return True, ""
    return False, "the ego passes no stopped vehicle at the pick-up zone"


def waiting_for_pedestrian_to_cross(d: Drive) -> tuple[bool, str]:
    walks = [a.geometry for a in d.road.data.areas if a.kind == "crosswalk"]
    peds = np.flatnonzero(d.obj_cat == types.ObjectCategory.PEDESTRIAN)
    if not walks or not len(peds) or d.route is None:
        return False, "no crosswalk or no pedestrian"
    s_e, _, _ = d.route.project(d.xy)
    pts = shapely.points(d.route.xy)
    first_s = []
    for w in walks:
        hit = shapely.contains(w, pts)
        first_s.append(float(d.route.s[np.argmax(hit)]) if hit.any() else math.inf)
    first_s = np.array(first_s)
    front = s_e + types.EGO.length_m / 2
    for t in np.flatnonzero(d.speed < WAITING_MPS):
        ahead = np.flatnonzero((first_s > front[t] - 1.0) & (first_s < s_e[t] + CROSSWALK_AHEAD_M))
        for k in ahead:
            on = d.obj.valid[peds, t] & shapely.contains(walks[k], shapely.points(d.obj.x[peds, t], d.obj.y[peds, t]))
            if on.any():
                return True, ""
    return False, "the ego never waits with a pedestrian on a crosswalk ahead"


def behind_long_vehicle(d: Drive) -> tuple[bool, str]:
    lead, _ = d.leads(LONG_LEAD_GAP_M)
    long = (lead >= 0) & (d.obj.length[np.maximum(lead, 0), 0] >= LONG_VEHICLE_M)
    frac = float(np.mean(long))
    return frac >= MOST, f"a long vehicle ahead {100 * frac:.0f}% of the drive"


def stationary_in_traffic(d: Drive) -> tuple[bool, str]:
    if d.speed[0] > STOPPED_MPS:
        return False, f"ego at {d.speed[0]:.2f} m/s at the current step"
    s_e, lat_e, s_o, lat_o, aligned = d.route_frame()
    queue = (d.obj.valid[:, 0] & aligned[:, 0] & (d.obj_cat == types.ObjectCategory.VEHICLE)
             & (np.abs(lat_o[:, 0] - lat_e[0]) < LANE_HALF_WIDTH_M) & (s_o[:, 0] > s_e[0])
             & (s_o[:, 0] - s_e[0] < 35.0) & (d.obj_speed[:, 0] < STOPPED_MPS))
    n = int(queue.sum())
    return n >= 2, f"{n} stopped vehicles ahead"


def near_multiple_vehicles(d: Drive) -> tuple[bool, str]:
    veh = (d.obj_cat == types.ObjectCategory.VEHICLE)[:, None] & d.obj.valid
    dist = np.hypot(d.obj.x - d.x[None], d.obj.y - d.y[None])
    count = (veh & (dist <= NEAR_RADIUS_M)).sum(0)
    frac = float(np.mean(count >= NEAR_COUNT))
    ok = frac >= MOST and float(np.mean(d.speed)) >= 1.0
    return ok, f">= {NEAR_COUNT} vehicles within {NEAR_RADIUS_M} m {100 * frac:.0f}% of the drive"


def _neighbours(road: maps_lib.RoadMap, i: int) -> set[int]:
    out = set()
    lane = road.lanes[i]
    for n in (lane.left_neighbor, lane.right_neighbor):
        if n is not None and n in road.lane_index:
            out.add(road.lane_index[n])
    return out


def lane_change_steps(road: maps_lib.RoadMap, xy: np.ndarray, heading: np.ndarray) -> list[int]:
    """Steps at which the lane under the centre switches to a neighbour lane (or its next piece)."""
    lane, _, _ = road.assign_lanes(xy, heading)
    out, last = [], -1
    for t, i in enumerate(lane):
        if i < 0 or i == last:
            continue
        if last >= 0:
            beside = _neighbours(road, last)
            if (i in beside or any(i in _neighbours(road, s) for s in road.successors[last])
                    or any(p in beside for p in road.predecessors[i])):
                out.append(t)
        last = i
    return out


def changing_lane(d: Drive) -> tuple[bool, str]:
    steps = lane_change_steps(d.road, d.xy, d.heading)
    return bool(steps), ("" if steps else "the ego stays in its lane")


def following_lane_with_lead(d: Drive) -> tuple[bool, str]:
    lead, _ = d.leads(LEAD_GAP_M)
    frac = float(np.mean(lead >= 0))
    ok = frac >= MOSTLY and float(np.mean(d.speed)) >= 3.0
    return ok, f"a lead vehicle {100 * frac:.0f}% of the drive, mean speed {np.mean(d.speed):.1f} m/s"


CHECKS = {name: globals()[name] for name in types.SCENARIO_TYPES}


def check(scenario: types.Scenario, road: maps_lib.RoadMap) -> tuple[bool, str]:
    """(shows its type, why not) for one scenario; unknown types pass."""
    fn = CHECKS.get(scenario.scenario_type)
    if fn is None:
        return True, ""
    ok, why = fn(Drive(scenario, road))
    return bool(ok), why
