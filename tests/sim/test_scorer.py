"""The trajectory score Q (METRICS.md, last section) on hand-built candidates."""

from __future__ import annotations

import numpy as np
import pytest

from r2lpl.sim import controller, maps, metrics, scorer, types

from test_metrics import DT, EGO_HALF_LENGTH, LANE_W, straight_road

V = types.ObjectCategory
R = types.EGO.rear_axle_to_center_m  # rear axle -> box centre [m]
STEPS = 40


@pytest.fixture(scope="module")
def road() -> maps.RoadMap:
    return straight_road(lanes=3, map_id="scorer-road")


@pytest.fixture(scope="module")
def route(road) -> maps.ReferencePath:
    return road.reference_path(["l0"])


def straight_candidates(speeds_mps: np.ndarray, y: float = 0.0, x0: float = 0.0, decel: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Rear-axle candidates along +x at dt .. 40 dt: constant speed, or braking at ``decel`` to a stop."""
    speeds_mps = np.asarray(speeds_mps, dtype=np.float64)
    t = DT * np.arange(1, STEPS + 1)
    decel = np.zeros_like(speeds_mps) if decel is None else np.asarray(decel, dtype=np.float64)
    speed = np.maximum(speeds_mps[:, None] - decel[:, None] * t, 0.0)
    x = x0 + np.cumsum(speed * DT, axis=1)
    poses = np.stack([x, np.full_like(x, y), np.zeros_like(x)], -1)
    return poses, speed


def stopped_car(x: float, y: float = 0.0) -> tuple[types.Trajectory, np.ndarray]:
    tr = types.Trajectory.zeros((1, STEPS))
    tr.x[:], tr.y[:], tr.length[:], tr.width[:], tr.valid[:] = x, y, 4.5, 2.0, True
    return tr, np.array([V.VEHICLE], dtype=np.int8)


def test_ramming_a_stopped_car_scores_zero_and_stopping_short_scores_above_zero(road, route) -> None:
    # car rear at x = 37.75. Candidate 0 keeps 10 m/s (front reaches 37.75 within 4 s); candidate 1
    # brakes at 3 m/s2 and stops after 16.7 m, its front at 1.46 + 16.7 + 2.59 = 20.7 m
    poses, speed = straight_candidates(np.array([10.0, 10.0]), decel=np.array([0.0, 3.0]))
    agents, cats = stopped_car(40.0)
    res = scorer.score_candidates(poses, speed, agents, cats, road, route)
    assert res.components["no_at_fault_collision"].tolist() == [0.0, 1.0]
    assert res.q[0] == 0.0
    assert res.q[1] > 0.0
    front_at_stop = poses[1, -1, 0] + R + EGO_HALF_LENGTH
    assert front_at_stop < 37.75


def test_the_best_progress_candidate_gets_full_progress_and_the_others_their_share(road, route) -> None:
    poses, speed = straight_candidates(np.array([2.0, 5.0, 10.0]))
    agents = types.Trajectory.zeros((0, STEPS))
    res = scorer.score_candidates(poses, speed, agents, np.zeros(0, np.int8), road, route)
    # progress from the first to the last pose: 39 steps of v * dt
    np.testing.assert_allclose(res.progress_m, 39 * DT * np.array([2.0, 5.0, 10.0]), atol=1e-6)
    np.testing.assert_allclose(res.components["progress"], [0.2, 0.5, 1.0], atol=1e-9)
    assert np.argmax(res.q) == 2


def test_progress_normalises_by_the_best_feasible_candidate_only(road, route) -> None:
    # the fastest candidate rams the car; the best feasible one (5 m/s) defines full progress
    poses, speed = straight_candidates(np.array([2.0, 5.0, 14.0]))
    agents, cats = stopped_car(60.0)
    res = scorer.score_candidates(poses, speed, agents, cats, road, route)
    assert res.components["no_at_fault_collision"][2] == 0.0
    np.testing.assert_allclose(res.components["progress"][:2], [0.4, 1.0], atol=1e-9)
    assert res.q[2] == 0.0


def test_when_no_feasible_candidate_moves_every_feasible_one_gets_full_progress() -> None:
    p = scorer.normalised_progress(np.array([0.05, 0.0, 3.0]), np.array([1.0, 1.0, 0.0]), 0.1)
    np.testing.assert_allclose(p, [1.0, 1.0, 0.0])


def test_q_is_the_multipliers_times_the_weighted_components(road, route) -> None:
    poses, speed = straight_candidates(np.linspace(0.0, 20.0, 9))  # 20 m/s exceeds the 15 m/s limit
    res = scorer.score_candidates(poses, speed, types.Trajectory.zeros((0, STEPS)), np.zeros(0, np.int8), road, route)
    c = res.components
    # METRICS.md's Q since issue 19: two more multipliers and lane centre (weight 1) in the mean
    expected = (c["no_at_fault_collision"] * c["drivable_area"] * c["driving_direction"] * c["following"]
                * c["red_light"]
                * (5 * c["progress"] + 5 * c["ttc"] + 4 * c["speed_limit"] + 2 * c["comfort"] + c["lane_centre"]) / 17)
    np.testing.assert_allclose(res.q, expected)
    assert c["speed_limit"][-1] < 1.0 and c["speed_limit"][0] == 1.0
    assert ((res.q >= 0) & (res.q <= 1)).all()


def test_leaving_the_road_zeroes_q(road, route) -> None:
    poses, speed = straight_candidates(np.array([8.0, 8.0]))
    poses[1, :, 1] = np.linspace(0.0, -4.0, STEPS)  # drifts off the right edge (y = -1.75)
    poses[1, :, 2] = np.arctan2(-4.0 / (STEPS * DT), 8.0)
    res = scorer.score_candidates(poses, speed, types.Trajectory.zeros((0, STEPS)), np.zeros(0, np.int8), road, route)
    assert res.components["drivable_area"].tolist() == [1.0, 0.0]
    assert res.q[1] == 0.0


def _now(x: float = 0.0, y: float = 0.0, speed: float = 0.0, expert_progress_m: float | None = None,
         **lights) -> scorer.ScoreContext:
    """The state the candidates start from: rear axle at (x, y) heading +x."""
    return scorer.ScoreContext(np.array([x, y, 0.0]), speed, expert_progress_m, **lights)


def _free(poses, speed, road, route, context=None, cfg=scorer.ScorerConfig()) -> scorer.ScoreResult:
    return scorer.score_candidates(poses, speed, types.Trajectory.zeros((0, STEPS)), np.zeros(0, np.int8),
                                   road, route, cfg, context=context)


def test_going_faster_than_1_2x_the_expert_earns_no_more_progress_than_1_2x(road, route) -> None:
    # from x = 0 over 4 s: 8, 12 (= 1.2 x the expert's 10 m) and 15 m of progress
    poses, speed = straight_candidates(np.array([2.0, 3.0, 3.75]))
    res = _free(poses, speed, road, route, _now(expert_progress_m=10.0))
    np.testing.assert_allclose(res.progress_m, [8.0, 12.0, 15.0], atol=1e-9)
    np.testing.assert_allclose(res.components["progress"], [8.0 / 12.0, 1.0, 1.0], atol=1e-9)
    assert res.q[2] <= res.q[1]
    pdm = _free(poses, speed, road, route, _now(expert_progress_m=10.0), scorer.PDM_CLOSED)
    np.testing.assert_allclose(pdm.components["progress"], [8.0 / 15.0, 12.0 / 15.0, 1.0], atol=1e-9)


def test_without_an_expert_future_progress_is_capped_by_the_kinematic_bound(road, route) -> None:
    # v0 = 1 m/s over T = 4 s: v0 T + 1.5 T^2 / 2 = 16 m < the best candidate's 20 m
    poses, speed = straight_candidates(np.array([2.0, 5.0]))
    res = _free(poses, speed, road, route, _now(speed=1.0))
    np.testing.assert_allclose(res.components["progress"], [0.5, 1.0], atol=1e-9)
    # a route (lane a, ending at x = 50) with 8 m left ahead of the centre: the normaliser is what is left
    light_road, _ = _light_road()
    short = light_road.reference_path(["a"])
    x0 = 50.0 - 8.0 - R
    poses, speed = straight_candidates(np.array([1.0, 2.5]), x0=x0)
    res = _free(poses, speed, light_road, short, _now(x=x0, speed=1.0))
    np.testing.assert_allclose(res.progress_m, [4.0, 10.0], atol=1e-6)
    np.testing.assert_allclose(res.components["progress"], [0.5, 1.0], atol=1e-6)


def test_an_expert_standing_still_gives_every_feasible_candidate_full_progress(road, route) -> None:
    poses, speed = straight_candidates(np.array([0.0, 1.0, 4.0]))
    res = _free(poses, speed, road, route, _now(expert_progress_m=0.5))
    np.testing.assert_allclose(res.components["progress"], 1.0)


def test_a_candidate_off_the_lane_centre_scores_lower_on_alignment(road, route) -> None:
    # lane 0's centreline is y = 0: 0.1 m off (full), 0.85 m off (half way from 0.2 to 1.5 m), 1.6 m off
    poses, speed = straight_candidates(np.array([5.0, 5.0, 5.0]))
    poses[:, :, 1] = np.array([0.1, 0.85, 1.6])[:, None]
    res = _free(poses, speed, road, route, _now())
    np.testing.assert_allclose(res.components["lane_centre"], [1.0, 0.5, 0.0], atol=1e-6)
    assert res.q[0] > res.q[1] > res.q[2]


def test_closing_on_a_slower_lead_within_3m_plus_1s_headway_is_penalised_never_below_0_2(road, route) -> None:
    # lead at 5 m/s; the 5.5 m/s candidate starts 9.52 m behind it (bumper to bumper), closes 0.5 m/s and
    # is inside 3 m + 1 s x 5.5 m/s = 8.5 m from t = 2.04 s: 20 steps x 0.05 m = 1 m of unsafe progress
    t = DT * np.arange(1, STEPS + 1)
    poses, speed = straight_candidates(np.array([5.5, 7.0, 5.0]))
    half_lengths = EGO_HALF_LENGTH + 2.25
    lead = types.Trajectory.zeros((1, STEPS))
    lead.x[:] = R + 9.52 + half_lengths + 5.0 * t
    lead.vx[:], lead.length[:], lead.width[:], lead.valid[:] = 5.0, 4.5, 2.0, True
    cats = np.array([V.VEHICLE], np.int8)
    res = scorer.score_candidates(poses, speed, lead, cats, road, route, context=_now(speed=5.5))
    f = res.components["following"]
    assert f[0] == pytest.approx(np.exp(-1.2 * (1.0 - 0.1)), abs=1e-9)
    # 7 m/s closes 8 m, all of it inside 3 m + 7 m: exp(-1.2 x 7.9) is floored
    assert res.components["no_at_fault_collision"][1] == 1.0 and f[1] == 0.2
    assert f[2] == 1.0  # as fast as the lead: never closes
    # a faster lead is no lead
    lead.x[:] = R + 5.0 + half_lengths + 12.0 * t
    lead.vx[:] = 12.0
    fast = scorer.score_candidates(poses, speed, lead, cats, road, route, context=_now(speed=5.5))
    np.testing.assert_array_equal(fast.components["following"], 1.0)


def _light_road() -> tuple[maps.RoadMap, maps.ReferencePath]:
    """Lane a (x -50..50), connector c (50..70) with a light, lane b (70..300), all at y = 0."""
    half = np.array([0.0, LANE_W / 2])
    out = []
    for lane_id, kind, lo, hi, pred, succ in (("a", "lane", -50.0, 50.0, [], ["c"]),
                                              ("c", "lane_connector", 50.0, 70.0, ["a"], ["b"]),
                                              ("b", "lane", 70.0, 300.0, ["c"], [])):
        c = np.stack([np.linspace(lo, hi, 11), np.zeros(11)], 1)
        out.append(types.Lane(lane_id, kind, "rb-" + lane_id, c, c + half, c - half, LANE_W, 15.0,
                              predecessors=pred, successors=succ))
    road = maps.RoadMap(types.MapData("light-road", out))
    return road, road.reference_path(["a", "c", "b"])


def test_running_a_red_light_is_penalised() -> None:
    road, route = _light_road()
    # fronts 20 m before the connector now (x = 30 - R - half length): stopping at 10 m in 4 s is fine,
    # 10 m/s crosses 20 m into it, 5.1 m/s reaches 0.4 m in
    x0 = 30.0 - R - EGO_HALF_LENGTH
    poses, speed = straight_candidates(np.array([2.5, 10.0, 5.1]), x0=x0)
    lanes = np.array([road.lane_index["c"]])
    red = np.full((1, STEPS), types.TrafficLight.RED, np.int8)
    res = _free(poses, speed, road, route, _now(x=x0, speed=5.0, light_lanes=lanes, light_states=red))
    into = poses[:, -1, 0] + R + EGO_HALF_LENGTH - 50.0  # [m] past the connector's start at 4 s
    np.testing.assert_allclose(res.components["red_light"],
                               np.maximum(0.05, np.where(into > 0.2, np.exp(-1.2 * (into - 0.2)), 1.0)), atol=1e-6)
    assert res.components["red_light"][0] == 1.0 and res.components["red_light"][1] == 0.05
    assert 0.05 < res.components["red_light"][2] < 1.0
    green = np.full((1, STEPS), types.TrafficLight.GREEN, np.int8)
    ok = _free(poses, speed, road, route, _now(x=x0, speed=5.0, light_lanes=lanes, light_states=green))
    np.testing.assert_array_equal(ok.components["red_light"], 1.0)


def test_progress_is_zero_where_ttc_fails(road, route) -> None:
    # a lead at 2 m/s 0.5 m ahead of the front: braking at 3 m/s2 from 3 m/s closes 0.17 m on it (no
    # collision), but its constant-velocity projection meets it within 0.95 s; 1 m/s never closes
    poses, speed = straight_candidates(np.array([3.0, 1.0]), decel=np.array([3.0, 0.0]))
    agents, cats = stopped_car(R + EGO_HALF_LENGTH + 0.5 + 2.25)
    agents.x[:] += 2.0 * DT * np.arange(1, STEPS + 1)
    agents.vx[:] = 2.0
    res = scorer.score_candidates(poses, speed, agents, cats, road, route, context=_now(speed=3.0))
    assert res.components["no_at_fault_collision"].tolist() == [1.0, 1.0]
    assert res.components["ttc"].tolist() == [0.0, 1.0]
    assert res.components["progress"][0] == 0.0 and res.components["progress"][1] > 0.0
    ungated = scorer.score_candidates(poses, speed, agents, cats, road, route,
                                      scorer.ScorerConfig(progress_needs_ttc=False), context=_now(speed=3.0))
    assert ungated.components["progress"][0] > 0.0


def test_an_unknown_progress_normaliser_is_refused() -> None:
    with pytest.raises(ValueError, match="progress_normaliser"):
        scorer.ScorerConfig(progress_normaliser="fastest")


def _random_case(seed: int, num_cand: int = 24):
    rng = np.random.default_rng(seed)
    speeds = rng.uniform(0.0, 16.0, num_cand)
    poses, speed = straight_candidates(speeds, decel=rng.uniform(0.0, 4.0, num_cand))
    lateral = rng.uniform(-2.0, 2.0 * LANE_W + 2.0, num_cand)[:, None] * np.linspace(0.0, 1.0, STEPS)[None]
    poses[..., 1] = lateral
    poses[..., 2] = np.arctan2(np.gradient(lateral, DT, axis=1), np.maximum(speed, 0.5))
    n = 8
    t = DT * np.arange(1, STEPS + 1)
    agents = types.Trajectory.zeros((n, STEPS))
    for i in range(n):
        v, y = rng.uniform(0.0, 12.0), rng.choice([0.0, LANE_W, 2 * LANE_W])
        agents.x[i], agents.y[i] = rng.uniform(5.0, 60.0) + v * t, y
        agents.vx[i], agents.length[i], agents.width[i], agents.valid[i] = v, 4.5, 2.0, True
    cats = np.full(n, V.VEHICLE, dtype=np.int8)
    return poses, speed, agents, cats


def test_batched_q_components_equal_scoring_each_candidate_alone(road, route) -> None:
    poses, speed, agents, cats = _random_case(0)
    batch = scorer.score_candidates(poses, speed, agents, cats, road, route)
    assert 0 < (batch.q > 0).sum() < len(batch.q)  # feasible and infeasible candidates
    for c in range(len(poses)):
        alone = scorer.score_candidates(poses[c:c + 1], speed[c:c + 1], agents, cats, road, route)
        for name in ("no_at_fault_collision", "drivable_area", "driving_direction", "ttc", "speed_limit", "comfort"):
            assert alone.components[name][0] == batch.components[name][c], name
        assert alone.progress_m[0] == pytest.approx(batch.progress_m[c])
    multiplier = (batch.components["no_at_fault_collision"] * batch.components["drivable_area"]
                  * batch.components["driving_direction"])
    expected = scorer.normalised_progress(batch.progress_m, multiplier, 0.1)
    np.testing.assert_allclose(batch.components["progress"], expected)


def test_the_scorer_uses_the_episode_metrics_on_the_candidates(road, route) -> None:
    """Q's multipliers equal evaluate_episodes on the candidates as drives (same functions)."""
    poses, speed, agents, cats = _random_case(1, num_cand=6)
    res = scorer.score_candidates(poses, speed, agents, cats, road, route)
    c = len(poses)
    h = poses[..., 2]
    ego = types.Trajectory(*(a[:, None] for a in (
        poses[..., 0] + R * np.cos(h), poses[..., 1] + R * np.sin(h), h, speed * np.cos(h), speed * np.sin(h),
        np.full((c, STEPS), types.EGO.length_m), np.full((c, STEPS), types.EGO.width_m), np.ones((c, STEPS), bool))))
    slot = types.Trajectory.zeros((1, STEPS))
    objs = types.Trajectory(*(np.concatenate([getattr(slot, f), getattr(agents, f)])[None].repeat(c, 0)
                              for f in ("x", "y", "heading", "vx", "vy", "length", "width", "valid")))
    out = metrics.evaluate_episodes(metrics.EpisodeInputs(
        ego=ego, ego_speed=speed, ego_accel=None, agents=objs,
        categories=np.r_[V.EGO, cats][None].repeat(c, 0), expert=ego, maps=[road] * c, routes=[route] * c, dt=DT))
    for ours, theirs in (("no_at_fault_collision", "no_ego_at_fault_collisions"),
                         ("drivable_area", "drivable_area_compliance"),
                         ("driving_direction", "driving_direction_compliance"),
                         ("ttc", "time_to_collision_within_bound"), ("speed_limit", "speed_limit_compliance"),
                         ("comfort", "ego_is_comfortable")):
        np.testing.assert_array_equal(res.components[ours], out.values[theirs], err_msg=ours)


def test_rollout_without_controller_interpolates_the_plan() -> None:
    state = np.zeros(controller.NUM_STATES)
    state[controller.StateIndex.VELOCITY] = 10.0
    times = 0.2 * np.arange(1, 21)
    anchors = np.stack([10.0 * times, np.zeros(20), np.zeros(20)], -1)[None].repeat(3, 0)
    anchors[1, :, 0] *= 0.5  # 5 m/s
    out = scorer.rollout_candidates(state, anchors, times, STEPS, DT, controller="none")
    assert out.poses.shape == (3, STEPS, 3)
    np.testing.assert_allclose(out.poses[0, :, 0], 10.0 * DT * np.arange(1, STEPS + 1))
    np.testing.assert_allclose(out.speed[0], 10.0)
    np.testing.assert_allclose(out.speed[1, 1:], 5.0)  # the first step blends from the current pose


def test_rollout_with_the_lqr_tracks_a_straight_plan() -> None:
    state = np.zeros(controller.NUM_STATES)
    state[controller.StateIndex.VELOCITY] = 10.0
    times = 0.2 * np.arange(1, 21)
    anchors = np.stack([10.0 * times, np.zeros(20), np.zeros(20)], -1)[None].repeat(2, 0)
    out = scorer.rollout_candidates(state, anchors, times, STEPS, DT, controller="lqr")
    assert out.poses.shape == (2, STEPS, 3) and out.speed.shape == (2, STEPS)
    np.testing.assert_allclose(out.poses[:, :, 1], 0.0, atol=1e-6)
    # the plan ends at 4 s and holds its last pose: the tracker slows down for it towards the end
    np.testing.assert_allclose(out.speed[:, :25], 10.0, atol=0.1)
    assert out.speed[0, -1] < out.speed[0, 0]
    with pytest.raises(ValueError, match="controller"):
        scorer.rollout_candidates(state, anchors, times, STEPS, DT, controller="pid")
