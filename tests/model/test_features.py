"""Scene features: ego frame, invariance to a rigid transform, batching, masks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely.affinity

from r2lpl.model import features
from r2lpl.sim import maps, planners, runner, types

import scenes

CFG = features.FeatureConfig(max_agents=6, max_lanes=12, points_per_lane=8, max_static=3)
Cat = types.ObjectCategory


def rich_map(map_id: str = "rich") -> types.MapData:
    """Two straight lanes along +x, a curved connector off lane1 (no speed limit) and an area."""
    data = scenes.straight_map(map_id, length_m=200.0)
    a = np.linspace(0.0, np.pi / 2, 12)
    arc = np.stack([200.0 + 30.0 * np.sin(a), 3.5 + 30.0 * (1 - np.cos(a))], 1)
    half = 1.75
    data.lanes.append(types.Lane("conn", "lane_connector", "rb1", arc, np.zeros((0, 2)), np.zeros((0, 2)),
                                 width=2 * half, speed_limit=None, predecessors=["lane1"]))
    data.lanes[1].successors.append("conn")
    data.areas.append(types.MapArea("d0", "drivable_area", shapely.box(-5, -3, 210, 8)))
    return data


def rich_scenario(scenario_id: str = "r0", map_id: str = "rich", seed: int = 0, num_steps: int = 26
                  ) -> types.Scenario:
    rng = np.random.default_rng(seed)
    others = [dict(x=20.0 + rng.uniform(5, 50), y=3.5 * rng.integers(0, 2) + rng.uniform(-0.3, 0.3),
                   speed=rng.uniform(2, 12), heading=rng.uniform(-0.1, 0.1)) for _ in range(7)]
    others += [dict(x=35.0, y=-2.5, speed=1.2, heading=np.pi / 2, length=0.6, width=0.6,
                    category=Cat.PEDESTRIAN),
                dict(x=44.0, y=6.0, speed=4.0, length=1.8, width=0.7, category=Cat.BICYCLE),
                dict(x=30.5, y=1.9, length=0.4, width=0.4, category=Cat.TRAFFIC_CONE),
                dict(x=52.0, y=-1.9, length=3.0, width=0.5, heading=0.3, category=Cat.BARRIER),
                dict(x=300.0, y=0.0, length=4.0, width=2.0)]  # far away: outside every radius
    s = scenes.straight_scenario(scenario_id, speed_mps=6.0 + seed, num_steps=num_steps,
                                 map_id=map_id, others=others)
    s.tracks.valid[3, :12] = False  # a track that appears mid-history
    s.traffic_lights = {"lane1": np.full(num_steps, types.TrafficLight.RED, np.int8)}
    s.route_lane_ids = ["lane1", "conn"]
    return s


def first_observation(scenarios: list[types.Scenario], map_data: dict[str, types.MapData],
                      road_maps: dict | None = None) -> planners.Observation:
    """The runner's observation at the first simulated step (its real construction)."""
    road_maps = road_maps or {k: maps.RoadMap(v) for k, v in map_data.items()}
    return runner.first_observation(runner.make_batch(scenarios, road_maps))


def transform_map(data: types.MapData, angle: float, shift: np.ndarray) -> types.MapData:
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])

    def pts(p):
        return p @ rot.T + shift if len(p) else p
    lanes = [dataclasses.replace(l, centerline=pts(l.centerline), left_boundary=pts(l.left_boundary),
                                 right_boundary=pts(l.right_boundary), successors=list(l.successors),
                                 predecessors=list(l.predecessors)) for l in data.lanes]
    areas = [dataclasses.replace(a, geometry=shapely.affinity.affine_transform(
        a.geometry, [c, -s, s, c, shift[0], shift[1]])) for a in data.areas]
    return types.MapData(data.map_id, lanes, areas)


def transform_scenario(sc: types.Scenario, angle: float, shift: np.ndarray) -> types.Scenario:
    c, s = np.cos(angle), np.sin(angle)
    t = sc.tracks
    tr = dataclasses.replace(
        t, x=c * t.x - s * t.y + shift[0], y=s * t.x + c * t.y + shift[1],
        heading=types.wrap_angle(t.heading + angle), vx=c * t.vx - s * t.vy, vy=s * t.vx + c * t.vy)
    return dataclasses.replace(sc, tracks=tr)


def assert_same(a: features.SceneFeatures, b: features.SceneFeatures, atol: float = 0.0) -> None:
    for k in a.field_names():
        x, y = getattr(a, k), getattr(b, k)
        assert x.shape == y.shape and x.dtype == y.dtype, k
        if atol and x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, atol=atol, rtol=0, err_msg=k)
        else:
            np.testing.assert_array_equal(x, y, err_msg=k)


@pytest.fixture(scope="module")
def obs() -> planners.Observation:
    return first_observation([rich_scenario("r0", seed=0), rich_scenario("r1", seed=1)],
                             {"rich": rich_map()})


