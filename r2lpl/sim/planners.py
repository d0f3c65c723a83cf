"""The planner interface of the closed-loop runner and the built-in planners.

A planner sees one `Observation` for a batch of B scenarios in lockstep (never the future,
except the logged ego future for privileged planners) and returns a `PlannedTrajectory` of
rear-axle poses. Built-ins:
- ``log-replay`` (privileged): the logged ego pose now and its logged future, box centres moved to
  the rear axle, carried on at the last logged velocity where the log ends (the devkit's
  LogFuturePlanner: the logged current state, then the logged future);
- ``constant-velocity``: the current speed along the current heading;
- ``idm``: the devkit's IDMPlanner — the route centreline from the ego's projected position with
  an IDM speed profile behind the nearest object on the route corridor, stopping for red
  connectors on the route (`paths.corridor_leaders`, the same query as the reactive agents).
`registry.make_planner(name)` builds one by name (these, ``pdm``, and ``prefix:ARG`` names such as
``checkpoint:PATH`` that the program using them registers).

Differences of ``idm`` from the devkit (abstract_idm_planner.py, idm_planner.yaml), on purpose:
- the leader moves at its current speed along the route during the 8 s rollout (the devkit
  re-measures the distance to its current, frozen position at every rollout step);
- objects anywhere on the corridor (up to the IDM lookahead, at least v0 * 8 s) count; the devkit
  only puts objects within 40 m of the ego into its occupancy map;
- the target speed is the speed limit at each rollout point (the devkit: the first route lane's
  limit or the ego's speed), and the plan is sampled every 0.1 s (the devkit: 0.5 s);
- the rollout steps semi-implicitly (s += v' dt: the devkit's Euler moves the first pose by the
  current speed, so an ego placed on its plan, as the perfect controller does, would never
  change speed);
- the plan starts with a pose now on the route (`with_pose_now`, as ``pdm``'s), but not exactly the
  devkit's: the devkit's first pose is the route's pose at the ego's projected progress (so its
  tracker sees the ego's true lateral offset); ours is extrapolated back from the first two
  planned poses (a few centimetres from that pose: a dt^2 along, (v dt)^2 / R across) and then
  moved away from the ego by `lateral_gain_boost` x the offset, so the tracker sees up to 3x the
  offset below 4 m/s and 1x from 7 m/s. Without any pose now (the ego's own pose as the reference now: zero lateral error)
  idm scored 0 on every synth-random junction turn.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np

from r2lpl.sim import idm as idm_lib
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import paths as paths_lib
from r2lpl.sim import types
from r2lpl.sim import controller as controller_lib

PLAN_HORIZON_S = 8.0  # [s]
PLAN_STEP_S = 0.1  # [s]
StateIndex = controller_lib.StateIndex
PROJECTION_STRIDE = 8  # route points per coarse candidate when projecting the ego
HEADING_PENALTY_M2 = 100.0  # [m^2] per unit (1 - cos) heading mismatch in the coarse projection


@dataclasses.dataclass(frozen=True)
class Observation:
    """What a planner sees at one step, for B scenarios in lockstep; never the future."""

    step: int  # common sim index t
    active: np.ndarray  # (B,) scenario still running
    ego_state: np.ndarray  # (B, 7) rear-axle dynamic state, controller.StateIndex
    ego_history: types.Trajectory  # (B, 1, H) ego box-centre history, last index = now
    agents: types.Trajectory  # (B, N, H) other objects' history up to now (object 0 invalid)
    categories: np.ndarray  # (B, N) ObjectCategory
    maps: list[maps_lib.RoadMap]  # (B,)
    routes: list[maps_lib.ReferencePath]  # (B,) route reference path
    route_lane_ids: list[list[str]]
    traffic_lights: np.ndarray  # (B, K) TrafficLight codes now, for light_lanes
    light_lanes: np.ndarray  # (B, K) lane indices, -1 padded
    dt: float  # [s]
    scenario_ids: list[str]
    # Privileged planners only (the expert, log replay): the logs from now (index 0 = now).
    expert_future: types.Trajectory | None = None  # (B, 1, F) the logged ego
    objects_future: types.Trajectory | None = None  # (B, N, F) logged objects, ego slot invalid


@dataclasses.dataclass(frozen=True)
class PlannedTrajectory:
    """poses (B, H, 3): rear-axle x, y [m], heading [rad], map frame; times_s (H,) from now."""

    poses: np.ndarray
    times_s: np.ndarray


class Planner(Protocol):
    name: str
    privileged: bool  # needs Observation.expert_future

    def reset(self, batch_info: Any = None) -> None: ...  # per-batch setup; built-ins need none

    def plan(self, obs: Observation) -> PlannedTrajectory: ...


def plan_times(horizon_s: float = PLAN_HORIZON_S, step_s: float = PLAN_STEP_S) -> np.ndarray:
    """(H,) times [s] step_s, 2 step_s, ..., horizon_s."""
    return np.arange(1, int(round(horizon_s / step_s)) + 1) * step_s


def _center_to_rear(x, y, heading) -> np.ndarray:
    r = types.EGO.rear_axle_to_center_m
    return np.stack([x - r * np.cos(heading), y - r * np.sin(heading), heading], -1)


class LogReplayPlanner:
    """Follows the logged ego (privileged): its logged pose now (t = 0), then its logged future;
    where the log ends it carries on from the last valid pose at that pose's logged velocity
    (holding the pose would make a tracker that looks ahead, as the LQR does at 1 s, brake during
    the log's last second).

    The pose now is the devkit's LogFuturePlanner (the logged current state first): the tracker
    measures the lateral and heading error against the plan's pose at t = 0, so a plan that
    started at +dt would get the simulated ego's own pose there (`controller._reference_from_now`),
    zero error, and nothing would pull a drifting ego back to its log. ``logged_pose_now=False``
    is that older plan, kept for the synthetic generator's check of its expert (so the splits
    stay byte-identical; `synthetic.world.make_scenarios`).
    """

    name = "log-replay"
    privileged = True

    def __init__(self, horizon_s: float = PLAN_HORIZON_S, step_s: float = PLAN_STEP_S,
                 logged_pose_now: bool = True):
        self.logged_pose_now = logged_pose_now
        future_s = plan_times(horizon_s, step_s)
        self.times_s = np.r_[0.0, future_s] if logged_pose_now else future_s  # (H,) [s] from now

    def reset(self, batch_info: Any = None) -> None:
        self._rear = None
        log = getattr(batch_info, "log", None)
        if log is None or not log.valid[:, 0].any():
            return
        # The whole plan source once per batch: the logged ego, carried on past its last valid
        # step at that step's velocity, as rear-axle poses; plan() then only slices it.
        t = log.shape[-1]
        steps = np.arange(t + len(self.times_s))
        valid = np.pad(log.valid[:, 0], ((0, 0), (0, len(self.times_s))))
        last = np.maximum.accumulate(np.where(valid, steps[None], -1), axis=1)
        gi = np.maximum(last, 0)
        rows = np.arange(log.shape[0])[:, None]
        ahead_s = (steps[None] - gi) * float(getattr(batch_info, "dt", PLAN_STEP_S))
        x = log.x[rows, 0, gi] + log.vx[rows, 0, gi] * ahead_s
        y = log.y[rows, 0, gi] + log.vy[rows, 0, gi] * ahead_s
        self._rear = _center_to_rear(x, y, log.heading[rows, 0, gi])  # (B, T + H, 3)

    def plan(self, obs: Observation) -> PlannedTrajectory:
        if getattr(self, "_rear", None) is not None and self._rear.shape[0] == obs.ego_state.shape[0]:
            steps = obs.step + np.rint(self.times_s / obs.dt).astype(np.int64)
            return PlannedTrajectory(self._rear[:, steps], self.times_s.copy())
        fut = obs.expert_future
        if fut is None:
            raise ValueError("log-replay needs Observation.expert_future: run it as a privileged planner")
        h = len(self.times_s)
        steps = np.rint(self.times_s / obs.dt).astype(np.int64)  # future indices (index 0 = now)
        bsz, _, f = fut.shape
        i = np.minimum(steps, f - 1)
        valid = fut.valid[:, 0, i] & (steps < f)[None]  # (B, H)
        if valid.all():  # the log covers the horizon: no extrapolation needed
            take = slice(0, h) if np.array_equal(steps, np.arange(h)) else i
            poses = _center_to_rear(fut.x[:, 0, take], fut.y[:, 0, take], fut.heading[:, 0, take])
            return PlannedTrajectory(poses, self.times_s.copy())
        # each pose takes the last valid index at or before it (-1: none yet), moved on from there
        last = np.maximum.accumulate(np.where(valid, np.arange(h)[None], -1), axis=1)
        gi = i[np.maximum(last, 0)]
        ahead_s = (steps[None, :] - gi) * obs.dt
        rows = np.arange(bsz)[:, None]
        x = fut.x[rows, 0, gi] + fut.vx[rows, 0, gi] * ahead_s
        y = fut.y[rows, 0, gi] + fut.vy[rows, 0, gi] * ahead_s
        poses = _center_to_rear(x, y, fut.heading[rows, 0, gi])
        now = obs.ego_state[:, [StateIndex.X, StateIndex.Y, StateIndex.HEADING]]
        poses = np.where((last < 0)[..., None], now[:, None, :], poses)
        return PlannedTrajectory(poses, self.times_s.copy())


def with_pose_now(plan: PlannedTrajectory, ego_state: np.ndarray) -> PlannedTrajectory:
    """The plan with a pose at t = 0 on its path (extrapolated back from its first two poses),
    moved away from the ego by `lateral_gain_boost` x the ego's offset from it.

    Not the devkit's pose now: its IDM planner and PDM-Closed start their plans at the path's pose
    at the ego's projected progress and show the tracker the ego's true offset; the boost is ours.

    The tracker takes its reference now from a plan's pose at t = 0 and otherwise from the
    ego's own pose, which zeroes the lateral error: a plan that starts beside the ego (as PDM's,
    from the ego's projection on its path) is then never steered back to (on a 20 m bend the ego
    drifts 2.4 m; with this pose, 0.6 m). The devkit's planners include the state now. The
    tracker's lateral weight is light (q 1 against 10 on heading): at turning speeds it cuts a
    junction's right turn by ~1.2-1.5 m; the boost (up to 3x the error below 4 m/s, none from
    7 m/s) halves that without unsettling it at speed.
    """
    times = np.asarray(plan.times_s)
    if times[0] <= 1e-9:
        return plan
    p = plan.poses
    dt0 = times[0] / max(times[1] - times[0], 1e-9)
    now = p[:, 0] - dt0 * (p[:, 1] - p[:, 0])
    now[:, 2] = p[:, 0, 2] - dt0 * types.wrap_angle(p[:, 1, 2] - p[:, 0, 2])
    n = np.stack([-np.sin(now[:, 2]), np.cos(now[:, 2])], -1)
    lateral = np.sum((ego_state[:, :2] - now[:, :2]) * n, -1)
    now[:, :2] -= (lateral_gain_boost(ego_state[:, 3]) * lateral)[:, None] * n
    return PlannedTrajectory(np.concatenate([now[:, None], p], 1), np.r_[0.0, times])


def lateral_gain_boost(speed_mps: np.ndarray) -> np.ndarray:
    """Extra multiple of the lateral error shown to the tracker: 2 up to 4 m/s, 0 from 7 m/s."""
    return np.clip(2.0 * (7.0 - np.asarray(speed_mps)) / 3.0, 0.0, 2.0)


class ConstantVelocityPlanner:
    """The ego's current rear-axle speed along its current heading."""

    name = "constant-velocity"
    privileged = False

    def __init__(self, horizon_s: float = PLAN_HORIZON_S, step_s: float = PLAN_STEP_S):
        self.times_s = plan_times(horizon_s, step_s)

    def reset(self, batch_info: Any = None) -> None:
        pass

    def plan(self, obs: Observation) -> PlannedTrajectory:
        st = obs.ego_state
        h = st[:, StateIndex.HEADING]
        dist = st[:, StateIndex.VELOCITY][:, None] * self.times_s[None]  # (B, H)
        poses = np.stack([st[:, StateIndex.X][:, None] + dist * np.cos(h)[:, None],
                          st[:, StateIndex.Y][:, None] + dist * np.sin(h)[:, None],
                          np.broadcast_to(h[:, None], dist.shape)], -1)
        return PlannedTrajectory(poses, self.times_s.copy())


