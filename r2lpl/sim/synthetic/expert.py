"""The synthetic world's expert driver: PDM-Closed on the objects' logged futures, made careful.

``pdm-privileged`` (`pdm.PDMPlanner` with ``privileged``) drives the generator's ego. Around
it, `LoggedFutures` adds what a careful driver with perfect foresight does and what the
tracker needs (each item measured on the generator's scenarios):

- clearance: objects not coming towards it look LENGTH_MARGIN_M longer (PDM alone stops
  ~0.3 m behind a stopped car, and the log replayed by the tracker then touches it);
- its followers are left out of its forecasts (their first-pass futures drive through the
  ego's place; the generator re-simulates them behind the expert's drive);
- proposals along the centreline only (LATERAL_OFFSETS_M: PDM's 1 m side-steps leave the
  lane after tight turns, dodging time-to-collision with queued oncoming cars);
- a pose now (`planners.with_pose_now`, which ``pdm`` itself now adds to every plan; kept here for
  the plans it holds between replans);
- replanning at 5 Hz (REPLAN_EVERY), holding the plan in between (PDM costs ~3 ms a
  scenario-step; with logged futures reacting later costs nothing).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from r2lpl.sim import pdm
from r2lpl.sim import planners as planners_lib
from r2lpl.sim import registry
from r2lpl.sim import types

EXPERT_PLANNER = "pdm-privileged"
LATERAL_OFFSETS_M = (0.0,)  # [m] the expert's proposal paths ...
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)  # ... and speeds (x the limit; PDM's)
REPLAN_EVERY = 2  # [steps] the expert plans at 5 Hz
LENGTH_MARGIN_M = 3.0  # [m] objects look this much longer (half at each end) ...
ONCOMING_RAD = math.radians(120.0)  # ... except those heading towards the ego
FOLLOWER_LATERAL_M = 2.0  # [m] vehicles behind the ego this close to its axis ...
FOLLOWER_HEADING_RAD = math.radians(45.0)  # ... and heading its way are its followers


class _ObservationWithFutures:
    """An Observation plus ``objects_future`` (the objects' logged futures, index 0 = now)."""

    def __init__(self, obs: planners_lib.Observation, future: types.Trajectory):
        self._obs, self.objects_future = obs, future

    def __getattr__(self, name: str) -> Any:
        return getattr(self._obs, name)


class LoggedFutures:
    """A privileged planner fed the objects' logged futures (from the batch where the runner
    passes none), with the expert's adjustments: boxes not coming towards the ego longer by
    ``length_margin_m`` (oncoming ones stay: longer straight boxes bulge into the ego's lane on
    curves), ``drop_followers``, ``pose_now`` (`with_pose_now`) and ``replan_every`` k (plan
    every k-th step, hold the plan in between)."""

    def __init__(self, inner: planners_lib.Planner, length_margin_m: float = 0.0, drop_followers: bool = False,
                 pose_now: bool = False, replan_every: int = 1):
        self.inner, self.name, self.privileged = inner, inner.name, True
        self.pose_now, self.replan_every = pose_now, replan_every
        self.length_margin_m = length_margin_m
        self.drop_followers = drop_followers
        self._log: types.Trajectory | None = None

    def reset(self, batch_info: Any = None) -> None:
        self._log = batch_info.log
        self._last: tuple[int, planners_lib.PlannedTrajectory] | None = None
        self.inner.reset(batch_info)

    def plan(self, obs: planners_lib.Observation) -> planners_lib.PlannedTrajectory:
        if self.replan_every > 1 and self._last is not None and obs.step - self._last[0] < self.replan_every:
            step, last = self._last  # hold the plan between replans, in time from now
            times = last.times_s - (obs.step - step) * obs.dt
            keep = times > 1e-9
            plan = planners_lib.PlannedTrajectory(last.poses[:, keep], times[keep])
            return planners_lib.with_pose_now(plan, obs.ego_state) if self.pose_now else plan
        plan = self._plan(obs)
        self._last = (obs.step, plan)
        return planners_lib.with_pose_now(plan, obs.ego_state) if self.pose_now else plan

    def _plan(self, obs: planners_lib.Observation) -> planners_lib.PlannedTrajectory:
        future = getattr(obs, "objects_future", None)
        if future is None:
            future = self._log.map(lambda a: a[:, :, obs.step:])
        if self.length_margin_m or self.drop_followers:
            rel = _relative_now(obs, future)
            if self.length_margin_m:
                grow = future.valid & (np.abs(rel["dh"]) < ONCOMING_RAD)[..., None]
                future = dataclasses.replace(future, length=np.where(grow, future.length + self.length_margin_m,
                                                                     future.length))
            if self.drop_followers:
                behind = (rel["along"] < 0.0) & (np.abs(rel["lateral"]) < FOLLOWER_LATERAL_M) & (
                    np.abs(rel["dh"]) < FOLLOWER_HEADING_RAD) & future.valid[..., 0]
                future = dataclasses.replace(future, valid=future.valid & ~behind[..., None])
        return self.inner.plan(_ObservationWithFutures(obs, future))


def _relative_now(obs: planners_lib.Observation, future: types.Trajectory) -> dict[str, np.ndarray]:
    """(B, N) objects now in the ego's frame: along, lateral [m] from its centre, heading difference."""
    st = obs.ego_state
    h = st[:, 2:3]
    cx = st[:, 0:1] + types.EGO.rear_axle_to_center_m * np.cos(h)
    cy = st[:, 1:2] + types.EGO.rear_axle_to_center_m * np.sin(h)
    dx, dy = future.x[..., 0] - cx, future.y[..., 0] - cy
    return {"along": dx * np.cos(h) + dy * np.sin(h), "lateral": -dx * np.sin(h) + dy * np.cos(h),
            "dh": types.wrap_angle(future.heading[..., 0] - h)}


def make_planner(name: str) -> planners_lib.Planner:
    """A registered planner; a privileged one gets the objects' logged futures whatever the runner."""
    planner = registry.make_planner(name)
    return LoggedFutures(planner) if planner.privileged and name != "log-replay" else planner


def expert_planner() -> planners_lib.Planner:
    """The generator's expert (see the module docstring)."""
    cfg = dataclasses.replace(pdm.PDMConfig(), lateral_offsets_m=LATERAL_OFFSETS_M, speed_fractions=SPEED_FRACTIONS)
    return LoggedFutures(pdm.PDMPlanner(cfg, privileged=True), LENGTH_MARGIN_M, drop_followers=True,
                         pose_now=True, replan_every=REPLAN_EVERY)
