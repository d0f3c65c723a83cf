"""Reactive IDM agents and their lane-graph paths, on small maps built in code."""

from __future__ import annotations

import functools

import numpy as np
import shapely
import shapely.ops

from r2lpl.sim import agents, maps, paths, types

from scenes import straight_map

DT = 0.1
T = 171
START = 20
NO_LIGHTS = (np.full((1, 1), -1), np.zeros((1, 1, T), np.int8))


def _lane(lane_id: str, kind: str, centre: np.ndarray, successors=(), limit: float | None = 15.0
          ) -> types.Lane:
    d = np.gradient(centre, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1, keepdims=True)
    return types.Lane(lane_id, kind, "rb_" + lane_id, centre, centre + 1.75 * normal,
                      centre - 1.75 * normal, 3.5, limit, successors=list(successors))


def junction_map() -> types.MapData:
    """Lane a (x 0..100) -> connectors straight (to 130) and left (arc r 20 to (120, 20));
    then lane b (x 130..300) and lane d (x = 120, y 20..200)."""
    line = lambda p, q, n: np.stack([np.linspace(p[0], q[0], n), np.linspace(p[1], q[1], n)], 1)
    arc = np.linspace(-np.pi / 2, 0.0, 25)
    lanes = [
        _lane("a", "lane", line((0, 0), (100, 0), 21), ["straight", "left"]),
        _lane("straight", "lane_connector", line((100, 0), (130, 0), 7), ["b"]),
        _lane("left", "lane_connector", np.stack([100 + 20 * np.cos(arc), 20 + 20 * np.sin(arc)], 1), ["d"]),
        _lane("b", "lane", line((130, 0), (300, 0), 35)),
        _lane("d", "lane", line((120, 20), (120, 200), 37)),
    ]
    return types.MapData("junction", lanes)


@functools.lru_cache(maxsize=None)
def junction_road() -> maps.RoadMap:
    """`junction_map` as a RoadMap, built once (its drivable raster takes a while)."""
    return maps.RoadMap(junction_map())


@functools.lru_cache(maxsize=None)
def straight_road(lanes: int = 2) -> maps.RoadMap:
    return maps.RoadMap(straight_map(lanes=lanes))


def make_log(objects: list[dict], num_steps: int = T) -> tuple[types.Trajectory, np.ndarray]:
    """(1, N, T) log of constant-velocity objects; object 0 is the ego. Each dict: x, y, heading,
    speed, length, width, category, first (first valid step)."""
    tr = types.Trajectory.zeros((1, len(objects), num_steps))
    t = np.arange(num_steps) * DT
    cats = []
    for i, o in enumerate(objects):
        h, v = o.get("heading", 0.0), o.get("speed", 0.0)
        tr.x[0, i] = o["x"] + v * np.cos(h) * (t - START * DT)  # at x, y at the start step
        tr.y[0, i] = o["y"] + v * np.sin(h) * (t - START * DT)
        tr.heading[0, i], tr.vx[0, i], tr.vy[0, i] = h, v * np.cos(h), v * np.sin(h)
        tr.length[0, i], tr.width[0, i] = o.get("length", 4.5), o.get("width", 2.0)
        tr.valid[0, i, o.get("first", 0):] = True
        cats.append(o.get("category", types.ObjectCategory.EGO if i == 0 else types.ObjectCategory.VEHICLE))
    return tr, np.array([cats], dtype=np.int8)


def ego_box(x: float, y: float, heading: float = 0.0) -> np.ndarray:
    return np.array([[x, y, heading, types.EGO.length_m, types.EGO.width_m]])


def run(log, cats, road, ego, steps: int, lights=NO_LIGHTS, ego_speed: float = 0.0):
    """Step the agents with a fixed ego box; returns the state and the (steps, N) outputs."""
    state = agents.init_idm_agents(log, cats, [road], START)
    outs = []
    for t in range(START, START + steps):
        state, out = agents.step_idm_agents(state, ego, np.array([ego_speed]), log, t, lights[0],
                                            lights[1], DT)
        outs.append(out)
    return state, outs


# ----------------------------------------------------------------------------- paths


def test_snap_prefers_the_lane_with_the_closest_heading_and_plain_lanes_over_connectors() -> None:
    road = junction_road()
    xy = np.array([[50.0, 0.3], [101.0, 0.1], [101.0, 0.1], [500.0, 0.0]])
    lane, s = paths.snap_to_lane(road, xy, np.array([0.0, 0.0, 0.3, 0.0]))
    names = [road.lane_ids[i] if i >= 0 else None for i in lane]
    assert names == ["a", "straight", "left", None]
    np.testing.assert_allclose(s[0], 50.0, atol=1e-6)


