"""The rule-based trajectory score Q of METRICS.md (last section), for many candidates at once.

Q = (no at-fault collision x drivable area x driving direction)
    x (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16,
the closed-loop metrics evaluated on short candidates (as tuplan_garage's PDM scorer does),
with objects following their logged futures (NR). The candidates are the batch: every
metric is the function of `metrics.py` / `collisions.py`, called with B = C. Only progress
differs: the raw progress along the route is normalised by the best progress among the
candidates that pass the multipliers (1 for all where that best moves < 0.1 m).

Differences from PDM's scorer, each to keep one definition: collisions count as in nuPlan
(one static object 0.5, two 0), TTC is nuPlan's (constant-velocity projections from each
step, not PDM's 0-0.9 s of the candidate), speed limit is included (METRICS.md; PDM drops
it), and no collision history from before "now" exists (PDM excludes objects already hit).

Steps:
1. boxes  — candidate rear-axle poses -> ego boxes; objects pruned to those that any
   candidate can reach within the TTC horizon;
2. map    — lane, off-road distance and speed limit at every candidate step (one query);
   "in multiple lanes" only for the steps a collision or TTC test asks about;
3. metrics — collisions, drivable area, driving direction, TTC, speed limit, comfort;
4. Q      — progress normalisation and the weighted product.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from r2lpl.sim import collisions, maps, metrics, types
from r2lpl.sim import controller as controller_lib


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
    min_best_progress_m: float = 0.1  # [m] below: progress 1 for every feasible candidate (PDM)


@dataclasses.dataclass(frozen=True)
class ScoreResult:
    """Q and its components per candidate, all (C,)."""

    q: np.ndarray
    components: dict[str, np.ndarray]  # no_at_fault_collision, drivable_area, driving_direction,
    #                                    progress, ttc, speed_limit, comfort
    progress_m: np.ndarray  # raw progress along the route [m]


@dataclasses.dataclass(frozen=True)
class CandidateRollout:
    """Candidates as driven: rear-axle poses (C, T, 3), speed (C, T) and acceleration (C, T)."""

    poses: np.ndarray
    speed: np.ndarray
    accel: np.ndarray


def score_candidates(ego_poses: np.ndarray, ego_speed: np.ndarray, agents: types.Trajectory,
                     categories: np.ndarray, road_map: maps.RoadMap, route: maps.ReferencePath,
                     cfg: ScorerConfig = ScorerConfig(), ego_accel: np.ndarray | None = None
                     ) -> ScoreResult:
    """Q of C candidates of one state, in one vectorised call.

    ego_poses (C, T, 3): rear-axle (x, y, heading) at dt, 2 dt, ... from now, map frame;
    ego_speed (C, T) [m/s]; agents (N, T): the other objects at the same times (EGO-category
    rows are ignored); categories (N,); ego_accel (C, T) [m/s^2] or None (derived from speed).
    """
    # 1. boxes
    poses = np.asarray(ego_poses, dtype=np.float64)
    num_cand, num_steps = poses.shape[:2]
    heading = poses[..., 2]
    r = types.EGO.rear_axle_to_center_m
    full = np.ones((num_cand, num_steps))
    ego = collisions.EgoBoxes(poses[..., 0] + r * np.cos(heading), poses[..., 1] + r * np.sin(heading),
                              heading, full * types.EGO.length_m, full * types.EGO.width_m,
                              np.asarray(ego_speed, dtype=np.float64), np.ones((num_cand, num_steps), bool))
    objects = _reachable_objects(ego, agents, categories, cfg.ttc_horizon_s)

    # 2. map signals at every candidate step (the corner lane test only on demand)
    flat = {k: getattr(ego, k).reshape(-1) for k in ("x", "y", "heading", "length", "width")}
    m = metrics.ego_map_signals(road_map, flat["x"], flat["y"], flat["heading"], flat["length"],
                                flat["width"], context=False, exact_off_road=False)
    lane = m["lane"].reshape(num_cand, num_steps)

    def context(b: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k, back = np.unique(b * num_steps + t, return_inverse=True)  # each step once
        off, junction = metrics.lane_context(road_map, *(flat[f][k] for f in ("x", "y", "heading", "length", "width")),
                                             m["centre_lanes"][k], m["lane"][k])
        return off[back], junction[back]

    # 3. the metrics, candidates as the batch
    valid = ego.valid
    pairs = collisions.candidate_pairs(ego, objects, cfg.ttc_horizon_s, swept=True)
    col = collisions.find_collisions(ego, objects, context, pairs)
    ttc = collisions.time_to_collision(ego, objects, col, context, pairs, cfg.ttc_horizon_s)
    step_progress = metrics.lane_progress(lane, m["s"].reshape(num_cand, num_steps), valid)
    direction, _ = metrics.driving_direction_compliance(step_progress, valid, cfg.dt)
    overspeed = np.maximum(0.0, np.nan_to_num(np.abs(ego.speed) - m["speed_limit"].reshape(num_cand, num_steps)))
    comfort = metrics.comfort_signals(heading, ego.speed, ego_accel, valid, cfg.dt)
    comp = {
        "no_at_fault_collision": collisions.at_fault_collision_score(col, num_cand),
        "drivable_area": metrics.drivable_area_compliance(m["off_road_m"].reshape(num_cand, num_steps), valid),
        "driving_direction": direction,
        "ttc": collisions.ttc_within_bound(ttc, valid),
        "speed_limit": metrics.speed_limit_compliance(overspeed, valid, cfg.dt),
        "comfort": metrics.ego_is_comfortable(comfort, valid),
    }

    # 4. progress normalised by the best feasible candidate, then Q
    s, _, _ = route.project(np.stack([ego.x[:, [0, -1]], ego.y[:, [0, -1]]], -1))
    progress_m = s[:, 1] - s[:, 0]
    multiplier = comp["no_at_fault_collision"] * comp["drivable_area"] * comp["driving_direction"]
    comp["progress"] = normalised_progress(progress_m, multiplier, cfg.min_best_progress_m)
    weights = {"progress": cfg.progress_weight, "ttc": cfg.ttc_weight, "speed_limit": cfg.speed_limit_weight,
               "comfort": cfg.comfort_weight}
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
