"""Read and write scenario sets (FORMAT.md, version 1) with the validation rules it lists.

A bad set is refused with one line naming the file, the scenario and the field
(`ScenarioFormatError`); nothing is dropped silently. ``skip_invalid=True`` skips bad
scenarios instead, returning one reason per skipped scenario.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from r2lpl import atomic
from r2lpl.sim import types

FORMAT_KEY = b"r2lpl.format"
FORMAT_NAME = "scenario-set"
FORMAT_VERSION = 1
FORMAT_VALUE = f"{FORMAT_NAME}/{FORMAT_VERSION}".encode()

_POINT = pa.struct([("x", pa.float64()), ("y", pa.float64())])
_POLYLINE = pa.list_(_POINT)

SCENARIOS_SCHEMA = pa.schema([
    ("scenario_id", pa.string()),
    ("scenario_type", pa.string()),
    ("map_id", pa.string()),
    ("dt", pa.float64()),
    ("num_steps", pa.int32()),
    ("current_step", pa.int32()),
    ("ego_track_id", pa.string()),
    ("route_lane_ids", pa.list_(pa.string())),
    ("source", pa.string()),
    ("split", pa.string()),
    ("seed", pa.int64()),
    ("metadata", pa.string()),
])
TRACKS_SCHEMA = pa.schema([
    ("scenario_id", pa.string()),
    ("track_id", pa.string()),
    ("category", pa.string()),
    ("step", pa.int32()),
    ("x", pa.float64()),
    ("y", pa.float64()),
    ("heading", pa.float64()),
    ("vx", pa.float64()),
    ("vy", pa.float64()),
    ("length", pa.float64()),
    ("width", pa.float64()),
    ("valid", pa.bool_()),
])
LANES_SCHEMA = pa.schema([
    ("map_id", pa.string()),
    ("lane_id", pa.string()),
    ("kind", pa.string()),
    ("roadblock_id", pa.string()),
    ("centerline", _POLYLINE),
    ("left_boundary", _POLYLINE),
    ("right_boundary", _POLYLINE),
    ("width", pa.float64()),
    ("speed_limit", pa.float64()),
    ("predecessors", pa.list_(pa.string())),
    ("successors", pa.list_(pa.string())),
    ("left_neighbor", pa.string()),
    ("right_neighbor", pa.string()),
])
MAP_AREAS_SCHEMA = pa.schema([
    ("map_id", pa.string()),
    ("area_id", pa.string()),
    ("kind", pa.string()),
    ("geometry", pa.binary()),
])
TRAFFIC_LIGHTS_SCHEMA = pa.schema([
    ("scenario_id", pa.string()),
    ("step", pa.int32()),
    ("lane_id", pa.string()),
    ("state", pa.string()),
])
FILES: dict[str, pa.Schema] = {
    "scenarios.parquet": SCENARIOS_SCHEMA,
    "tracks.parquet": TRACKS_SCHEMA,
    "lanes.parquet": LANES_SCHEMA,
    "map_areas.parquet": MAP_AREAS_SCHEMA,
    "traffic_lights.parquet": TRAFFIC_LIGHTS_SCHEMA,
}
OPTIONAL_FILES = ("traffic_lights.parquet",)
_TRACK_VALUE_FIELDS = ("x", "y", "heading", "vx", "vy", "length", "width")
_COORD_FIELDS = ("x", "y", "heading")
_LANE_KINDS = ("lane", "lane_connector")


class ScenarioFormatError(ValueError):
    """A scenario set that breaks FORMAT.md; the message names file, scenario and field."""

    def __init__(self, file: str, field: str, message: str, scenario: str | None = None):
        self.file, self.field, self.scenario = file, field, scenario
        where = f"{file}: " + (f"scenario {scenario!r}: " if scenario else "") + f"field {field!r}"
        super().__init__(f"{where}: {message}")


# ----------------------------------------------------------------------------- writing


def _polyline(a: np.ndarray) -> list[dict[str, float]]:
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    return [{"x": float(x), "y": float(y)} for x, y in a]


def _write_table(table: pa.Table, path: pathlib.Path) -> None:
    """Atomic write with the format key in the file metadata: temp file, fsync, rename."""
    meta = dict(table.schema.metadata or {})
    meta[FORMAT_KEY] = FORMAT_VALUE
    table = table.replace_schema_metadata(meta)
    atomic.write_via(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))


def scenario_tables(scenario_set: types.ScenarioSet) -> dict[str, pa.Table]:
    """The five FORMAT.md tables of a set, rows sorted as the format requires."""
    scen_rows: dict[str, list] = {f.name: [] for f in SCENARIOS_SCHEMA}
    track_cols: dict[str, list[np.ndarray]] = {f.name: [] for f in TRACKS_SCHEMA}
    light_rows: dict[str, list] = {f.name: [] for f in TRAFFIC_LIGHTS_SCHEMA}
    for s in sorted(scenario_set.scenarios, key=lambda s: s.scenario_id):
        for name, value in (
            ("scenario_id", s.scenario_id), ("scenario_type", s.scenario_type),
            ("map_id", s.map_id), ("dt", float(s.dt)), ("num_steps", int(s.num_steps)),
            ("current_step", int(s.current_step)), ("ego_track_id", s.ego_track_id),
            ("route_lane_ids", list(s.route_lane_ids)), ("source", s.source),
            ("split", s.split), ("seed", s.seed),
            ("metadata", json.dumps(s.metadata, sort_keys=True)),
        ):
            scen_rows[name].append(value)
        order = sorted(range(s.num_objects), key=lambda i: s.track_ids[i])
        for i in order:
            n = s.tracks.shape[1]
            steps = np.flatnonzero(s.tracks.valid[i])
            k = len(steps)
            track_cols["scenario_id"].append(np.full(k, s.scenario_id, dtype=object))
            track_cols["track_id"].append(np.full(k, s.track_ids[i], dtype=object))
            cat = types.ObjectCategory(int(s.categories[i])).label
            track_cols["category"].append(np.full(k, cat, dtype=object))
            track_cols["step"].append(steps.astype(np.int32))
            for f in _TRACK_VALUE_FIELDS:
                track_cols[f].append(getattr(s.tracks, f)[i, steps].astype(np.float64))
            track_cols["valid"].append(np.ones(k, dtype=bool))
            assert n == s.num_steps, f"{s.scenario_id}: tracks have {n} steps, num_steps {s.num_steps}"
        for lane_id in sorted(s.traffic_lights):
            states = s.traffic_lights[lane_id]
            for step, code in enumerate(states):
                light_rows["scenario_id"].append(s.scenario_id)
                light_rows["step"].append(step)
                light_rows["lane_id"].append(lane_id)
                light_rows["state"].append(types.TrafficLight(int(code)).name.lower())
    # traffic_lights rows sorted (scenario, step, lane)
    order = sorted(range(len(light_rows["step"])),
                   key=lambda i: (light_rows["scenario_id"][i], light_rows["step"][i],
                                  light_rows["lane_id"][i]))
    light_rows = {k: [v[i] for i in order] for k, v in light_rows.items()}

    lane_rows: dict[str, list] = {f.name: [] for f in LANES_SCHEMA}
    area_rows: dict[str, list] = {f.name: [] for f in MAP_AREAS_SCHEMA}
    for map_id in sorted(scenario_set.maps):
        m = scenario_set.maps[map_id]
        for lane in sorted(m.lanes, key=lambda l: l.lane_id):
            for name, value in (
                ("map_id", map_id), ("lane_id", lane.lane_id), ("kind", lane.kind),
                ("roadblock_id", lane.roadblock_id), ("centerline", _polyline(lane.centerline)),
                ("left_boundary", _polyline(lane.left_boundary)),
                ("right_boundary", _polyline(lane.right_boundary)),
                ("width", lane.width), ("speed_limit", lane.speed_limit),
                ("predecessors", list(lane.predecessors)), ("successors", list(lane.successors)),
                ("left_neighbor", lane.left_neighbor), ("right_neighbor", lane.right_neighbor),
            ):
                lane_rows[name].append(value)
        for area in sorted(m.areas, key=lambda a: a.area_id):
            area_rows["map_id"].append(map_id)
            area_rows["area_id"].append(area.area_id)
            area_rows["kind"].append(area.kind)
            area_rows["geometry"].append(shapely.to_wkb(area.geometry))

    tracks = pa.table({
        f.name: pa.array(np.concatenate(track_cols[f.name]) if track_cols[f.name] else [],
                         type=f.type)
        for f in TRACKS_SCHEMA
    }, schema=TRACKS_SCHEMA)
    return {
        "scenarios.parquet": pa.table(scen_rows, schema=SCENARIOS_SCHEMA),
        "tracks.parquet": tracks,
        "lanes.parquet": pa.table(lane_rows, schema=LANES_SCHEMA),
        "map_areas.parquet": pa.table(area_rows, schema=MAP_AREAS_SCHEMA),
        "traffic_lights.parquet": pa.table(light_rows, schema=TRAFFIC_LIGHTS_SCHEMA),
    }


def write_scenario_set(scenario_set: types.ScenarioSet, out_dir: str | os.PathLike) -> pathlib.Path:
    """Write a set as FORMAT.md Parquet files; same set → byte-identical files."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, table in scenario_tables(scenario_set).items():
        _write_table(table, out / name)
    return out


