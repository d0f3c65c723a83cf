"""PDM-Closed as a batched planner: ``pdm`` and ``pdm-privileged`` (the synthetic world's expert).

PDM-Closed (Dauner et al., CoRL 2023; tuplan_garage's ``pdm_planner``) proposes IDM speed
profiles along the route centreline and its lateral offsets, simulates them with the
controller, scores them with the closed-loop metrics and drives the best. Here one `plan`
call serves B scenarios in lockstep, every step array code over the B x P x V proposals:

1. observe  — the route, the objects now and their forecasts at 0.1 s: constant velocity from
   the current state (``pdm``, as PDM-Closed), or the objects' logged futures
   (``pdm-privileged``, ``Observation.objects_future``, index 0 = now);
2. propose  — P paths (the route centreline shifted by `lateral_offsets_m`) x V IDM profiles
   (`speed_fractions` of the speed limit) behind the nearest forecast object on the path's
   corridor (`paths.corridor_leaders`, `idm`), stopping at red route connectors;
3. simulate — each proposal through the LQR tracker and bicycle from the current state;
4. score    — PDM-Closed's own scorer against the forecasts (`score_proposals`: the metric functions
   of `scorer.score_candidates` under `scorer.PDM_CLOSED`, progress normalised by each scenario's best
   proposal, not the method's Q with its expert cap, lane-centre, following and red-light terms);
5. select   — per scenario the best proposal, its IDM rollout extended to the trajectory
   horizon; its un-simulated rear-axle poses are the plan.

Differences from tuplan_garage, each on purpose:
- the box centre moves along the path (as our ``idm`` planner and agents: corridor gaps are
  bumper to bumper); PDM moves the rear axle;
- the IDM target speed is the fraction of the limit at each rollout point (the speed-limit
  metric's limit), PDM's the starting lane's; between leader updates the leader moves on at
  its speed, PDM holds its progress;
- Q is METRICS.md's (our metric functions); ties go to the faster proposal, PDM's argmax to
  the first (the slowest on the centreline);
- where every proposal has Q = 0, see `select_proposals` (PDM instead brakes when the best
  proposal's at-fault collision is <= 2 s away at <= 5 m/s, else drives the argmax);
- the plan starts with a pose now on its path, shifted to correct the ego's lateral error
  (`with_pose_now`): our LQR tracker (the devkit's law) takes its reference now from the plan
  and otherwise from the ego's own pose, so a plan that starts beside the ego is never steered
  back to, and its light lateral weight cuts tight junction turns. Without it ``pdm`` left the
  road in 20 of 20 synth-random right turns (score 0.0); with it, 90.3. PDM's own first pose is
  the path's pose at the ego's projected rear axle (the ego's true lateral offset); ours is
  extrapolated back from the first two poses and boosted (`planners.lateral_gain_boost`: up to
  3x the offset below 4 m/s). Kept: ``pdm`` ranks synth-hard's candidates and the expert drives
  with it, so changing it would change every split;
- the proposals are simulated from a reference that starts at the ego's own pose (zero lateral
  error over the scored 4 s); tuplan_garage's BatchLQRTracker starts them at the projection.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Callable

import numpy as np

from r2lpl.sim import collisions, geometry, idm as idm_lib, maps, metric_maps, metrics, paths as paths_lib
from r2lpl.sim import planners, scorer, types
from r2lpl.sim import controller as controller_lib

S = controller_lib.StateIndex


@dataclasses.dataclass(frozen=True)
class PDMConfig:
    """PDM-Closed constants (tuplan_garage pdm_closed_planner.yaml where it has them)."""

    lateral_offsets_m: tuple[float, ...] = (-1.0, 0.0, 1.0)  # [m] path offsets, left +
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the speed limit
    idm: idm_lib.IDMConfig = idm_lib.IDMConfig()  # default target 10 m/s where the limit is unknown
    proposal_horizon_s: float = 4.0  # [s] proposals simulated and scored
    trajectory_horizon_s: float = 8.0  # [s] the plan handed to the controller
    step_s: float = 0.1  # [s] proposal and forecast step
    leader_update_steps: int = 2  # [steps] PDM's leading_agent_update_rate
    # [steps] the same past the proposal horizon (the chosen proposal's extension only shapes the
    # far plan, which the controller's 1 s reference barely reads; each query costs ~0.3 ms)
    extension_leader_update_steps: int = 10
    path_spacing_m: float = paths_lib.PATH_SPACING_M  # [m]
    emergency_decel_mps2: float = 4.0  # [m/s^2] stop profile, inside the comfort bound 4.05
    refit_each_step: bool = False  # True: controller.track refits the plan at every step
    pose_now: bool = True  # plans start with a pose now on the path (`with_pose_now`)
    scorer: scorer.ScorerConfig = scorer.PDM_CLOSED  # PDM-Closed's own scorer, not the method's Q

    @property
    def num_proposal_steps(self) -> int:
        return int(round(self.proposal_horizon_s / self.step_s))

    @property
    def num_trajectory_steps(self) -> int:
        return int(round(self.trajectory_horizon_s / self.step_s))


# ----------------------------------------------------------------------------- 1. observe


def constant_velocity_forecast(now: types.Trajectory, num_steps: int, dt: float) -> types.Trajectory:
    """(B, N, K) objects at dt, 2 dt, ..., K dt, moving from their state now (B, N) at constant velocity."""
    t = dt * np.arange(1, num_steps + 1)
    out = now.map(lambda a: np.repeat(np.asarray(a)[..., None], num_steps, axis=-1))
    return dataclasses.replace(out, x=now.x[..., None] + now.vx[..., None] * t,
                               y=now.y[..., None] + now.vy[..., None] * t)


def logged_forecast(future: types.Trajectory, num_steps: int, dt: float) -> types.Trajectory:
    """(B, N, K) objects at dt ... K dt from their logged future (B, N, F), index 0 = now;
    past the log's end, constant velocity from its last step."""
    have = min(num_steps, future.shape[-1] - 1)
    out = future.map(lambda a: a[..., 1:1 + have])
    if have < num_steps:
        rest = constant_velocity_forecast(future.map(lambda a: a[..., -1]), num_steps - have, dt)
        out = types.Trajectory(**{f.name: np.concatenate([getattr(out, f.name), getattr(rest, f.name)], -1)
                                  for f in dataclasses.fields(types.Trajectory)})
    return out


