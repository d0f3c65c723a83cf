"""Argoverse 2 importer: motion-forecasting scenarios and sensor-log annotations -> ScenarioSet.

Layouts accepted (a source may also be a folder holding many of them, searched recursively):

- forecasting: ``scenario_<id>.parquet`` (tracks at 10 Hz, the ego is track ``AV``) and
  ``log_map_archive_<id>.json`` in one folder;
- sensor log: ``annotations*.feather`` (3D boxes in the ego frame at each ~10 Hz lidar
  timestamp), ``city_SE3_egovehicle.feather`` (ego poses in the city frame, ~165 Hz) and
  ``map/log_map_archive_<log id>____<city>.json``.

Everything is put in the city frame of the log (metres), on a 0.1 s grid. The AV2
egovehicle frame has its origin at the rear axle, so ego positions are moved forward to
the box centre. Forecasting tracks carry no box sizes: per-category defaults are used and
``metadata["box_sizes"]`` says so. Map: VEHICLE and BUS lane segments (bike lanes are
left out), centreline = the given one or the mid-line of the boundaries, lane connector
where ``is_intersection``, only same-direction neighbours kept, drivable areas and
pedestrian crossings as polygons. Data licence: CC BY-NC-SA 4.0.
"""

from __future__ import annotations

import json
import pathlib
import re

import numpy as np
import pyarrow.feather
import pyarrow.parquet
import scipy.spatial.transform as sst
import shapely
import shapely.geometry

from r2lpl.sim import types
from r2lpl.sim.importers import common
from r2lpl.sim.importers import lanes as lanes_lib
from r2lpl.sim.importers import tracks as tracks_lib

C = types.ObjectCategory
# The AV2 fleet car (Ford Fusion Hybrid): box size and rear axle -> box centre [m].
EGO_LENGTH_M, EGO_WIDTH_M = 4.87, 1.85
EGO_REAR_AXLE_TO_CENTRE_M = 1.39
ANNOTATION_MAX_GAP_S = 0.25  # interpolate a track across at most one missed lidar sweep
KEPT_LANE_TYPES = ("VEHICLE", "BUS")

SENSOR_CATEGORIES: dict[str, types.ObjectCategory] = {
    **{k: C.VEHICLE for k in ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "ARTICULATED_BUS",
                              "SCHOOL_BUS", "BOX_TRUCK", "TRUCK", "TRUCK_CAB",
                              "VEHICULAR_TRAILER", "RAILED_VEHICLE")},
    # two-wheelers, motorised or not, share nuPlan's bicycle class (as ScenarioNet's CYCLIST)
    **{k: C.BICYCLE for k in ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_RIDER")},
    **{k: C.PEDESTRIAN for k in ("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR",
                                 "WHEELED_DEVICE")},
    "CONSTRUCTION_CONE": C.TRAFFIC_CONE, "CONSTRUCTION_BARREL": C.TRAFFIC_CONE,
    "BOLLARD": C.BARRIER,
    **{k: C.CZONE_SIGN for k in ("MESSAGE_BOARD_TRAILER", "MOBILE_PEDESTRIAN_CROSSING_SIGN",
                                 "TRAFFIC_LIGHT_TRAILER")},
}
SENSOR_GENERIC_CATEGORIES = ("SIGN", "STOP_SIGN", "ANIMAL", "DOG")  # -> GENERIC_OBJECT, as unknowns
FORECASTING_CATEGORIES: dict[str, types.ObjectCategory] = {
    "VEHICLE": C.VEHICLE, "BUS": C.VEHICLE, "PEDESTRIAN": C.PEDESTRIAN, "CYCLIST": C.BICYCLE,
    "MOTORCYCLIST": C.BICYCLE, "RIDERLESS_BICYCLE": C.BICYCLE, "CONSTRUCTION": C.TRAFFIC_CONE,
    # STATIC, BACKGROUND, UNKNOWN: GENERIC_OBJECT
}
# Forecasting tracks have no sizes: (length, width) [m] per object_type.
FORECASTING_BOX_SIZES_M: dict[str, tuple[float, float]] = {
    "vehicle": (4.5, 2.0), "bus": (12.0, 2.6), "pedestrian": (0.6, 0.6), "cyclist": (2.0, 0.7),
    "motorcyclist": (2.0, 0.8), "riderless_bicycle": (2.0, 0.7), "construction": (0.5, 0.5),
    "other": (1.0, 1.0),
}

