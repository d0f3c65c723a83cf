"""Built-in planners: log replay, constant velocity, IDM; the registry."""

from __future__ import annotations

import dataclasses
import types as pytypes

import numpy as np
import pytest

from r2lpl.sim import controller, maps, planners, types
from r2lpl.sim import registry

from test_agents import junction_road

H = 21  # history steps
ROUTE = ["a", "straight", "b"]
REAR = types.EGO.rear_axle_to_center_m
FRONT_FROM_REAR = types.EGO.front_from_rear_axle_m


@pytest.fixture(scope="module")
def road() -> maps.RoadMap:
    return junction_road()


def observation(road, state: np.ndarray, objects: types.Trajectory | None = None, light=None,
                expert: types.Trajectory | None = None) -> planners.Observation:
    """One step of B scenarios on the junction map, route a -> straight -> b, light on 'straight'."""
    b = len(state)
    if objects is None:
        objects = types.Trajectory.zeros((b, 2, H))
    light = types.TrafficLight.GREEN if light is None else light
    return planners.Observation(
        step=20, active=np.ones(b, bool), ego_state=state, ego_history=types.Trajectory.zeros((b, 1, H)),
        agents=objects, categories=np.ones(objects.shape[:2], np.int8), maps=[road] * b,
        routes=[road.reference_path(ROUTE)] * b, route_lane_ids=[ROUTE] * b,
        traffic_lights=np.full((b, 1), light, np.int8),
        light_lanes=np.full((b, 1), road.lane_index["straight"]), dt=0.1,
        scenario_ids=[f"s{i}" for i in range(b)], expert_future=expert)


def ego_state(x: float, v: float, y: float = 0.0, heading: float = 0.0) -> np.ndarray:
    return np.array([[x, y, heading, v, 0.0, 0.0, 0.0]])


def stopped_car(b: int, x: float, y: float = 0.0) -> types.Trajectory:
    objects = types.Trajectory.zeros((b, 2, H))
    objects.x[:, 1], objects.y[:, 1] = x, y
    objects.length[:, 1], objects.width[:, 1], objects.valid[:, 1] = 4.5, 2.0, True
    return objects


def closed_loop(road, planner, state, steps: int, objects=None, light_at=lambda k: None):
    """Perfect tracking of the planner's plans; returns the (steps + 1, 7) states."""
    out = [state]
    for k in range(steps):
        plan = planner.plan(observation(road, state, objects, light_at(k)))
        state = controller.perfect_track(state, plan.poses, plan.times_s, 0.1)
        out.append(state)
    return np.concatenate(out)


def test_constant_velocity_extrapolates_speed_along_heading_exactly(road) -> None:
    rng = np.random.default_rng(0)
    state = np.zeros((5, 7))
    state[:, :4] = rng.uniform([-50, -50, -np.pi, 0], [50, 50, np.pi, 20], (5, 4))
    plan = registry.make_planner("constant-velocity").plan(observation(road, state))
    t = np.arange(1, 81) * 0.1
    np.testing.assert_allclose(plan.times_s, t)
    expect_x = state[:, :1] + state[:, 3:4] * t * np.cos(state[:, 2:3])
    expect_y = state[:, 1:2] + state[:, 3:4] * t * np.sin(state[:, 2:3])
    np.testing.assert_allclose(plan.poses[..., 0], expect_x)
    np.testing.assert_allclose(plan.poses[..., 1], expect_y)
    np.testing.assert_allclose(plan.poses[..., 2], np.broadcast_to(state[:, 2:3], (5, 80)))