# ----------------------------------------------------------------------------- reading


def _read_table(folder: pathlib.Path, name: str) -> pa.Table:
    path = folder / name
    if not path.exists():
        raise ScenarioFormatError(str(path), "<file>", "missing file")
    try:
        pf = pq.ParquetFile(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one clear error
        raise ScenarioFormatError(str(path), "<file>", f"not a readable Parquet file ({e})") from e
    meta = pf.schema_arrow.metadata or {}
    fmt = meta.get(FORMAT_KEY)
    if fmt is None:
        raise ScenarioFormatError(str(path), "r2lpl.format", "missing file metadata key")
    name_part, _, ver = fmt.decode().partition("/")
    if name_part != FORMAT_NAME or not ver.split(".")[0].isdigit():
        raise ScenarioFormatError(str(path), "r2lpl.format", f"unknown format {fmt.decode()!r}")
    if int(ver.split(".")[0]) > FORMAT_VERSION:
        raise ScenarioFormatError(
            str(path), "r2lpl.format",
            f"format version {ver} is newer than this reader ({FORMAT_VERSION}); upgrade r2lpl")
    table = pf.read()
    schema = FILES[name]
    for f in schema:
        if f.name not in table.column_names:
            raise ScenarioFormatError(str(path), f.name, "missing column")
        actual = table.schema.field(f.name).type
        if not _compatible(actual, f.type):
            raise ScenarioFormatError(str(path), f.name, f"wrong type {actual}, expected {f.type}")
        if actual != f.type:
            table = table.set_column(table.column_names.index(f.name), f.name,
                                     table.column(f.name).cast(f.type))
    return table


def _compatible(actual: pa.DataType, expected: pa.DataType) -> bool:
    if actual == expected:
        return True
    if pa.types.is_string(expected):
        return pa.types.is_string(actual) or pa.types.is_large_string(actual)
    if pa.types.is_floating(expected):
        return pa.types.is_floating(actual)
    if pa.types.is_integer(expected):
        return pa.types.is_integer(actual)
    if pa.types.is_list(expected):
        return (pa.types.is_list(actual) or pa.types.is_large_list(actual)) and _compatible(
            actual.value_type, expected.value_type)
    if pa.types.is_struct(expected):
        return pa.types.is_struct(actual) and all(
            actual.get_field_index(f.name) >= 0 and _compatible(actual.field(f.name).type, f.type)
            for f in expected)
    if pa.types.is_binary(expected):
        return pa.types.is_binary(actual) or pa.types.is_large_binary(actual)
    return False


def _points(rows: list[dict[str, float]] | None) -> np.ndarray:
    if not rows:
        return np.zeros((0, 2), dtype=np.float64)
    return np.array([[p["x"], p["y"]] for p in rows], dtype=np.float64)


def _read_maps(folder: pathlib.Path) -> dict[str, types.MapData]:
    lanes_file = str(folder / "lanes.parquet")
    lanes = _read_table(folder, "lanes.parquet").to_pylist()
    maps: dict[str, types.MapData] = {}
    seen: set[tuple[str, str]] = set()
    for row in lanes:
        key = (row["map_id"], row["lane_id"])
        where = f"map {row['map_id']!r} lane {row['lane_id']!r}"
        if key in seen:
            raise ScenarioFormatError(lanes_file, "lane_id", f"duplicate id in {where}")
        seen.add(key)
        if row["kind"] not in _LANE_KINDS:
            raise ScenarioFormatError(lanes_file, "kind", f"{where}: {row['kind']!r} is not one of {_LANE_KINDS}")
        lane = types.Lane(
            lane_id=row["lane_id"], kind=row["kind"], roadblock_id=row["roadblock_id"] or row["lane_id"],
            centerline=_points(row["centerline"]), left_boundary=_points(row["left_boundary"]),
            right_boundary=_points(row["right_boundary"]), width=row["width"],
            speed_limit=row["speed_limit"], predecessors=list(row["predecessors"] or []),
            successors=list(row["successors"] or []), left_neighbor=row["left_neighbor"],
            right_neighbor=row["right_neighbor"],
        )
        for field in ("centerline", "left_boundary", "right_boundary"):
            pts = getattr(lane, field)
            if not np.all(np.isfinite(pts)):
                raise ScenarioFormatError(lanes_file, field, f"{where}: NaN or infinite coordinate")
        if len(lane.centerline) < 2:
            raise ScenarioFormatError(lanes_file, "centerline", f"{where}: needs at least 2 points")
        if len(lane.left_boundary) == 0 and len(lane.right_boundary) == 0 and not (
                lane.width and lane.width > 0):
            raise ScenarioFormatError(lanes_file, "width", f"{where}: no boundaries and no positive width")
        maps.setdefault(row["map_id"], types.MapData(row["map_id"], [])).lanes.append(lane)
    areas_file = str(folder / "map_areas.parquet")
    for row in _read_table(folder, "map_areas.parquet").to_pylist():
        where = f"map {row['map_id']!r} area {row['area_id']!r}"
        if row["kind"] not in types.MAP_AREA_KINDS:
            raise ScenarioFormatError(areas_file, "kind", f"{where}: {row['kind']!r} is not one of {types.MAP_AREA_KINDS}")
        try:
            geom = shapely.from_wkb(row["geometry"])
        except Exception as e:  # noqa: BLE001
            raise ScenarioFormatError(areas_file, "geometry", f"{where}: not valid WKB ({e})") from e
        maps.setdefault(row["map_id"], types.MapData(row["map_id"], [])).areas.append(
            types.MapArea(row["area_id"], row["kind"], geom))
    return maps


def read_scenario_set(folder: str | os.PathLike, skip_invalid: bool = False
                      ) -> tuple[types.ScenarioSet, list[str]]:
    """Read and validate a set. Returns (set, reasons for scenarios skipped by skip_invalid)."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise ScenarioFormatError(str(folder), "<folder>", "scenario set folder does not exist")
    scen_file = str(folder / "scenarios.parquet")
    tracks_file = str(folder / "tracks.parquet")
    scen = _read_table(folder, "scenarios.parquet").to_pylist()
    maps = _read_maps(folder)
    tracks = _read_table(folder, "tracks.parquet")
    lights = (_read_table(folder, "traffic_lights.parquet").to_pylist()
              if (folder / "traffic_lights.parquet").exists() else [])

    ids = [r["scenario_id"] for r in scen]
    dup = {i for i in ids if ids.count(i) > 1} if len(set(ids)) != len(ids) else set()
    if dup:
        raise ScenarioFormatError(scen_file, "scenario_id", f"duplicate ids {sorted(dup)[:3]}",
                                  scenario=sorted(dup)[0])

    cols = {c: tracks.column(c).to_numpy(zero_copy_only=False) for c in tracks.column_names
            if c in TRACKS_SCHEMA.names}
    sid = cols["scenario_id"]
    order = np.argsort(sid, kind="stable")
    bounds = {}
    if len(sid):
        sorted_ids = sid[order]
        starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
        ends = np.r_[starts[1:], len(sorted_ids)]
        bounds = {sorted_ids[a]: order[a:b] for a, b in zip(starts, ends)}
    lights_by: dict[str, list[dict]] = {}
    for r in lights:
        lights_by.setdefault(r["scenario_id"], []).append(r)

    scenarios, skipped = [], []
    for row in scen:
        try:
            scenarios.append(_build_scenario(row, cols, bounds.get(row["scenario_id"]),
                                             lights_by.get(row["scenario_id"], []), maps,
                                             scen_file, tracks_file, str(folder / "traffic_lights.parquet")))
        except ScenarioFormatError as e:
            if not skip_invalid:
                raise
            skipped.append(str(e))
    used = {s.map_id for s in scenarios}
    return types.ScenarioSet(scenarios, {k: v for k, v in maps.items() if k in used}), skipped


def _build_scenario(row: dict[str, Any], cols: dict[str, np.ndarray], idx: np.ndarray | None,
                    light_rows: list[dict], maps: dict[str, types.MapData], scen_file: str,
                    tracks_file: str, lights_file: str) -> types.Scenario:
    sid = row["scenario_id"]

    def fail(file: str, field: str, msg: str) -> ScenarioFormatError:
        return ScenarioFormatError(file, field, msg, scenario=sid)

    for field in ("scenario_id", "scenario_type", "map_id", "dt", "num_steps", "current_step",
                  "ego_track_id"):
        if row[field] is None:
            raise fail(scen_file, field, "missing value")
    if row["scenario_type"] not in types.SCENARIO_TYPES + (types.UNKNOWN_SCENARIO_TYPE,):
        raise fail(scen_file, "scenario_type", f"{row['scenario_type']!r} is not a METRICS.md type or 'unknown'")
    dt, num_steps, current = row["dt"], row["num_steps"], row["current_step"]
    if not (np.isfinite(dt) and dt > 0):
        raise fail(scen_file, "dt", f"must be a positive number, got {dt}")
    if num_steps < 2:
        raise fail(scen_file, "num_steps", f"must be at least 2, got {num_steps}")
    if not 0 <= current < num_steps - 1:
        raise fail(scen_file, "current_step", f"{current} is outside the scenario (0 … {num_steps - 2})")
    if row["map_id"] not in maps:
        raise fail(scen_file, "map_id", f"map {row['map_id']!r} has no lanes in lanes.parquet")
    lane_ids = {l.lane_id for l in maps[row["map_id"]].lanes}
    route = list(row["route_lane_ids"] or [])
    missing = [l for l in route if l not in lane_ids]
    if missing:
        raise fail(scen_file, "route_lane_ids", f"lane {missing[0]!r} is not in map {row['map_id']!r}")
    try:
        metadata = json.loads(row["metadata"]) if row["metadata"] else {}
    except json.JSONDecodeError as e:
        raise fail(scen_file, "metadata", f"not a JSON object ({e})") from e
    if idx is None or len(idx) == 0:
        raise fail(tracks_file, "scenario_id", "no track rows")

    valid_rows = cols["valid"][idx].astype(bool)
    idx = idx[valid_rows]  # false rows may be present and are ignored
    track_col = cols["track_id"][idx]
    step = cols["step"][idx].astype(np.int64)
    if np.any((step < 0) | (step >= num_steps)):
        bad = track_col[np.flatnonzero((step < 0) | (step >= num_steps))[0]]
        raise fail(tracks_file, "step", f"track {bad!r}: step outside 0 … {num_steps - 1}")
    for f in _TRACK_VALUE_FIELDS:
        vals = cols[f][idx].astype(np.float64)
        bad = ~np.isfinite(vals)
        if np.any(bad):
            raise fail(tracks_file, f, f"track {track_col[np.flatnonzero(bad)[0]]!r}: NaN or infinite value")
    ego_id = row["ego_track_id"]
    unique_ids = sorted(set(track_col.tolist()))
    if ego_id not in unique_ids:
        raise fail(tracks_file, "track_id", f"ego track {ego_id!r} has no valid rows")
    track_ids = [ego_id] + [t for t in unique_ids if t != ego_id]
    index_of = {t: i for i, t in enumerate(track_ids)}
    obj = np.array([index_of[t] for t in track_col], dtype=np.int64)
    pair = obj * num_steps + step
    if len(np.unique(pair)) != len(pair):
        dup = track_col[np.flatnonzero(np.bincount(pair)[pair] > 1)[0]]
        raise fail(tracks_file, "step", f"track {dup!r}: duplicate rows for one step")

    n = len(track_ids)
    tr = types.Trajectory.zeros((n, num_steps))
    for f in _TRACK_VALUE_FIELDS:
        getattr(tr, f)[obj, step] = cols[f][idx]
    tr.valid[obj, step] = True
    object.__setattr__(tr, "heading", types.wrap_angle(tr.heading))
    if not tr.valid[0].all():
        first = int(np.flatnonzero(~tr.valid[0])[0])
        raise fail(tracks_file, "valid", f"ego track {ego_id!r} is not valid at step {first}")

    categories = np.zeros(n, dtype=np.int8)
    cat_col = cols["category"][idx]
    _, first_row = np.unique(obj, return_index=True)
    for i, r in zip(np.unique(obj), first_row):
        name = cat_col[r]
        if name not in types.CATEGORY_NAMES:
            raise fail(tracks_file, "category", f"track {track_ids[i]!r}: unknown category {name!r}")
        categories[i] = types.ObjectCategory.from_name(name)
    if categories[0] != types.ObjectCategory.EGO:
        raise fail(tracks_file, "category", f"ego track {ego_id!r} has category "
                   f"{types.ObjectCategory(int(categories[0])).label!r}, expected 'ego'")

    lights: dict[str, np.ndarray] = {}
    for r in light_rows:
        if not 0 <= r["step"] < num_steps:
            raise fail(lights_file, "step", f"lane {r['lane_id']!r}: step {r['step']} outside the scenario")
        if r["lane_id"] not in lane_ids:
            raise fail(lights_file, "lane_id", f"lane {r['lane_id']!r} is not in map {row['map_id']!r}")
        try:
            code = types.TrafficLight.from_name(r["state"])
        except KeyError:
            raise fail(lights_file, "state", f"lane {r['lane_id']!r}: unknown state {r['state']!r}") from None
        lights.setdefault(r["lane_id"], np.zeros(num_steps, dtype=np.int8))[r["step"]] = code

    known = set(SCENARIOS_SCHEMA.names)
    return types.Scenario(
        scenario_id=sid, scenario_type=row["scenario_type"], map_id=row["map_id"], dt=float(dt),
        num_steps=int(num_steps), current_step=int(current), route_lane_ids=route,
        track_ids=track_ids, categories=categories, tracks=tr, traffic_lights=lights,
        source=row["source"] or "", split=row["split"] or "", seed=row["seed"],
        metadata=metadata, extra={k: v for k, v in row.items() if k not in known},
    )