def test_chain_follows_the_lowest_curvature_successor_and_marks_connector_stops() -> None:
    road = junction_road()
    chain = paths.lane_chain(road, road.lane_index["a"], 250.0)
    assert [road.lane_ids[i] for i in chain.lanes] == ["a", "straight", "b"]
    np.testing.assert_allclose(chain.stop_s_m, [100.0])
    assert road.lane_ids[chain.stop_lane[0]] == "straight"
    np.testing.assert_allclose(chain.frame[:, 1], 0.0, atol=1e-9)  # a straight line at y = 0
    batched = paths.paths_on_chains([chain], np.array([0, 0]), np.array([20.5, 120.0]),
                                    np.array([100.0, 500.0]))
    np.testing.assert_allclose(batched.length_m, [100.0, 180.0])  # the second is cut at the end
    np.testing.assert_allclose(batched.pose_at(np.array([0, 1]), np.array([0.0, 0.0]))[:, 0], [20.5, 120.0])
    np.testing.assert_allclose(batched.stop_s_m[0], [79.5])  # 100 - 20.5, the connector start
    assert np.isnan(batched.stop_s_m[1]).all()  # already past it


def test_projection_on_an_arc_recovers_arc_length_and_lateral_offset() -> None:
    road = junction_road()
    chain = paths.lane_chain(road, road.lane_index["left"], 50.0)  # arc, then lane d
    path = paths.paths_on_chains([chain], np.array([0]), np.array([0.0]), np.array([60.0]))
    rng = np.random.default_rng(0)
    ang = rng.uniform(-np.pi / 2 + 0.1, -0.1, 200)
    lat = rng.uniform(-2.5, 2.5, 200)  # left (towards the arc centre) positive
    r = 20.0 - lat
    s, lateral, _, _ = path.project(np.zeros(200, np.int64), 100 + r * np.cos(ang), 20 + r * np.sin(ang),
                                    np.hypot(r * np.cos(ang), 20 + r * np.sin(ang)))
    # the 25-point polyline deviates from the circle by ~1 cm
    np.testing.assert_allclose(s, 20.0 * (ang + np.pi / 2), atol=0.03)
    np.testing.assert_allclose(lateral, lat, atol=0.02)