FORECASTING_COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y",
                       "heading", "velocity_x", "velocity_y")
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m",
                      "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_MAP_NAME = re.compile(r"log_map_archive_(?P<log>.+?)(?:____(?P<city>.+))?\.json$")


def import_av2(sources: list[pathlib.Path]) -> tuple[types.ScenarioSet, list[str]]:
    """Import AV2 forecasting scenarios and sensor logs; returns (set, ["PATH: reason", ...])."""
    return common.run_importer(sources, find_logs, import_log,
                               "AV2 scenario (scenario_*.parquet or annotations*.feather)")


def find_logs(src: pathlib.Path) -> list[pathlib.Path]:
    """Folders under ``src`` (or ``src``'s folder, for a file) that hold one AV2 scenario."""
    root = src.parent if src.is_file() else src
    hits = [*root.rglob("scenario_*.parquet"), *root.rglob("annotations*.feather")]
    if src.is_file():
        hits = [h for h in hits if h.parent == root]
    return sorted({h.parent for h in hits})


def import_log(folder: pathlib.Path) -> tuple[types.Scenario, types.MapData]:
    """One AV2 folder -> (Scenario, MapData); raises common.SourceError on bad input."""
    if list(folder.glob("scenario_*.parquet")):
        return _import_forecasting(folder)
    return _import_sensor(folder)


# ------------------------------------------------------------------ files
def _one(folder: pathlib.Path, patterns: tuple[str, ...], what: str) -> pathlib.Path:
    for pattern in patterns:
        found = sorted(folder.glob(pattern))
        if found:
            return found[0]
    raise common.SourceError(folder, f"no {what} ({' or '.join(patterns)}) found")


def _read_columns(path: pathlib.Path, table, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise common.SourceError(path, f"missing column(s) {', '.join(missing)}", "table", missing[0])
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}


def _check_finite(path, cols: dict[str, np.ndarray], names: tuple[str, ...], record_of) -> None:
    for name in names:
        common.require_finite(path, cols[name], record_of, name)


