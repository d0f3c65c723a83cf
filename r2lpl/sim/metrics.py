"""The closed-loop metrics of METRICS.md over a batch of drives, and the per-scenario score.

Each metric is one pure function whose docstring cites METRICS.md; `evaluate_episodes`
computes the per-step map signals once (grouped by map), calls every metric, and returns
the values, the score and the per-step signals:
  no_ego_at_fault_collisions      collisions.find_collisions + collisions.at_fault_collision_score
  drivable_area_compliance        drivable_area_compliance
  driving_direction_compliance    lane_progress + driving_direction_compliance
  ego_is_making_progress          ego_is_making_progress
  ego_progress_along_expert_route ego_progress_ratio
  time_to_collision_within_bound  collisions.time_to_collision + collisions.ttc_within_bound
  speed_limit_compliance          speed_limit_compliance
  ego_is_comfortable              comfort_signals + ego_is_comfortable
  score                           episode_score
Arrays are batch-first (B scenarios, T steps); only steps where ``ego.valid`` is true count
(the simulated steps), and a drive is taken as its window from the first to the last of them.

Differences from the nuPlan devkit (our map model has no route-object tracking):
- lanes at a point come from the lane surfaces (`metric_maps.MetricLaneGrid`); the centre's lane is
  the containing lane closest in heading and offset, not the devkit's "stay on the previous
  lane while it still contains the point";
- "in multiple lanes or off the drivable area": not every corner inside a lane containing
  the centre or one linked to it (predecessor/successor), a simplification of the devkit's
  common-or-connected corner test; "in an intersection": the rear axle in an intersection
  area, or on maps without such areas the centre on a lane connector;
- drivable area: the corners' signed distance to the union of lanes and drivable areas from
  the 0.1 m raster (+-0.05 m), not polygon distances to the centre's lane / drivable layer;
- driving direction: the per-step progress is 0 on a lane switch and off lanes; the devkit
  also zeroes the second step in a new lane and bridges off-lane gaps;
- progress: the centre projected on the route centreline at the drive's first and last step
  (as PDM does), not the devkit's roadblock-by-roadblock sum, which stops off the route;
- comfort: rear-axle accelerations (longitudinal a, lateral v * yaw rate; jerk from their
  magnitude), not the devkit's centre acceleration (a + d (yaw rate^2 + yaw accel), and
  lateral 0 in closed loop because its bicycle model stores none); windows shrink on drives
  shorter than a filter (the devkit raises).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.signal

from r2lpl.sim import collisions, geometry, maps, metric_maps, types

METRIC_NAMES = (
    "no_ego_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
    "ego_is_making_progress", "ego_progress_along_expert_route", "time_to_collision_within_bound",
    "speed_limit_compliance", "ego_is_comfortable",
)
MULTIPLIER_METRICS = METRIC_NAMES[:4]
WEIGHTED_METRICS = {"ego_progress_along_expert_route": 5, "time_to_collision_within_bound": 5,
                    "speed_limit_compliance": 4, "ego_is_comfortable": 2}

DRIVABLE_VIOLATION_M = 0.3  # [m] a corner this far off the drivable surface fails
DIRECTION_HORIZON_S = 1.0  # [s] window of the driving-direction sum
DIRECTION_COMPLIANT_M = 2.0  # [m] backward progress below this in a window: 1
DIRECTION_VIOLATION_M = 6.0  # [m] below this: 0.5, else 0
PROGRESS_FLOOR_M = 2.0  # [m] progress ratio floor (devkit score_progress_threshold)
MIN_PROGRESS_RATIO = 0.2  # ego_is_making_progress threshold
MAX_OVERSPEED_MPS = 2.23  # [m/s] devkit max_overspeed_value_threshold
# Comfort: (low, high) open bounds and the Savitzky-Golay (window, order) of each signal.
COMFORT_BOUNDS = {
    "lon_accel_mps2": (-4.05, 2.40), "lat_accel_mps2": (-4.89, 4.89), "jerk_mps3": (-8.37, 8.37),
    "lon_jerk_mps3": (-4.13, 4.13), "yaw_rate_radps": (-0.95, 0.95), "yaw_accel_radps2": (-1.93, 1.93),
}
_SDF_SLACK_M = 0.1  # [m] two raster lookups, each within +-0.05 m of the true distance
ACCEL_FILTER = (8, 2)  # smoothing of accelerations
JERK_FILTER = (15, 2)  # derivative of the smoothed acceleration
YAW_RATE_FILTER = (5, 2)  # first derivative of the unwrapped heading
YAW_ACCEL_FILTER = (5, 3)  # second derivative of the unwrapped heading


@dataclasses.dataclass(frozen=True)
class EpisodeInputs:
    """One batch of simulated drives, all arrays batch-first (B, ...)."""

    ego: types.Trajectory  # (B, 1, T) simulated ego box-centre track; valid = simulated steps
    ego_speed: np.ndarray  # (B, T) longitudinal (rear-axle) speed [m/s]
    ego_accel: np.ndarray | None  # (B, T) longitudinal acceleration [m/s^2]; None: derived
    agents: types.Trajectory  # (B, N, T) other objects as simulated; object 0 (ego slot) ignored
    categories: np.ndarray  # (B, N) ObjectCategory
    expert: types.Trajectory  # (B, 1, T) the logged ego
    maps: list[maps.RoadMap]  # (B,)
    routes: list[maps.ReferencePath]  # (B,) the expert's route centreline
    dt: float  # [s]


@dataclasses.dataclass(frozen=True)
class EpisodeMetrics:
    """Per-scenario metric values in [0, 1], the score, and per-step signals (B, T).

    Signals (float ones NaN outside the drive): ``min_ttc_s`` (inf where nothing is in reach),
    ``at_fault_collision`` (a new at-fault collision), ``any_collision`` (the ego box touches
    an object), ``collision_type`` (int8 `collisions.CollisionType` of the step's new
    collision, -1 none), ``collision_category`` (int8 `types.ObjectCategory` of the object
    of that collision, -1 none), ``off_road_m`` (worst corner's distance outside the drivable
    surface), ``ego_lane`` (-1 off lanes), ``lane_s``, ``in_multiple_lanes`` (not within one
    lane or linked lanes, incl. off the lanes), ``in_intersection``, ``progress_m`` /
    ``expert_progress_m`` (along the route since the first step), ``speed_limit_mps``,
    ``overspeed_mps``, ``lane_progress_m`` (per-step progress along the ego's lane),
    ``wrong_way_m`` (that progress summed over the last second: the driving-direction window,
    negative when going the wrong way), and the six filtered comfort signals
    (``lon_accel_mps2`` ... ``yaw_accel_radps2``, see COMFORT_BOUNDS).
    """

    values: dict[str, np.ndarray]  # metric name -> (B,)
    score: np.ndarray  # (B,)
    signals: dict[str, np.ndarray]  # name -> (B, T)


@dataclasses.dataclass(frozen=True)
class FirstCollision:
    """Each drive's first at-fault collision, (B,) arrays: the aligned step (-1 none), its
    `collisions.CollisionType` and the `types.ObjectCategory` of the object hit (-1 none)."""

    step: np.ndarray  # int64
    kind: np.ndarray  # int8
    category: np.ndarray  # int8

    @property
    def happened(self) -> np.ndarray:
        return self.step >= 0

    def kind_name(self, b: int) -> str | None:
        """e.g. 'stopped_track'; None where row b has no at-fault collision."""
        return collisions.CollisionType(int(self.kind[b])).name.lower() if self.step[b] >= 0 else None

    def category_name(self, b: int) -> str | None:
        """e.g. 'pedestrian' (FORMAT.md's category names); None where row b has none."""
        return types.ObjectCategory(int(self.category[b])).name.lower() if self.step[b] >= 0 else None


def first_at_fault_collision(signals: dict[str, np.ndarray]) -> FirstCollision:
    """What each drive hit first at fault (the collision that METRICS.md's
    no_ego_at_fault_collisions counts first), from `evaluate_episodes`' signals."""
    at_fault = np.asarray(signals["at_fault_collision"], bool)
    happened = at_fault.any(1)
    step = np.where(happened, at_fault.argmax(1), -1)
    rows, at = np.arange(len(step)), np.maximum(step, 0)
    none = np.int8(collisions.NO_COLLISION)
    kind = np.where(happened, signals["collision_type"][rows, at], none).astype(np.int8)
    category = np.where(happened, signals["collision_category"][rows, at], none).astype(np.int8)
    return FirstCollision(step.astype(np.int64), kind, category)


def episode_score(values: dict[str, np.ndarray]) -> np.ndarray:
    """METRICS.md per-scenario score: product of the multipliers times the weighted mean."""
    mult = np.prod([values[k] for k in MULTIPLIER_METRICS], axis=0)
    total = sum(WEIGHTED_METRICS.values())
    return mult * sum(w * values[k] for k, w in WEIGHTED_METRICS.items()) / total


# ----------------------------------------------------------------------------- the metrics


def drivable_area_compliance(off_road_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B,) METRICS.md drivable_area_compliance: 0 if at some step a corner of the ego box is
    >= 0.3 m off the drivable surface (``off_road_m``: the worst corner's signed distance)."""
    return 1.0 - np.any((off_road_m >= DRIVABLE_VIOLATION_M) & valid, axis=-1)


def lane_progress(lane: np.ndarray, s: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B, T) per-step progress [m] of the ego centre along its lane; 0 off lanes, on a lane
    switch and at the first step (METRICS.md driving_direction_compliance)."""
    out = np.zeros(lane.shape)
    same = (lane[:, 1:] == lane[:, :-1]) & (lane[:, 1:] >= 0) & valid[:, 1:] & valid[:, :-1]
    out[:, 1:] = np.where(same, s[:, 1:] - s[:, :-1], 0.0)
    return out


def driving_direction_compliance(step_progress: np.ndarray, valid: np.ndarray, dt: float
                                 ) -> tuple[np.ndarray, np.ndarray]:
    """METRICS.md driving_direction_compliance: (B,) score and (B, T) windowed progress [m].

    The window at step t sums the per-step progress of steps t-10 ... t (the devkit's
    ``progress[max(0, t - n_horizon) : t + 1]`` with n_horizon = 1 s / dt). m = the most
    negative window's magnitude: m < 2 m -> 1, m < 6 m -> 0.5, else 0.
    """
    horizon = int(round(DIRECTION_HORIZON_S / dt))
    c = np.cumsum(np.where(valid, step_progress, 0.0), axis=-1)
    window = c.copy()
    window[:, horizon + 1:] -= c[:, :-(horizon + 1)]
    backward = np.maximum(0.0, -np.min(np.where(valid, window, np.inf), axis=-1, initial=np.inf))
    score = np.where(backward < DIRECTION_COMPLIANT_M, 1.0, np.where(backward < DIRECTION_VIOLATION_M, 0.5, 0.0))
    return score, np.where(valid, window, np.nan)


def ego_progress_ratio(ego_progress_m: np.ndarray, expert_progress_m: np.ndarray) -> np.ndarray:
    """(B,) METRICS.md ego_progress_along_expert_route:
    min(1, max(P_ego, 2) / max(P_expert, 2)), and 0 if P_ego < -2 m."""
    ratio = np.minimum(1.0, np.maximum(ego_progress_m, PROGRESS_FLOOR_M)
                       / np.maximum(expert_progress_m, PROGRESS_FLOOR_M))
    return np.where(ego_progress_m < -PROGRESS_FLOOR_M, 0.0, ratio)


def ego_is_making_progress(progress_ratio: np.ndarray) -> np.ndarray:
    """(B,) METRICS.md ego_is_making_progress: 1 iff the progress ratio is >= 0.2."""
    return (progress_ratio >= MIN_PROGRESS_RATIO).astype(np.float64)


def speed_limit_compliance(overspeed_mps: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """(B,) METRICS.md speed_limit_compliance: max(0, 1 - sum(overspeed) dt / (2.23 m/s x duration)),
    duration = (valid steps - 1) dt; 1 without overspeed or for a single step."""
    duration = (valid.sum(-1) - 1) * dt
    loss = np.where(valid, overspeed_mps, 0.0).sum(-1) * dt / (MAX_OVERSPEED_MPS * np.maximum(duration, 1e-9))
    return np.where(duration > 0, np.maximum(0.0, 1.0 - loss), 1.0)


def comfort_signals(heading: np.ndarray, speed: np.ndarray, accel: np.ndarray | None,
                    valid: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """(B, T) Savitzky-Golay filtered comfort signals of METRICS.md ego_is_comfortable.

    Rear-axle signals in the ego frame: longitudinal acceleration (given, else d speed / dt)
    and lateral acceleration v * yaw rate, each smoothed (window 8, order 2); jerk is the
    derivative (window 15, order 2) of the smoothed acceleration magnitude, longitudinal jerk
    that of the smoothed longitudinal acceleration; yaw rate and yaw acceleration are the
    first (window 5, order 2) and second (window 5, order 3) derivatives of the unwrapped
    heading. Windows longer than a drive shrink to its length (order below the window).
    """
    def fn(h, v, a):
        if h.shape[-1] > 1:  # unwrapped: successive differences within (-pi, pi] (np.unwrap, cheaper)
            h = h[..., :1] + np.concatenate([np.zeros(h.shape[:-1] + (1,)),
                                             np.cumsum(types.wrap_angle(np.diff(h, axis=-1)), axis=-1)], -1)
        raw_yaw_rate = _derivative(h, dt)
        if a is None:
            a = _derivative(v, dt)
        lon = _savgol(a, *ACCEL_FILTER, 0, dt)
        lat = _savgol(v * raw_yaw_rate, *ACCEL_FILTER, 0, dt)
        magnitude = _savgol(np.hypot(a, v * raw_yaw_rate), *ACCEL_FILTER, 0, dt)
        return {"lon_accel_mps2": lon, "lat_accel_mps2": lat,
                "jerk_mps3": _savgol(magnitude, *JERK_FILTER, 1, dt),
                "lon_jerk_mps3": _savgol(lon, *JERK_FILTER, 1, dt),
                "yaw_rate_radps": _savgol(h, *YAW_RATE_FILTER, 1, dt),
                "yaw_accel_radps2": _savgol(h, *YAW_ACCEL_FILTER, 2, dt)}

    return _per_window(valid, fn, heading, speed, accel)


def ego_is_comfortable(signals: dict[str, np.ndarray], valid: np.ndarray) -> np.ndarray:
    """(B,) METRICS.md ego_is_comfortable: 1 iff all six filtered signals stay strictly inside
    their bounds over the whole drive."""
    ok = np.ones(valid.shape[0], dtype=bool)
    for name, (low, high) in COMFORT_BOUNDS.items():
        x = signals[name]
        ok &= np.all(((x > low) & (x < high)) | ~valid, axis=-1)
    return ok.astype(np.float64)


# ----------------------------------------------------------------------------- map signals


def corner_lanes_off_one_lane(road: maps.RoadMap, corner_lanes: np.ndarray, centre_lanes: np.ndarray,
                              centre_lane: np.ndarray) -> np.ndarray:
    """(P,) True where the ego's corners are not all within one lane or linked lanes.

    The devkit's "not in common or connected route objects" (ego in multiple lanes or off
    the lanes): False iff some lane L containing the centre has every corner inside L or a
    lane linked to L (predecessor/successor). corner_lanes (P, 4, M) and centre_lanes (P, Mc)
    from `LaneHits.lane` (NO_LANE where not inside), centre_lane (P,) the assigned lane.
    """
    ok = (centre_lane >= 0) & np.all(np.any(corner_lanes == centre_lane[:, None, None], axis=-1), axis=-1)
    rest = np.flatnonzero(~ok & (centre_lane >= 0) & np.all(np.any(corner_lanes >= 0, axis=-1), axis=-1))
    if len(rest):  # straddling a lane end, or the centre in several lanes: try every centre lane
        lc = centre_lanes[rest][:, :, None, None]  # (R, Mc, 1, 1)
        lk = corner_lanes[rest][:, None]  # (R, 1, 4, M)
        linked = (lc >= 0) & (lk >= 0) & road.lanes_linked(np.maximum(lc, 0), np.maximum(lk, 0))
        ok[rest] = np.any(np.all(np.any(linked, axis=-1), axis=-1), axis=-1)
    return ~ok


def lane_context(road: maps.RoadMap, x, y, heading, length, width, centre_lanes: np.ndarray,
                 centre_lane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P,) off-one-lane (`corner_lanes_off_one_lane`) and in-intersection flags of ego boxes.

    In an intersection: the rear axle in an ``intersection`` map area; on maps without such
    areas, the centre on a lane connector. centre_lanes (P, M) / centre_lane (P,) as in
    `ego_map_signals`.
    """
    corners = geometry.box_corners(x, y, heading, length, width)  # (P, 4, 2)
    corner_lanes = metric_maps.metric_lane_grid(road).hits(corners, lanes_only=True).lane
    off = corner_lanes_off_one_lane(road, corner_lanes, centre_lanes, centre_lane)
    if metric_maps.has_intersection_areas(road):
        r = types.EGO.rear_axle_to_center_m
        junction = metric_maps.in_intersection(road, np.stack([x - r * np.cos(heading), y - r * np.sin(heading)], -1))
    else:
        junction = (centre_lane >= 0) & road.is_connector[np.maximum(centre_lane, 0)]
    return off, junction


def ego_map_signals(road: maps.RoadMap, x, y, heading, length, width, context: bool = True,
                    exact_off_road: bool = True) -> dict[str, np.ndarray]:
    """Per-point map signals of ego boxes (P,): ``lane`` (NO_LANE off lanes), ``s`` along it,
    ``lateral`` the centre's signed offset from its centreline [m] (NaN off lanes),
    ``centre_lanes`` (P, M) every lane containing the centre, ``off_road_m`` (worst corner's
    distance outside the drivable surface), ``speed_limit``, and with ``context`` the
    `lane_context` flags ``off_one_lane`` and ``in_intersection``.

    Without ``exact_off_road``, boxes whose centre is so deep inside that no corner can reach
    0.3 m out get the bound (centre distance + radius) instead of the corners' distance: the
    same drivable-area verdict, fewer lookups.
    """
    hits = metric_maps.metric_lane_grid(road).hits(np.stack([x, y], -1))
    lane, s, _, lateral = hits.best(heading)
    if exact_off_road:
        off_road = road.distance_to_drivable(geometry.box_corners(x, y, heading, length, width)).max(-1)
    else:  # distance is 1-Lipschitz: a corner is at most the radius further out (+ raster slack)
        off_road = road.distance_to_drivable(np.stack([x, y], -1)) + geometry.bounding_radius(length, width)
        k = np.flatnonzero(off_road >= DRIVABLE_VIOLATION_M - _SDF_SLACK_M)
        corners = geometry.box_corners(x[k], y[k], heading[k], length[k], width[k])
        off_road[k] = road.distance_to_drivable(corners).max(-1)
    out = {"lane": lane, "s": s, "lateral": lateral, "centre_lanes": hits.lane, "off_road_m": off_road,
           "speed_limit": np.where(lane >= 0, metric_maps.metric_speed_limit(road)[np.maximum(lane, 0)], np.nan)}
    if context:
        out["off_one_lane"], out["in_intersection"] = lane_context(road, x, y, heading, length, width,
                                                                   hits.lane, lane)
    return out


def group_by_map(road_maps: list[maps.RoadMap], rows: np.ndarray):
    """Yield (road, positions into ``rows``) for every distinct RoadMap object among rows' maps."""
    ids = np.array([id(m) for m in road_maps])
    uniq, first, inv = np.unique(ids, return_index=True, return_inverse=True)
    key = inv[rows]
    order = np.argsort(key, kind="stable")
    bounds = np.searchsorted(key[order], np.arange(len(uniq) + 1))
    for k in range(len(uniq)):
        if bounds[k + 1] > bounds[k]:
            yield road_maps[first[k]], order[bounds[k]:bounds[k + 1]]


# ----------------------------------------------------------------------------- whole episodes


def evaluate_episodes(inputs: EpisodeInputs) -> EpisodeMetrics:
    """Every METRICS.md metric for every drive of the batch, the score and per-step signals."""
    ego_tr = inputs.ego.map(lambda a: a[:, 0])  # (B, T)
    valid = ego_tr.valid
    shape = valid.shape
    dt = inputs.dt
    size = lambda a, default: np.where(a > 0, a, default)  # noqa: E731  (a log may leave the size unset)
    ego = collisions.EgoBoxes(ego_tr.x, ego_tr.y, ego_tr.heading, size(ego_tr.length, types.EGO.length_m),
                              size(ego_tr.width, types.EGO.width_m), np.asarray(inputs.ego_speed, dtype=np.float64),
                              valid)
    objects = collisions.ObjectBoxes.from_trajectory(inputs.agents, inputs.categories)
    objects.valid[:, 0] = False  # object 0 is the ego's slot

    # 1. per-step map signals, one query per map
    vb, vt = np.nonzero(valid)
    sig = {"ego_lane": np.full(shape, maps.NO_LANE, np.int64), "lane_s": np.full(shape, np.nan),
           "off_road_m": np.full(shape, np.nan), "speed_limit_mps": np.full(shape, np.nan),
           "in_intersection": np.zeros(shape, bool), "in_multiple_lanes": np.zeros(shape, bool)}
    names = {"lane": "ego_lane", "s": "lane_s", "off_road_m": "off_road_m", "speed_limit": "speed_limit_mps",
             "in_intersection": "in_intersection", "off_one_lane": "in_multiple_lanes"}
    for road, pos in group_by_map(inputs.maps, vb):
        b, t = vb[pos], vt[pos]
        m = ego_map_signals(road, ego.x[b, t], ego.y[b, t], ego.heading[b, t], ego.length[b, t], ego.width[b, t])
        for key, name in names.items():
            sig[name][b, t] = m[key]
    context = lambda b, t: (sig["in_multiple_lanes"][b, t], sig["in_intersection"][b, t])  # noqa: E731

    # 2. collisions and TTC
    pairs = collisions.candidate_pairs(ego, objects, collisions.TTC_HORIZON_S, swept=True)
    col = collisions.find_collisions(ego, objects, context, pairs)
    ttc = collisions.time_to_collision(ego, objects, col, context, pairs)
    sig["at_fault_collision"], sig["collision_type"], sig["collision_category"] = collisions.step_collision_signals(
        col, shape)
    sig["any_collision"] = col.overlap
    sig["min_ttc_s"] = np.where(valid, ttc, np.nan)

    # 3. progress along the expert's route
    sig["progress_m"], p_ego, sig["expert_progress_m"], p_expert = _route_progress(inputs, valid)

    # 4. the rest
    sig["lane_progress_m"] = lane_progress(sig["ego_lane"], sig["lane_s"], valid)
    direction, sig["wrong_way_m"] = driving_direction_compliance(sig["lane_progress_m"], valid, dt)
    over = np.maximum(0.0, np.nan_to_num(np.abs(ego.speed) - sig["speed_limit_mps"], nan=0.0))
    sig["overspeed_mps"] = np.where(valid, over, np.nan)
    accel = None if inputs.ego_accel is None else np.asarray(inputs.ego_accel, dtype=np.float64)
    comfort = comfort_signals(ego.heading, ego.speed, accel, valid, dt)
    sig.update(comfort)

    ratio = ego_progress_ratio(p_ego, p_expert)
    values = {
        "no_ego_at_fault_collisions": collisions.at_fault_collision_score(col, shape[0]),
        "drivable_area_compliance": drivable_area_compliance(sig["off_road_m"], valid),
        "driving_direction_compliance": direction,
        "ego_is_making_progress": ego_is_making_progress(ratio),
        "ego_progress_along_expert_route": ratio,
        "time_to_collision_within_bound": collisions.ttc_within_bound(ttc, valid),
        "speed_limit_compliance": speed_limit_compliance(over, valid, dt),
        "ego_is_comfortable": ego_is_comfortable(comfort, valid),
    }
    return EpisodeMetrics(values, episode_score(values), sig)


def _route_progress(inputs: EpisodeInputs, valid: np.ndarray):
    """Ego and expert progress along each scenario's route [m]: per step (B, T) from the first
    valid step (NaN outside), and over the drive (B,); one projection per distinct route."""
    ex = inputs.expert.map(lambda a: a[:, 0])
    both = valid & ex.valid
    ego_cum = np.full(valid.shape, np.nan)
    exp_cum = np.full(valid.shape, np.nan)
    for route, rows in _group_by_identity(inputs.routes):
        v = valid[rows]
        rb, rt = np.nonzero(v)
        s, _, _ = route.project(np.stack([inputs.ego.x[rows, 0][rb, rt], inputs.ego.y[rows, 0][rb, rt]], -1))
        cum = np.full(v.shape, np.nan)
        cum[rb, rt] = s
        ego_cum[rows] = cum - _first_valid(cum, v)[:, None]
        w = both[rows]
        rb, rt = np.nonzero(w)
        s, _, _ = route.project(np.stack([ex.x[rows][rb, rt], ex.y[rows][rb, rt]], -1))
        cum = np.full(w.shape, np.nan)
        cum[rb, rt] = s
        exp_cum[rows] = cum - _first_valid(cum, w)[:, None]
    p_ego = np.nan_to_num(_last_valid(ego_cum, valid))
    p_expert = np.nan_to_num(_last_valid(exp_cum, both))
    return ego_cum, p_ego, exp_cum, p_expert


def _group_by_identity(objs: list):
    groups: dict[int, list[int]] = {}
    for i, o in enumerate(objs):
        groups.setdefault(id(o), []).append(i)
    for idx in groups.values():
        yield objs[idx[0]], np.array(idx)


def _first_valid(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    k = np.argmax(valid, axis=-1)
    return np.where(valid.any(-1), x[np.arange(len(x)), k], np.nan)


def _last_valid(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    k = valid.shape[-1] - 1 - np.argmax(valid[:, ::-1], axis=-1)
    return np.where(valid.any(-1), x[np.arange(len(x)), k], np.nan)


# ----------------------------------------------------------------------------- filters


def _per_window(valid: np.ndarray, fn, *arrays):
    """Apply fn to each drive's window (first..last valid step), rows of equal length together.

    fn takes (R, n) arrays (None passes through) and returns a dict of (R, n) arrays; the
    result is a dict of (B, T) arrays, NaN outside the windows.
    """
    num_rows, num_steps = valid.shape
    first = np.argmax(valid, axis=-1)
    last = num_steps - 1 - np.argmax(valid[:, ::-1], axis=-1)
    length = np.where(valid.any(-1), last - first + 1, 0)
    out: dict[str, np.ndarray] = {}
    if len(length) and (length == length[0]).all() and (first == first[0]).all() and length[0] > 0:
        window = slice(int(first[0]), int(first[0] + length[0]))  # one shared window: plain slices
        for name, value in fn(*(None if a is None else np.asarray(a, dtype=np.float64)[:, window]
                                for a in arrays)).items():
            out[name] = np.full((num_rows, num_steps), np.nan)
            out[name][:, window] = value
        return out
    for n in np.unique(length[length > 0]):
        rows = np.flatnonzero(length == n)
        idx = first[rows, None] + np.arange(n)
        parts = [None if a is None else np.take_along_axis(np.asarray(a, dtype=np.float64)[rows], idx, 1)
                 for a in arrays]
        for name, value in fn(*parts).items():
            if name not in out:
                out[name] = np.full((num_rows, num_steps), np.nan)
            out[name][rows[:, None], idx] = value
    return out


def _derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """Finite-difference d/dt along the last axis (central inside, one-sided at the ends)."""
    if x.shape[-1] < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=-1)


def _savgol(x: np.ndarray, window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    """scipy's savgol_filter (mode "interp") along the last axis; the window shrinks to short drives.

    The filter is linear: scipy's own output on the identity gives its (n, n) matrix, which is a
    shifted kernel except for the edge rows. We apply the kernel to sliding windows and the
    edge rows directly (einsum: no BLAS threads for these small products).
    """
    kernel, lead, inner, edges, edge_rows = _savgol_operator(x.shape[-1], window, order, deriv, float(dt))
    out = np.empty(x.shape)
    if inner.stop > inner.start:
        windows = np.lib.stride_tricks.sliding_window_view(x, len(kernel), axis=-1)
        out[..., inner] = np.einsum("...kw,w->...k", windows[..., inner.start - lead:inner.stop - lead, :], kernel)
    out[..., edges] = np.einsum("...n,en->...e", x, edge_rows)
    return out


@functools.lru_cache(maxsize=256)
def _savgol_operator(n: int, window: int, order: int, deriv: int, dt: float):
    """(kernel, lead, interior slice, edge row indices, edge rows (E, n)) of the filter on n samples."""
    window = min(window, n)
    order = min(order, window - 1)
    if deriv > order:
        m = np.zeros((n, n))
    else:
        m = scipy.signal.savgol_filter(np.eye(n), window, order, deriv=deriv, delta=dt, axis=0)
    mid = n // 2
    support = np.flatnonzero(np.abs(m[mid]) > 0)
    first, last = (support[0], support[-1]) if len(support) else (mid, mid)
    lead, kernel = mid - first, m[mid, first:last + 1]
    rows = np.arange(lead, n - (len(kernel) - 1 - lead))
    same = np.array([np.allclose(m[i, i - lead:i - lead + len(kernel)], kernel, rtol=0, atol=1e-12)
                     and np.abs(m[i]).sum() - np.abs(m[i, i - lead:i - lead + len(kernel)]).sum() < 1e-12
                     for i in rows], dtype=bool)
    inner_rows = rows[same] if same.all() else rows[:0]  # expected: every non-edge row is the kernel
    inner = slice(int(inner_rows[0]), int(inner_rows[-1]) + 1) if len(inner_rows) else slice(0, 0)
    edges = np.setdiff1d(np.arange(n), np.arange(inner.start, inner.stop))
    return kernel, lead, inner, edges, m[edges]