# ----------------------------------------------------------------------------- 2. propose


def offset_chain(chain: paths_lib.LaneChain, offset_m: float, spacing_m: float) -> paths_lib.LaneChain:
    """The chain shifted sideways by offset_m (left +), resampled every spacing_m of its own arc."""
    tangent = chain.frame[:, 2:]
    xy = chain.frame[:, :2] + offset_m * np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    arc = np.maximum.accumulate(geometry.arc_length_hypot(xy))
    q = np.arange(max(2, int(np.floor(arc[-1] / spacing_m + 1e-9)) + 1)) * spacing_m
    frame = geometry.interpolate_at_arc_length(q, arc, chain.frame)
    frame[:, 2:] /= np.maximum(np.linalg.norm(frame[:, 2:], axis=1, keepdims=True), 1e-12)
    nearest = np.clip(np.searchsorted(arc, q), 0, len(arc) - 1)
    centre_arc = np.arange(len(arc)) * spacing_m  # chain point k lies at arc k spacing
    return dataclasses.replace(chain, frame=frame, lane=chain.lane[nearest],
                               speed_limit_mps=chain.speed_limit_mps[nearest], length_m=float(q[-1]),
                               stop_s_m=np.interp(chain.stop_s_m, centre_arc, arc))


def proposal_paths(road_maps: list[maps.RoadMap], routes: list[maps.ReferencePath], offsets_m: tuple[float, ...],
                   spacing_m: float) -> tuple[paths_lib.BatchedPaths, paths_lib.BatchedPaths]:
    """(route paths, B rows; proposal paths, row b * P + j = route b shifted by offsets_m[j]).

    The speed limit along a path is the speed-limit metric's (a connector takes its neighbours').
    """
    chains = []
    for road, ref in zip(road_maps, routes):
        chain = paths_lib.route_chain(road, ref, spacing_m)
        chains.append(dataclasses.replace(chain, speed_limit_mps=np.where(
            chain.lane >= 0, metric_maps.metric_speed_limit(road)[np.maximum(chain.lane, 0)], np.nan)))
    shifted = [offset_chain(c, off, spacing_m) for c in chains for off in offsets_m]
    return tuple(paths_lib.paths_on_chains(c, np.arange(len(c)), np.zeros(len(c)), np.full(len(c), np.inf),
                                           spacing_m) for c in (chains, shifted))


