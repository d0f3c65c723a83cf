"""The rule-based trajectory score Q of METRICS.md (last section), for many candidates at once.

Q = M x (5 progress + 5 TTC + 4 speed limit + 2 comfort + 1 lane centre) / 17,
M = no at-fault collision x drivable area x driving direction x following x red light,
the closed-loop metrics evaluated on short candidates (as tuplan_garage's PDM scorer does),
shaped as the method's own scorer shapes them, with objects following their logged futures
(NR). The candidates are the batch: every closed-loop metric is the function of `metrics.py`
/ `collisions.py`, called with B = C. The terms of the method's scorer, one function each:
`expert_capped_progress` (the normaliser capped at 1.2 x the expert's progress, or the
kinematic bound without an expert future), `lane_centre_alignment`, `following_penalty`,
`red_light_penalty`; progress is 0 where TTC fails (`progress_needs_ttc`, the method's
code; METRICS.md's text does not say it). `PDM_CLOSED` is PDM-Closed's own scorer (the `pdm`
planner's: progress over the best candidate, four weighted terms, three multipliers).

Differences from PDM's scorer, each to keep one definition: collisions count as in nuPlan
(one static object 0.5, two 0), TTC is nuPlan's (constant-velocity projections from each
step, not PDM's 0-0.9 s of the candidate), speed limit is included (METRICS.md; PDM drops
it), and no collision history from before "now" exists (PDM excludes objects already hit).

Steps:
1. boxes  — candidate rear-axle poses -> ego boxes; objects pruned to those that any
   candidate can reach within the TTC horizon;
2. map    — lane, lateral offset, off-road distance and speed limit at every candidate step
   (one query); "in multiple lanes" only for the steps a collision or TTC test asks about;
3. metrics — collisions, drivable area, driving direction, TTC, speed limit, comfort, lane
   centre, following, red light;
4. Q      — progress normalisation and the weighted product.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from r2lpl.sim import collisions, geometry, maps, metrics, plan_kernels, types
from r2lpl.sim import controller as controller_lib

PROGRESS_NORMALISERS = ("expert", "best")
# objects that can be a lead vehicle of the following term (moving agents on the road)
LEAD_CATEGORIES = (types.ObjectCategory.VEHICLE, types.ObjectCategory.BICYCLE)


@dataclasses.dataclass(frozen=True)
class ScorerConfig:
    """Constants of Q; the metric thresholds themselves are those of metrics.py/collisions.py."""

    horizon_s: float = 4.0  # [s] candidate length (informational: the scorer uses what it gets)
    dt: float = 0.1  # [s] step of the candidate poses
    # [s] TTC projections up to the last step that can fail the 0.95 s bound: the TTC score is
    # that of the full 2.9 s horizon, with far fewer object pairs to test.
    ttc_horizon_s: float = collisions.TTC_STEP_S * int(collisions.LEAST_MIN_TTC_S / collisions.TTC_STEP_S)
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    speed_limit_weight: float = 4.0
    comfort_weight: float = 2.0
    lane_centre_weight: float = 1.0  # weight of lane-centre alignment (0: PDM's four terms)
    min_best_progress_m: float = 0.1  # [m] normaliser below: progress 1 for every counted candidate (PDM)
    # progress normaliser: "expert" = min(best, 1.2 x the expert's progress), or without an expert
    # future the kinematic bound (METRICS.md); "best" = the best counted candidate (PDM-Closed)
    progress_normaliser: str = "expert"
    expert_progress_cap: float = 1.2  # normaliser at most this x the expert's progress over the horizon
    min_expert_progress_m: float = 1.0  # [m] expert progress below: it stands still, progress 1 if counted
    min_normaliser_m: float = 1.0  # [m] floor of the normaliser without an expert future
    normaliser_accel_mps2: float = 1.5  # [m/s^2] a in the no-expert bound v0 T + a T^2 / 2
    progress_needs_ttc: bool = True  # progress 0 (and not counted in the best) where TTC fails
    lane_centre_window_s: float = 1.0  # [s] the candidate's last part that lane-centre alignment averages
    lane_centre_full_m: float = 0.2  # [m] mean centre-to-centreline distance at most: alignment 1
    lane_centre_zero_m: float = 1.5  # [m] at least (and off every lane): alignment 0
    following: bool = True  # the following-distance multiplier (False: 1)
    following_min_gap_m: float = 3.0  # [m] safe gap to a slower lead, bumper to bumper ...
    following_headway_s: float = 1.0  # [s] ... plus this x ego speed
    following_tolerance_m: float = 0.1  # [m] unsafe closing forgiven
    following_rate_per_m: float = 1.2  # [1/m] multiplier exp(-rate x unsafe metres)
    following_floor: float = 0.2  # the multiplier's lower bound
    red_light: bool = True  # the red-light multiplier (False: 1)
    red_light_tolerance_m: float = 0.2  # [m] progress into a red stop area forgiven
    red_light_rate_per_m: float = 1.2  # [1/m] multiplier exp(-rate x metres beyond the tolerance)
    red_light_floor: float = 0.05  # the multiplier's lower bound

    def __post_init__(self) -> None:
        if self.progress_normaliser not in PROGRESS_NORMALISERS:
            raise ValueError(f"scorer progress_normaliser {self.progress_normaliser!r}: choose one of "
                             f"{PROGRESS_NORMALISERS}")

    @property
    def weights(self) -> dict[str, float]:
        """The weighted terms of Q and their weights (zero weights dropped)."""
        w = {"progress": self.progress_weight, "ttc": self.ttc_weight, "speed_limit": self.speed_limit_weight,
             "comfort": self.comfort_weight, "lane_centre": self.lane_centre_weight}
        return {k: v for k, v in w.items() if v != 0.0}


# PDM-Closed's own scorer (the `pdm` planner): progress over the best candidate, no lane centre,
# following or red-light terms, progress not gated by TTC
PDM_CLOSED = ScorerConfig(lane_centre_weight=0.0, progress_normaliser="best", progress_needs_ttc=False,
                          following=False, red_light=False)


@dataclasses.dataclass(frozen=True)
class ScoreContext:
    """What Q needs besides the candidates: the state they start from, the expert, the lights.

    ``pose_now`` (3,) rear-axle x, y [m], heading [rad] now; ``speed_now_mps`` v0;
    ``expert_progress_m`` the logged expert's progress along the route over the horizon (None:
    no expert future; `expert_progress`); ``light_lanes`` (K,) road-map lane indices with a
    light and ``light_states`` (K, T) their TrafficLight codes at the candidate steps.
    """

    pose_now: np.ndarray
    speed_now_mps: float
    expert_progress_m: float | None = None
    light_lanes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    light_states: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0), np.int8))

    @classmethod
    def from_state(cls, ego_state: np.ndarray, expert_progress_m: float | None = None,
                   light_lanes: np.ndarray | None = None, light_states: np.ndarray | None = None
                   ) -> "ScoreContext":
        """From the rear-axle dynamic state (7,) the candidates start from (controller.StateIndex)."""
        state = np.asarray(ego_state, dtype=np.float64)
        si = controller_lib.StateIndex
        lights = {} if light_lanes is None else {"light_lanes": np.asarray(light_lanes, np.int64),
                                                 "light_states": np.asarray(light_states)}
        return cls(state[si.X:si.HEADING + 1], float(state[si.VELOCITY]), expert_progress_m, **lights)


@dataclasses.dataclass(frozen=True)
class ScoreResult:
    """Q and its components per candidate, all (C,)."""

    q: np.ndarray
    components: dict[str, np.ndarray]  # no_at_fault_collision, drivable_area, driving_direction,
    #                                    following, red_light, progress, ttc, speed_limit, comfort, lane_centre
    progress_m: np.ndarray  # raw progress along the route [m]


@dataclasses.dataclass(frozen=True)
class CandidateRollout:
    """Candidates as driven: rear-axle poses (C, T, 3), speed (C, T) and acceleration (C, T)."""

    poses: np.ndarray
    speed: np.ndarray
    accel: np.ndarray


MULTIPLIERS = ("no_at_fault_collision", "drivable_area", "driving_direction", "following", "red_light")


def score_candidates(ego_poses: np.ndarray, ego_speed: np.ndarray, agents: types.Trajectory,
                     categories: np.ndarray, road_map: maps.RoadMap, route: maps.ReferencePath,
                     cfg: ScorerConfig = ScorerConfig(), ego_accel: np.ndarray | None = None,
                     context: ScoreContext | None = None) -> ScoreResult:
    """Q of C candidates of one state, in one vectorised call.

    ego_poses (C, T, 3): rear-axle (x, y, heading) at dt, 2 dt, ... from now, map frame;
    ego_speed (C, T) [m/s]; agents (N, T): the other objects at the same times (EGO-category
    rows are ignored); categories (N,); ego_accel (C, T) [m/s^2] or None (derived from speed).
    ``context`` None: no expert future, no lights, and "now" is the candidates' first step
    (progress from there; v0 the largest first-step speed).
    """
    # 1. boxes
    poses = np.asarray(ego_poses, dtype=np.float64)
    num_cand, num_steps = poses.shape[:2]
    heading = poses[..., 2]
    full = np.ones((num_cand, num_steps))
    cx, cy = controller_lib.rear_axle_to_center(poses[..., 0], poses[..., 1], heading)
    ego = collisions.EgoBoxes(cx, cy, heading, full * types.EGO.length_m, full * types.EGO.width_m,
                              np.asarray(ego_speed, dtype=np.float64), np.ones((num_cand, num_steps), bool))
    objects = _reachable_objects(ego, agents, categories, cfg.ttc_horizon_s)

    # 2. map signals at every candidate step (the corner lane test only on demand)
    flat = {k: getattr(ego, k).reshape(-1) for k in ("x", "y", "heading", "length", "width")}
    m = metrics.ego_map_signals(road_map, flat["x"], flat["y"], flat["heading"], flat["length"],
                                flat["width"], context=False, exact_off_road=False)
    lane = m["lane"].reshape(num_cand, num_steps)

    def lane_ctx(b: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k, back = np.unique(b * num_steps + t, return_inverse=True)  # each step once
        off, junction = metrics.lane_context(road_map, *(flat[f][k] for f in ("x", "y", "heading", "length", "width")),
                                             m["centre_lanes"][k], m["lane"][k])
        return off[back], junction[back]

    # 3. the metrics, candidates as the batch
    valid = ego.valid
    pairs = collisions.candidate_pairs(ego, objects, cfg.ttc_horizon_s, swept=True)
    col = collisions.find_collisions(ego, objects, lane_ctx, pairs)
    ttc = collisions.time_to_collision(ego, objects, col, lane_ctx, pairs, cfg.ttc_horizon_s,
                                       bound_s=collisions.LEAST_MIN_TTC_S)  # only the verdict counts
    step_progress = metrics.lane_progress(lane, m["s"].reshape(num_cand, num_steps), valid)
    direction, _ = metrics.driving_direction_compliance(step_progress, valid, cfg.dt)
    overspeed = np.maximum(0.0, np.nan_to_num(np.abs(ego.speed) - m["speed_limit"].reshape(num_cand, num_steps)))
    comfort = metrics.comfort_signals(heading, ego.speed, ego_accel, valid, cfg.dt)
    comp = {
        "no_at_fault_collision": collisions.at_fault_collision_score(col, num_cand),
        "drivable_area": metrics.drivable_area_compliance(m["off_road_m"].reshape(num_cand, num_steps), valid),
        "driving_direction": direction,
        "following": following_penalty(ego, objects, cfg) if cfg.following else np.ones(num_cand),
        "ttc": collisions.ttc_within_bound(ttc, valid),
        "speed_limit": metrics.speed_limit_compliance(overspeed, valid, cfg.dt),
        "comfort": metrics.ego_is_comfortable(comfort, valid),
        "lane_centre": lane_centre_alignment(m["lateral"].reshape(num_cand, num_steps), valid, cfg),
    }

    # 4. progress along the route from now, normalised, then Q
    if context is None:
        s, _, _ = route.project(np.stack([ego.x[:, [0, -1]], ego.y[:, [0, -1]]], -1))
        s_now, progress_m, v0 = float(s[:, 0].min()), s[:, 1] - s[:, 0], float(np.max(ego.speed[:, 0], initial=0.0))
    else:
        now_x, now_y = controller_lib.rear_axle_to_center(*np.asarray(context.pose_now, dtype=np.float64))
        s, _, _ = route.project(np.concatenate([[[now_x, now_y]], np.stack([ego.x[:, -1], ego.y[:, -1]], -1)]))
        s_now, progress_m, v0 = float(s[0]), s[1:] - s[0], float(context.speed_now_mps)
    has_lights = context is not None and cfg.red_light and len(context.light_lanes) > 0
    comp["red_light"] = (red_light_penalty(ego, road_map, route, s_now, context, cfg) if has_lights
                         else np.ones(num_cand))
    multiplier = np.prod([comp[k] for k in MULTIPLIERS], axis=0)
    counted = multiplier > 0
    if cfg.progress_needs_ttc:
        counted &= comp["ttc"] > 0
    if cfg.progress_normaliser == "best":
        comp["progress"] = normalised_progress(progress_m, multiplier * counted, cfg.min_best_progress_m)
    else:
        horizon_s = num_steps * cfg.dt
        bound_m = min(route.length - s_now, v0 * horizon_s + 0.5 * cfg.normaliser_accel_mps2 * horizon_s ** 2)
        comp["progress"] = expert_capped_progress(progress_m, counted, None if context is None else
                                                  context.expert_progress_m, bound_m, cfg)
    weights = cfg.weights
    weighted = sum(w * comp[k] for k, w in weights.items()) / sum(weights.values())
    return ScoreResult(multiplier * weighted, comp, progress_m)


def normalised_progress(progress_m: np.ndarray, multiplier: np.ndarray, min_best_m: float) -> np.ndarray:
    """(C,) PDM's progress normalisation: raw progress x multiplier over its maximum; when that
    maximum is below min_best_m, 1 for candidates with a non-zero multiplier, else 0."""
    raw = progress_m * multiplier
    best = raw.max(initial=-np.inf)
    if best > min_best_m:
        return np.clip(raw / best, 0.0, 1.0)
    return (multiplier > 0).astype(np.float64)


def expert_capped_progress(progress_m: np.ndarray, counted: np.ndarray, expert_progress_m: float | None,
                           kinematic_bound_m: float, cfg: ScorerConfig = ScorerConfig()) -> np.ndarray:
    """(C,) METRICS.md Q "progress": P_c / N clipped to [0, 1] for counted candidates (M > 0 and,
    with progress_needs_ttc, TTC passed), 0 for the others.

    With the expert's progress P_E >= min_expert_progress_m: N = min(max_c P_c, 1.2 P_E), so
    going faster than 1.2 x the expert earns nothing; an expert standing still (P_E below it):
    1 for every counted candidate. Without an expert future (None): N = max(1 m,
    min(kinematic_bound_m, max_c P_c)), kinematic_bound_m = min(remaining route, v0 T + a T^2 / 2).
    Where N < min_best_progress_m (no counted candidate moves): 1 for every counted one (PDM).
    """
    counted = np.asarray(counted, bool)
    best = np.max(progress_m, where=counted, initial=-np.inf)
    if expert_progress_m is not None and expert_progress_m < cfg.min_expert_progress_m:
        return counted.astype(np.float64)
    if expert_progress_m is None:
        normaliser = max(cfg.min_normaliser_m, min(kinematic_bound_m, best))
    else:
        normaliser = min(best, cfg.expert_progress_cap * expert_progress_m)
    if not normaliser > cfg.min_best_progress_m:
        return counted.astype(np.float64)
    return np.where(counted, np.clip(progress_m / normaliser, 0.0, 1.0), 0.0)


def expert_progress(route: maps.ReferencePath, expert_poses: np.ndarray, expert_valid: np.ndarray
                    ) -> float | None:
    """The logged expert's progress [m] along the route from its first to its last rear-axle pose
    (E, 3) (box centres projected, as the candidates'); None unless both are valid."""
    valid = np.asarray(expert_valid, bool)
    if not (valid[0] and valid[-1]):
        return None
    ends = np.asarray(expert_poses, dtype=np.float64)[[0, -1]]
    x, y = controller_lib.rear_axle_to_center(ends[:, 0], ends[:, 1], ends[:, 2])
    s, _, _ = route.project(np.stack([x, y], -1))
    return float(s[1] - s[0])


def lane_centre_alignment(lateral_m: np.ndarray, valid: np.ndarray, cfg: ScorerConfig = ScorerConfig()
                          ) -> np.ndarray:
    """(C,) METRICS.md Q "lane centre": from the mean distance d [m] of the candidate's centre from
    its lane's centreline over the last lane_centre_window_s, 1 at d <= 0.2 m, 0 at d >= 1.5 m,
    linear between. lateral_m (C, T) signed offset from the lane's centreline (NaN off every lane,
    counted as lane_centre_zero_m); a candidate without a valid step in the window scores 0."""
    n = max(1, int(round(cfg.lane_centre_window_s / cfg.dt)))
    d = np.minimum(np.nan_to_num(np.abs(lateral_m[:, -n:]), nan=cfg.lane_centre_zero_m), cfg.lane_centre_zero_m)
    w = valid[:, -n:]
    mean = np.where(w.any(1), (d * w).sum(1) / np.maximum(w.sum(1), 1), cfg.lane_centre_zero_m)
    span = cfg.lane_centre_zero_m - cfg.lane_centre_full_m
    return np.clip((cfg.lane_centre_zero_m - mean) / span, 0.0, 1.0)


def following_penalty(ego: collisions.EgoBoxes, objects: collisions.ObjectBoxes, cfg: ScorerConfig = ScorerConfig()
                      ) -> np.ndarray:
    """(C,) METRICS.md Q "following" multiplier in [0.2, 1]: exp(-1.2 x (U - 0.1 m)) floored at 0.2,
    U the metres of unsafe progress: per step, with the nearest vehicle or bicycle ahead on the
    candidate's corridor (centre ahead along the ego heading, lateral offset within the half
    widths) slower than the ego and a bumper-to-bumper gap below 3 m + 1 s x ego speed, the
    metres the ego closes on it, (v_ego - v_lead) dt (`plan_kernels.unsafe_following_m`)."""
    # lead candidates: vehicles and bicycles that some candidate can have within its safe gap
    reach = (cfg.following_min_gap_m + cfg.following_headway_s * np.abs(ego.speed) + ego.radius).max(0)  # (T,)
    reach = reach[None] + geometry.bounding_radius(objects.length[0], objects.width[0])  # (N, T)
    x, y = objects.x[0], objects.y[0]
    near = (objects.valid[0] & (x >= ego.x.min(0) - reach) & (x <= ego.x.max(0) + reach)
            & (y >= ego.y.min(0) - reach) & (y <= ego.y.max(0) + reach)).any(-1)
    k = np.flatnonzero(near & np.isin(objects.category[0], LEAD_CATEGORIES))
    unsafe = np.zeros(ego.x.shape[0])
    if len(k):
        o = [np.ascontiguousarray(getattr(objects, f)[0, k])
             for f in ("x", "y", "vx", "vy", "length", "width", "valid")]
        plan_kernels.unsafe_following_m(ego.x, ego.y, ego.heading, ego.speed, ego.length, ego.width, ego.valid, *o,
                                   cfg.following_min_gap_m, cfg.following_headway_s, cfg.dt, unsafe)
    excess = np.maximum(0.0, unsafe - cfg.following_tolerance_m)
    return np.maximum(cfg.following_floor, np.exp(-cfg.following_rate_per_m * excess))


def red_light_penalty(ego: collisions.EgoBoxes, road_map: maps.RoadMap, route: maps.ReferencePath, s_now_m: float,
                      context: ScoreContext, cfg: ScorerConfig = ScorerConfig()) -> np.ndarray:
    """(C,) METRICS.md Q "red light" multiplier in [0.05, 1]: exp(-1.2 x (metres - 0.2 m)) floored
    at 0.05, metres = the candidate's progress into a red-light stop area: a lane with a light on
    the route ahead of the ego's front bumper now, entered at its centreline's first point; per step the
    light is red, how far the front bumper (centre arc along the route + half a length) is past that
    entry; the largest over the steps."""
    num_cand, num_steps = ego.x.shape
    half_length = 0.5 * types.EGO.length_m
    lanes = np.asarray(context.light_lanes, np.int64)
    starts = np.array([road_map.lanes[k].centerline[0] for k in lanes]).reshape(-1, 2)
    entry, _, _ = route.project(starts)  # (K,) [m] where each lane begins along the route
    entry = np.where(np.isin(lanes, route.lane_index), entry, np.nan)  # lanes off the route: never
    states = np.asarray(context.light_states)[:, :num_steps]
    red = (states == types.TrafficLight.RED) & (entry > s_now_m + half_length)[:, None]  # (K, T)
    if not red.any():
        return np.ones(num_cand)
    s, _, _ = route.project(np.stack([ego.x, ego.y], -1))  # (C, T)
    into = (s + half_length)[:, None, :] - entry[None, :, None]  # (C, K, T)
    metres = np.max(np.where(red[None], into, 0.0), axis=(1, 2), initial=0.0)
    excess = np.maximum(0.0, metres - cfg.red_light_tolerance_m)
    return np.maximum(cfg.red_light_floor, np.exp(-cfg.red_light_rate_per_m * excess))


def _reachable_objects(ego: collisions.EgoBoxes, agents: types.Trajectory, categories: np.ndarray,
                       horizon_s: float) -> collisions.ObjectBoxes:
    """The objects (as (1, N', T)) that some candidate may touch or reach within the TTC horizon:
    per step, within the candidates' bounding box grown by both reaches."""
    obj = collisions.ObjectBoxes.from_trajectory(agents.map(lambda a: np.asarray(a)[None]),
                                                 np.asarray(categories)[None])
    grow = (ego.radius + horizon_s * np.abs(ego.speed)).max(0)  # (T,)
    lo_x, hi_x = ego.x.min(0) - grow, ego.x.max(0) + grow
    lo_y, hi_y = ego.y.min(0) - grow, ego.y.max(0) + grow
    reach = (obj.max_radius + horizon_s * obj.max_speed)[0][:, None]  # (N, 1)
    x, y = obj.x[0], obj.y[0]
    near = obj.valid[0] & (x >= lo_x - reach) & (x <= hi_x + reach) & (y >= lo_y - reach) & (y <= hi_y + reach)
    keep = np.flatnonzero(near.any(-1))
    return collisions.ObjectBoxes(*(a[:, keep] for a in (obj.x, obj.y, obj.heading, obj.length, obj.width,
                                                         obj.vx, obj.vy, obj.valid, obj.category)))


def rollout_candidates(ego_state: np.ndarray, anchors_map_frame: np.ndarray, anchor_times_s: np.ndarray,
                       num_steps: int, dt: float, controller: str = "lqr") -> CandidateRollout:
    """Run C candidate plans from the current dynamic state for num_steps of dt.

    ego_state (7,) rear-axle state (controller.StateIndex); anchors_map_frame (C, H, 3) planned
    rear-axle poses at anchor_times_s (H,) [s] from now. ``"lqr"``: the devkit's two-stage
    controller tracks each (fixed) plan, B = C, as time advances, refitting the rest of the plan
    at every step; ``"lqr-batch"``: the same law and bicycle with the plan, interpolated at dt
    from the current pose, fitted once (`controller.track_fixed_plans`, tuplan_garage's
    BatchLQRTracker that PDM scores with; ~4x cheaper); ``"none"``: the plan is taken as-is,
    interpolated at dt, 2 dt, ... with speed and acceleration from finite differences.
    """
    anchors = np.asarray(anchors_map_frame, dtype=np.float64)
    times = np.asarray(anchor_times_s, dtype=np.float64)
    num_cand = anchors.shape[0]
    state = np.repeat(np.asarray(ego_state, dtype=np.float64)[None], num_cand, axis=0)
    if controller == "none":
        query = dt * np.arange(num_steps + 1)  # now, then the steps
        poses = _interpolate_plan(state[:, :3], anchors, times, query)
        disp = np.diff(poses[..., :2], axis=1)
        speed = np.sum(disp * np.stack([np.cos(poses[:, :-1, 2]), np.sin(poses[:, :-1, 2])], -1), -1) / dt
        accel = np.diff(np.concatenate([state[:, None, controller_lib.StateIndex.VELOCITY], speed], 1), axis=1) / dt
        return CandidateRollout(poses[:, 1:], speed, accel)
    if controller == "lqr-batch":
        grid = _interpolate_plan(state[:, :3], anchors, times, dt * np.arange(num_steps + 1))  # (C, K + 1, 3)
        out = controller_lib.track_fixed_plans(state, grid, dt)
    elif controller == "lqr":
        out = track_plans(state, anchors, times, num_steps, dt)
    else:
        raise ValueError(f"controller {controller!r}: choose 'lqr', 'lqr-batch' or 'none'")
    si = controller_lib.StateIndex
    return CandidateRollout(out[..., si.X:si.HEADING + 1], out[..., si.VELOCITY], out[..., si.ACCELERATION])


def track_plans(states: np.ndarray, plans: np.ndarray, plan_times_s: np.ndarray, num_steps: int, dt: float
                ) -> np.ndarray:
    """(R, num_steps, 7) states of the devkit's two-stage controller tracking R fixed plans
    (R, H, 3) at plan_times_s (H,) from now, one row each from states (R, 7), refitting the rest
    of each plan at every step. The one loop behind `rollout_candidates` ("lqr") and the
    many-states `model.targets.rollout_many`."""
    out = np.zeros((len(states), num_steps, controller_lib.NUM_STATES))
    state = states
    for k in range(num_steps):
        state = controller_lib.track(state, plans, plan_times_s - k * dt, dt)
        out[:, k] = state
    return out


def _interpolate_plan(now: np.ndarray, anchors: np.ndarray, times: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(C, Q, 3) poses at query times [s], linear, held at the ends; the current pose (C, 3) is
    the plan at t = 0 where the anchors start later. Headings interpolate the short way round."""
    if times[0] > 1e-6:
        times = np.concatenate([[0.0], times])
        anchors = np.concatenate([now[:, None], anchors], 1)
    anchors = anchors.copy()
    anchors[..., 2] = anchors[..., :1, 2] + np.concatenate(
        [np.zeros((len(anchors), 1)), np.cumsum(types.wrap_angle(np.diff(anchors[..., 2], axis=1)), axis=1)], 1)
    q = np.clip(query, times[0], times[-1])
    i = np.clip(np.searchsorted(times, q, side="right") - 1, 0, len(times) - 2)
    w = ((q - times[i]) / np.maximum(times[i + 1] - times[i], 1e-9))[None, :, None]
    out = anchors[:, i] + w * (anchors[:, i + 1] - anchors[:, i])
    out[..., 2] = types.wrap_angle(out[..., 2])
    return out
