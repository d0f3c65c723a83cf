"""Importers: real sample logs (skipped where absent) and tiny fixtures built in code."""

from __future__ import annotations

import json
import os
import pathlib
import pickle

import numpy as np
import pyarrow.feather
import pytest

from r2lpl.sim import types
from r2lpl.sim.importers import av2, common, scenarionet
from r2lpl.sim.importers import lanes as lanes_lib
from r2lpl.sim.importers import tracks as tracks_lib

import importer_fixtures as fx

REAL = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
C = types.ObjectCategory


def _real(sub: str) -> pathlib.Path:
    path = REAL / sub
    if not path.exists():
        pytest.skip(f"real sample logs not found at {path} (they are not part of the repository)")
    return path


@pytest.fixture(scope="module")
def av2_set():
    return av2.import_av2([_real("av2")])


@pytest.fixture(scope="module")
def nuscenes_set():
    return scenarionet.import_scenarionet([_real("nuscenes")])


@pytest.fixture(scope="module", params=["av2", "nuscenes"])
def real_set(request):
    return request.getfixturevalue(f"{request.param}_set")[0]


def _min_distance(points: np.ndarray, lanes: list[types.Lane]) -> np.ndarray:
    return np.min([lanes_lib.project_to_polyline(points, ln.centerline)[0] for ln in lanes], axis=0)


# ------------------------------------------------------------------ real sample logs
def test_each_av2_sample_folder_imports(av2_set):
    scenario_set, rejected = av2_set
    assert rejected == []
    assert sorted(s.scenario_id[:12] for s in scenario_set.scenarios) == [
        "av2-0a1e6f0a", "av2-7fab2350", "av2-adcf7d18"]
    assert all(s.source == "av2" and s.map_id in scenario_set.maps for s in scenario_set.scenarios)


def test_each_nuscenes_pickle_imports(nuscenes_set):
    scenario_set, rejected = nuscenes_set
    assert rejected == []
    assert sorted(s.scenario_id for s in scenario_set.scenarios) == [
        f"nuscenes-scene-{n}" for n in ("0061", "0103", "0553", "0655", "0757")]


def test_real_ego_is_first_and_valid_at_every_step(real_set):
    for s in real_set.scenarios:
        assert s.categories[0] == C.EGO and (s.categories[1:] != C.EGO).all()
        assert s.tracks.valid[0].all() and s.tracks.shape == (s.num_objects, s.num_steps)
        assert s.tracks.length[0, 0] > s.tracks.width[0, 0] > 1.5


def test_real_scenarios_are_on_the_tenth_second_grid_with_two_seconds_history(real_set):
    for s in real_set.scenarios:
        assert s.dt == 0.1 and s.current_step == 20 and s.num_steps >= 100
        assert np.isfinite(s.tracks.xy[s.tracks.valid]).all()


def test_real_logged_ego_drive_lies_on_connected_route_lanes(real_set):
    for s in real_set.scenarios:
        lanes = {ln.lane_id: ln for ln in real_set.maps[s.map_id].lanes}
        route = [lanes[i] for i in s.route_lane_ids]
        d = _min_distance(s.tracks.xy[0], route)
        assert np.mean(d < 3.0) > 0.9 and d.max() < 5.0, s.scenario_id
        for a, b in zip(route, route[1:]):
            assert b.lane_id in a.successors + [a.left_neighbor, a.right_neighbor], s.scenario_id


def test_real_moving_vehicle_boxes_lie_near_lane_centrelines(real_set):
    # checks the ego-frame -> map-frame transform of sensor boxes (a wrong one puts them metres off)
    for s in real_set.scenarios:
        moving = s.tracks.valid & (s.tracks.speed > 2.0) & (s.categories == C.VEHICLE)[:, None]
        d = _min_distance(s.tracks.xy[moving], real_set.maps[s.map_id].lanes)
        assert moving.sum() > 20 and np.median(d) < 3.0, s.scenario_id