def _brute_force_leader(path_xy, s_f, half_width, ahead, boxes):
    """Reference with shapely: boxes (n, 5) whose polygon meets the corridor polygon; leader = the
    one whose first intersection lies at the smallest arc length (centre ahead of s_f)."""
    line = shapely.LineString(path_xy)
    corridor = shapely.ops.substring(line, s_f, s_f + ahead).buffer(half_width, cap_style="flat")
    best, best_s = -1, np.inf
    for k, (x, y, h, ln, wd) in enumerate(boxes):
        c, s = np.cos(h), np.sin(h)
        corners = [(x + c * a * ln / 2 - s * b * wd / 2, y + s * a * ln / 2 + c * b * wd / 2)
                   for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        poly = shapely.Polygon(corners)
        if line.project(shapely.Point(x, y)) <= s_f or not poly.intersects(corridor):
            continue
        inter = poly.intersection(corridor)
        first = min(line.project(shapely.Point(p)) for p in np.asarray(inter.exterior.coords))
        if first < best_s:
            best, best_s = k, first
    return best, best_s


def test_corridor_leader_matches_a_shapely_reference_on_random_scenes() -> None:
    road = junction_road()
    rng = np.random.default_rng(1)
    chains = [paths.lane_chain(road, road.lane_index["a"], 300.0),
              paths.lane_chain(road, road.lane_index["left"], 300.0)]
    start = np.array([60.0, 0.0])
    path = paths.paths_on_chains(chains, np.array([0, 1]), start, np.array([200.0, 200.0]))
    for trial in range(40):
        r = trial % 2
        s_f = rng.uniform(0, 20)
        n = 8
        s_obj = s_f + rng.uniform(-10, 55, n)  # our test is a box in the path frame: not at the end
        pose = path.pose_at(np.full(n, r), s_obj)
        lat = rng.uniform(-4, 4, n)
        x = pose[:, 0] - np.sin(pose[:, 2]) * lat
        y = pose[:, 1] + np.cos(pose[:, 2]) * lat
        h = pose[:, 2] + rng.uniform(-0.2, 0.2, n)
        boxes = np.stack([x, y, h, np.full(n, 4.5), np.full(n, 2.0)], 1)
        objects = types.Trajectory(x[None], y[None], h[None], np.zeros((1, n)), np.zeros((1, n)),
                                   boxes[None, :, 3], boxes[None, :, 4], np.ones((1, n), bool))
        lead = paths.corridor_leaders(path, np.array([[r]]), np.array([[s_f]]), np.array([[4.5]]),
                                      np.array([[2.0]]), np.array([[60.0]]), np.ones((1, 1), bool), objects)
        xy = path.poses[r, :, :2][: int(path.length_m[r]) + 1]
        k, first = _brute_force_leader(xy, s_f, 1.0, 60.0, boxes)
        assert lead.index[0, 0] == k, trial
        if k >= 0:
            # our gap runs to the box's rearmost point along the path, the reference to where the
            # box enters the corridor: equal for a box fully inside, smaller by < its length else
            gap_ref = first - s_f - 2.25  # the reference corridor starts at the follower's centre
            assert lead.gap_m[0, 0] <= gap_ref + 0.3, trial  # a straight box on a bend: arcs scale
            if gap_ref > 0:
                assert gap_ref - 4.5 <= lead.gap_m[0, 0], trial
            inside = np.abs(lat[lead.index[0, 0]]) < 0.5
            if inside and gap_ref > 0:
                assert lead.gap_m[0, 0] >= gap_ref - 0.3, trial


# ----------------------------------------------------------------------------- agents


def test_agent_behind_a_stopped_ego_stops_at_the_min_gap_without_overlap() -> None:
    road = straight_road()
    log, cats = make_log([dict(x=150.0, y=0.0), dict(x=40.0, y=0.0, speed=12.0)])
    state, outs = run(log, cats, road, ego_box(120.0, 0.0), 150)
    rear_of_ego = 120.0 - 0.5 * types.EGO.length_m
    gaps = np.array([rear_of_ego - (o.x[0, 1] + 2.25) for o in outs])
    assert gaps.min() >= state.config.idm.min_gap_m - 0.05
    assert gaps[-1] < 1.5 and state.speed_mps[0, 0] < 0.05
    np.testing.assert_allclose([o.y[0, 1] for o in outs], 0.0, atol=1e-9)  # on its lane


def test_agent_stops_behind_a_static_object_and_follows_a_moving_vehicle() -> None:
    road = straight_road()
    log, cats = make_log([
        dict(x=60.0, y=12.0, speed=0.0),  # ego, off the road
        dict(x=30.0, y=0.0, speed=10.0),  # IDM agent
        dict(x=90.0, y=0.0, category=types.ObjectCategory.BARRIER, length=1.0, width=1.0),
        dict(x=20.0, y=3.5, speed=8.0),  # IDM agent in lane 1, nothing ahead
    ])
    state, outs = run(log, cats, road, ego_box(60.0, 12.0), 120)
    front = np.array([o.x[0, 1] + 2.25 for o in outs])
    assert front.max() <= 89.5 - 1.0 + 0.05
    np.testing.assert_allclose(outs[-1].x[0, 2], 90.0)  # the barrier replays its log
    speed = np.array([o.speed[0, 3] for o in outs])
    assert (np.diff(speed[:70]) > 0).all() and 12.0 < speed[69] < 15.0  # free road: to the limit


def test_agent_waits_at_a_red_connector_and_goes_on_green() -> None:
    road = junction_road()
    log, cats = make_log([dict(x=120.0, y=60.0, heading=np.pi / 2), dict(x=40.0, y=0.0, speed=10.0)])
    states = np.full((1, 1, T), types.TrafficLight.RED, np.int8)
    states[..., START + 100:] = types.TrafficLight.GREEN
    lights = (np.array([[road.lane_index["straight"]]]), states)
    _, outs = run(log, cats, road, ego_box(120.0, 60.0, np.pi / 2), 150, lights)
    front = np.array([o.x[0, 1] + 2.25 for o in outs])
    assert front[:99].max() <= 100.0 - 1.0 + 0.05  # held at the connector's start
    assert outs[98].speed[0, 1] < 1.0  # IDM creeps up to the line
    assert front[-1] > 105.0  # moving again after green, straight ahead
    np.testing.assert_allclose([o.y[0, 1] for o in outs], 0.0, atol=1e-9)


def test_agents_far_from_the_ego_leave_and_later_vehicles_never_spawn() -> None:
    road = straight_road()
    log, cats = make_log([
        dict(x=20.0, y=0.0),
        dict(x=130.0, y=3.5, speed=0.0),  # 110 m away: leaves at once
        dict(x=100.0, y=0.0, speed=12.0),  # 80 m, driving away: leaves after ~2 s
        dict(x=60.0, y=3.5, speed=5.0, first=START + 5),  # appears later: not spawned
        dict(x=40.0, y=3.5, category=types.ObjectCategory.PEDESTRIAN, speed=1.0, heading=np.pi / 2),
    ])
    _, outs = run(log, cats, road, ego_box(20.0, 0.0), 60)
    valid = np.array([o.valid[0] for o in outs])  # (steps, N)
    assert not valid[:, 0].any() and not valid[:, 1].any() and not valid[:, 3].any()
    gone = np.flatnonzero(~valid[:, 2])
    assert 10 < gone[0] < 40 and (~valid[gone[0]:, 2]).all()
    far = np.array([o.x[0, 2] for o in outs])[gone[0] - 1] - 20.0
    assert 98.0 < far <= 101.5
    np.testing.assert_allclose([o.y[0, 4] for o in outs], log.y[0, 4, START + 1:START + 61])


def test_unroutable_and_overlapping_vehicles_are_not_spawned() -> None:
    road = straight_road()
    log, cats = make_log([
        dict(x=20.0, y=0.0),
        dict(x=60.0, y=30.0),  # off every lane
        dict(x=60.0, y=0.4),  # kept
        dict(x=61.0, y=-0.4),  # overlaps the previous one once both are snapped
        dict(x=22.0, y=0.0),  # overlaps the ego
    ])
    state = agents.init_idm_agents(log, cats, [road], START)
    assert sorted(state.obj[state.active].tolist()) == [2]
    keep_all = agents.IDMAgentsConfig(drop_unroutable=False, drop_overlapping=False)
    state = agents.init_idm_agents(log, cats, [road], START, keep_all)
    assert sorted(state.obj[state.active].tolist()) == [2, 3, 4] and state.replayed[0, 1]


def test_batched_steps_equal_one_scenario_at_a_time() -> None:
    road = straight_road(3)
    rng = np.random.default_rng(3)
    logs, catss = [], []
    for b in range(4):
        objs = [dict(x=rng.uniform(0, 60), y=0.0, speed=rng.uniform(0, 10))]
        for _ in range(7):
            cat = rng.choice([types.ObjectCategory.VEHICLE] * 3 + [types.ObjectCategory.GENERIC_OBJECT])
            objs.append(dict(x=rng.uniform(0, 200), y=3.5 * rng.integers(0, 3), speed=rng.uniform(0, 14),
                             category=cat, first=int(rng.integers(0, START + 3))))
        log, cats = make_log(objs)
        logs.append(log)
        catss.append(cats)
    log = types.Trajectory(**{f: np.concatenate([getattr(l, f) for l in logs]) for f in
                              ("x", "y", "heading", "vx", "vy", "length", "width", "valid")})
    cats = np.concatenate(catss)
    ego_x = log.x[:, 0]
    states = np.full((4, 1, T), types.TrafficLight.UNKNOWN, np.int8)
    lights = np.full((4, 1), -1)

    def roll(lg, ct, idx):
        st = agents.init_idm_agents(lg, ct, [road] * len(idx), START)
        out = []
        for t in range(START, START + 50):
            box = np.stack([ego_x[idx, t], lg.y[:, 0, t], np.zeros(len(idx)), np.full(len(idx), 5.176),
                            np.full(len(idx), 2.297)], -1)
            st, o = agents.step_idm_agents(st, box, np.full(len(idx), 5.0), lg, t, lights[idx],
                                           states[idx], DT)
            out.append(np.stack([np.where(o.valid, o.x, np.nan), np.where(o.valid, o.y, np.nan),
                                 np.where(o.valid, o.vx, np.nan)], -1))
        return np.stack(out, 1)  # (B, steps, N, 3)

    batched = roll(log, cats, np.arange(4))
    for b in range(4):
        single = roll(log.map(lambda a: a[b:b + 1]), cats[b:b + 1], np.array([b]))
        np.testing.assert_allclose(batched[b:b + 1], single, atol=1e-9)