def test_log_replay_starts_at_the_logged_pose_now_and_carries_on_where_the_log_ends(road) -> None:
    f = 51  # now + 5 s: shorter than the 8 s plan
    fut = types.Trajectory.zeros((2, 1, f))
    t = np.arange(f) * 0.1
    fut.x[:, 0] = 10.0 + 8.0 * t
    fut.y[:, 0] = np.array([[0.0], [3.0]]) + 0.5 * t
    fut.vx[:, 0], fut.vy[:, 0] = 8.0, 0.5
    fut.heading[:, 0] = 0.1 * t
    fut.valid[:] = True
    fut.valid[1, 0, 30:] = False  # the second log ends after 2.9 s
    planner = registry.make_planner("log-replay")
    assert planner.privileged
    plan = planner.plan(observation(road, np.zeros((2, 7)), expert=fut))  # the ego far from its log
    np.testing.assert_allclose(plan.times_s, np.arange(81) * 0.1)  # now, then 8 s at 0.1 s
    rear_x = fut.x[:, 0] - REAR * np.cos(fut.heading[:, 0])
    rear_y = fut.y[:, 0] - REAR * np.sin(fut.heading[:, 0])
    # t = 0 is the logged pose now (the devkit's LogFuturePlanner), not the simulated ego's
    np.testing.assert_allclose(plan.poses[:, 0], np.stack([rear_x[:, 0], rear_y[:, 0], fut.heading[:, 0, 0]], -1))
    np.testing.assert_allclose(plan.poses[0, :51, 0], rear_x[0])
    np.testing.assert_allclose(plan.poses[0, :51, 1], rear_y[0])
    np.testing.assert_allclose(plan.poses[1, :30, 0], rear_x[1, :30])
    # past the end: the last valid pose moved on at its velocity, heading held
    later = np.arange(1, 31) * 0.1
    np.testing.assert_allclose(plan.poses[0, 51:, 0], rear_x[0, 50] + 8.0 * later)
    np.testing.assert_allclose(plan.poses[0, 51:, 2], fut.heading[0, 0, 50])
    np.testing.assert_allclose(plan.poses[1, 30:, 1], rear_y[1, 29] + 0.5 * np.arange(1, 52) * 0.1)
    with pytest.raises(ValueError, match="expert_future"):
        planner.plan(observation(road, np.zeros((2, 7))))


def test_log_replay_without_the_pose_now_is_the_generators_older_plan(road) -> None:
    fut = types.Trajectory.zeros((1, 1, 81))
    fut.x[:, 0] = 10.0 + 8.0 * np.arange(81) * 0.1
    fut.vx[:] = 8.0
    fut.valid[:] = True
    plan = planners.LogReplayPlanner(logged_pose_now=False).plan(observation(road, np.zeros((1, 7)), expert=fut))
    np.testing.assert_allclose(plan.times_s, np.arange(1, 81) * 0.1)
    np.testing.assert_allclose(plan.poses[0, :, 0], fut.x[0, 0, 1:] - REAR)


def _displaced_replay(road, planner, lateral_m: float, steps: int) -> np.ndarray:
    """(steps + 1,) lateral offsets [m] of an LQR-tracked ego that starts lateral_m beside a
    straight 10 m/s log, replaying it through the runner's path (reset with the batch's log)."""
    log = types.Trajectory.zeros((1, 1, 151))
    log.x[:] = 10.0 * np.arange(151) * 0.1
    log.vx[:], log.valid[:] = 10.0, True
    planner.reset(pytypes.SimpleNamespace(log=log, dt=0.1))
    state = np.array([[log.x[0, 0, 0] - REAR, lateral_m, 0.0, 10.0, 0.0, 0.0, 0.0]])
    offsets = [lateral_m]
    for k in range(steps):
        obs = dataclasses.replace(observation(road, state, expert=log.map(lambda a: a[:, :, k:])), step=k)
        plan = planner.plan(obs)
        state = controller.track(state, plan.poses, plan.times_s, 0.1)
        offsets.append(state[0, 1])
    return np.array(offsets)


def test_log_replay_pulls_an_ego_displaced_sideways_back_to_its_log(road) -> None:
    offsets = _displaced_replay(road, registry.make_planner("log-replay"), 1.0, 60)
    assert np.abs(offsets[-10:]).max() < 0.2  # within 0.2 m after 5 s
    # the plan that started at +0.1 s showed the tracker its own pose now: zero error, no pull
    older = _displaced_replay(road, planners.LogReplayPlanner(logged_pose_now=False), 1.0, 60)
    assert np.abs(older[-10:]).min() > 0.8


