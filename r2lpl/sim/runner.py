"""Batched closed-loop simulation (METRICS.md "Simulation protocol").

All scenarios of a batch step in lockstep. Their logs are aligned so that every
scenario's ``current_step`` falls on one common index ``start``; a scenario that ends
earlier is masked (``active``) from its last step on. One simulated step:

1. observe   — planners see the ego's and objects' 2 s history, map, route, lights;
2. plan      — one call for the whole batch returns a trajectory per scenario;
3. track     — the ego controller (`lqr` or `perfect`) moves the ego one dt;
4. agents    — objects replay their log (`log`, NR) or are driven by IDM (`idm`, R).

After the loop every metric is computed over the whole batch at once (`metrics`).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Iterator, Literal, Sequence

import numpy as np

from r2lpl.sim import agents as agents_lib
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import metrics as metrics_lib
from r2lpl.sim import planners as planners_lib
from r2lpl.sim import types

Controller = Literal["lqr", "perfect"]  # the ego tracker: LQR, or the plan executed as planned
AgentMode = Literal["log", "idm"]  # log = non-reactive (NR), idm = reactive (R)
CONTROLLERS = typing.get_args(Controller)
AGENT_MODES = typing.get_args(AgentMode)
HISTORY_STEPS = 20  # 2 s at 0.1 s, plus the current step
PRIVILEGED_FUTURE_STEPS = 81  # 8 s of logged futures for privileged planners (index 0 = now)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """How a batch is simulated."""

    controller: str = "lqr"  # lqr | perfect
    agents: str = "log"  # log (non-reactive, NR) | idm (reactive, R)
    history_steps: int = HISTORY_STEPS
    record_plans: bool = False  # keep every planned trajectory (B, T, H, 3)

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller {self.controller!r}: choose one of {CONTROLLERS}")
        if self.agents not in AGENT_MODES:
            raise ValueError(f"agents {self.agents!r}: choose one of {AGENT_MODES}")


@dataclasses.dataclass(frozen=True)
class SimBatch:
    """Scenarios aligned for lockstep simulation; arrays (B, N, T) with a common ``start``."""

    scenarios: list[types.Scenario]
    log: types.Trajectory  # (B, N, T) logged tracks, ego = object 0, aligned
    categories: np.ndarray  # (B, N) ObjectCategory, padded objects are GENERIC and invalid
    start: int  # common index of every scenario's current_step
    end: np.ndarray  # (B,) one past each scenario's last step (aligned index)
    offset: np.ndarray  # (B,) aligned index = scenario step + offset
    maps: list[maps_lib.RoadMap]  # (B,)
    routes: list[maps_lib.ReferencePath]  # (B,)
    light_lanes: np.ndarray  # (B, K) lane index in that scenario's map, -1 padded
    light_states: np.ndarray  # (B, K, T) TrafficLight codes
    dt: float

    @property
    def size(self) -> int:
        return len(self.scenarios)

    @property
    def num_steps(self) -> int:
        return self.log.shape[-1]

    @property
    def scenario_ids(self) -> list[str]:
        return [s.scenario_id for s in self.scenarios]


def make_batch(scenarios: Sequence[types.Scenario], road_maps: dict[str, maps_lib.RoadMap]
               ) -> SimBatch:
    """Align scenarios on their current step and pad objects and steps (invalid)."""
    if not scenarios:
        raise ValueError("make_batch needs at least one scenario")
    dts = {round(s.dt, 9) for s in scenarios}
    if len(dts) != 1:
        raise ValueError(f"one batch needs one dt, got {sorted(dts)}")
    start = max(s.current_step for s in scenarios)
    offset = np.array([start - s.current_step for s in scenarios], dtype=np.int64)
    end = np.array([s.num_steps for s in scenarios], dtype=np.int64) + offset
    n = max(s.num_objects for s in scenarios)
    t = int(end.max())
    log = types.Trajectory.zeros((len(scenarios), n, t))
    cats = np.full((len(scenarios), n), int(types.ObjectCategory.GENERIC_OBJECT), dtype=np.int8)
    for b, s in enumerate(scenarios):
        o = offset[b]
        for f in dataclasses.fields(types.Trajectory):
            getattr(log, f.name)[b, :s.num_objects, o:o + s.num_steps] = getattr(s.tracks, f.name)
        cats[b, :s.num_objects] = s.categories
    maps = [road_maps[s.map_id] for s in scenarios]
    routes = [route_reference_path(s, m) for s, m in zip(scenarios, maps)]
    k = max([len(s.traffic_lights) for s in scenarios] + [1])
    light_lanes = np.full((len(scenarios), k), -1, dtype=np.int64)
    light_states = np.zeros((len(scenarios), k, t), dtype=np.int8)
    for b, s in enumerate(scenarios):
        o = offset[b]
        for j, (lane_id, states) in enumerate(sorted(s.traffic_lights.items())):
            light_lanes[b, j] = maps[b].lane_index[lane_id]
            light_states[b, j, o:o + s.num_steps] = states
    return SimBatch(list(scenarios), log, cats, start, end, offset, maps, routes,
                    light_lanes, light_states, float(scenarios[0].dt))


def route_reference_path(scenario: types.Scenario, road_map: maps_lib.RoadMap) -> maps_lib.ReferencePath:
    """The route's centreline; a scenario with no route uses the lanes its logged ego drives."""
    lane_ids = list(scenario.route_lane_ids)
    if not lane_ids:
        lane_ids = lanes_driven(scenario, road_map)
    return road_map.reference_path(lane_ids)


