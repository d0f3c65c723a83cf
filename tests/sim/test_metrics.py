"""Closed-loop metrics (METRICS.md) on small hand-built drives, and batched == looped."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from r2lpl.sim import collisions, maps, metrics, types

DT = 0.1
LANE_W = 3.5
EGO_HALF_LENGTH = types.EGO.length_m / 2  # 2.588 m
EGO_HALF_WIDTH = types.EGO.width_m / 2  # 1.1485 m
V = types.ObjectCategory


def straight_road(lanes: int = 3, opposite: bool = False, speed_limit: float | None = 15.0,
                  map_id: str = "test-road") -> maps.RoadMap:
    """Lanes l0, l1, ... along +x at y = 0, 3.5, ...; with ``opposite`` a lane "west" at y = -3.5
    running along -x. x from -50 to 400 m; lanes are 3.5 m wide."""
    x = np.linspace(-50.0, 400.0, 91)
    half = np.array([0.0, LANE_W / 2])
    out = []
    for k in range(lanes):
        c = np.stack([x, np.full_like(x, LANE_W * k)], 1)
        out.append(types.Lane(f"l{k}", "lane", "rb", c, c + half, c - half, LANE_W, speed_limit))
    if opposite:
        c = np.stack([x[::-1], np.full_like(x, -LANE_W)], 1)
        out.append(types.Lane("west", "lane", "rb-west", c, c - half, c + half, LANE_W, speed_limit))
    return maps.RoadMap(types.MapData(map_id, out))


def track(x, y, heading=0.0, vx=None, vy=None, length=types.EGO.length_m, width=types.EGO.width_m,
          num_steps: int | None = None) -> types.Trajectory:
    """A (1, T) box-centre track; scalars are held; velocity from finite differences by default."""
    num_steps = num_steps or max(np.size(a) for a in (x, y, heading))
    full = lambda a: np.broadcast_to(np.asarray(a, dtype=np.float64), (num_steps,)).copy()  # noqa: E731
    x, y, heading = full(x), full(y), full(heading)
    vx = full(np.gradient(x, DT) if vx is None and num_steps > 1 else (0.0 if vx is None else vx))
    vy = full(np.gradient(y, DT) if vy is None and num_steps > 1 else (0.0 if vy is None else vy))
    tr = types.Trajectory(x[None], y[None], heading[None], vx[None], vy[None], full(length)[None],
                          full(width)[None], np.ones((1, num_steps), bool))
    return tr


def constant_speed(x0: float, speed: float, num_steps: int, y: float = 0.0, heading: float = 0.0) -> dict:
    t = DT * np.arange(num_steps)
    return dict(x=x0 + speed * t * np.cos(heading), y=y + speed * t * np.sin(heading), heading=heading,
                speed=np.full(num_steps, speed))


def episode(road: maps.RoadMap, ego: dict, objects: list[tuple[types.Trajectory, int]] = (),
            expert: dict | None = None, route_lanes: tuple[str, ...] = ("l0",), accel=None) -> metrics.EpisodeInputs:
    """A one-scenario batch: ego dict(x, y, heading, speed) per step, objects (track (1, T), category)."""
    speed = np.asarray(ego["speed"], dtype=np.float64)
    num_steps = len(speed)
    ego_tr = track(ego["x"], ego["y"], ego["heading"], num_steps=num_steps)
    expert = expert or ego
    expert_tr = track(expert["x"], expert["y"], expert["heading"], num_steps=num_steps)
    slot = types.Trajectory.zeros((1, num_steps))  # object 0: the ego's slot, ignored
    tracks = [slot] + [o for o, _ in objects]
    agents = types.Trajectory(*(np.concatenate([getattr(t, f.name) for t in tracks])[None]
                                for f in dataclasses.fields(types.Trajectory)))
    cats = np.array([[V.EGO] + [c for _, c in objects]], dtype=np.int8)
    add_batch = lambda tr: tr.map(lambda a: a[None])  # noqa: E731
    return metrics.EpisodeInputs(
        ego=add_batch(ego_tr), ego_speed=speed[None], ego_accel=None if accel is None else np.asarray(accel)[None],
        agents=agents, categories=cats, expert=add_batch(expert_tr), maps=[road],
        routes=[road.reference_path(list(route_lanes))], dt=DT)


def stack(episodes: list[metrics.EpisodeInputs]) -> metrics.EpisodeInputs:
    """Scenarios of equal length into one batch; objects padded with invalid rows."""
    num_obj = max(e.agents.shape[1] for e in episodes)

    def pad(tr: types.Trajectory) -> types.Trajectory:
        extra = num_obj - tr.shape[1]
        return tr.map(lambda a: np.concatenate([a, np.zeros((a.shape[0], extra) + a.shape[2:], a.dtype)], 1))

    cat = lambda trs: types.Trajectory(*(np.concatenate([getattr(t, f.name) for t in trs])  # noqa: E731
                                         for f in dataclasses.fields(types.Trajectory)))
    cats = np.concatenate([np.pad(e.categories, ((0, 0), (0, num_obj - e.categories.shape[1])),
                                  constant_values=V.GENERIC_OBJECT) for e in episodes])
    return metrics.EpisodeInputs(
        ego=cat([e.ego for e in episodes]), ego_speed=np.concatenate([e.ego_speed for e in episodes]),
        ego_accel=None, agents=cat([pad(e.agents) for e in episodes]), categories=cats,
        expert=cat([e.expert for e in episodes]), maps=[m for e in episodes for m in e.maps],
        routes=[r for e in episodes for r in e.routes], dt=DT)


@pytest.fixture(scope="module")
def road() -> maps.RoadMap:
    return straight_road()


# ----------------------------------------------------------------------------- collisions


def test_rear_ending_a_stopped_car_is_at_fault_and_zeroes_the_score(road) -> None:
    # ego at 10 m/s from x = 0; a stopped 4.5 m car centred at x = 60 (rear at 57.75).
    # The ego front is at 10 t + 2.588: it reaches 57.75 at t = 5.516 s, i.e. step 56.
    ego = constant_speed(0.0, 10.0, 100)
    car = track(60.0, 0.0, vx=0.0, vy=0.0, length=4.5, width=2.0, num_steps=100)
    out = metrics.evaluate_episodes(episode(road, ego, [(car, V.VEHICLE)]))
    first = int(np.ceil((57.75 - EGO_HALF_LENGTH) / 1.0))
    assert np.flatnonzero(out.signals["at_fault_collision"][0]).tolist() == [first]
    assert out.signals["collision_type"][0, first] == collisions.CollisionType.STOPPED_TRACK
    assert out.signals["min_ttc_s"][0, first] == 0.0  # at-fault step
    assert out.values["no_ego_at_fault_collisions"][0] == 0.0
    assert out.score[0] == 0.0


def test_first_at_fault_collision_names_the_object_hit_and_ignores_collisions_not_at_fault(road) -> None:
    # row 0 drives into a cone (x = 30) and then a stopped car (x = 60): the cone is the first
    # at-fault hit. Row 1 waits and is rear-ended (not at fault): no at-fault record.
    n = 100
    drive = metrics.evaluate_episodes(episode(road, constant_speed(0.0, 10.0, n), [
        (track(30.0, 0.0, vx=0.0, vy=0.0, length=0.5, width=0.5, num_steps=n), V.TRAFFIC_CONE),
        (track(60.0, 0.0, vx=0.0, vy=0.0, length=4.5, width=2.0, num_steps=n), V.VEHICLE)]))
    waiting = metrics.evaluate_episodes(episode(road, dict(x=np.full(60, 50.0), y=0.0, heading=0.0,
                                                           speed=np.zeros(60)),
                                                [(track(20.0 + 8.0 * DT * np.arange(60), 0.0, length=4.5,
                                                        width=2.0), V.PEDESTRIAN)]))
    first = metrics.first_at_fault_collision(drive.signals)
    cone_step = int(np.ceil((30.0 - 0.25 - EGO_HALF_LENGTH) / 1.0))  # the ego front meets the cone's rear
    assert first.step.tolist() == [cone_step]
    assert first.category_name(0) == "traffic_cone" and first.kind_name(0) == "stopped_track"
    assert drive.signals["collision_category"][0, np.flatnonzero(drive.signals["at_fault_collision"][0])].tolist() \
        == [V.TRAFFIC_CONE, V.VEHICLE]
    none = metrics.first_at_fault_collision(waiting.signals)
    assert waiting.signals["collision_category"][0].max() == V.PEDESTRIAN  # the contact is recorded ...
    # ... but not at fault
    assert none.step.tolist() == [-1] and none.category_name(0) is None and none.kind_name(0) is None


def test_being_rear_ended_while_waiting_is_not_at_fault(road) -> None:
    # the ego waits at x = 50; a car comes from behind at 8 m/s and drives into it
    ego = dict(x=np.full(60, 50.0), y=0.0, heading=0.0, speed=np.zeros(60))
    car = track(20.0 + 8.0 * DT * np.arange(60), 0.0, length=4.5, width=2.0)
    out = metrics.evaluate_episodes(episode(road, ego, [(car, V.VEHICLE)]))
    kinds = out.signals["collision_type"][0]
    assert (kinds == collisions.CollisionType.STOPPED_EGO).sum() == 1
    assert out.values["no_ego_at_fault_collisions"][0] == 1.0
    assert out.values["time_to_collision_within_bound"][0] == 1.0  # a stopped ego has no TTC
    assert out.score[0] == 1.0  # the expert waited too: full progress ratio


def test_rear_collision_while_moving_slowly_is_not_at_fault(road) -> None:
    ego = constant_speed(50.0, 2.0, 60)
    car = track(20.0 + 10.0 * DT * np.arange(60), 0.0, length=4.5, width=2.0)
    out = metrics.evaluate_episodes(episode(road, ego, [(car, V.VEHICLE)]))
    assert collisions.CollisionType.ACTIVE_REAR in out.signals["collision_type"][0]
    assert out.values["no_ego_at_fault_collisions"][0] == 1.0


@pytest.mark.parametrize("cones, expected", [(1, 0.5), (2, 0.0)])
def test_hitting_static_cones_scores_half_for_one_and_zero_for_two(road, cones, expected) -> None:
    ego = constant_speed(0.0, 10.0, 100)
    objects = [(track(60.0 + 20.0 * k, 0.0, vx=0.0, vy=0.0, length=0.5, width=0.5, num_steps=100), V.TRAFFIC_CONE)
               for k in range(cones)]
    out = metrics.evaluate_episodes(episode(road, ego, objects))
    assert out.signals["at_fault_collision"][0].sum() == cones  # each cone counts once
    assert out.values["no_ego_at_fault_collisions"][0] == expected


def test_a_cut_in_hitting_the_ego_side_while_it_keeps_its_lane_is_not_at_fault(road) -> None:
    # a car alongside in lane l1 drifts at 1 m/s into the ego's lane and touches its left side
    n = 40
    t = DT * np.arange(n)
    ego = constant_speed(0.0, 10.0, n)
    y = np.clip(LANE_W - 1.0 * t, 1.0, None)
    car = track(10.0 * t, y, length=4.5, width=2.0)
    out = metrics.evaluate_episodes(episode(road, ego, [(car, V.VEHICLE)]))
    kinds = out.signals["collision_type"][0]
    assert collisions.CollisionType.ACTIVE_LATERAL in kinds
    assert not out.signals["in_multiple_lanes"][0, kinds == collisions.CollisionType.ACTIVE_LATERAL].any()
    assert out.values["no_ego_at_fault_collisions"][0] == 1.0


# ----------------------------------------------------------------------------- drivable area


@pytest.mark.parametrize("over_m, expected", [(0.2, 1.0), (1.0, 0.0)])
def test_a_corner_over_the_road_edge_fails_from_0_3_m(road, over_m, expected) -> None:
    # the road's right edge is y = -1.75; the ego drifts right until its right corners are over_m past it
    n = 60
    y_final = -LANE_W / 2 - over_m + EGO_HALF_WIDTH
    y = np.interp(np.arange(n), [0, 20, 40, 59], [0.0, y_final, y_final, y_final])
    ego = dict(x=10.0 + DT * 10.0 * np.arange(n), y=y, heading=0.0, speed=np.full(n, 10.0))
    out = metrics.evaluate_episodes(episode(road, ego))
    assert np.nanmax(out.signals["off_road_m"]) == pytest.approx(over_m, abs=0.06)
    assert out.values["drivable_area_compliance"][0] == expected


# ----------------------------------------------------------------------------- driving direction


def _two_way() -> maps.RoadMap:
    return straight_road(lanes=1, opposite=True, map_id="two-way")


@pytest.mark.parametrize("speed, moving_steps, expected", [(7.0, 30, 0.0), (3.0, 10, 0.5), (1.5, 10, 1.0)])
def test_wrong_way_driving_scores_by_the_worst_second(speed, moving_steps, expected) -> None:
    # the ego faces -x on lane l0 (which runs +x): 7 m/s for 3 s covers > 6 m in any second;
    # 3 m/s for 1 s then a stop covers 3 m in total (0.5); 1.5 m total stays compliant.
    n = 60
    step = np.where(np.arange(n) < moving_steps, speed * DT, 0.0)
    x = 100.0 - np.r_[0.0, np.cumsum(step[:-1])]
    ego = dict(x=x, y=0.0, heading=np.pi, speed=np.r_[np.full(moving_steps, speed), np.zeros(n - moving_steps)])
    out = metrics.evaluate_episodes(episode(_two_way(), ego))
    assert (out.signals["ego_lane"][0] == 0).all()  # assigned to l0 throughout
    assert out.values["driving_direction_compliance"][0] == expected


def test_driving_with_the_lane_direction_is_compliant() -> None:
    out = metrics.evaluate_episodes(episode(_two_way(), constant_speed(0.0, 10.0, 60)))
    assert out.values["driving_direction_compliance"][0] == 1.0
    np.testing.assert_allclose(out.signals["lane_progress_m"][0, 1:], 1.0, atol=1e-6)


# ----------------------------------------------------------------------------- speed limit


def test_overspeed_loss_is_the_integrated_excess_over_2_23_m_s_times_duration(road) -> None:
    # 50 steps at 17 m/s on a 15 m/s road, then 51 steps at 15: sum(overspeed) dt = 50 * 2 * 0.1
    # = 10 m over a 10 s drive -> 1 - 10 / (2.23 * 10)
    speed = np.r_[np.full(50, 17.0), np.full(51, 15.0)]
    x = np.r_[0.0, np.cumsum(speed[:-1] * DT)]
    out = metrics.evaluate_episodes(episode(road, dict(x=x, y=0.0, heading=0.0, speed=speed)))
    assert out.values["speed_limit_compliance"][0] == pytest.approx(1.0 - 10.0 / (2.23 * 10.0))
    assert np.nansum(out.signals["overspeed_mps"]) == pytest.approx(100.0)


def test_no_speed_limit_means_no_overspeed() -> None:
    out = metrics.evaluate_episodes(episode(straight_road(speed_limit=None, map_id="no-limit"),
                                            constant_speed(0.0, 30.0, 50)))
    assert out.values["speed_limit_compliance"][0] == 1.0


# ----------------------------------------------------------------------------- comfort


def test_a_harsh_brake_is_uncomfortable_and_a_steady_drive_is_not(road) -> None:
    n = 80
    speed = np.clip(15.0 - 6.0 * np.clip(DT * np.arange(n) - 2.0, 0.0, None), 0.0, None)  # -6 m/s2 from t = 2 s
    x = np.r_[0.0, np.cumsum(speed[:-1] * DT)]
    harsh = metrics.evaluate_episodes(episode(road, dict(x=x, y=0.0, heading=0.0, speed=speed)))
    assert np.nanmin(harsh.signals["lon_accel_mps2"]) < -4.05
    assert harsh.values["ego_is_comfortable"][0] == 0.0
    steady = metrics.evaluate_episodes(episode(road, constant_speed(0.0, 10.0, n)))
    assert steady.values["ego_is_comfortable"][0] == 1.0
    gentle = np.clip(15.0 - 1.0 * DT * np.arange(n), 0.0, None)  # -1 m/s2
    gx = np.r_[0.0, np.cumsum(gentle[:-1] * DT)]
    soft = metrics.evaluate_episodes(episode(road, dict(x=gx, y=0.0, heading=0.0, speed=gentle)))
    assert soft.values["ego_is_comfortable"][0] == 1.0


def test_comfort_handles_drives_shorter_than_the_filter_windows(road) -> None:
    for n in (1, 2, 3, 4, 6):
        out = metrics.evaluate_episodes(episode(road, constant_speed(0.0, 5.0, n)))
        assert out.values["ego_is_comfortable"][0] == 1.0


# ----------------------------------------------------------------------------- TTC


def test_closing_in_on_a_stopped_car_fails_ttc_without_touching_it(road) -> None:
    # ego at 10 m/s stops dead with its front 4.5 m behind a stopped car's rear (x = 57.75);
    # at its last moving step the projection touches after ceil(4.5 / 1.0) = 5 steps: TTC 0.5 s
    n = 80
    stop_x = 57.75 - 4.5 - EGO_HALF_LENGTH
    x = np.minimum(10.0 * DT * np.arange(n), stop_x)
    speed = np.where(x < stop_x, 10.0, 0.0)
    car = track(60.0, 0.0, vx=0.0, vy=0.0, length=4.5, width=2.0, num_steps=n)
    out = metrics.evaluate_episodes(episode(road, dict(x=x, y=0.0, heading=0.0, speed=speed), [(car, V.VEHICLE)]))
    last_moving = np.flatnonzero(speed > 0)[-1]
    gap = 57.75 - (x[last_moving] + EGO_HALF_LENGTH)
    assert out.signals["min_ttc_s"][0, last_moving] == pytest.approx(0.1 * np.ceil(gap / 1.0 - 1e-9))
    assert not out.signals["any_collision"].any()
    assert out.values["no_ego_at_fault_collisions"][0] == 1.0
    assert out.values["time_to_collision_within_bound"][0] == 0.0


def test_following_at_the_same_speed_keeps_ttc(road) -> None:
    ego = constant_speed(0.0, 10.0, 80)
    lead = track(15.0 + 10.0 * DT * np.arange(80), 0.0, length=4.5, width=2.0)
    out = metrics.evaluate_episodes(episode(road, ego, [(lead, V.VEHICLE)]))
    assert np.isinf(out.signals["min_ttc_s"]).all()
    assert out.values["time_to_collision_within_bound"][0] == 1.0


def test_a_car_alongside_is_ignored_by_ttc_unless_the_ego_straddles_lanes(road) -> None:
    # a car in l1 slowly converging: only relevant while the ego is in multiple lanes
    n = 30
    t = DT * np.arange(n)
    car = track(4.0 + 10.0 * t, LANE_W - 0.3 * t, length=4.5, width=2.0)
    in_lane = metrics.evaluate_episodes(episode(road, constant_speed(0.0, 10.0, n), [(car, V.VEHICLE)]))
    assert in_lane.values["time_to_collision_within_bound"][0] == 1.0
    straddling = constant_speed(0.0, 10.0, n, y=LANE_W / 2 - 0.3)  # left corners over the l0/l1 line
    out = metrics.evaluate_episodes(episode(road, straddling, [(car, V.VEHICLE)]))
    assert out.signals["in_multiple_lanes"][0].all()
    assert out.values["time_to_collision_within_bound"][0] == 0.0


# ----------------------------------------------------------------------------- progress


def test_half_the_expert_distance_gives_a_progress_ratio_of_one_half(road) -> None:
    expert = constant_speed(0.0, 10.0, 101)  # 100 m along l0
    out = metrics.evaluate_episodes(episode(road, constant_speed(0.0, 5.0, 101), expert=expert))
    assert out.signals["progress_m"][0, -1] == pytest.approx(50.0, abs=1e-6)
    assert out.signals["expert_progress_m"][0, -1] == pytest.approx(100.0, abs=1e-6)
    assert out.values["ego_progress_along_expert_route"][0] == pytest.approx(0.5)
    assert out.values["ego_is_making_progress"][0] == 1.0


def test_under_a_fifth_of_the_expert_progress_zeroes_the_score(road) -> None:
    expert = constant_speed(0.0, 10.0, 101)
    out = metrics.evaluate_episodes(episode(road, constant_speed(0.0, 1.0, 101), expert=expert))
    assert out.values["ego_progress_along_expert_route"][0] == pytest.approx(0.1)
    assert out.values["ego_is_making_progress"][0] == 0.0
    assert out.score[0] == 0.0


def test_progress_ratio_floors_and_backward_limit() -> None:
    ratio = metrics.ego_progress_ratio(np.array([0.0, 1.0, 30.0, -1.0, -3.0]), np.array([1.0, 10.0, 20.0, 50.0, 50.0]))
    np.testing.assert_allclose(ratio, [1.0, 0.2, 1.0, 2.0 / 50.0, 0.0])


def test_score_is_the_multipliers_times_the_weighted_mean() -> None:
    values = {k: np.array([1.0]) for k in metrics.METRIC_NAMES}
    values.update(ego_progress_along_expert_route=np.array([0.5]), speed_limit_compliance=np.array([0.25]))
    np.testing.assert_allclose(metrics.episode_score(values), (5 * 0.5 + 5 + 4 * 0.25 + 2) / 16)
    values["driving_direction_compliance"] = np.array([0.5])
    np.testing.assert_allclose(metrics.episode_score(values), 0.5 * (5 * 0.5 + 5 + 4 * 0.25 + 2) / 16)


def test_only_the_valid_steps_count(road) -> None:
    ego = constant_speed(0.0, 10.0, 100)
    car = track(60.0, 0.0, vx=0.0, vy=0.0, length=4.5, width=2.0, num_steps=100)
    inputs = episode(road, ego, [(car, V.VEHICLE)])
    valid = inputs.ego.valid.copy()
    valid[..., 40:] = False  # the drive ends before the collision at step 56
    out = metrics.evaluate_episodes(dataclasses.replace(inputs, ego=dataclasses.replace(inputs.ego, valid=valid)))
    assert out.values["no_ego_at_fault_collisions"][0] == 1.0
    assert np.isnan(out.signals["off_road_m"][0, 40:]).all()


def test_garbage_on_invalid_steps_changes_nothing(road) -> None:
    # importers may leave NaN (or anything) where a track is not observed
    ego = constant_speed(0.0, 10.0, 100)
    car = track(60.0, 0.0, vx=0.0, vy=0.0, length=4.5, width=2.0, num_steps=100)
    clean = metrics.evaluate_episodes(episode(road, ego, [(car, V.VEHICLE)]))
    for f in ("x", "y", "heading", "vx", "vy", "length", "width"):
        getattr(car, f)[0, :10] = np.nan
    car.valid[0, :10] = False
    inputs = episode(road, ego, [(car, V.VEHICLE)])
    inputs.ego.x[0, 0, :5] = np.nan
    inputs.ego.valid[0, 0, :5] = False
    out = metrics.evaluate_episodes(inputs)
    assert out.values["no_ego_at_fault_collisions"][0] == 0.0
    assert out.signals["at_fault_collision"][0].tolist() == clean.signals["at_fault_collision"][0].tolist()


# ----------------------------------------------------------------------------- batched == looped


def _random_episode(rng: np.random.Generator, road: maps.RoadMap, num_steps: int) -> metrics.EpisodeInputs:
    t = DT * np.arange(num_steps)
    v = rng.uniform(0.0, 14.0)
    yaw_rate = rng.uniform(-0.05, 0.05)
    heading = yaw_rate * t
    x = rng.uniform(0, 50) + np.r_[0.0, np.cumsum(v * np.cos(heading[:-1]) * DT)]
    y = rng.choice([0.0, LANE_W, 2 * LANE_W]) + np.r_[0.0, np.cumsum(v * np.sin(heading[:-1]) * DT)]
    objects = []
    for _ in range(rng.integers(1, 12)):
        ov = rng.uniform(0.0, 14.0)
        oh = rng.choice([0.0, 0.0, np.pi, np.pi / 2])
        cat = int(rng.choice([V.VEHICLE, V.PEDESTRIAN, V.BICYCLE, V.TRAFFIC_CONE]))
        ov = 0.0 if cat == V.TRAFFIC_CONE else ov
        ox = x[0] + rng.uniform(-20, 60) + ov * np.cos(oh) * t
        oy = rng.uniform(-3, 10) + ov * np.sin(oh) * t
        o = track(ox, oy, oh, length=rng.uniform(0.5, 5), width=rng.uniform(0.5, 2.2))
        o.valid[0, : rng.integers(0, num_steps // 3)] = False
        objects.append((o, cat))
    ego = dict(x=x, y=y, heading=heading, speed=np.full(num_steps, v))
    expert = constant_speed(x[0], rng.uniform(0, 14), num_steps, y=y[0])
    return episode(road, ego, objects, expert=expert, route_lanes=("l0", ))


def _assert_same(a: metrics.EpisodeMetrics, b: metrics.EpisodeMetrics, row: int) -> None:
    for name in metrics.METRIC_NAMES:
        np.testing.assert_allclose(a.values[name][row], b.values[name][0], err_msg=name)
    for name, value in b.signals.items():
        np.testing.assert_allclose(a.signals[name][row], value[0], err_msg=name, atol=1e-9)


def test_batched_metrics_equal_a_loop_over_scenarios(road) -> None:
    rng = np.random.default_rng(7)
    other = straight_road(lanes=2, map_id="other-road")
    scenes = [_random_episode(rng, road if i % 3 else other, 70) for i in range(12)]
    batch = metrics.evaluate_episodes(stack(scenes))
    assert 0 < (batch.values["no_ego_at_fault_collisions"] < 1).sum() < len(scenes)  # both outcomes
    for i, scene in enumerate(scenes):
        _assert_same(batch, metrics.evaluate_episodes(scene), i)