def test_real_box_headings_agree_with_their_motion(real_set):
    for s in real_set.scenarios:
        moving = s.tracks.valid & (s.tracks.speed > 3.0)
        moving[1:] &= (s.categories[1:] == C.VEHICLE)[:, None]
        if moving.sum() < 20:
            continue
        motion = np.arctan2(s.tracks.vy[moving], s.tracks.vx[moving])
        assert np.median(lanes_lib.angle_diff(motion, s.tracks.heading[moving])) < 0.1, s.scenario_id


def test_real_metadata_keeps_source_paths_ids_and_licence(real_set):
    for s in real_set.scenarios:
        assert s.metadata["licence"] == "CC BY-NC-SA 4.0"
        assert all(pathlib.Path(p).exists() for p in s.metadata["source_paths"])
        assert s.metadata["source_ids"] and s.scenario_type == "unknown"
        json.dumps(s.metadata)


@pytest.mark.parametrize("source", ["av2", "nuscenes"])
def test_real_log_replay_with_the_lqr_tracker_stays_on_the_log_and_scores_85(source, request):
    """Issue 15: the expert's logs replayed through the devkit's LQR (NR) score >= 85 per source:
    the plan starts at the logged pose now, so a drifting ego is pulled back to its log."""
    from r2lpl.sim import maps, runner
    from r2lpl.sim import registry

    scenario_set = request.getfixturevalue(f"{source}_set")[0]
    road_maps = {k: maps.RoadMap(v) for k, v in scenario_set.maps.items()}
    batch = runner.make_batch(scenario_set.scenarios, road_maps)
    res = runner.simulate(batch, registry.make_planner("log-replay"), runner.SimConfig(controller="lqr", agents="log"))
    assert res.metrics.score.mean() >= 0.85, res.metrics.score
    for name in ("no_ego_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance"):
        assert res.metrics.values[name].min() == 1.0, name
    m = res.simulated
    lateral = (-(res.ego.x - batch.log.x) * np.sin(batch.log.heading)
               + (res.ego.y - batch.log.y) * np.cos(batch.log.heading))[:, 0][m]
    assert np.abs(lateral).max() < 2.0  # before the fix: 8.1 m (AV2 7fab2350), 1.0 m (nuScenes 0655)


def test_av2_map_has_connectors_areas_and_only_same_direction_neighbours(av2_set):
    for m in av2_set[0].maps.values():
        kinds = {a.kind for a in m.areas}
        assert {"drivable_area", "crosswalk"} <= kinds
        assert any(ln.kind == "lane_connector" for ln in m.lanes)
        by_id = {ln.lane_id: ln for ln in m.lanes}
        for ln in m.lanes:
            assert ln.speed_limit is None and len(ln.left_boundary) >= 2
            for n in (ln.left_neighbor, ln.right_neighbor):
                if n is not None:
                    d0, d1 = ln.centerline[-1] - ln.centerline[0], by_id[n].centerline[-1] - by_id[n].centerline[0]
                    assert d0 @ d1 > 0


def test_nuscenes_lane_graph_is_inferred_and_ego_size_unswapped(nuscenes_set):
    for s in nuscenes_set[0].scenarios:
        lanes = nuscenes_set[0].maps[s.map_id].lanes
        assert np.mean([bool(ln.successors) for ln in lanes]) > 0.5
        assert all(ln.speed_limit is None and ln.width for ln in lanes)
        assert s.tracks.length[0, 0] == pytest.approx(4.08)
        # the converter's velocities are 0 at the end; re-derived ones follow the motion
        step_speed = np.hypot(*np.diff(s.tracks.xy[0, -3:], axis=0).T) / s.dt
        assert s.tracks.speed[0, -1] == pytest.approx(step_speed[-1], abs=0.5)


