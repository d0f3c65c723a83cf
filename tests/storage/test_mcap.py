"""MCAP drive logs: exact round trip, Foxglove scene topics, determinism, refusals, the CLI."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pyarrow
import pyarrow.ipc
import pytest
import shapely
from mcap import reader as mcap_reader
from mcap_protobuf import decoder as mcap_decoder
from typer.testing import CliRunner

from r2lpl.pipeline import cli
from r2lpl.sim import evaluation, maps, mcap_export, runner, types
from r2lpl.sim import registry
from r2lpl.sim import format as fmt
from r2lpl.storage import drive_log, mcap_log

from scenes import straight_map, straight_scenario, straight_set


def _boxes(shape, rng, dtype=np.float64) -> drive_log.Boxes:
    return drive_log.Boxes(
        x=rng.normal(size=shape).astype(dtype), y=rng.normal(size=shape).astype(dtype),
        heading=rng.uniform(-3, 3, shape).astype(dtype), length=np.full(shape, 4.5, dtype),
        width=np.full(shape, 2.0, dtype), valid=rng.random(shape) > 0.2)


def _log(t: int = 12, n: int = 3, h: int = 5, seed: int = 0) -> drive_log.DriveLog:
    """A small hand-made drive: random values, one float32 field, a polygon with a hole."""
    rng = np.random.default_rng(seed)
    line = np.stack([np.linspace(0, 50, 11), np.zeros(11)], 1)
    square = np.array([[0, -5], [50, -5], [50, 5], [0, 5], [0, -5]], float)
    hole = np.array([[20, -1], [30, -1], [30, 1], [20, 1], [20, -1]], float)
    layers = drive_log.MapLayers(
        lane_ids=["a", "b"], centerlines=[line, line + [0, 3.5]],
        left_boundaries=[line + [0, 1.75], np.zeros((0, 2))], right_boundaries=[line - [0, 1.75], line + [0, 1.75]],
        is_connector=np.array([False, True]), on_route=np.array([True, False]),
        polygon_kinds=["drivable", "crosswalk"], polygon_exteriors=[square, square[:4].copy() * 0.1],
        polygon_holes=[hole], hole_polygon=np.array([0]),
        polygon_triangles=[np.array([[0, 1, 2], [0, 2, 3]]), np.array([[0, 1, 2]])])
    ego = _boxes((t,), rng)
    ego = drive_log.Boxes(ego.x, ego.y, ego.heading, ego.length, ego.width, np.ones(t, bool))
    return drive_log.DriveLog(
        scenario_id="drive-0", scenario_type="unknown", map_id="m", dt_s=0.1,
        times_s=np.arange(t) * 0.1, simulated=np.arange(t) >= 2, ego=ego,
        ego_speed_mps=rng.random(t).astype(np.float32), expert=_boxes((t,), rng), agents=_boxes((n, t), rng),
        agent_ids=[f"obj{i}" for i in range(n)], agent_categories=np.array([1, 2, 4][:n], np.int8),
        map=layers, light_lanes=np.array([1]), light_states=np.r_[np.full(t // 2, 3), np.full(t - t // 2, 1)
                                                                      ].astype(np.int8)[None],
        plan_poses=rng.normal(size=(t, h, 3)), plan_times_s=np.arange(1, h + 1) * 0.1,
        plan_valid=np.arange(t) >= 2, metadata={"planner": "test"})


def _assert_same(a: drive_log.DriveLog, b: drive_log.DriveLog) -> None:
    aa, bb = a.arrays(), b.arrays()
    assert aa.keys() == bb.keys()
    for k in aa:
        assert aa[k].dtype == bb[k].dtype and aa[k].shape == bb[k].shape, k
        assert aa[k].tobytes() == bb[k].tobytes(), k
    for f in ("scenario_id", "scenario_type", "map_id", "dt_s", "agent_ids", "metadata"):
        assert getattr(a, f) == getattr(b, f), f
    assert a.map.lane_ids == b.map.lane_ids and a.map.polygon_kinds == b.map.polygon_kinds


def _decoded(path: pathlib.Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[mcap_decoder.DecoderFactory()])
        for schema, channel, message, proto in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, proto))
    return out


def test_write_then_read_gives_the_arrays_back_exactly(tmp_path) -> None:
    log = _log()
    back = mcap_log.read_drive(mcap_log.write_drive(tmp_path / "d.mcap", log))
    _assert_same(log, back)
    assert back.ego_speed_mps.dtype == np.float32 and back.agent_categories.dtype == np.int8
    assert not (tmp_path / "d.mcap.tmp").exists()


def test_a_log_without_plans_or_expert_round_trips(tmp_path) -> None:
    import dataclasses

    log = dataclasses.replace(_log(), plan_poses=None, plan_times_s=None, plan_valid=None, expert=None)
    back = mcap_log.read_drive(mcap_log.write_drive(tmp_path / "d.mcap", log))
    assert back.plan_poses is None and back.expert is None
    _assert_same(log, back)
    assert "/plan" not in _decoded(tmp_path / "d.mcap")


def test_the_file_is_foxglove_scene_updates_with_the_objects_of_each_step(tmp_path) -> None:
    log = _log()
    topics = _decoded(mcap_log.write_drive(tmp_path / "d.mcap", log))
    for topic in ("/map", "/ego", "/agents", "/plan"):
        assert {name for name, _, _ in topics[topic]} == {"foxglove.SceneUpdate"}, topic
    assert {name for name, _, _ in topics["/tf"]} == {"foxglove.FrameTransforms"}
    assert len(topics["/map"]) == 1 and len(topics["/ego"]) == log.num_steps
    assert len(topics["/plan"]) == int(log.plan_valid.sum())
    k = 7
    ns = int(round(log.times_s[k] * 1e9))
    _, t, update = topics["/agents"][k]
    assert t == ns
    valid = np.flatnonzero(log.agents.valid[:, k])
    assert [e.id for e in update.entities] == [log.agent_ids[i] for i in valid]
    for e, i in zip(update.entities, valid):
        assert e.frame_id == "map" and e.lifetime.ToNanoseconds() == 100_000_000
        p = e.cubes[0].pose.position
        assert (p.x, p.y) == pytest.approx((log.agents.x[i, k], log.agents.y[i, k]))
        assert e.cubes[0].size.x == pytest.approx(4.5)
    ego = topics["/ego"][k][2].entities[0]
    assert ego.id == "ego" and ego.cubes[0].pose.position.x == pytest.approx(log.ego.x[k])
    yaw = 2 * np.arctan2(ego.cubes[0].pose.orientation.z, ego.cubes[0].pose.orientation.w)
    assert types.wrap_angle(yaw - log.ego.heading[k]) == pytest.approx(0.0, abs=1e-9)
    plan = topics["/plan"][k - 2][2].entities[0].lines[0]
    assert (plan.points[-1].x, plan.points[-1].y) == pytest.approx(tuple(log.plan_poses[k, -1, :2]))
    entities = {e.id: e for e in topics["/map"][0][2].entities}
    assert {"lanes/centerlines", "lanes/route", "lanes/boundaries", "area/drivable", "area/crosswalk"} <= set(entities)
    assert len(entities["area/drivable"].triangles[0].indices) == 6
    assert len(topics["/traffic_lights"]) == 2  # red, then green


def test_same_log_gives_byte_identical_files(tmp_path) -> None:
    a = mcap_log.write_drive(tmp_path / "a.mcap", _log()).read_bytes()
    b = mcap_log.write_drive(tmp_path / "b.mcap", _log()).read_bytes()
    assert a == b
    assert mcap_log.encode_drive(_log(seed=1)) != a


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty"])
def test_a_damaged_file_is_refused_with_one_line_naming_it(tmp_path, damage: str) -> None:
    path = mcap_log.write_drive(tmp_path / "d.mcap", _log())
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[:len(data) // 2]
    elif damage == "flip":  # inside the compressed arrays or a chunk: a CRC must catch it
        data[len(data) // 3] ^= 0xFF
    else:
        data = bytearray()
    path.write_bytes(bytes(data))
    with pytest.raises(drive_log.DriveLogError) as err:
        mcap_log.read_drive(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg
    if damage == "truncate":
        assert "truncated" in msg


def test_an_inconsistent_log_is_refused_before_writing(tmp_path) -> None:
    import dataclasses

    log = _log()
    bad = dataclasses.replace(log, ego_speed_mps=log.ego_speed_mps[:-1])
    with pytest.raises(drive_log.DriveLogError, match="ego_speed_mps"):
        mcap_log.write_drive(tmp_path / "d.mcap", bad)
    assert not (tmp_path / "d.mcap").exists()


def _attachment(path: pathlib.Path):
    with open(path, "rb") as f:
        (att,) = [a for a in mcap_reader.make_reader(f).iter_attachments() if a.name == mcap_log.ARRAYS_ATTACHMENT]
    return att


def test_the_arrays_attachment_opens_with_plain_pyarrow(tmp_path) -> None:
    log = _log()
    att = _attachment(mcap_log.write_drive(tmp_path / "d.mcap", log))
    assert att.media_type == "application/vnd.apache.arrow.file"
    table = pyarrow.ipc.open_file(pyarrow.py_buffer(att.data)).read_all()  # no r2lpl code from here on
    assert table.num_rows == 1
    header = json.loads(table.schema.metadata[b"r2lpl.drive"])
    assert header["format"] == "r2lpl.drive" and header["version"] == 2 and header["scenario_id"] == "drive-0"
    row = table.to_pylist()[0]
    assert row["agents.x"] == log.agents.x.tolist() and row["agents.valid"] == log.agents.valid.tolist()
    assert row["plan_poses"] == log.plan_poses.tolist() and row["ego_speed_mps"] == log.ego_speed_mps.tolist()
    assert row["agent_ids"] == log.agent_ids and row["map.lane_ids"] == ["a", "b"]
    assert row["map.centerlines"] == [c.tolist() for c in log.map.centerlines]
    assert row["map.left_boundaries"][1] == []  # ragged: a lane without a boundary
    assert row["map.polygon_triangles"] == [t.tolist() for t in log.map.polygon_triangles]
    assert table.schema.field("ego_speed_mps").type == pyarrow.list_(pyarrow.float32())
    assert table.schema.field("agents.x").type == pyarrow.list_(pyarrow.list_(pyarrow.float64(), 12))
    assert json.loads(table.schema.field("agents.x").metadata[b"r2lpl.shape"]) == [3, 12]


def test_a_log_without_agents_lanes_or_steps_round_trips(tmp_path) -> None:
    import dataclasses

    log = dataclasses.replace(_log(t=0, n=0, h=0), map=drive_log.MapLayers.empty(), light_lanes=np.zeros(0, np.int64),
                              light_states=np.zeros((0, 0), np.int8))
    _assert_same(log, mcap_log.read_drive(mcap_log.write_drive(tmp_path / "d.mcap", log)))


def test_a_version_1_log_is_refused_with_the_fix(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(mcap_log, "_pack_arrays", lambda header, arrays: b"R2LPLDRV" + bytes(8))
    path = mcap_log.write_drive(tmp_path / "old.mcap", _log())
    with pytest.raises(drive_log.DriveLogError) as err:
        mcap_log.read_drive(path)
    msg = str(err.value)
    assert str(path) in msg and "version 1" in msg and "export the drive again" in msg and "\n" not in msg


@pytest.fixture(scope="module")
def simulated() -> runner.SimulationResult:
    road = {"straight": maps.RoadMap(straight_map(length_m=200.0))}
    scen = [straight_scenario("a", speed_mps=10.0, num_steps=60, others=[dict(x=80.0, y=3.5, speed=9.0)]),
            straight_scenario("b", speed_mps=6.0, num_steps=45, current_step=15,
                              others=[dict(x=70.0, y=0.0, speed=8.0), dict(x=40.0, y=3.5, speed=0.0)])]
    return runner.simulate(runner.make_batch(scen, road), registry.make_planner("idm"),
                           runner.SimConfig(agents="idm", record_plans=True))


def test_a_simulated_batch_exported_and_read_back_matches_the_result(simulated, tmp_path) -> None:
    res = simulated
    paths = mcap_export.write_drive_logs(res, tmp_path, metadata={"planner": "idm"})
    assert [p.name for p in paths] == ["a.mcap", "b.mcap"]
    for b, (path, scenario) in enumerate(zip(paths, res.batch.scenarios)):
        log = mcap_log.read_drive(path)
        o = res.batch.offset[b]
        own = slice(o, o + scenario.num_steps)  # the scenario's own steps, not the batch padding
        assert log.num_steps == scenario.num_steps and log.num_agents == scenario.num_objects - 1
        np.testing.assert_array_equal(log.ego.x, res.ego.x[b, 0, own])
        np.testing.assert_array_equal(log.ego.y, res.ego.y[b, 0, own])
        np.testing.assert_array_equal(log.ego.heading, res.ego.heading[b, 0, own])
        np.testing.assert_array_equal(log.ego.valid, res.ego.valid[b, 0, own])
        np.testing.assert_array_equal(log.simulated, res.simulated[b, own])
        np.testing.assert_array_equal(log.agents.x, res.agents.x[b, 1:scenario.num_objects, own])
        np.testing.assert_array_equal(log.plan_poses[log.plan_valid], res.plans[b, own][log.plan_valid])
        assert log.plan_valid.sum() == scenario.num_steps - scenario.current_step - 1
        assert log.agent_ids == scenario.track_ids[1:]
        assert log.map.on_route.tolist() == [True, False]  # route lane0 of the two lanes
        assert log.metadata["planner"] == "idm"
        assert float(log.metadata["score"]) == pytest.approx(res.metrics.score[b])


def test_map_polygons_with_holes_are_triangulated_without_the_holes() -> None:
    data = straight_map(length_m=60.0)
    ring = shapely.Polygon([(-30, -30), (-10, -30), (-10, -10), (-30, -10)],
                           holes=[[(-25, -25), (-15, -25), (-15, -15), (-25, -15)]])
    data.areas.append(types.MapArea("x0", "intersection", ring))
    road = maps.RoadMap(data)
    layers, kept = mcap_export.map_layers(road, {0})
    k = layers.polygon_kinds.index("intersection")
    v = layers.polygon_vertices(k)
    tri = v[layers.polygon_triangles[k]]  # (Q, 3, 2)
    u, w = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.abs(u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]).sum()
    assert area == pytest.approx(ring.area)
    assert kept.tolist() == [0, 1]
    cropped, kept = mcap_export.map_layers(road, {0}, bounds=(50, 2, 60, 5))
    assert kept.tolist() == [1] and "intersection" not in cropped.polygon_kinds


def test_a_crop_that_clipping_makes_self_intersecting_is_repaired_and_triangulated() -> None:
    """A round-1 rollout on synth-hard failed here: clip_by_rect of the city grid's drivable
    surface to a drive's bounds gave a self-intersecting polygon, which GEOS cannot triangulate."""
    from r2lpl.sim import synthetic

    road = maps.RoadMap(synthetic.layout_catalog(0)["city-grid-0"].map)
    bounds = (-117.11204681319398, 188.8402286920883, 305.5464459178495, 269.9903987635505)
    clipped = shapely.clip_by_rect(road.drivable, *bounds)
    assert not all(q.is_valid for q in shapely.get_parts(clipped))  # the premise: clipping broke one
    layers, _ = mcap_export.map_layers(road, set(), bounds)
    area = 0.0
    for k, kind in enumerate(layers.polygon_kinds):
        if kind == "drivable":
            tri = layers.polygon_vertices(k)[layers.polygon_triangles[k]]  # (Q, 3, 2)
            u, w = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            area += 0.5 * np.abs(u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]).sum()
    assert area == pytest.approx(clipped.area, rel=1e-9)


