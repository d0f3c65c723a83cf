"""Tiny AV2 and ScenarioNet sources built in code for the importer tests (no real data)."""

from __future__ import annotations

import json
import pathlib
import pickle

import numpy as np
import pyarrow as pa
import pyarrow.feather
import pyarrow.parquet


def lane_json(lane_id, x0, x1, y=0.0, successors=(), predecessors=(), **extra):
    pts = lambda yy: [{"x": x0, "y": yy, "z": 0.0}, {"x": x1, "y": yy, "z": 0.0}]  # noqa: E731
    return {"id": lane_id, "is_intersection": False, "lane_type": "VEHICLE",
            "left_lane_boundary": pts(y + 1.75), "right_lane_boundary": pts(y - 1.75),
            "successors": list(successors), "predecessors": list(predecessors),
            "left_neighbor_id": None, "right_neighbor_id": None, **extra}


def write_map(path: pathlib.Path, **overrides) -> None:
    data = {
        "lane_segments": {"1": lane_json(1, -50.0, 20.0, successors=[2]),
                          "2": {**lane_json(2, 20.0, 90.0), "is_intersection": True}},  # one-sided link
        "drivable_areas": {"7": {"id": 7, "area_boundary": [{"x": -50, "y": -5, "z": 0}, {"x": 90, "y": -5, "z": 0},
                                                            {"x": 90, "y": 5, "z": 0}, {"x": -50, "y": 5, "z": 0}]}},
        "pedestrian_crossings": {"9": {"id": 9, "edge1": [{"x": 30, "y": -5}, {"x": 30, "y": 5}],
                                       "edge2": [{"x": 33, "y": -5}, {"x": 33, "y": 5}]}},
    }
    data.update(overrides)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def forecasting_folder(root: pathlib.Path, log="abc-1", drop=None, nan_at=None) -> pathlib.Path:
    folder = root / f"forecasting-{log}"
    folder.mkdir(parents=True)
    rows = []
    for track, kind, x0, v in (("AV", "vehicle", -40.0, 12.0), ("17", "vehicle", -20.0, 6.0),
                               ("23", "pedestrian", 0.0, 0.0)):
        for t in range(60):
            rows.append(dict(observed=t < 50, track_id=track, object_type=kind, object_category=1,
                             timestep=t, position_x=x0 + v * 0.1 * t, position_y=0.0, heading=0.0,
                             velocity_x=v, velocity_y=0.0, scenario_id=log, city="austin",
                             focal_track_id="17", start_timestamp=0.0, end_timestamp=5.9e9,
                             num_timestamps=60))
    if nan_at is not None:
        rows[nan_at]["position_y"] = float("nan")
    table = pa.Table.from_pylist(rows)
    if drop:
        table = table.drop_columns([drop])
    pyarrow.parquet.write_table(table, folder / f"scenario_{log}.parquet")
    write_map(folder / f"log_map_archive_{log}.json")
    return folder