def lanes_driven(scenario: types.Scenario, road_map: maps_lib.RoadMap) -> list[str]:
    """Ordered lanes the logged ego drives through (repeats collapsed)."""
    ego = scenario.tracks
    lane, _, _ = road_map.assign_lanes(ego.xy[0], ego.heading[0])
    out: list[str] = []
    for i in lane[lane >= 0]:
        lid = road_map.lane_ids[int(i)]
        if not out or out[-1] != lid:
            out.append(lid)
    if not out:
        raise ValueError(f"scenario {scenario.scenario_id!r}: the ego log touches no lane, "
                         "so no route can be derived; give route_lane_ids")
    return out


def iter_batches(scenarios: Sequence[types.Scenario], batch_size: int) -> Iterator[list[types.Scenario]]:
    for i in range(0, len(scenarios), batch_size):
        yield list(scenarios[i:i + batch_size])


def batches_by_map(scenarios: Sequence[types.Scenario], batch_size: int) -> list[list[types.Scenario]]:
    """Lockstep batches with one map each: maps in sorted order, scenarios in the given order
    (deterministic, whatever the workers that later simulate them)."""
    by_map: dict[str, list[types.Scenario]] = {}
    for s in scenarios:
        by_map.setdefault(s.map_id, []).append(s)
    return [chunk for m in sorted(by_map) for chunk in iter_batches(by_map[m], batch_size)]


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """A simulated batch: ego states, the tracks as simulated, and the metrics."""

    batch: SimBatch
    ego_states: np.ndarray  # (B, T, 7) rear-axle dynamic state (controller.StateIndex)
    ego: types.Trajectory  # (B, 1, T) ego box track: log before start, simulated after
    agents: types.Trajectory  # (B, N, T) objects as simulated (NR: the log)
    simulated: np.ndarray  # (B, T) True on simulated steps (start … end-1)
    metrics: metrics_lib.EpisodeMetrics
    plans: np.ndarray | None  # (B, T, H, 3) planned rear-axle poses, if recorded
    plan_times_s: np.ndarray | None  # (H,)