def test_idm_planner_follows_the_route_centreline_towards_the_speed_limit(road) -> None:
    planner = registry.make_planner("idm")
    plan = planner.plan(observation(road, ego_state(20.0, 5.0, y=0.6)))
    assert plan.times_s[0] == 0.0 and len(plan.times_s) == 81  # a pose now, then 8 s at 0.1 s
    np.testing.assert_allclose(plan.poses[0, 1:, 1], 0.0, atol=1e-9)  # snapped to the centreline
    # the pose now lies on the path's line, beyond it from the ego (with_pose_now's boost at 5 m/s),
    # so the tracker sees the 0.6 m offset and steers back
    assert plan.poses[0, 0, 1] == pytest.approx(-planners.lateral_gain_boost(5.0) * 0.6)
    step = np.diff(plan.poses[0, 1:, 0]) / 0.1
    assert (np.diff(step) > 0).all() and 10.0 < step[-1] < 15.0  # IDM towards the 15 m/s limit


def test_idm_planner_stops_behind_a_stopped_lead_in_closed_loop(road) -> None:
    planner = registry.make_planner("idm")
    states = closed_loop(road, planner, ego_state(20.0, 10.0), 200, stopped_car(1, 80.0))
    front = states[:, 0] + FRONT_FROM_REAR
    rear_of_lead = 80.0 - 2.25
    assert front.max() <= rear_of_lead - 1.0 + 0.05  # IDM's minimum gap
    assert states[-1, 3] < 0.05


def test_idm_planner_waits_at_a_red_route_connector_and_goes_on_green(road) -> None:
    planner = registry.make_planner("idm")
    red_until = 120
    light = lambda k: types.TrafficLight.RED if k < red_until else types.TrafficLight.GREEN
    states = closed_loop(road, planner, ego_state(20.0, 10.0), 160, light_at=light)
    centre_front = states[:, 0] + REAR + 0.5 * types.EGO.length_m  # the box front
    assert centre_front[:red_until + 1].max() <= 100.0 - 1.0 + 0.05  # connector starts at x = 100
    assert centre_front[-1] > 101.0


def test_idm_planner_batched_equals_one_scenario_at_a_time(road) -> None:
    rng = np.random.default_rng(2)
    b = 5
    state = np.zeros((b, 7))
    state[:, 0] = rng.uniform(0, 60, b)
    state[:, 1] = rng.uniform(-0.5, 0.5, b)
    state[:, 3] = rng.uniform(0, 14, b)
    objects = types.Trajectory.zeros((b, 6, H))
    for name, lo, hi in (("x", 0, 200), ("y", -4, 4), ("heading", -0.3, 0.3), ("vx", 0, 12)):
        getattr(objects, name)[:, 1:] = rng.uniform(lo, hi, (b, 5, 1))
    objects.length[:, 1:], objects.width[:, 1:] = 4.5, 2.0
    objects.valid[:, 1:] = rng.random((b, 5, 1)) < 0.8
    lights = rng.choice([types.TrafficLight.RED, types.TrafficLight.GREEN], b)
    obs = observation(road, state, objects)
    obs = planners.Observation(**{**obs.__dict__, "traffic_lights": lights[:, None].astype(np.int8)})
    batched = registry.make_planner("idm").plan(obs).poses
    for i in range(b):
        one = observation(road, state[i:i + 1], objects.map(lambda a: a[i:i + 1]), lights[i])
        np.testing.assert_allclose(batched[i:i + 1], registry.make_planner("idm").plan(one).poses,
                                   atol=1e-9)


def test_make_planner_knows_the_builtins_and_prefixes() -> None:
    assert set(registry.PLANNERS) >= {"log-replay", "constant-velocity", "idm"}
    assert registry.make_planner("idm").name == "idm"
    made = []
    registry.PLANNER_PREFIXES["fake"] = lambda arg: made.append(arg) or planners.ConstantVelocityPlanner()
    try:
        assert registry.make_planner("fake:some/path.pt").name == "constant-velocity"
        assert made == ["some/path.pt"]
    finally:
        del registry.PLANNER_PREFIXES["fake"]
    with pytest.raises(ValueError, match="unknown planner 'nope'"):
        registry.make_planner("nope")