def test_real_sets_round_trip_through_the_scenario_set_format(av2_set, nuscenes_set, tmp_path):
    fmt = pytest.importorskip("r2lpl.sim.format")
    merged = types.ScenarioSet(av2_set[0].scenarios + nuscenes_set[0].scenarios,
                               {**av2_set[0].maps, **nuscenes_set[0].maps})
    fmt.write_scenario_set(merged, tmp_path)
    back, skipped = fmt.read_scenario_set(tmp_path)
    assert skipped == [] and len(back) == len(merged)
    for s in merged.scenarios:
        b = back.by_id(s.scenario_id)
        idx = [b.track_ids.index(t) for t in s.track_ids]
        assert b.track_ids[0] == s.track_ids[0] and b.route_lane_ids == s.route_lane_ids
        np.testing.assert_array_equal(b.categories[idx], s.categories)
        for field in ("x", "y", "heading", "vx", "vy", "length", "width", "valid"):
            np.testing.assert_array_equal(getattr(b.tracks, field)[idx], getattr(s.tracks, field))


# ------------------------------------------------------------------ AV2 fixtures
def test_av2_forecasting_fixture_imports_with_default_box_sizes(tmp_path):
    folder = fx.forecasting_folder(tmp_path)
    scenario_set, rejected = av2.import_av2([folder])
    assert rejected == []
    (s,) = scenario_set.scenarios
    assert s.scenario_id == "av2-abc-1" and s.map_id == "av2-abc-1" and s.num_steps == 60
    assert s.track_ids == ["AV", "17", "23"] and list(s.categories) == [C.EGO, C.VEHICLE, C.PEDESTRIAN]
    np.testing.assert_allclose(s.tracks.length[1:, 0], [4.5, 0.6])
    assert "default" in s.metadata["box_sizes"]["source"]
    # the AV pose is the rear axle: the box centre lies ahead of it
    assert s.tracks.x[0, 0] == pytest.approx(-40.0 + av2.EGO_REAR_AXLE_TO_CENTRE_M)
    assert s.route_lane_ids == ["1", "2"]
    m = scenario_set.maps[s.map_id]
    assert [ln.kind for ln in m.lanes] == ["lane", "lane_connector"]
    assert m.lanes[1].predecessors == ["1"]  # made mutual from lane 1's successors
    centre = m.lanes[0].centerline  # mid-line of the boundaries, resampled every ~1 m
    np.testing.assert_allclose(centre[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(centre[[0, -1], 0], [-50.0, 20.0])
    assert m.lanes[0].width == pytest.approx(3.5)
    assert sorted(a.kind for a in m.areas) == ["crosswalk", "drivable_area"]


def test_av2_forecasting_missing_column_names_file_and_column(tmp_path):
    folder = fx.forecasting_folder(tmp_path, drop="heading")
    scenario_set, rejected = av2.import_av2([folder])
    assert len(scenario_set) == 0 and len(rejected) == 1
    assert "scenario_abc-1.parquet" in rejected[0] and "'heading'" in rejected[0]


def test_av2_forecasting_nan_coordinate_names_track_timestep_and_field(tmp_path):
    folder = fx.forecasting_folder(tmp_path, nan_at=65)
    with pytest.raises(common.SourceError, match=r"scenario_abc-1\.parquet: row 65 \(track 17, timestep 5\): "
                                                 r"field 'position_y': NaN"):
        av2.import_log(folder)


def test_av2_map_lane_without_boundary_names_the_lane_segment(tmp_path):
    folder = fx.forecasting_folder(tmp_path)
    bad = fx.lane_json(1, -50.0, 20.0)
    del bad["right_lane_boundary"]
    fx.write_map(folder / "log_map_archive_abc-1.json", lane_segments={"1": bad})
    with pytest.raises(common.SourceError, match=r"lane_segment 1: field 'right_lane_boundary': missing"):
        av2.import_log(folder)


@pytest.mark.parametrize("name", ["annotations.feather", "annotations_with_ego.feather"])
def test_av2_sensor_boxes_are_moved_from_ego_frame_to_city_frame(tmp_path, name):
    scenario_set, rejected = av2.import_av2([fx.sensor_folder(tmp_path, name)])
    assert rejected == []
    (s,) = scenario_set.scenarios
    assert s.scenario_id == "av2-11111111-2222-3333-4444-555555555555" and s.num_steps == 60
    assert s.track_ids == ["ego", "car", "cone"]
    assert list(s.categories) == [C.EGO, C.VEHICLE, C.TRAFFIC_CONE]
    t = np.arange(60) * 0.1
    tr = s.tracks
    np.testing.assert_allclose(tr.y[0], -40.0 + 5.0 * t + av2.EGO_REAR_AXLE_TO_CENTRE_M, atol=0.02)
    np.testing.assert_allclose(tr.x[1], 0.0, atol=1e-6)  # 10 m ahead of a north-facing ego
    np.testing.assert_allclose(tr.y[1], -30.0 + 5.0 * t, atol=0.02)
    np.testing.assert_allclose(tr.heading[:2], np.pi / 2, atol=1e-6)
    np.testing.assert_allclose(tr.xy[2], np.tile([2.0, 0.0], (60, 1)), atol=0.02)  # parked cone
    np.testing.assert_allclose(tr.vy[:2], 5.0, atol=0.05)
    np.testing.assert_allclose(tr.speed[2], 0.0, atol=0.05)
    np.testing.assert_allclose(tr.length[1], 4.0)
    assert s.route_lane_ids == ["5"]
    np.testing.assert_allclose(scenario_set.maps[s.map_id].lanes[0].centerline[:, 0], 0.0, atol=1e-9)


def test_av2_folder_of_logs_is_searched_and_each_bad_one_reported(tmp_path):
    fx.forecasting_folder(tmp_path / "logs", log="good-1")
    bad = fx.forecasting_folder(tmp_path / "logs" / "deeper", log="bad-2")
    (bad / "log_map_archive_bad-2.json").unlink()
    scenario_set, rejected = av2.import_av2([tmp_path / "logs", tmp_path / "missing"])
    assert [s.scenario_id for s in scenario_set.scenarios] == ["av2-good-1"]
    assert len(rejected) == 2
    assert rejected[0].startswith(str(bad)) and "no AV2 map" in rejected[0]
    assert rejected[1] == f"{tmp_path / 'missing'}: does not exist"


def test_av2_sensor_pose_file_without_a_column_is_rejected_by_name(tmp_path):
    folder = fx.sensor_folder(tmp_path)
    pose = folder / "city_SE3_egovehicle.feather"
    pyarrow.feather.write_feather(pyarrow.feather.read_table(pose).drop_columns(["qz"]), pose)
    (tmp_path / "empty").mkdir()
    scenario_set, rejected = av2.import_av2([folder, tmp_path / "empty"])
    assert len(scenario_set) == 0
    assert rejected[0] == f"{pose}: table: field 'qz': missing column(s) qz"
    assert rejected[1].startswith(f"{tmp_path / 'empty'}: no AV2 scenario")


# ------------------------------------------------------------------ ScenarioNet fixtures
def test_scenarionet_fixture_imports_with_inferred_lane_graph_and_lights(tmp_path):
    scenario_set, rejected = scenarionet.import_scenarionet([fx.write_pickle(tmp_path, fx.scenarionet_dict())])
    assert rejected == []
    (s,) = scenario_set.scenarios
    assert s.scenario_id == "nuscenes-scene-0001" and s.source == "nuscenes" and s.num_steps == 50
    assert s.track_ids == ["ego", "car"] and s.tracks.length[0, 0] == pytest.approx(4.08)
    assert s.tracks.x[0, 0] == pytest.approx(scenarionet.EGO_REAR_AXLE_TO_CENTRE_M["nuscenes"])
    lanes = {ln.lane_id: ln for ln in scenario_set.maps[s.map_id].lanes}
    assert lanes["lane-a"].successors == ["lane-b"] and lanes["lane-b"].predecessors == ["lane-a"]
    assert lanes["lane-a"].kind == "lane" and lanes["lane-b"].kind == "lane_connector"
    assert lanes["lane-a"].width == pytest.approx(3.0) and lanes["lane-b"].speed_limit is None
    assert s.route_lane_ids == ["lane-a", "lane-b"]
    lights = s.traffic_lights["lane-b"]
    assert (lights[:20] == types.TrafficLight.RED).all() and (lights[20:] == types.TrafficLight.GREEN).all()


def test_scenarionet_two_hertz_source_is_resampled_to_ten_hertz(tmp_path):
    scenario_set, rejected = scenarionet.import_scenarionet(
        [fx.write_pickle(tmp_path, fx.scenarionet_dict(num_steps=10, sample_rate=0.5))])
    (s,) = scenario_set.scenarios
    assert rejected == [] and s.num_steps == 46 and s.tracks.valid[0].all()
    np.testing.assert_allclose(np.diff(s.tracks.x[0]), 0.5, atol=1e-9)  # 5 m/s * 0.1 s


@pytest.mark.parametrize("where, key", [((), "tracks"), (("tracks", "car", "state"), "heading"),
                                        (("metadata",), "sdc_id")])
def test_scenarionet_missing_key_names_file_record_and_key(tmp_path, where, key):
    data = fx.scenarionet_dict()
    node = data
    for k in where:
        node = node[k]
    del node[key]
    scenario_set, rejected = scenarionet.import_scenarionet([fx.write_pickle(tmp_path, data)])
    assert len(scenario_set) == 0 and len(rejected) == 1
    assert rejected[0].startswith(str(tmp_path / "scene-0001.pkl")) and f"field '{key}'" in rejected[0]


def test_scenarionet_nan_position_names_track_and_step(tmp_path):
    data = fx.scenarionet_dict()
    data["tracks"]["car"]["state"]["position"][7, 1] = np.nan
    with pytest.raises(common.SourceError, match=r"scene-0001\.pkl: track car step 7: field 'state.position': NaN"):
        scenarionet.import_pickle(fx.write_pickle(tmp_path, data))


class _Evil:
    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    path = fx.write_pickle(tmp_path, {"tracks": _Evil(marker)}, name="evil.pkl")
    with pytest.raises(scenarionet.RefusedGlobalError, match=r"evil\.pkl: refused global (posix|nt|os)\.system"):
        scenarionet.restricted_load(path)
    scenario_set, rejected = scenarionet.import_scenarionet([tmp_path])
    assert len(scenario_set) == 0 and "refused global" in rejected[0]
    assert not marker.exists()


def test_pickle_reaching_for_builtins_eval_is_refused(tmp_path):
    class Eval:
        def __reduce__(self):
            return eval, ("1 + 1",)

    with pytest.raises(scenarionet.RefusedGlobalError, match=r"builtins\.eval"):
        scenarionet.restricted_load(fx.write_pickle(tmp_path, [Eval()], name="eval.pkl"))


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_restricted_load_reads_numpy_arrays_and_builtin_containers(tmp_path, protocol):
    obj = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": {1, 2}, "t": (np.float64(1.5), [b"x"]),
           "f": frozenset({"k"}), "i": np.int64(3)}
    back = scenarionet.restricted_load(fx.write_pickle(tmp_path, obj, protocol=protocol))
    np.testing.assert_array_equal(back["a"], obj["a"])
    assert back["s"] == {1, 2} and back["t"][0] == 1.5 and back["f"] == frozenset({"k"}) and back["i"] == 3


def test_restricted_load_names_a_truncated_file(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(fx.scenarionet_dict())[:100])
    with pytest.raises(common.SourceError, match=r"cut\.pkl: not a readable pickle"):
        scenarionet.restricted_load(path)


# ------------------------------------------------------------------ shared helpers
def test_mid_line_of_unequal_boundaries_is_resampled_by_arc_length():
    left = np.array([[0.0, 2.0], [10.0, 2.0]])
    right = np.array([[0.0, -2.0], [3.0, -2.0], [4.0, -2.0], [10.0, -2.0]])
    mid = lanes_lib.mid_line(left, right)
    np.testing.assert_allclose(mid[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(mid[[0, -1], 0], [0.0, 10.0])


def test_lane_graph_inference_needs_nearby_ends_and_agreeing_headings():
    mk = lambda i, pts: types.Lane(i, "lane", "", np.array(pts, float), np.zeros((0, 2)), np.zeros((0, 2)))  # noqa: E731
    lanes = lanes_lib.infer_lane_graph([mk("a", [[0, 0], [10, 0]]), mk("b", [[11, 0], [20, 0]]),
                                     mk("c", [[10, 0.5], [10, 10]]), mk("d", [[13, 0], [20, 0]])])
    assert lanes[0].successors == ["b"] and lanes[1].predecessors == ["a"]


def test_neighbours_are_parallel_same_direction_lanes_a_lane_width_aside():
    mk = lambda i, pts: types.Lane(i, "lane", "", np.array(pts, float), np.zeros((0, 2)), np.zeros((0, 2)))  # noqa: E731
    lanes = lanes_lib.assign_roadblocks(lanes_lib.infer_neighbours([
        mk("mid", [[0, 0], [30, 0]]), mk("left", [[0, 3.5], [30, 3.5]]),
        mk("oncoming", [[30, -3.5], [0, -3.5]])]))
    assert (lanes[0].left_neighbor, lanes[0].right_neighbor) == ("left", None)
    assert lanes[1].right_neighbor == "mid" and lanes[2].left_neighbor is None
    assert lanes[0].roadblock_id == lanes[1].roadblock_id != lanes[2].roadblock_id


def test_route_follows_the_drive_and_bridges_skipped_lanes_along_successors():
    mk = lambda i, pts, succ=(): types.Lane(i, "lane", "", np.array(pts, float), np.zeros((0, 2)),  # noqa: E731
                                            np.zeros((0, 2)), successors=list(succ))
    lanes = [mk("a", [[0, 0], [20, 0]], ["b", "turn"]), mk("b", [[20, 0], [20.5, 0]], ["c"]),
             mk("c", [[20.5, 0], [60, 0]]), mk("turn", [[20, 0], [30, 10]]), mk("back", [[60, 0.5], [0, 0.5]])]
    xy = np.stack([np.linspace(1, 55, 30), np.zeros(30)], -1)  # no pose is nearest to the short "b"
    assert lanes_lib.route_from_ego(lanes, xy, np.zeros(30)) == ["a", "b", "c"]
    assert lanes_lib._bridge_gaps(["a", "c"], {ln.lane_id: ln for ln in lanes}) == ["a", "b", "c"]


def test_velocity_from_positions_recovers_constant_velocity_per_valid_run():
    t = np.arange(30) * 0.1
    valid = np.ones(30, bool)
    valid[12] = False
    vx, vy = tracks_lib.velocity_from_positions(3.0 * t, -1.0 * t, valid)
    np.testing.assert_allclose(vx[valid], 3.0, atol=1e-9)
    np.testing.assert_allclose(vy[valid], -1.0, atol=1e-9)


def test_ego_position_jumps_flag_a_teleporting_step_only():
    xy = np.stack([np.arange(40) * 0.8, np.zeros(40)], -1)  # 8 m/s
    xy[30:] += [1.0, 0.0]  # a 1 m jump between steps 29 and 30
    assert tracks_lib.ego_position_jumps(xy, np.zeros(40)).tolist() == [30]


def test_interpolate_to_grid_leaves_long_gaps_invalid():
    t_src = np.array([0.0, 0.1, 0.2, 0.9, 1.0])
    values, valid = tracks_lib.interpolate_to_grid(t_src, t_src[:, None] * 2.0, np.arange(11) * 0.1)
    assert valid.tolist() == [True] * 3 + [False] * 6 + [True] * 2
    np.testing.assert_allclose(values[valid, 0], 2.0 * np.arange(11)[valid] * 0.1)


# ------------------------------------------------------------------ ego-pose smoothing
def _second_difference_accel(x: np.ndarray, y: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """(T-2,) finite-difference acceleration magnitudes [m/s^2] of a (T,) track."""
    return np.hypot(np.diff(x, 2), np.diff(y, 2)) / dt**2


def test_smooth_poses_removes_along_track_jitter_and_keeps_the_drive():
    t = np.arange(200) * 0.1  # 20 s: 5 m/s accelerating at 1 m/s^2 on a 100 m radius arc
    arc = 5.0 * t + 0.5 * t**2
    true_x, true_y, true_h = 100.0 * np.sin(arc / 100.0), 100.0 * (1 - np.cos(arc / 100.0)), arc / 100.0
    jitter = np.random.default_rng(0).normal(0.0, 0.04, len(t))  # 4 cm along the track, as nuScenes
    x, y = true_x + jitter * np.cos(true_h), true_y + jitter * np.sin(true_h)
    assert _second_difference_accel(x, y).max() > 15.0  # what comfort would see raw
    sx, sy, sh = tracks_lib.smooth_poses(x, y, true_h, np.ones(len(t), bool), window_s=3.0)
    # 1 m/s^2 along the arc plus v^2 / R across it, up to 6.25 m/s^2 at 25 m/s
    expect = np.hypot(1.0, (5.0 + t[1:-1]) ** 2 / 100.0)
    assert np.abs(_second_difference_accel(sx, sy) - expect).max() < 1.0
    err = np.hypot(sx - true_x, sy - true_y)
    assert err.max() < 0.04 and np.sqrt(np.mean(err**2)) < 0.015  # the jitter: 4 cm standard deviation
    np.testing.assert_allclose(sh, true_h, atol=1e-9)  # a quadratic heading is fitted exactly


def test_smooth_poses_fits_each_valid_run_alone_and_zero_window_returns_the_inputs():
    x = np.r_[np.zeros(40), np.full(40, 100.0)]  # two runs 100 m apart, split by an invalid step
    valid = np.ones(80, bool)
    valid[40] = False
    sx, _, _ = tracks_lib.smooth_poses(x, np.zeros(80), np.zeros(80), valid, window_s=3.0)
    np.testing.assert_allclose(sx[valid], x[valid], atol=1e-9)  # no run leaks into the other
    raw = (x, np.zeros(80), np.zeros(80))
    assert all(a is b for a, b in zip(tracks_lib.smooth_poses(*raw, valid, window_s=0.0), raw))


def _jittery_ego_pickle(tmp_path) -> tuple[pathlib.Path, dict]:
    data = fx.scenarionet_dict(num_steps=50)
    pos = data["tracks"]["ego"]["state"]["position"]
    pos[:, 0] += np.random.default_rng(1).normal(0.0, 0.04, len(pos))
    return fx.write_pickle(tmp_path, data), data


def test_scenarionet_ego_smoothing_zero_keeps_the_source_poses_byte_identical(tmp_path):
    path, data = _jittery_ego_pickle(tmp_path)
    state = data["tracks"]["ego"]["state"]
    src_x, src_y = tracks_lib.shift_forward(state["position"][:, 0], state["position"][:, 1], state["heading"],
                                        scenarionet.EGO_REAR_AXLE_TO_CENTRE_M["nuscenes"])
    raw, = scenarionet.import_scenarionet([path], ego_smoothing_s=0.0)[0].scenarios
    assert raw.tracks.x[0].tobytes() == src_x.tobytes() and raw.tracks.y[0].tobytes() == src_y.tobytes()
    assert raw.tracks.heading[0].tobytes() == np.asarray(state["heading"], np.float64).tobytes()
    assert raw.metadata["ego_smoothing"].startswith("none")
    smooth, = scenarionet.import_scenarionet([path])[0].scenarios  # nuScenes: smoothed by default
    assert "Savitzky-Golay" in smooth.metadata["ego_smoothing"] and "3 s window" in smooth.metadata["ego_smoothing"]
    assert _second_difference_accel(smooth.tracks.x[0], smooth.tracks.y[0]).max() < 0.2 * \
        _second_difference_accel(raw.tracks.x[0], raw.tracks.y[0]).max()
    np.testing.assert_array_equal(smooth.tracks.x[1], raw.tracks.x[1])  # other tracks as logged


def test_scenarionet_ego_smoothing_refuses_a_negative_window(tmp_path):
    with pytest.raises(ValueError, match="ego_smoothing_s must be a window in seconds >= 0"):
        scenarionet.import_scenarionet([tmp_path], ego_smoothing_s=-1.0)
