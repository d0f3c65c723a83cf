"""One scenario's drive as an MCAP file: Foxglove scene topics plus the exact arrays.

A file holds two views of one ``drive_log.DriveLog``:

- topics Foxglove's 3D panel draws top-down, every entity in frame ``map``
  (``foxglove.SceneUpdate`` unless said): ``/map`` (lanes and areas, once at t0),
  ``/paths`` (the whole driven and logged ego paths, once at t0), ``/ego``, ``/agents``
  (one cube per object per step, entity id = track id, lifetime one step), ``/plan`` (the
  planned trajectory of each step), ``/traffic_lights`` (when a state changes) and ``/tf``
  (``foxglove.FrameTransforms`` map → ego, so a panel can follow the ego);
- the attachment ``drive.arrays``: every array of the log, values as written, so
  ``read_drive`` is an exact round trip. It is an Arrow IPC file (media type
  ``application/vnd.apache.arrow.file``, zstd-compressed buffers) of one row: each array a
  column of nested lists, one level per axis (fixed-size below the first), its exact shape
  in the field metadata ``r2lpl.shape``; the map's ragged polylines and triangles a list (one per lane or
  polygon) of lists of fixed-size point lists; the id lists ``list<string>``; the scalar
  header JSON in the schema metadata ``r2lpl.drive``. Any Arrow reader opens it
  (``pyarrow.ipc.open_file``); docs/foxglove.md lists the columns.

Format version 2 (this one) replaced version 1's own container (magic bytes, JSON offsets,
crc32, zstd); a version 1 file is refused with a message saying to export the drive again.
Log and publish times are the sim clock (``times_s`` in ns from the scenario's step 0),
and every writer option is fixed, so one log always gives the same bytes.
Depends on numpy, pyarrow, mcap and protobuf only (no r2lpl module but `r2lpl.atomic`).
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.ipc
from foxglove_schemas_protobuf import Color_pb2, CubePrimitive_pb2, FrameTransform_pb2
from foxglove_schemas_protobuf import FrameTransforms_pb2, LinePrimitive_pb2, Pose_pb2, Quaternion_pb2
from foxglove_schemas_protobuf import SceneEntity_pb2, SceneUpdate_pb2, TriangleListPrimitive_pb2
from foxglove_schemas_protobuf import Point3_pb2, Vector3_pb2
from google.protobuf import duration_pb2, timestamp_pb2
from mcap import records as mcap_records
from mcap import stream_reader as mcap_stream_reader
from mcap import writer as mcap_writer
from mcap_protobuf import schema as mcap_schema

from r2lpl import atomic
from r2lpl.storage import drive_log

FORMAT = "r2lpl.drive"
FORMAT_VERSION = 2
FRAME = "map"
ARRAYS_ATTACHMENT = "drive.arrays"
ARRAYS_MEDIA_TYPE = "application/vnd.apache.arrow.file"
_V1_ARRAYS_MAGIC = b"R2LPLDRV"  # how a version-1 attachment (our own container) began
_HEADER_KEY = b"r2lpl.drive"  # schema metadata: the header JSON
_SHAPE_KEY = b"r2lpl.shape"  # field metadata of a dense array: its shape as JSON
_LIBRARY = f"r2lpl.storage.mcap_log/{FORMAT_VERSION}"  # fixed: no library versions in the bytes
_CHUNK_SIZE = 256 * 1024  # [bytes] uncompressed; fixed so that chunking is reproducible
PLAN_LINE_POINTS = 20  # poses of a plan drawn on /plan (the arrays keep all of them)
_ARRAYS_ZSTD_LEVEL = 3  # level 10 saves ~5 % for 3x the time
TOPICS = ("/map", "/paths", "/ego", "/agents", "/plan", "/traffic_lights", "/tf")

# Object category codes are r2lpl.sim.types.ObjectCategory (EGO = 0 … GENERIC_OBJECT = 7);
# colours follow r2lpl.sim.render.CATEGORY_COLOUR, heights [m] are for the 3D view only.
CATEGORY_RGBA = {
    0: (0.878, 0.192, 0.192, 1.0), 1: (0.290, 0.471, 0.710, 0.9), 2: (0.820, 0.478, 0.133, 0.9),
    3: (0.482, 0.310, 0.639, 0.9), 4: (0.910, 0.349, 0.047, 0.9), 5: (0.525, 0.557, 0.588, 0.9),
    6: (0.941, 0.549, 0.0, 0.9), 7: (0.286, 0.314, 0.341, 0.9),
}
CATEGORY_HEIGHT_M = {0: 1.8, 1: 1.6, 2: 1.8, 3: 1.5, 4: 0.7, 5: 1.0, 6: 1.5, 7: 1.0}
POLYGON_RGBA = {
    "drivable": (0.902, 0.902, 0.902, 1.0), "drivable_area": (0.851, 0.851, 0.851, 1.0),
    "intersection": (0.812, 0.812, 0.812, 1.0), "carpark": (0.788, 0.839, 0.890, 1.0),
    "walkway": (0.914, 0.886, 0.812, 1.0), "crosswalk": (1.0, 1.0, 1.0, 0.9),
    "stop_line": (0.698, 0.133, 0.133, 1.0),
}
LIGHT_RGBA = {1: (0.169, 0.541, 0.243, 1.0), 2: (0.961, 0.624, 0.0, 1.0), 3: (0.788, 0.165, 0.165, 1.0)}


_ARROW_TYPES = {"<f8": pa.float64(), "<f4": pa.float32(), "|b1": pa.bool_(), "|i1": pa.int8(), "<i8": pa.int64()}
_NUMPY_DTYPES = {t: np.dtype(d) for d, t in _ARROW_TYPES.items()}
_STRING_LISTS = {"agent_ids": "agent_ids", "lane_ids": "map.lane_ids", "polygon_kinds": "map.polygon_kinds"}


def _one_row(level: pa.Array, sizes: list[tuple[int, int]]) -> pa.Array:
    """Wrap ``level`` in list levels, innermost first: (length of each list, number of lists);
    the last level has one list, the row."""
    for size, count in sizes:
        level = pa.ListArray.from_arrays(pa.array(np.arange(count + 1, dtype=np.int32) * size, pa.int32()), level)
    return level


def _dense_column(a: np.ndarray) -> tuple[pa.Array, dict[bytes, bytes]]:
    """An array of shape (s0, …, sk) as one row: a list of s0 items, each a fixed-size list of
    s1 items, and so on (a list where an inner length is 0, which Arrow's fixed-size lists do
    not allow; a 0-d array as a list of one), with its field metadata."""
    shape = a.shape or (1,)
    level = pa.array(np.ascontiguousarray(a).reshape(-1), type=_ARROW_TYPES[a.dtype.str])
    for i in reversed(range(1, len(shape))):
        level = (pa.FixedSizeListArray.from_arrays(level, shape[i]) if shape[i] else
                 _one_row(level, [(0, int(np.prod(shape[:i], dtype=np.int64)))]))
    return _one_row(level, [(shape[0], 1)]), {_SHAPE_KEY: json.dumps(list(a.shape)).encode()}


def _ragged_column(points: np.ndarray, offsets: np.ndarray) -> pa.Array:
    """Parts (P_i, W) given as stacked points + offsets: one row, a list of parts, each a list of
    fixed-size (W) lists."""
    width = points.shape[1]
    values = pa.array(np.ascontiguousarray(points).reshape(-1), type=_ARROW_TYPES[points.dtype.str])
    parts = pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32), pa.int32()),
                                     pa.FixedSizeListArray.from_arrays(values, width))
    return _one_row(parts, [(len(offsets) - 1, 1)])


def _pack_arrays(header: dict, arrays: dict[str, np.ndarray]) -> bytes:
    """The Arrow IPC file of one drive's arrays (module docstring): one row, sorted columns."""
    meta = {k: v for k, v in header.items() if k not in _STRING_LISTS}
    columns = {name: (pa.array([list(header[key])], pa.list_(pa.string())), None)
               for key, name in _STRING_LISTS.items()}
    for name, a in arrays.items():
        if name.endswith(".offsets"):
            continue
        if name.endswith(".points"):
            base = name[:-len(".points")]
            columns[base] = (_ragged_column(a, arrays[f"{base}.offsets"]), None)
        else:
            columns[name] = _dense_column(a)
    names = sorted(columns)
    schema = pa.schema([pa.field(n, columns[n][0].type, nullable=False, metadata=columns[n][1]) for n in names],
                       metadata={_HEADER_KEY: json.dumps(dict(meta, format=FORMAT, version=FORMAT_VERSION),
                                                         sort_keys=True, separators=(",", ":")).encode()})
    table = pa.Table.from_arrays([columns[n][0] for n in names], schema=schema)
    sink = pa.BufferOutputStream()
    options = pa.ipc.IpcWriteOptions(compression=pa.Codec("zstd", compression_level=_ARRAYS_ZSTD_LEVEL),
                                     use_threads=False)
    with pa.ipc.new_file(sink, schema, options=options) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def _numpy(values: pa.Array, name: str) -> np.ndarray:
    if values.type not in _NUMPY_DTYPES:
        raise ValueError(f"column {name}: values of type {values.type}, "
                         "not one of float64, float32, bool, int8, int64")
    return values.to_numpy(zero_copy_only=False).astype(_NUMPY_DTYPES[values.type], copy=True)