def ego_box_from_state(state: np.ndarray) -> dict[str, np.ndarray]:
    """Box centre, heading and centre velocity of the ego from rear-axle states (..., 7)."""
    si = controller_lib.StateIndex
    h = state[..., si.HEADING]
    v = state[..., si.VELOCITY]
    c, s = np.cos(h), np.sin(h)
    return {
        "x": state[..., si.X] + types.EGO.rear_axle_to_center_m * c,
        "y": state[..., si.Y] + types.EGO.rear_axle_to_center_m * s,
        "heading": h, "vx": v * c, "vy": v * s,
    }


def _history(tr: types.Trajectory, t: int, h: int) -> types.Trajectory:
    """Steps t-h … t of (B, N, T) tracks (invalid before 0)."""
    lo = t - h
    if lo >= 0:
        return tr.map(lambda a: a[..., lo:t + 1])
    pad = -lo
    return tr.map(lambda a: np.concatenate(
        [np.zeros(a.shape[:-1] + (pad,), a.dtype), a[..., :t + 1]], axis=-1))


def _chord_speed_state(state: np.ndarray, log: types.Trajectory, t: int, dt: float) -> np.ndarray:
    """The perfect controller's speeds are chords between consecutive poses; start from the
    same definition (speed of the last logged step, acceleration from the two before) so the
    handover to simulation adds no artificial jump to the comfort signals."""
    if t < 2:
        return state
    si = controller_lib.StateIndex
    x, y, h = log.x[:, 0, t - 2:t + 1], log.y[:, 0, t - 2:t + 1], log.heading[:, 0, t - 2:t + 1]
    mid = h[:, :-1] + 0.5 * types.wrap_angle(np.diff(h, axis=1))
    chord = (np.cos(mid) * np.diff(x, axis=1) + np.sin(mid) * np.diff(y, axis=1)) / dt  # (B, 2)
    ok = log.valid[:, 0, t - 2:t + 1].all(axis=1)
    out = state.copy()
    out[:, si.VELOCITY] = np.where(ok, chord[:, 1], state[:, si.VELOCITY])
    out[:, si.ACCELERATION] = np.where(ok, (chord[:, 1] - chord[:, 0]) / dt, state[:, si.ACCELERATION])
    return out