# ------------------------------------------------------------------ map
def read_map(path: pathlib.Path, map_id: str) -> tuple[types.MapData, dict]:
    """An AV2 ``log_map_archive_*.json`` -> (MapData, facts for metadata)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise common.SourceError(path, f"not a readable JSON map ({exc})") from None
    for key in ("lane_segments", "drivable_areas", "pedestrian_crossings"):
        if not isinstance(data.get(key), dict):
            raise common.SourceError(path, "missing or not an object", "map", key)

    def get(rec: dict, key: str, record: str, kind=None):
        if not isinstance(rec, dict):
            raise common.SourceError(path, f"is {type(rec).__name__}, expected an object", record)
        if key not in rec:
            raise common.SourceError(path, "missing", record, key)
        if kind is not None and not isinstance(rec[key], kind):
            raise common.SourceError(path, f"is {type(rec[key]).__name__}, expected {kind.__name__}",
                                     record, key)
        return rec[key]

    segments = {common.sanitize_id(k): v for k, v in data["lane_segments"].items()}
    for k, v in segments.items():
        if not isinstance(v, dict):
            raise common.SourceError(path, f"is {type(v).__name__}, expected an object", f"lane_segment {k}")
    kept = {k: v for k, v in segments.items() if v.get("lane_type", "VEHICLE") in KEPT_LANE_TYPES}
    lanes = []
    for lane_id, seg in kept.items():
        record = f"lane_segment {lane_id}"
        left = lanes_lib.polyline_xy(path, get(seg, "left_lane_boundary", record), record, "left_lane_boundary")
        right = lanes_lib.polyline_xy(path, get(seg, "right_lane_boundary", record), record, "right_lane_boundary")
        centre = (lanes_lib.polyline_xy(path, seg["centerline"], record, "centerline")
                  if seg.get("centerline") else lanes_lib.mid_line(left, right))
        lanes.append(types.Lane(
            lane_id=lane_id, kind="lane_connector" if get(seg, "is_intersection", record) else "lane",
            roadblock_id="", centerline=centre, left_boundary=left, right_boundary=right,
            width=lanes_lib.mean_separation(left, right), speed_limit=None,  # AV2 has no limits
            predecessors=[common.sanitize_id(x) for x in get(seg, "predecessors", record, list)],
            successors=[common.sanitize_id(x) for x in get(seg, "successors", record, list)],
            left_neighbor=_opt_id(seg.get("left_neighbor_id")),
            right_neighbor=_opt_id(seg.get("right_neighbor_id")),
            extra={"lane_type": seg.get("lane_type", "VEHICLE")}))
    lanes, dropped_neighbours = _clean_links(lanes)
    lanes = lanes_lib.assign_roadblocks(lanes)

    areas = []
    for area_id, rec in data["drivable_areas"].items():
        ring = lanes_lib.polyline_xy(path, get(rec, "area_boundary", f"drivable_area {area_id}"),
                                  f"drivable_area {area_id}", "area_boundary", min_points=3)
        areas.append(types.MapArea(f"da-{common.sanitize_id(area_id)}", "drivable_area",
                                   _polygon(ring)))
    for area_id, rec in data["pedestrian_crossings"].items():
        record = f"pedestrian_crossing {area_id}"
        e1 = lanes_lib.polyline_xy(path, get(rec, "edge1", record), record, "edge1")
        e2 = lanes_lib.polyline_xy(path, get(rec, "edge2", record), record, "edge2")
        areas.append(types.MapArea(f"cw-{common.sanitize_id(area_id)}", "crosswalk",
                                   _polygon(np.concatenate([e1, e2[::-1]]))))
    facts = {"map_file": str(path), "lanes_dropped_by_type": len(segments) - len(kept),
             "opposite_direction_neighbours_dropped": dropped_neighbours}
    return types.MapData(map_id=map_id, lanes=lanes, areas=areas), facts


def _opt_id(raw) -> str | None:
    return None if raw is None else common.sanitize_id(raw)


def _polygon(ring: np.ndarray):
    poly = shapely.geometry.Polygon(ring)
    if not poly.is_valid:  # e.g. crosswalk edges given in opposite directions
        fixed = shapely.make_valid(poly)
        poly = fixed if fixed.geom_type in ("Polygon", "MultiPolygon") else poly.convex_hull
    return poly


def _clean_links(lanes: list[types.Lane]) -> tuple[list[types.Lane], int]:
    """Drop links to lanes not in the map, make successor/predecessor lists mutual, and
    drop AV2's opposite-direction "neighbours" (FORMAT.md neighbours are same-direction
    lane-change targets)."""
    by_id = {ln.lane_id: ln for ln in lanes}

    def direction(ln: types.Lane) -> float:
        d = ln.centerline[-1] - ln.centerline[0]
        return float(np.arctan2(d[1], d[0]))

    dropped = 0
    for ln in lanes:
        ln.successors = [s for s in ln.successors if s in by_id]
        ln.predecessors = [p for p in ln.predecessors if p in by_id]
    # AV2 often lists a link on one side only (sensor maps: most predecessors are empty)
    for ln in lanes:
        for s in ln.successors:
            if ln.lane_id not in by_id[s].predecessors:
                by_id[s].predecessors.append(ln.lane_id)
        for p in ln.predecessors:
            if ln.lane_id not in by_id[p].successors:
                by_id[p].successors.append(ln.lane_id)
    for ln in lanes:
        for side in ("left_neighbor", "right_neighbor"):
            n = getattr(ln, side)
            if n is not None and (n not in by_id or
                                  lanes_lib.angle_diff(direction(ln), direction(by_id[n])) > np.pi / 2):
                dropped += n in by_id
                setattr(ln, side, None)
    return lanes, dropped


# ------------------------------------------------------------------ forecasting
def _import_forecasting(folder: pathlib.Path) -> tuple[types.Scenario, types.MapData]:
    parquet = _one(folder, ("scenario_*.parquet",), "scenario parquet")
    map_path = _one(folder, ("log_map_archive_*.json", "map/log_map_archive_*.json"), "AV2 map")
    try:
        table = pyarrow.parquet.read_table(parquet)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise common.SourceError(parquet, f"not a readable parquet file ({exc})") from None
    cols = _read_columns(parquet, table, FORECASTING_COLUMNS)
    tid = cols["track_id"].astype(str)
    step = cols["timestep"].astype(np.int64)
    _check_finite(parquet, cols, ("position_x", "position_y", "heading", "velocity_x", "velocity_y"),
                  lambda i: f"row {i} (track {tid[i]}, timestep {step[i]})")
    if "AV" not in set(tid):
        raise common.SourceError(parquet, "no ego track 'AV'", "track AV", "track_id")
    log_id = str(cols["scenario_id"][0]) if "scenario_id" in cols else parquet.stem[len("scenario_"):]
    dt_src = common.DT_S
    if {"start_timestamp", "end_timestamp", "num_timestamps"} <= set(cols):
        n = int(cols["num_timestamps"][0])
        if n > 1:
            dt_src = float(cols["end_timestamp"][0] - cols["start_timestamp"][0]) / (n - 1) / 1e9
    t_grid = np.arange(int(np.floor(step.max() * dt_src / common.DT_S + 1e-6)) + 1) * common.DT_S

    order = ["AV"] + sorted(set(tid) - {"AV"})
    rows, cats, sizes_used = [], [], {}
    for track in order:
        m = np.flatnonzero(tid == track)
        m = m[np.argsort(step[m], kind="stable")]
        if (np.diff(step[m]) == 0).any():
            k = int(step[m][1:][np.diff(step[m]) == 0][0])
            raise common.SourceError(parquet, "duplicate rows", f"track {track}, timestep {k}", "timestep")
        kind = str(cols["object_type"][m[0]])
        vals = np.stack([cols["position_x"][m], cols["position_y"][m], np.unwrap(cols["heading"][m]),
                         cols["velocity_x"][m], cols["velocity_y"][m]], axis=-1)
        grid, valid = tracks_lib.interpolate_to_grid(step[m] * dt_src, vals, t_grid,
                                                 max_gap_s=1.5 * dt_src, tol_s=0.01)
        x, y, h, vx, vy = grid.T
        if track == "AV":
            x, y = tracks_lib.shift_forward(x, y, h, EGO_REAR_AXLE_TO_CENTRE_M)
            size, cat = (EGO_LENGTH_M, EGO_WIDTH_M), C.EGO
        else:
            size = FORECASTING_BOX_SIZES_M.get(kind, FORECASTING_BOX_SIZES_M["other"])
            sizes_used[kind] = size
            cat = common.map_category(kind, FORECASTING_CATEGORIES)
        rows.append(dict(x=x, y=y, heading=h, vx=vx, vy=vy, length=np.full_like(x, size[0]),
                         width=np.full_like(x, size[1]), valid=valid))
        cats.append(int(cat))

    map_id = f"av2-{common.sanitize_id(log_id)}"
    map_data, map_facts = read_map(map_path, map_id)
    metadata = {
        "source_paths": [str(parquet), str(map_path)], "dataset": "argoverse2-motion-forecasting",
        "source_ids": {"scenario_id": log_id, "city": str(cols.get("city", [""])[0]),
                       "focal_track_id": str(cols.get("focal_track_id", [""])[0]),
                       "track_ids": "track_ids are the source track_id values"},
        "box_sizes": {"source": "per-category defaults (AV2 forecasting has no box sizes)",
                      "length_width_m": {k: list(v) for k, v in sorted(sizes_used.items())}},
        "ego_box": f"AV pose (rear axle) moved {EGO_REAR_AXLE_TO_CENTRE_M} m forward; "
                   f"{EGO_LENGTH_M} x {EGO_WIDTH_M} m",
        "source_dt_s": dt_src, "map": map_facts,
    }
    scenario = tracks_lib.finish_scenario(
        parquet, scenario_id=f"av2-{common.sanitize_id(log_id)}", map_data=map_data, source="av2",
        track_ids=[common.sanitize_id(t) for t in order], categories=cats,
        tracks=tracks_lib.stack_tracks(rows), metadata=metadata)
    return scenario, map_data


# ------------------------------------------------------------------ sensor logs
def _import_sensor(folder: pathlib.Path) -> tuple[types.Scenario, types.MapData]:
    ann_path = _one(folder, ("annotations.feather", "annotations*.feather"), "annotations")
    pose_path = _one(folder, ("city_SE3_egovehicle.feather",), "ego poses")
    map_path = _one(folder, ("map/log_map_archive_*.json", "log_map_archive_*.json"), "AV2 map")
    ann = _read_columns(ann_path, _read_feather(ann_path), ANNOTATION_COLUMNS)
    pose = _read_columns(pose_path, _read_feather(pose_path), POSE_COLUMNS)
    uuid = ann["track_uuid"].astype(str)
    _check_finite(ann_path, ann, ANNOTATION_COLUMNS[3:],
                  lambda i: f"row {i} (track {uuid[i]}, timestamp_ns {ann['timestamp_ns'][i]})")
    _check_finite(pose_path, pose, POSE_COLUMNS[1:],
                  lambda i: f"row {i} (timestamp_ns {pose['timestamp_ns'][i]})")
    if len(ann["timestamp_ns"]) == 0 or len(pose["timestamp_ns"]) < 2:
        raise common.SourceError(ann_path, "no annotations or fewer than 2 ego poses")
    match = _MAP_NAME.search(map_path.name)
    log_id = match.group("log") if match else folder.name
    city = (match.group("city") if match else None) or ""

    # times [s] relative to the first annotated sweep; the grid is every 0.1 s from there
    t0 = int(ann["timestamp_ns"].min())
    order = np.argsort(pose["timestamp_ns"])
    t_pose = (pose["timestamp_ns"][order] - t0) / 1e9
    rot_pose = sst.Rotation.from_quat(np.stack([pose[k][order] for k in ("qx", "qy", "qz", "qw")], -1))
    xyz_pose = np.stack([pose[k][order] for k in ("tx_m", "ty_m", "tz_m")], -1)
    if (np.diff(t_pose) <= 0).any():
        k = int(order[1:][np.diff(t_pose) <= 0][0])
        raise common.SourceError(pose_path, "repeats an earlier timestamp", f"row {k}", "timestamp_ns")
    slerp = sst.Slerp(t_pose, rot_pose)

    def ego_at(t: np.ndarray):
        """(R city<-ego, translation (K, 3)) interpolated at times t [s] inside the pose span."""
        return slerp(t), np.stack([np.interp(t, t_pose, xyz_pose[:, d]) for d in range(3)], -1)

    t_ann = (ann["timestamp_ns"] - t0) / 1e9
    in_span = (t_ann >= t_pose[0]) & (t_ann <= t_pose[-1])
    keep = in_span & (ann["category"].astype(str) != "EGO_VEHICLE")  # *_with_ego files box the ego
    num_steps = int(np.round((t_ann[keep].max() if keep.any() else 0.0) / common.DT_S)) + 1
    t_grid = np.arange(num_steps) * common.DT_S

    # ego: pose at each grid time, rear axle -> box centre (velocities: finish_scenario)
    ego_valid = (t_grid >= t_pose[0]) & (t_grid <= t_pose[-1])
    r, xyz = ego_at(np.clip(t_grid, t_pose[0], t_pose[-1]))
    yaw = r.as_matrix()
    h = np.arctan2(yaw[:, 1, 0], yaw[:, 0, 0])
    x, y = tracks_lib.shift_forward(xyz[:, 0], xyz[:, 1], h, EGO_REAR_AXLE_TO_CENTRE_M)
    rows = [dict(x=x, y=y, heading=h, length=np.full_like(x, EGO_LENGTH_M),
                 width=np.full_like(x, EGO_WIDTH_M), valid=ego_valid)]
    cats, ids = [int(C.EGO)], ["ego"]

    # boxes: ego frame -> city frame with the ego pose at the sweep's own timestamp
    r_e, t_e = ego_at(t_ann[keep])
    box_r = sst.Rotation.from_quat(np.stack([ann[k][keep] for k in ("qx", "qy", "qz", "qw")], -1))
    centre = r_e.apply(np.stack([ann[k][keep] for k in ("tx_m", "ty_m", "tz_m")], -1)) + t_e
    m_city = (r_e * box_r).as_matrix()
    box_yaw = np.arctan2(m_city[:, 1, 0], m_city[:, 0, 0])
    uuid_k, cat_k = uuid[keep], ann["category"][keep].astype(str)
    unmapped = sorted({c for c in cat_k if c.upper() not in SENSOR_CATEGORIES}
                      - set(SENSOR_GENERIC_CATEGORIES))
    for track in sorted(set(uuid_k)):
        m = np.flatnonzero(uuid_k == track)
        m = m[np.argsort(t_ann[keep][m])]
        vals = np.stack([centre[m, 0], centre[m, 1], np.unwrap(box_yaw[m]),
                         ann["length_m"][keep][m], ann["width_m"][keep][m]], -1)
        grid, valid = tracks_lib.interpolate_to_grid(t_ann[keep][m], vals, t_grid,
                                                 max_gap_s=ANNOTATION_MAX_GAP_S, tol_s=0.05)
        rows.append(dict(x=grid[:, 0], y=grid[:, 1], heading=grid[:, 2], length=grid[:, 3],
                         width=grid[:, 4], valid=valid))
        cats.append(int(common.map_category(cat_k[m[0]], SENSOR_CATEGORIES)))
        ids.append(common.sanitize_id(track))

    map_id = f"av2-{common.sanitize_id(log_id)}"
    map_data, map_facts = read_map(map_path, map_id)
    metadata = {
        "source_paths": [str(ann_path), str(pose_path), str(map_path)], "dataset": "argoverse2-sensor",
        "source_ids": {"log_id": log_id, "city": city, "first_sweep_timestamp_ns": t0,
                       "track_ids": "track_ids are the source track_uuid values; ego is 'ego'"},
        "box_sizes": "source annotations", "velocities": "smoothed finite differences (Savitzky-Golay)",
        "ego_box": f"city_SE3_egovehicle (rear axle) moved {EGO_REAR_AXLE_TO_CENTRE_M} m forward; "
                   f"{EGO_LENGTH_M} x {EGO_WIDTH_M} m",
        "unmapped_categories_as_generic_object": unmapped, "map": map_facts,
        "annotations_outside_ego_pose_span_dropped": int((~in_span).sum()),
    }
    scenario = tracks_lib.finish_scenario(
        ann_path, scenario_id=f"av2-{common.sanitize_id(log_id)}", map_data=map_data, source="av2",
        track_ids=ids, categories=cats, tracks=tracks_lib.stack_tracks(rows), metadata=metadata,
        velocities_from_positions=True)
    return scenario, map_data


def _read_feather(path: pathlib.Path):
    try:
        return pyarrow.feather.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise common.SourceError(path, f"not a readable feather file ({exc})") from None