def _unpack_arrays(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """Header and flat arrays (ragged parts as ``.points`` + ``.offsets``) of `_pack_arrays`' bytes."""
    table = pa.ipc.open_file(pa.py_buffer(data)).read_all()
    table.validate(full=True)
    if table.num_rows != 1:
        raise ValueError(f"{table.num_rows} rows, expected 1")
    header = json.loads((table.schema.metadata or {}).get(_HEADER_KEY, b"{}"))
    if header.get("version") != FORMAT_VERSION:
        raise ValueError(f"drive arrays version {header.get('version')}, this code reads {FORMAT_VERSION}")
    arrays: dict[str, np.ndarray] = {}
    for field, column in zip(table.schema, table.columns):
        level = column.combine_chunks()
        if field.name in _STRING_LISTS.values():
            key = next(k for k, v in _STRING_LISTS.items() if v == field.name)
            header[key] = level.flatten().to_pylist()
        elif field.metadata and _SHAPE_KEY in field.metadata:  # dense: check each level's lengths
            shape = json.loads(field.metadata[_SHAPE_KEY])
            for size in shape or [1]:
                if pa.types.is_fixed_size_list(level.type):
                    fits = level.type.list_size == size
                else:
                    fits = pa.types.is_list(level.type) and not (len(level) and pc.any(pc.not_equal(
                        pc.list_value_length(level), size)).as_py())
                if not fits:
                    raise ValueError(f"column {field.name}: lists do not match its shape {shape}")
                level = level.flatten()
            arrays[field.name] = _numpy(level, field.name).reshape(shape)
        else:  # ragged: one row of parts of fixed-size points
            parts = level.flatten()
            if not (pa.types.is_list(parts.type) and pa.types.is_fixed_size_list(parts.type.value_type)):
                raise ValueError(f"column {field.name}: type {field.type}, expected list<list<fixed_size_list>>")
            offsets = parts.offsets.to_numpy().astype(np.int64)
            points = parts.flatten()
            arrays[f"{field.name}.offsets"] = offsets - offsets[0]
            arrays[f"{field.name}.points"] = _numpy(points.flatten(), field.name).reshape(
                len(points), points.type.list_size)
    return header, arrays


# ---------------------------------------------------------------------------------------------
# Foxglove scene messages

def _ns(t_s: float) -> int:
    return int(round(float(t_s) * 1e9))


def _stamp(ns: int) -> timestamp_pb2.Timestamp:
    return timestamp_pb2.Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _duration(ns: int) -> duration_pb2.Duration:
    return duration_pb2.Duration(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _color(rgba) -> Color_pb2.Color:
    return Color_pb2.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _pose(x: float, y: float, z: float, heading: float) -> Pose_pb2.Pose:
    return Pose_pb2.Pose(position=Vector3_pb2.Vector3(x=x, y=y, z=z),
                         orientation=Quaternion_pb2.Quaternion(z=np.sin(heading / 2), w=np.cos(heading / 2)))


def _line(xy: np.ndarray, rgba, thickness: float, z: float = 0.0, loop: bool = False
          ) -> LinePrimitive_pb2.LinePrimitive:
    kind = LinePrimitive_pb2.LinePrimitive.LINE_LOOP if loop else LinePrimitive_pb2.LinePrimitive.LINE_STRIP
    return LinePrimitive_pb2.LinePrimitive(  # z in the pose: points carry x, y only (smaller)
        type=kind, pose=_pose(0.0, 0.0, z, 0.0), thickness=thickness, scale_invariant=False,
        points=[Point3_pb2.Point3(x=float(p[0]), y=float(p[1])) for p in xy], color=_color(rgba))


def _entity(ns: int, entity_id: str, lifetime_ns: int = 0, **primitives) -> SceneEntity_pb2.SceneEntity:
    return SceneEntity_pb2.SceneEntity(timestamp=_stamp(ns), frame_id=FRAME, id=entity_id,
                                       lifetime=_duration(lifetime_ns), **primitives)


def _cube(x, y, heading, length, width, category: int) -> CubePrimitive_pb2.CubePrimitive:
    h = CATEGORY_HEIGHT_M.get(category, 1.0)
    return CubePrimitive_pb2.CubePrimitive(
        pose=_pose(float(x), float(y), h / 2, float(heading)),
        size=Vector3_pb2.Vector3(x=float(length), y=float(width), z=h),
        color=_color(CATEGORY_RGBA.get(category, CATEGORY_RGBA[7])))


def _map_update(log: drive_log.DriveLog, ns: int) -> SceneUpdate_pb2.SceneUpdate:
    m = log.map
    entities = []
    for kind in sorted(set(m.polygon_kinds)):  # one entity per polygon kind, drawn under the lanes
        idx = [i for i, k in enumerate(m.polygon_kinds) if k == kind]
        z = -0.05 if kind == "drivable" else -0.03
        verts, tris, base = [], [], 0
        for i in idx:
            v = m.polygon_vertices(i)
            verts.append(v)
            tris.append(np.asarray(m.polygon_triangles[i], dtype=np.int64).reshape(-1) + base)
            base += len(v)
        pts = np.concatenate(verts)
        tri = TriangleListPrimitive_pb2.TriangleListPrimitive(
            pose=_pose(0.0, 0.0, z, 0.0), color=_color(POLYGON_RGBA.get(kind, (0.867, 0.867, 0.867, 1.0))),
            points=[Point3_pb2.Point3(x=float(p[0]), y=float(p[1])) for p in pts],
            indices=np.concatenate(tris).tolist())
        outlines = [_line(m.polygon_exteriors[i], (0.6, 0.6, 0.6, 1.0), 0.1, z + 0.01, loop=True)
                    for i in idx] if kind == "crosswalk" else []
        entities.append(_entity(ns, f"area/{kind}", triangles=[tri], lines=outlines))
    bounds, centres, route = [], [], []
    for i in range(len(m.lane_ids)):
        c = m.centerlines[i]
        if len(c) >= 2:
            grey = (0.678, 0.710, 0.741, 1.0)
            (route if m.on_route[i] else centres).append(
                _line(c, (0.184, 0.620, 0.267, 1.0) if m.on_route[i] else grey,
                      0.3 if m.on_route[i] else 0.1, 0.02 if m.on_route[i] else 0.01))
        if not m.is_connector[i]:
            bounds += [_line(b, (0.525, 0.557, 0.588, 1.0), 0.08, 0.0)
                       for b in (m.left_boundaries[i], m.right_boundaries[i]) if len(b) >= 2]
    entities += [_entity(ns, "lanes/boundaries", lines=bounds), _entity(ns, "lanes/centerlines", lines=centres),
                 _entity(ns, "lanes/route", lines=route)]
    return SceneUpdate_pb2.SceneUpdate(entities=entities)


def _paths_update(log: drive_log.DriveLog, ns: int) -> SceneUpdate_pb2.SceneUpdate:
    ents = []
    drive = log.simulated & log.ego.valid
    if drive.any():
        xy = np.stack([log.ego.x[drive], log.ego.y[drive]], -1)
        ents.append(_entity(ns, "ego/driven", lines=[_line(xy, CATEGORY_RGBA[0], 0.25, 0.05)]))
    if log.expert is not None and log.expert.valid.any():
        v = log.expert.valid
        xy = np.stack([log.expert.x[v], log.expert.y[v]], -1)
        ents.append(_entity(ns, "ego/expert", lines=[_line(xy, (0.110, 0.494, 0.839, 1.0), 0.15, 0.04)]))
    return SceneUpdate_pb2.SceneUpdate(entities=ents)


def _scene_messages(log: drive_log.DriveLog):
    """(topic, log_time_ns, message) in time order; per step: /tf, /ego, /agents, /plan, lights."""
    times = [_ns(t) for t in log.times_s]
    life = _ns(log.dt_s)  # per-step entities live one step unless renewed
    t0 = times[0] if times else 0
    yield "/map", t0, _map_update(log, t0)
    yield "/paths", t0, _paths_update(log, t0)
    ego, ag = log.ego, log.agents
    cats = [int(c) for c in log.agent_categories]
    last_lights = None
    if log.has_plans:  # the drawn plan: at most PLAN_LINE_POINTS poses, always the last one
        h = log.plan_poses.shape[1]
        plan_idx = np.unique(np.r_[np.arange(0, h, max(1, -(-h // PLAN_LINE_POINTS))), h - 1]) if h else []
    for k, ns in enumerate(times):
        if ego.valid[k]:
            yield "/tf", ns, FrameTransforms_pb2.FrameTransforms(transforms=[FrameTransform_pb2.FrameTransform(
                timestamp=_stamp(ns), parent_frame_id=FRAME, child_frame_id="ego",
                translation=Vector3_pb2.Vector3(x=float(ego.x[k]), y=float(ego.y[k])),
                rotation=_pose(0, 0, 0, float(ego.heading[k])).orientation)])
            yield "/ego", ns, SceneUpdate_pb2.SceneUpdate(entities=[_entity(
                ns, "ego", life, cubes=[_cube(ego.x[k], ego.y[k], ego.heading[k], ego.length[k], ego.width[k], 0)])])
        idx = np.flatnonzero(ag.valid[:, k])
        yield "/agents", ns, SceneUpdate_pb2.SceneUpdate(entities=[_entity(
            ns, log.agent_ids[i], life, cubes=[_cube(ag.x[i, k], ag.y[i, k], ag.heading[i, k],
                                                    ag.length[i, k], ag.width[i, k], cats[i])]) for i in idx])
        if log.has_plans and log.plan_valid[k]:
            yield "/plan", ns, SceneUpdate_pb2.SceneUpdate(entities=[_entity(
                ns, "plan", life, lines=[_line(log.plan_poses[k, plan_idx, :2], (0.969, 0.514, 0.675, 1.0),
                                               0.3, 0.1)])])
        lights = tuple(int(s) for s in log.light_states[:, k])
        if len(lights) and lights != last_lights:
            ents = []
            for j, lane in enumerate(log.light_lanes):
                c = log.map.centerlines[int(lane)]
                rgba = LIGHT_RGBA.get(lights[j], (0.5, 0.5, 0.5, 0.6))
                ents.append(_entity(ns, f"light/{log.map.lane_ids[int(lane)]}",
                                    lines=[_line(c[:2], rgba, 0.8, 0.15)] if len(c) >= 2 else []))
            yield "/traffic_lights", ns, SceneUpdate_pb2.SceneUpdate(entities=ents)
            last_lights = lights


# ---------------------------------------------------------------------------------------------
# write / read

def encode_drive(log: drive_log.DriveLog) -> bytes:
    """The MCAP bytes of one drive log (what ``write_drive`` puts in the file)."""
    drive_log.validate(log)
    header, arrays = drive_log.flatten(log)
    buf = io.BytesIO()
    w = mcap_writer.Writer(buf, chunk_size=_CHUNK_SIZE, compression=mcap_writer.CompressionType.ZSTD,
                           enable_crcs=True, enable_data_crcs=True)
    w.start(profile="", library=_LIBRARY)
    t0 = _ns(log.times_s[0]) if log.num_steps else 0
    w.add_metadata("r2lpl.drive", {"format": FORMAT, "version": str(FORMAT_VERSION),
                                   "scenario_id": log.scenario_id, "scenario_type": log.scenario_type,
                                   "map_id": log.map_id, "dt_s": repr(float(log.dt_s)),
                                   **{f"meta.{k}": str(v) for k, v in sorted(log.metadata.items())}})
    w.add_attachment(create_time=0, log_time=t0, name=ARRAYS_ATTACHMENT, media_type=ARRAYS_MEDIA_TYPE,
                     data=_pack_arrays(header, arrays))
    channels: dict[str, int] = {}
    for topic, ns, msg in _scene_messages(log):
        if topic not in channels:
            schema_id = mcap_schema.register_schema(w, type(msg))
            channels[topic] = w.register_channel(topic=topic, message_encoding="protobuf", schema_id=schema_id)
        w.add_message(channel_id=channels[topic], log_time=ns, publish_time=ns,
                      data=msg.SerializeToString(deterministic=True))
    w.finish()
    return buf.getvalue()


def write_drive(path: str | os.PathLike, log: drive_log.DriveLog) -> pathlib.Path:
    """Write ``log`` as MCAP at ``path`` atomically (`r2lpl.atomic`)."""
    return atomic.write_bytes(path, encode_drive(log))


def read_drive(path: str | os.PathLike) -> drive_log.DriveLog:
    """Read a file written by ``write_drive`` back to its drive_log.DriveLog (arrays byte for byte).

    The whole file is checked (magic, every record, chunk and data CRCs, the arrays'
    checksum); anything wrong raises one drive_log.DriveLogError naming the file and the problem.
    """
    path = pathlib.Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise drive_log.DriveLogError(f"{path}: cannot read ({e.strerror or e})") from None
    magic = mcap_writer.MCAP0_MAGIC
    if data[:len(magic)] != magic:
        raise drive_log.DriveLogError(f"{path}: not an MCAP file (bad magic); write it with r2lpl's write_drive")
    if len(data) < 2 * len(magic) or data[-len(magic):] != magic:
        raise drive_log.DriveLogError(f"{path}: truncated MCAP file (no footer: the write did not finish); "
                            "write it again")
    attachment, footer = None, None
    try:
        for record in mcap_stream_reader.StreamReader(io.BytesIO(data), validate_crcs=True).records:
            if isinstance(record, mcap_records.Attachment) and record.name == ARRAYS_ATTACHMENT:
                attachment = record
            elif isinstance(record, mcap_records.Footer):
                footer = record
    except Exception as e:  # the mcap reader raises many kinds on corrupt bytes
        raise drive_log.DriveLogError(f"{path}: corrupt MCAP file ({type(e).__name__}: {e}); write it again") from None
    if footer is None:
        raise drive_log.DriveLogError(f"{path}: truncated MCAP file (no footer record); write it again")
    # The stream reader checks chunk and data-section CRCs; the summary's CRC is checked here
    # (it covers the summary and the footer up to the CRC field, magic excluded).
    end = len(data) - len(magic) - 4
    if footer.summary_crc != 0 and footer.summary_start and \
            zlib.crc32(data[footer.summary_start:end]) != footer.summary_crc:
        raise drive_log.DriveLogError(f"{path}: corrupt MCAP file (summary CRC mismatch); write it again")
    if attachment is None:
        raise drive_log.DriveLogError(f"{path}: MCAP file without the {ARRAYS_ATTACHMENT!r} attachment: "
                            "not a drive log written by r2lpl's write_drive")
    if bytes(attachment.data[:len(_V1_ARRAYS_MAGIC)]) == _V1_ARRAYS_MAGIC:
        raise drive_log.DriveLogError(f"{path}: drive log format version 1, which this r2lpl no longer reads "
                            f"(version {FORMAT_VERSION} keeps the arrays as Arrow IPC); export the drive "
                            "again (r2lpl evaluate ... --mcap-dir DIR)")
    try:
        header, arrays = _unpack_arrays(bytes(attachment.data))
        if header.get("format") != FORMAT:
            raise ValueError(f"format {header.get('format')!r}, expected {FORMAT!r}")
        log = drive_log.unflatten(header, arrays)
        drive_log.validate(log)
    except (ValueError, KeyError, TypeError, pa.ArrowException) as e:
        raise drive_log.DriveLogError(f"{path}: bad {ARRAYS_ATTACHMENT} attachment ({e}); write it again") from None
    return log