@dataclasses.dataclass(frozen=True)
class IDMPlannerConfig:
    """IDM planner constants (devkit idm_planner.yaml: the agents' IDM but decel_max 3 m/s^2)."""

    idm: idm_lib.IDMConfig = idm_lib.IDMConfig(decel_max_mps2=3.0)
    horizon_s: float = PLAN_HORIZON_S
    step_s: float = PLAN_STEP_S
    spacing_m: float = paths_lib.PATH_SPACING_M


class IDMPlanner:
    """Route centreline + IDM speed profile behind the route-corridor leader; stops at red lights."""

    name = "idm"
    privileged = False

    def __init__(self, cfg: IDMPlannerConfig = IDMPlannerConfig()):
        self.cfg = cfg
        self.times_s = plan_times(cfg.horizon_s, cfg.step_s)
        self._key: tuple | None = None
        self._paths: paths_lib.BatchedPaths | None = None
        self._v0_table: np.ndarray | None = None  # (B * P,) target speed at every route point

    def reset(self, batch_info: Any = None) -> None:
        self._key = self._paths = self._v0_table = None  # rebuilt from the next observation

    def route_paths(self, obs: Observation) -> paths_lib.BatchedPaths:
        """The batch's routes as BatchedPaths (row b = scenario b), cached per batch."""
        key = (tuple(obs.scenario_ids), tuple(id(r) for r in obs.routes))
        if key != self._key:
            chains = [paths_lib.route_chain(m, r, self.cfg.spacing_m) for m, r in zip(obs.maps, obs.routes)]
            b = len(chains)
            self._paths = paths_lib.paths_on_chains(chains, np.arange(b), np.zeros(b), np.full(b, np.inf),
                                                    self.cfg.spacing_m)
            self._v0_table = idm_lib.target_speed(self._paths.speed_limit_mps, self.cfg.idm).reshape(-1)
            self._key = key
        return self._paths

    @staticmethod
    def project_on_route(path: paths_lib.BatchedPaths, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Arc length (B,) of points (B, 2) on path rows 0..B-1: coarse nearest point, then Newton."""
        coarse = path.frame[:, :, ::PROJECTION_STRIDE]  # (4, B, Pc)
        d2 = (coarse[0] - xy[:, :1]) ** 2 + (coarse[1] - xy[:, 1:]) ** 2
        cos_dh = coarse[2] * np.cos(heading)[:, None] + coarse[3] * np.sin(heading)[:, None]
        d2 = d2 + HEADING_PENALTY_M2 * (1.0 - cos_dh)
        d2 = np.where(np.arange(coarse.shape[2]) * PROJECTION_STRIDE * path.spacing_m
                      <= path.length_m[:, None], d2, np.inf)
        s0 = np.argmin(d2, axis=1) * PROJECTION_STRIDE * path.spacing_m
        s, _, _, _ = path.project(np.arange(len(xy)), xy[:, 0], xy[:, 1], s0)
        return np.clip(s, 0.0, path.length_m)

    def plan(self, obs: Observation) -> PlannedTrajectory:
        cfg = self.cfg
        # 1. observe: the ego's box centre on its route
        path = self.route_paths(obs)
        st = obs.ego_state
        bsz = len(st)
        rows = np.arange(bsz)[:, None]
        heading = st[:, StateIndex.HEADING]
        r = types.EGO.rear_axle_to_center_m
        centre = np.stack([st[:, StateIndex.X] + r * np.cos(heading),
                           st[:, StateIndex.Y] + r * np.sin(heading)], -1)
        s = self.project_on_route(path, centre, heading)
        v = np.maximum(st[:, StateIndex.VELOCITY], 0.0)
        front = np.full(bsz, 0.5 * types.EGO.length_m)

        # 2. leader on the route corridor, red connectors on the route, end of the route
        v0_now = idm_lib.target_speed(path.value_at(path.speed_limit_mps, rows[:, 0], s), cfg.idm)  # (B,)
        lookahead = np.maximum(idm_lib.lookahead_distance(v, cfg.idm), v0_now * cfg.horizon_s)
        objects = obs.agents.map(lambda a: a[:, :, -1])
        lead = paths_lib.corridor_leaders(
            path, rows, s[:, None], np.full((bsz, 1), types.EGO.length_m),
            np.full((bsz, 1), types.EGO.width_m), lookahead[:, None], np.ones((bsz, 1), bool),
            objects, exclude=np.zeros((bsz, 1), np.int64))
        light_index = paths_lib.stop_light_index(path, rows, obs.light_lanes)
        red = paths_lib.red_light_gap(path, rows, s[:, None], front[:, None], light_index,
                                      obs.traffic_lights)[:, 0]
        stop_at = s + front + np.minimum(red, paths_lib.path_end_gap(path, rows[:, 0], s, front))
        lead_at = s + front + lead.gap_m[:, 0]  # its rear bumper, moving on at its speed
        lead_speed = lead.speed_mps[:, 0]

        # 3. IDM rollout along the route (lean array code: 80 steps on (B,) arrays)
        v0_table = self._v0_table
        base, last = np.arange(bsz) * path.num_points, path.num_points - 1
        lead_speed_fwd = np.maximum(lead_speed, 0.0)
        progress = np.zeros((bsz, len(self.times_s)))
        for k, t_s in enumerate(self.times_s):
            moving_lead = lead_at + lead_speed_fwd * (t_s - cfg.step_s)
            by_object = moving_lead < stop_at
            gap = np.where(by_object, moving_lead, stop_at) - (s + front)
            i = np.minimum((s * (1.0 / path.spacing_m) + 0.5).astype(np.int64), last)
            v0 = np.take(v0_table, base + i)
            accel = idm_lib.idm_acceleration(v, gap, np.where(by_object, lead_speed, 0.0), v0, cfg.idm)
            s, v = idm_lib.longitudinal_step(s, v, accel, cfg.step_s, cfg.idm, semi_implicit=True)
            s = np.minimum(s, path.length_m)
            progress[:, k] = s

        # 4. centre poses on the route -> rear axle
        pose = path.pose_at(rows, progress)
        plan = PlannedTrajectory(_center_to_rear(pose[..., 0], pose[..., 1], pose[..., 2]), self.times_s.copy())
        return with_pose_now(plan, st)  # as pdm: a pose now on the route, so the tracker steers back to it