@dataclasses.dataclass(frozen=True)
class Rollout:
    """IDM unrolled along path ``rows`` (B, F): centre arc s [m] and speed v [m/s], (B, F, K)."""

    rows: np.ndarray
    s: np.ndarray
    v: np.ndarray


def idm_rollout(path: paths_lib.BatchedPaths, rows: np.ndarray, s: np.ndarray, v: np.ndarray,
                fraction: np.ndarray, forecasts: types.Trajectory, light_index: np.ndarray,
                light_states: np.ndarray, first_step: int, num_steps: int, update_steps: int,
                cfg: PDMConfig) -> Rollout:
    """IDM followers (B, F) from arc s and speed v over forecast steps first_step ... + num_steps.

    Target speed fraction (B, F) x the limit at each point; leader: the nearest forecast object on
    the path corridor (refreshed every update_steps), a red connector ahead or the path's end.
    """
    dt = cfg.step_s
    shape = rows.shape
    front = np.full(shape, 0.5 * types.EGO.length_m)  # [m] centre to front bumper
    size = np.full(shape, types.EGO.length_m), np.full(shape, types.EGO.width_m)
    searched, itself = np.ones(shape, bool), np.zeros(shape, np.int64)  # every follower; the ego's slot
    out_s, out_v = np.empty(shape + (num_steps,)), np.empty(shape + (num_steps,))
    end = path.length_m[rows]
    # fixed over the rollout: the target speed at every path point, the red connector starts
    limit_target = idm_lib.target_speed(path.speed_limit_mps, cfg.idm)  # (A, P) [m/s]
    red_stops = paths_lib.red_stops(path, rows, light_index, light_states)  # (B, F, C) [m]
    for k in range(num_steps):
        step = first_step + k
        s_front = s + front  # [m] arc of the front bumper
        if k % update_steps == 0:
            # leaders at the end of this step, as arcs of their rear [m]; held until the next update
            objects = forecasts.map(lambda a: a[..., step])
            lead = paths_lib.corridor_leaders(path, rows, s, *size, idm_lib.lookahead_distance(v, cfg.idm),
                                              searched, objects, exclude=itself)
            lead_at, lead_speed = s_front + lead.gap_m, lead.speed_mps
            lead_step = np.maximum(lead_speed, 0.0) * dt  # [m] the leader's move per step
            red = paths_lib.gap_to_stops(red_stops, s, front)
            stop_at = s_front + np.minimum(red, paths_lib.path_end_gap(path, rows, s, front))
        else:
            lead_at = lead_at + lead_step
        by_object = lead_at < stop_at
        gap = np.where(by_object, lead_at, stop_at) - s_front
        v0 = fraction * path.value_at(limit_target, rows, s)
        accel = idm_lib.idm_acceleration(v, gap, np.where(by_object, lead_speed, 0.0), v0, cfg.idm)
        s, v = idm_lib.longitudinal_step(s, v, accel, dt, cfg.idm)
        np.minimum(s, end, out=s)
        out_s[..., k], out_v[..., k] = s, v
    return Rollout(rows, out_s, out_v)