def sensor_folder(root: pathlib.Path, annotations_name="annotations.feather") -> pathlib.Path:
    """Ego drives north (+y) at 5 m/s from (0, -40); one car 10 m ahead, one parked cone."""
    log = "11111111-2222-3333-4444-555555555555"
    folder = root / "sensor-log"
    folder.mkdir(parents=True)
    t0 = 315_000_000_000_000_000
    t_pose = np.arange(0, 6.2, 1 / 165.0)
    yaw = np.pi / 2  # quaternion about z: (w, z) = (cos(yaw/2), sin(yaw/2))
    pyarrow.feather.write_feather(pa.table({
        "timestamp_ns": t0 - 50_000_000 + (t_pose * 1e9).astype(np.int64),
        "qw": np.full(len(t_pose), np.cos(yaw / 2)), "qx": np.zeros(len(t_pose)),
        "qy": np.zeros(len(t_pose)), "qz": np.full(len(t_pose), np.sin(yaw / 2)),
        "tx_m": np.zeros(len(t_pose)), "ty_m": -40.0 + 5.0 * (t_pose - 0.05), "tz_m": np.zeros(len(t_pose))}),
        folder / "city_SE3_egovehicle.feather")
    t_ann = np.arange(60) * 0.1 + np.tile([0.0, 0.002, -0.003], 20)  # lidar jitter [s]
    rows = []
    for k, t in enumerate(t_ann):
        ego_y = -40.0 + 5.0 * t
        rows.append(dict(track_uuid="car", category="REGULAR_VEHICLE", tx_m=10.0, ty_m=0.0, length_m=4.0,
                         width_m=1.9, yaw=0.0, t=t))
        # cone fixed at city (2, 0): -ego_y ahead of the north-facing ego, 2 m to its right
        rows.append(dict(track_uuid="cone", category="CONSTRUCTION_CONE", tx_m=-ego_y, ty_m=-2.0,
                         length_m=0.4, width_m=0.4, yaw=0.0, t=t))
        if annotations_name != "annotations.feather":
            rows.append(dict(track_uuid="ego", category="EGO_VEHICLE", tx_m=0.0, ty_m=0.0, length_m=4.8,
                             width_m=1.9, yaw=0.0, t=t))
    pyarrow.feather.write_feather(pa.table({
        "timestamp_ns": [t0 + int(round(r["t"] * 1e9)) for r in rows],
        "track_uuid": [r["track_uuid"] for r in rows], "category": [r["category"] for r in rows],
        "length_m": [r["length_m"] for r in rows], "width_m": [r["width_m"] for r in rows],
        "height_m": [1.5] * len(rows), "qw": [1.0] * len(rows), "qx": [0.0] * len(rows),
        "qy": [0.0] * len(rows), "qz": [0.0] * len(rows), "tx_m": [r["tx_m"] for r in rows],
        "ty_m": [r["ty_m"] for r in rows], "tz_m": [0.0] * len(rows),
        "num_interior_pts": [10] * len(rows)}), folder / annotations_name)
    lane = {"id": 5, "is_intersection": False, "lane_type": "VEHICLE", "successors": [], "predecessors": [],
            "left_lane_boundary": [{"x": -1.75, "y": -60.0}, {"x": -1.75, "y": 0.0}, {"x": -1.75, "y": 60.0}],
            "right_lane_boundary": [{"x": 1.75, "y": -60.0}, {"x": 1.75, "y": 60.0}],
            "left_neighbor_id": None, "right_neighbor_id": None}
    write_map(folder / "map" / f"log_map_archive_{log}____PIT_city_1.json", lane_segments={"5": lane})
    return folder


def scenarionet_dict(num_steps=50, sample_rate=0.1):
    t = np.arange(num_steps) * sample_rate

    def track(kind, x0, v, length, width):
        pos = np.stack([x0 + v * t, np.zeros(num_steps), np.zeros(num_steps)], -1)
        return {"type": kind, "metadata": {"type": kind.lower()},
                "state": {"position": pos, "heading": np.zeros(num_steps),
                          "velocity": np.tile([v, 0.0], (num_steps, 1)), "valid": np.ones(num_steps),
                          "length": np.full((num_steps, 1), length), "width": np.full((num_steps, 1), width)}}

    lane = lambda x0, x1: np.stack([np.linspace(x0, x1, 20), np.zeros(20), np.zeros(20)], -1)  # noqa: E731
    return {
        "id": "scene-0001", "version": "v1.0-mini", "length": num_steps,
        "metadata": {"dataset": "nuscenes", "sdc_id": "ego", "sample_rate": sample_rate, "map": "boston",
                     "number_summary": {"types": {"VEHICLE"}}},
        "tracks": {"ego": track("VEHICLE", 0.0, 5.0, 1.73, 4.08), "car": track("VEHICLE", 15.0, 5.0, 4.5, 1.9)},
        "map_features": {
            "lane-a": {"type": "LANE_SURFACE_STREET", "polyline": lane(-10.0, 20.0),
                       "polygon": np.array([[-10, -1.5], [20, -1.5], [20, 1.5], [-10, 1.5]])},
            "lane-b": {"type": "LANE_SURFACE_STREET", "polyline": lane(20.5, 60.0), "speed_limit_kmh": 100},
            "cw": {"type": "CROSSWALK", "polygon": np.array([[30, -3], [33, -3], [33, 3], [30, 3]])},
        },
        "dynamic_map_states": {"lane-b": {"lane": "lane-b", "state": {
            "object_state": ["LANE_STATE_STOP"] * 20 + ["LANE_STATE_GO"] * (num_steps - 20)}}},
    }


def write_pickle(tmp_path, obj, name="scene-0001.pkl", protocol=4) -> pathlib.Path:
    path = tmp_path / name
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path