def test_render_draws_a_png_from_an_mcap_log(simulated, tmp_path) -> None:
    path = mcap_export.write_drive_logs(simulated, tmp_path)[0]
    out = tmp_path / "pic" / "a.png"
    res = CliRunner().invoke(cli.app, ["render", "--mcap", str(path), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    path.write_bytes(path.read_bytes()[:100])
    res = CliRunner().invoke(cli.app, ["render", "--mcap", str(path), "--out", str(out)])
    assert res.exit_code == 2 and "truncated" in res.output and "Traceback" not in res.output


def test_evaluate_writes_one_mcap_per_scenario_from_worker_processes(tmp_path) -> None:
    scenario_dir = fmt.write_scenario_set(straight_set(), tmp_path / "set")
    res = CliRunner().invoke(cli.app, [
        "evaluate", "--scenarios", str(scenario_dir), "--planner", "constant-velocity", "--out", str(tmp_path / "eval"),
        "--workers", "2", "--batch-size", "1", "--mcap-dir", str(tmp_path / "logs")])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["s0.mcap", "s1.mcap"]
    log = mcap_log.read_drive(tmp_path / "logs" / "s1.mcap")
    assert log.has_plans and log.metadata["planner"] == "constant-velocity" and log.metadata["controller"] == "lqr"


def test_evaluate_set_without_mcap_dir_records_no_plans(monkeypatch) -> None:
    seen = []
    real = runner.simulate
    monkeypatch.setattr(runner, "simulate", lambda b, p, cfg: seen.append(cfg.record_plans) or real(b, p, cfg))
    evaluation.evaluate_set(straight_set(1), "constant-velocity")
    assert seen == [False]