def simulate(batch: SimBatch, planner: planners_lib.Planner, cfg: SimConfig = SimConfig()
             ) -> SimulationResult:
    """Closed-loop simulation of one batch; returns tracks, states and every metric."""
    b, n, t_all = batch.log.shape
    dt, start = batch.dt, batch.start
    log = batch.log
    steps = np.arange(t_all)
    simulated = (steps[None, :] >= start) & (steps[None, :] < batch.end[:, None])

    # The ego track: the log up to start, then what the controller makes of the plans.
    ego = log.map(lambda a: a[:, :1].copy())
    ego.valid[:, 0, start + 1:] = False
    ego_states = np.zeros((b, t_all, len(controller_lib.StateIndex)))
    ego_states[:, start] = controller_lib.initial_state_from_track(
        log.map(lambda a: a[:, 0, :start + 1]))
    if cfg.controller == "perfect":
        ego_states[:, start] = _chord_speed_state(ego_states[:, start], log, start, dt)
    # NR objects are the log itself (only validity changes); reactive ones are written per step.
    objects = log.map(lambda a: a.copy()) if cfg.agents == "idm" else dataclasses.replace(
        log, valid=log.valid.copy())
    objects.valid[:, 0] = False  # the ego slot: planners see the ego separately
    if cfg.agents == "idm":
        agent_state = agents_lib.init_idm_agents(log, batch.categories, batch.maps, start)
        objects.valid[:, :, start + 1:] = False  # filled in as the agents move
    planner.reset(batch)

    if planner.privileged:  # the logged objects with the ego slot masked, sliced per step
        logged_objects = objects if cfg.agents == "log" else dataclasses.replace(
            log, valid=log.valid & (np.arange(n) > 0)[None, :, None])

    def objects_future(t: int) -> types.Trajectory:
        return logged_objects.map(lambda a: a[:, :, t:t + PRIVILEGED_FUTURE_STEPS])
    plans = None
    plan_times = None

    for t in range(start, t_all - 1):
        active = t < batch.end - 1  # the planner is called up to the second-last step
        if not active.any():
            break
        obs = planners_lib.Observation(
            step=t, active=active, ego_state=ego_states[:, t],
            ego_history=_history(ego, t, cfg.history_steps),
            agents=_history(objects, t, cfg.history_steps),
            categories=batch.categories, maps=batch.maps, routes=batch.routes,
            route_lane_ids=[s.route_lane_ids for s in batch.scenarios],
            traffic_lights=batch.light_states[:, :, t], light_lanes=batch.light_lanes,
            dt=dt, scenario_ids=batch.scenario_ids,
            expert_future=log.map(lambda a: a[:, :1, t:]) if planner.privileged else None,
            objects_future=objects_future(t) if planner.privileged else None,
        )
        plan = planner.plan(obs)
        if cfg.record_plans:
            if plans is None:
                plans = np.zeros((b, t_all) + plan.poses.shape[1:])
                plan_times = plan.times_s
            plans[:, t] = plan.poses
        track = controller_lib.track if cfg.controller == "lqr" else controller_lib.perfect_track
        nxt = track(ego_states[:, t], plan.poses, plan.times_s, dt)
        ego_states[:, t + 1] = np.where(active[:, None], nxt, ego_states[:, t])
        box = ego_box_from_state(ego_states[:, t + 1])
        for name, value in box.items():
            getattr(ego, name)[:, 0, t + 1] = value
        ego.valid[:, 0, t + 1] = active

        if cfg.agents == "idm":
            ego_box = np.stack([box["x"], box["y"], box["heading"],
                                np.full(b, types.EGO.length_m), np.full(b, types.EGO.width_m)], -1)
            agent_state, moved = agents_lib.step_idm_agents(
                agent_state, ego_box, ego_states[:, t + 1, controller_lib.StateIndex.VELOCITY],
                log, t, batch.light_lanes, batch.light_states, dt)
            for f in dataclasses.fields(types.Trajectory):
                getattr(objects, f.name)[:, :, t + 1] = getattr(moved, f.name)
            objects.valid[:, :, t + 1] &= active[:, None]
            objects.valid[:, 0, t + 1] = False

    ego.valid[:] = ego.valid & (steps[None, None, :] < batch.end[:, None, None])
    sim_ego = dataclasses.replace(ego, valid=simulated[:, None, :].copy())
    si = controller_lib.StateIndex
    result_metrics = metrics_lib.evaluate_episodes(metrics_lib.EpisodeInputs(
        ego=sim_ego, ego_speed=ego_states[..., si.VELOCITY],
        ego_accel=ego_states[..., si.ACCELERATION], agents=objects,
        categories=batch.categories, expert=log.map(lambda a: a[:, :1]),
        maps=batch.maps, routes=batch.routes, dt=dt,
    ))
    return SimulationResult(batch, ego_states, ego, objects, simulated, result_metrics,
                            plans, plan_times)


class _FirstObservation(Exception):
    def __init__(self, obs: planners_lib.Observation):
        super().__init__("first observation")
        self.obs = obs


class _StopAtFirstPlan:
    """A planner that ends the simulation at its first call, carrying the observation out."""

    name, privileged = "first-observation", False

    def reset(self, batch_info=None) -> None:
        pass

    def plan(self, obs: planners_lib.Observation) -> planners_lib.PlannedTrajectory:
        raise _FirstObservation(obs)


def first_observation(batch: SimBatch, cfg: SimConfig = SimConfig(controller="perfect")) -> planners_lib.Observation:
    """The observation a planner receives at the batch's first simulated step, built by
    `simulate` itself (features and planner tests, benches); nothing is simulated past it."""
    try:
        simulate(batch, _StopAtFirstPlan(), cfg)
    except _FirstObservation as stop:
        return stop.obs
    raise ValueError("the batch has no simulated step: no planner was called")