def rear_axle_poses(path: paths_lib.BatchedPaths, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., K, 3) rear-axle poses of a box centre at arcs s (..., K) on path rows (...)."""
    centre = path.pose_at(np.broadcast_to(rows[..., None], s.shape), s)
    x, y = controller_lib.center_to_rear_axle(centre[..., 0], centre[..., 1], centre[..., 2])
    return np.stack([x, y, centre[..., 2]], -1)


# ----------------------------------------------------------------------------- 3. simulate


def simulate_proposals(ego_state: np.ndarray, poses: np.ndarray, cfg: PDMConfig,
                       lqr: controller_lib.LQRConfig = controller_lib.LQRConfig()) -> np.ndarray:
    """(C, K, 7) states after each step of dt tracking proposals (C, K, 3) from states (C, 7).

    As tuplan_garage's BatchLQRTracker, the velocity and curvature profiles of each (fixed)
    proposal, the current pose prepended, are fitted once and sliced at every step; with
    ``refit_each_step`` the devkit's tracker (`controller.track`) refits them every step.
    """
    dt, (num, steps) = cfg.step_s, poses.shape[:2]
    state = np.asarray(ego_state, dtype=np.float64)
    out = np.empty((num, steps, controller_lib.NUM_STATES))
    if cfg.refit_each_step:
        times = dt * np.arange(1, steps + 1)
        for k in range(steps):
            out[:, k] = state = controller_lib.track(state, poses, times - k * dt, dt, lqr)
        return out
    ref = np.concatenate([state[:, None, :3], poses], 1)  # (C, K + 1, 3) at 0, dt, ..., K dt
    # the numpy path: the compiled one agrees only to rounding, and the expert of the synthetic
    # sets drives with this planner (their bytes stay those of the array code)
    return controller_lib.track_fixed_plans(state, ref, dt, lqr, compiled=False)


# ----------------------------------------------------------------------------- 4. score


def score_proposals(states: np.ndarray, scene: np.ndarray, forecasts: types.Trajectory, categories: np.ndarray,
                    road_maps: list[maps.RoadMap], route: paths_lib.BatchedPaths, route_s_guess: np.ndarray,
                    cfg: scorer.ScorerConfig = scorer.PDM_CLOSED) -> scorer.ScoreResult:
    """Q of C simulated candidates of B scenarios in one vectorised pass (map queries per map).

    states (C, T, 7) at dt ... T dt (controller.StateIndex); scene (C,) each candidate's scenario,
    sorted; forecasts (B, N, T) the objects at the same times; categories (B, N); route: B rows;
    route_s_guess (C, 2) arcs near the candidate's centre at its first and last step. As
    `scorer.score_candidates`, progress normalised among each scenario's candidates.
    """
    # 1. boxes; objects pruned per scenario to those its candidates can reach, then per candidate
    num, steps = states.shape[:2]
    counts = np.bincount(scene, minlength=len(road_maps))
    assert np.all(np.diff(scene) >= 0) and np.all(counts == counts[0]), "scene: sorted, equally many per scenario"
    heading, speed = states[..., S.HEADING], states[..., S.VELOCITY]
    full = np.ones((num, steps))
    cx, cy = controller_lib.rear_axle_to_center(states[..., S.X], states[..., S.Y], heading)
    ego = collisions.EgoBoxes(cx, cy, heading, full * types.EGO.length_m, full * types.EGO.width_m, speed,
                              np.ones((num, steps), bool))
    objects = _reachable_objects(ego, scene, forecasts, categories, cfg.ttc_horizon_s)

    # 2. map signals at every step, one query per map; corner lanes only on demand (context)
    sig = {"lane": np.full((num, steps), maps.NO_LANE), "s": np.zeros((num, steps)),
           "off_road_m": np.zeros((num, steps)), "speed_limit": np.zeros((num, steps))}
    groups, group_of = [], np.zeros(num, np.int64)
    for g, (road, bs) in enumerate(metrics.group_by_map(road_maps, np.arange(len(road_maps)))):
        rows = np.flatnonzero(np.isin(scene, bs))
        group_of[rows] = g
        flat = [getattr(ego, k)[rows].reshape(-1) for k in ("x", "y", "heading", "length", "width")]
        m = metrics.ego_map_signals(road, *flat, context=False, exact_off_road=False)
        for key in sig:
            sig[key][rows] = m[key].reshape(len(rows), steps)
        where = np.full(num, -1)
        where[rows] = np.arange(len(rows))
        groups.append((road, where, m["centre_lanes"].reshape(len(rows), steps, -1)))

    def context(b: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        off, junction = np.zeros(len(b), bool), np.zeros(len(b), bool)
        for g, (road, where, centre_lanes) in enumerate(groups):
            k = np.flatnonzero(group_of[b] == g)
            if len(k):
                bk, tk = b[k], t[k]
                off[k], junction[k] = metrics.lane_context(
                    road, *(getattr(ego, f)[bk, tk] for f in ("x", "y", "heading", "length", "width")),
                    centre_lanes[where[bk], tk], sig["lane"][bk, tk])
        return off, junction

    # 3. the metrics, candidates as the batch (as scorer.score_candidates)
    valid = ego.valid
    pairs = collisions.candidate_pairs(ego, objects, cfg.ttc_horizon_s, swept=True)
    col = collisions.find_collisions(ego, objects, context, pairs)
    ttc = collisions.time_to_collision(ego, objects, col, context, pairs, cfg.ttc_horizon_s)
    step_progress = metrics.lane_progress(sig["lane"], sig["s"], valid)
    direction, _ = metrics.driving_direction_compliance(step_progress, valid, cfg.dt)
    overspeed = np.maximum(0.0, np.nan_to_num(np.abs(speed) - sig["speed_limit"]))
    comfort = metrics.comfort_signals(heading, speed, states[..., S.ACCELERATION], valid, cfg.dt)
    comp = {
        "no_at_fault_collision": collisions.at_fault_collision_score(col, num),
        "drivable_area": metrics.drivable_area_compliance(sig["off_road_m"], valid),
        "driving_direction": direction,
        "ttc": collisions.ttc_within_bound(ttc, valid),
        "speed_limit": metrics.speed_limit_compliance(overspeed, valid, cfg.dt),
        "comfort": metrics.ego_is_comfortable(comfort, valid),
    }

    # 4. progress along the route normalised per scenario, then Q
    s, _, _, _ = route.project(np.repeat(scene, 2), ego.x[:, [0, -1]].reshape(-1), ego.y[:, [0, -1]].reshape(-1),
                               route_s_guess.reshape(-1))
    progress_m = s[1::2] - s[0::2]
    multiplier = comp["no_at_fault_collision"] * comp["drivable_area"] * comp["driving_direction"]
    comp["progress"] = np.zeros(num)
    bounds = np.searchsorted(scene, np.arange(len(road_maps) + 1))
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        comp["progress"][lo:hi] = scorer.normalised_progress(progress_m[lo:hi], multiplier[lo:hi],
                                                             cfg.min_best_progress_m)
    weights = {"progress": cfg.progress_weight, "ttc": cfg.ttc_weight, "speed_limit": cfg.speed_limit_weight,
               "comfort": cfg.comfort_weight}
    weighted = sum(w * comp[k] for k, w in weights.items()) / sum(weights.values())
    return scorer.ScoreResult(multiplier * weighted, comp, progress_m)


def _reachable_objects(ego: collisions.EgoBoxes, scene: np.ndarray, forecasts: types.Trajectory,
                       categories: np.ndarray, horizon_s: float) -> collisions.ObjectBoxes:
    """(C, N', T) objects of each candidate's scenario that some of its candidates may touch or
    reach within the TTC horizon (per step within their bounding box grown by both reaches)."""
    obj = collisions.ObjectBoxes.from_trajectory(forecasts, categories)
    bsz, steps = obj.x.shape[0], ego.x.shape[1]
    grow = ego.radius + horizon_s * np.abs(ego.speed)  # (C, T)
    per = (bsz, -1, steps)  # candidates grouped by scenario (sorted, equally many)
    lo_x, hi_x = (ego.x - grow).reshape(per).min(1), (ego.x + grow).reshape(per).max(1)  # (B, T)
    lo_y, hi_y = (ego.y - grow).reshape(per).min(1), (ego.y + grow).reshape(per).max(1)
    reach = (obj.max_radius + horizon_s * obj.max_speed)[..., None]  # (B, N, 1)
    near = obj.valid & (obj.x >= lo_x[:, None] - reach) & (obj.x <= hi_x[:, None] + reach)
    near &= (obj.y >= lo_y[:, None] - reach) & (obj.y <= hi_y[:, None] + reach)
    keep = near.any(-1)  # (B, N)
    width = max(1, int(keep.sum(1).max(initial=0)))
    order = np.argsort(~keep, axis=1, kind="stable")[:, :width]  # kept objects first, (B, N')
    rows, cols = scene[:, None], order[scene]  # (C, 1), (C, N')
    fields = [getattr(obj, f)[rows, cols] for f in ("x", "y", "heading", "length", "width", "vx", "vy")]
    valid = obj.valid[rows, cols] & np.take_along_axis(keep, order, 1)[scene][..., None]
    return collisions.ObjectBoxes(*fields, valid, obj.category[rows, cols])


# ----------------------------------------------------------------------------- 5. select


def select_proposals(q: np.ndarray, no_collision: np.ndarray, fraction: np.ndarray, offset_m: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Best proposal per scenario (B,) from (B, F) scores, and (B,) whether to brake to a stop.

    The highest Q; ties: the faster, then the one nearer the centreline. Where every proposal
    has Q = 0: the one with the best collision score, ties the slowest (most braking), and, if
    even that one collides, an emergency stop along its path instead.
    """
    best = np.lexsort((-np.abs(offset_m), fraction, q), axis=-1)[:, -1]
    fallback = np.lexsort((-np.abs(offset_m), -fraction, no_collision), axis=-1)[:, -1]
    dead_end = ~(q > 0).any(-1)
    choice = np.where(dead_end, fallback, best)
    brake = dead_end & (no_collision[np.arange(len(q)), fallback] < 1.0)
    return choice, brake


def stopping_travel(speed_mps: np.ndarray, times_s: np.ndarray, decel_mps2: float) -> np.ndarray:
    """(B, H) distance [m] covered at times_s braking from speed_mps (B,) at decel_mps2 to a stop."""
    v, t = speed_mps[:, None], times_s[None]
    return np.where(t < v / decel_mps2, v * t - 0.5 * decel_mps2 * t * t, 0.5 * v * v / decel_mps2)


class PDMPlanner:
    """PDM-Closed over a batch; ``privileged`` forecasts objects by their logged futures."""

    def __init__(self, cfg: PDMConfig = PDMConfig(), privileged: bool = False):
        self.cfg = cfg
        self.privileged = privileged
        self.name = "pdm-privileged" if privileged else "pdm"
        self.times_s = planners.plan_times(cfg.trajectory_horizon_s, cfg.step_s)
        self._key: tuple | None = None
        self._paths: tuple[paths_lib.BatchedPaths, paths_lib.BatchedPaths] | None = None
        self._warned = False
        self.last_scores: scorer.ScoreResult | None = None  # of the last plan's proposals (B F,)

    def reset(self, batch_info: Any = None) -> None:
        self._key, self._paths = None, None  # paths are rebuilt from the next observation

    def _route_paths(self, obs: planners.Observation) -> tuple[paths_lib.BatchedPaths, paths_lib.BatchedPaths]:
        key = (tuple(obs.scenario_ids), tuple(id(r) for r in obs.routes))
        if key != self._key:
            self._paths = proposal_paths(obs.maps, obs.routes, self.cfg.lateral_offsets_m, self.cfg.path_spacing_m)
            self._key = key
        return self._paths

    def forecast(self, obs: planners.Observation, num_steps: int) -> types.Trajectory:
        """(B, N, K) objects at dt ... K dt: logged futures (privileged) or constant velocity."""
        future = getattr(obs, "objects_future", None) if self.privileged else None
        if self.privileged and future is None and not self._warned:
            warnings.warn("pdm-privileged: Observation.objects_future is missing; forecasting objects at "
                          "constant velocity instead (the runner must pass the objects' logged futures)")
            self._warned = True
        if future is None:
            out = constant_velocity_forecast(obs.agents.map(lambda a: a[..., -1]), num_steps, self.cfg.step_s)
        else:
            out = logged_forecast(future, num_steps, self.cfg.step_s)
        valid = out.valid.copy()
        valid[:, 0] = False  # the ego's slot
        return dataclasses.replace(out, valid=valid)

    def plan(self, obs: planners.Observation) -> planners.PlannedTrajectory:
        cfg = self.cfg
        assert abs(obs.dt - cfg.step_s) < 1e-9, "PDM proposals and forecasts use the simulation step"
        num_paths, num_speeds = len(cfg.lateral_offsets_m), len(cfg.speed_fractions)
        per_scene = num_paths * num_speeds
        k_prop, k_traj = cfg.num_proposal_steps, cfg.num_trajectory_steps

        # 1. observe: routes as paths, the ego's box centre on each, forecasts, lights
        route, path = self._route_paths(obs)
        st = obs.ego_state
        bsz = len(st)
        centre = np.stack(controller_lib.rear_axle_to_center(st[:, S.X], st[:, S.Y], st[:, S.HEADING]), -1)
        s0 = planners.IDMPlanner.project_on_route(path, np.repeat(centre, num_paths, 0),
                                                  np.repeat(st[:, S.HEADING], num_paths))  # (B P,)
        forecasts = self.forecast(obs, k_traj)  # (B, N, K_traj)

        # 2. propose: proposal p = j * V + i follows path j at speed fraction i (B, F)
        j, i = np.divmod(np.arange(per_scene), num_speeds)
        rows = np.arange(bsz)[:, None] * num_paths + j[None]
        fraction = np.broadcast_to(np.asarray(cfg.speed_fractions)[i], rows.shape)
        v0 = np.broadcast_to(np.maximum(st[:, S.VELOCITY], 0.0)[:, None], rows.shape)
        lights = (paths_lib.stop_light_index(path, rows, obs.light_lanes), obs.traffic_lights)
        prop = idm_rollout(path, rows, s0[rows], v0, fraction, forecasts, *lights, 0, k_prop,
                           cfg.leader_update_steps, cfg)
        poses = rear_axle_poses(path, rows, prop.s)  # (B, F, K, 3)

        # 3. simulate: B F rows through tracker + bicycle
        states = simulate_proposals(np.repeat(st, per_scene, 0), poses.reshape(-1, k_prop, 3), cfg)

        # 4. score: Q against the forecasts
        scene = np.repeat(np.arange(bsz), per_scene)
        guess = prop.s.reshape(-1, k_prop)[:, [0, -1]]  # arcs on the proposals' own paths
        result = score_proposals(states, scene, forecasts.map(lambda a: a[..., :k_prop]), obs.categories,
                                 obs.maps, route, guess, cfg.scorer)

        # 5. select, extend the chosen rollout to the trajectory horizon (or brake), output poses
        offsets = np.asarray(cfg.lateral_offsets_m)[j]
        choice, brake = select_proposals(result.q.reshape(bsz, per_scene),
                                         result.components["no_at_fault_collision"].reshape(bsz, per_scene),
                                         fraction, np.broadcast_to(offsets, rows.shape))
        b = np.arange(bsz)
        best_rows = rows[b, choice][:, None]
        ext = idm_rollout(path, best_rows, prop.s[b, choice, -1:], prop.v[b, choice, -1:],
                          fraction[b, choice][:, None], forecasts, lights[0][b, choice][:, None],
                          obs.traffic_lights, k_prop, k_traj - k_prop, cfg.extension_leader_update_steps, cfg)
        s = np.concatenate([prop.s[b, choice], ext.s[:, 0]], -1)  # (B, K_traj)
        stop = s0[best_rows] + stopping_travel(v0[:, 0], self.times_s, cfg.emergency_decel_mps2)
        s = np.where(brake[:, None], stop, s)
        self.last_scores = result
        plan = planners.PlannedTrajectory(rear_axle_poses(path, best_rows[:, 0], s), self.times_s.copy())
        return planners.with_pose_now(plan, st) if cfg.pose_now else plan


def register(planners_registry: dict[str, Callable[[], Any]]) -> None:
    """Add ``pdm`` and ``pdm-privileged`` to a planner registry (registry.PLANNERS)."""
    planners_registry["pdm"] = lambda: PDMPlanner(PDMConfig(), privileged=False)
    planners_registry["pdm-privileged"] = lambda: PDMPlanner(PDMConfig(), privileged=True)