def test_shapes_dtypes_and_ego_frame(obs) -> None:
    f = features.build_features(obs, CFG)
    b, t = 2, CFG.history_frames
    assert f.ego_history.shape == (b, t, features.MOTION_DIM) and f.ego_history.dtype == np.float32
    assert f.agents.shape == (b, CFG.max_agents, t, features.MOTION_DIM)
    assert f.lanes.shape == (b, CFG.max_lanes, CFG.points_per_lane, features.LANE_POINT_DIM)
    assert f.static.shape == (b, CFG.max_static, features.STATIC_DIM)
    assert f.agent_type.dtype == np.int64 and f.lane_valid.dtype == bool
    # the ego box centre now is 1.461 m ahead of the rear axle, heading along +x
    np.testing.assert_allclose(f.ego_history[:, -1, :4], [[types.EGO.rear_axle_to_center_m, 0, 1, 0]] * 2,
                               atol=1e-4)
    assert f.ego_history_mask.all()  # 2 s of history are logged
    # nearest agent first; padded rows are zero and masked
    d = np.hypot(f.agents[:, :, -1, 0], f.agents[:, :, -1, 1])
    for row, ok in zip(d, f.agent_valid):
        assert (np.diff(row[ok]) >= -1e-5).all() and ok[:ok.sum()].all()  # valid rows first
    assert not f.agents[~f.agents_mask].any()
    types_seen = set(f.agent_type[f.agent_valid].tolist())
    assert {0, 1, 2} <= types_seen  # vehicle, pedestrian, bicycle
    assert sorted(f.static_type[0][f.static_valid[0]].tolist()) == [0, 1]  # cone, barrier
    # route = lane1 (y = 3.5 m, left of the ego), which carries the red light; lane0 neither
    valid = f.lane_valid
    on_lane1 = np.abs(f.lanes[..., 1].mean(-1) - 3.5) < 0.5
    assert valid.sum() > 4 and (on_lane1 | (np.abs(f.lanes[..., 1].mean(-1)) < 0.5))[valid].all()
    np.testing.assert_array_equal(f.lane_route, on_lane1 & valid)
    np.testing.assert_array_equal(f.lane_light, np.where(on_lane1 & valid, 1 + types.TrafficLight.RED, 0))
    assert f.lane_speed_limit_valid[valid].all() and not f.lane_connector[valid].any()
    np.testing.assert_allclose(f.lane_speed_limit[valid], 15.0)
    assert (np.hypot(f.lanes[..., 0], f.lanes[..., 1]).min(-1)[valid] <= CFG.lane_radius_m).all()
    assert not f.lanes[~valid].any()


def test_late_track_and_far_objects_are_masked(obs) -> None:
    f = features.build_features(obs, features.FeatureConfig())
    # 12 objects within range plus the far one: all 12 seen, the far one never
    assert f.agent_valid.sum(1).tolist() == [9, 9] and f.static_valid.sum(1).tolist() == [2, 2]
    partly = f.agents_mask.any(-1) & ~f.agents_mask.all(-1)
    assert partly.sum(1).tolist() == [1, 1]


def test_features_invariant_to_rigid_transform() -> None:
    scen = [rich_scenario("r0", seed=0), rich_scenario("r1", seed=1)]
    base = features.build_features(first_observation(scen, {"rich": rich_map()}), CFG)
    angle, shift = 2.1, np.array([1234.5, -987.25])
    moved_scen = [transform_scenario(s, angle, shift) for s in scen]
    moved = features.build_features(
        first_observation(moved_scen, {"rich": transform_map(rich_map(), angle, shift)}), CFG)
    assert_same(base, moved, atol=1e-5)


def test_batched_build_equals_per_scenario_builds() -> None:
    data = {"rich": rich_map(), "other": rich_map("other")}
    road_maps = {k: maps.RoadMap(v) for k, v in data.items()}
    scen = [rich_scenario("r0", seed=0), rich_scenario("r1", map_id="other", seed=1, num_steps=30),
            scenes.straight_scenario("s2", map_id="rich", num_steps=26)]
    whole = features.build_features(first_observation(scen, data, road_maps), CFG)
    parts = [features.build_features(first_observation([s], data, road_maps), CFG) for s in scen]
    # other batch shapes: numpy's vectorised loops may round other array lengths differently on
    # some CPUs, and a float64 difference of one bit can move a float32 feature by one step
    # (6e-8 relative: 4e-6 m at 60 m), so floats agree within 1e-5 absolute; the rest exactly
    assert_same(whole, features.SceneFeatures.concat(parts), atol=1e-5)
    assert_same(whole.take(np.array([1])), parts[1], atol=1e-5)


def test_storage_round_trip_and_torch(obs) -> None:
    f = features.build_features(obs, CFG)
    back = features.SceneFeatures.from_numpy_dict(f.to_numpy_dict())
    assert_same(f, back)
    t = f.to_torch()
    assert_same(f, features.SceneFeatures.from_numpy_dict(t.to_numpy_dict()))
    with pytest.raises(ValueError, match="missing field"):
        features.SceneFeatures.from_numpy_dict({"lanes": f.lanes})


def test_lane_pieces_cached_per_map(obs) -> None:
    road = obs.maps[0]
    assert features.lane_pieces(road, CFG) is features.lane_pieces(road, CFG)
    pieces = features.lane_pieces(road, CFG)
    # 200 m lanes -> 10 pieces each; the 47 m arc -> 2 pieces
    assert len(pieces.lane) == 10 + 10 + 2
