"""ScenarioNet importer: unified scenario description pickles (e.g. nuScenes) -> ScenarioSet.

A ScenarioNet ``.pkl`` is a dict: ``tracks`` {id: {type, state: {position (T, 2|3),
heading (T,), velocity (T, 2), valid (T,), length/width (T, 1)}, metadata}},
``map_features`` {id: {type, polyline, [polygon], ...}}, ``dynamic_map_states`` (traffic
lights), ``metadata`` (sdc_id, dataset, sample_rate, ...). Pickles can run code when
loaded, so ``restricted_load`` admits only the globals numpy arrays need and builtin
containers, and refuses everything else with the file and the global named.

nuScenes specifics handled here: the ego pose is the rear axle (moved forward to the box
centre) and the converter stores its size as (length, width) = (1.73, 4.08), i.e. swapped;
velocities are re-derived from positions (the source's are raw differences, 0 at the end);
lanes carry no connectivity, so successors/predecessors come from endpoint proximity and
same-direction neighbours from lateral offsets; lane records have a polygon, lane
connectors do not; the 100 km/h speed limit is the converter's placeholder (-> None); the
``boundary_*`` road lines are the closed rings of the drivable surface; the ego's poses
(with up to 4 cm along-track jitter) are smoothed by a cubic Savitzky-Golay fit over 3 s
(`EGO_SMOOTHING_S`; ``ego_smoothing_s=0`` keeps them raw). Data licence: CC BY-NC-SA 4.0
(nuScenes terms of use).
"""

from __future__ import annotations

import builtins
import dataclasses
import functools
import importlib
import pathlib
import pickle

import numpy as np
import shapely
import shapely.geometry

from r2lpl.sim import types
from r2lpl.sim.importers import common
from r2lpl.sim.importers import lanes as lanes_lib
from r2lpl.sim.importers import tracks as tracks_lib

C = types.ObjectCategory
# Globals a pickled numpy array needs (both numpy 1 and numpy 2 module names) and the
# builtin containers; "_codecs.encode" is how protocol <= 2 pickles carry array bytes.
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray") for n in ("_reconstruct", "scalar")]
    + [("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
       ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")]
    + [("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "bytearray", "bytes")])
CATEGORIES: dict[str, types.ObjectCategory] = {
    "VEHICLE": C.VEHICLE, "PEDESTRIAN": C.PEDESTRIAN, "CYCLIST": C.BICYCLE,
    "TRAFFIC_CONE": C.TRAFFIC_CONE, "TRAFFIC_BARRIER": C.BARRIER,
    # TRAFFIC_OBJECT, OTHER, UNSET, ...: GENERIC_OBJECT
}
DEFAULT_BOX_SIZES_M = {C.VEHICLE: (4.5, 2.0), C.PEDESTRIAN: (0.6, 0.6), C.BICYCLE: (2.0, 0.7)}
LIGHT_STATES = (("STOP", types.TrafficLight.RED), ("CAUTION", types.TrafficLight.YELLOW),
                ("GO", types.TrafficLight.GREEN))  # substrings of LANE_STATE_* names
# Renault Zoe (nuScenes): rear axle -> box centre [m]; other datasets give the box centre.
EGO_REAR_AXLE_TO_CENTRE_M = {"nuscenes": 1.385}
PLACEHOLDER_SPEED_LIMIT_KMH = {"nuscenes": 100.0}
# nuScenes has no velocity annotations: the converter's are raw forward differences, 0 at
# each track's last step; smoothed differences of the positions replace them.
VELOCITY_FROM_POSITIONS = ("nuscenes",)
# [s] Savitzky-Golay window of the ego's poses, per dataset. nuScenes' converted ego track
# jitters along the track (residual from the 3 s fit: 1.2-3.9 cm std on the sample scenes;
# second-difference accelerations up to 20 m/s^2, which fail comfort under the perfect
# controller); nuPlan's ego poses are smooth localisation output.
# Datasets not named here keep their poses; ``ego_smoothing_s`` overrides (0: the raw poses).
EGO_SMOOTHING_S = {"nuscenes": 3.0}
LANE_WIDTH_RANGE_M = (2.5, 6.0)
NOT_SCENARIOS = ("dataset_summary.pkl", "dataset_mapping.pkl")  # ScenarioNet index files


class RefusedGlobalError(common.SourceError):
    """A pickle asked for a global outside ALLOWED_GLOBALS; nothing was executed."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, path: pathlib.Path):
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str):
        module = "builtins" if module == "__builtin__" else module
        if (module, name) not in ALLOWED_GLOBALS:
            raise RefusedGlobalError(self._path, f"refused global {module}.{name}: only numpy "
                                     "arrays and builtin containers may be unpickled")
        if module == "builtins":
            return getattr(builtins, name)
        # numpy 2 keeps numpy.core only as a deprecated alias of numpy._core
        if hasattr(np, "_core"):
            module = module.replace("numpy.core", "numpy._core")
        else:
            module = module.replace("numpy._core", "numpy.core")
        return getattr(importlib.import_module(module), name)


def restricted_load(path) -> object:
    """Unpickle ``path`` admitting only numpy arrays and builtin containers."""
    path = pathlib.Path(path)
    try:
        with path.open("rb") as f:
            return _RestrictedUnpickler(f, path).load()
    except common.SourceError:
        raise
    except Exception as exc:  # a corrupt pickle can raise almost anything
        raise common.SourceError(path, f"not a readable pickle ({type(exc).__name__}: {exc})") from None


def import_scenarionet(sources: list[pathlib.Path], ego_smoothing_s: float | None = None
                       ) -> tuple[types.ScenarioSet, list[str]]:
    """Import ScenarioNet pickles (files or folders of them); returns (set, ["PATH: reason"]).

    ego_smoothing_s [s]: the window of the ego-pose fit (`tracks_lib.smooth_poses`); None: the
    dataset's default (EGO_SMOOTHING_S), 0: the raw source poses."""
    if ego_smoothing_s is not None and not (np.isfinite(ego_smoothing_s) and ego_smoothing_s >= 0.0):
        raise ValueError(f"ego_smoothing_s must be a window in seconds >= 0 (0: raw poses), got {ego_smoothing_s}")
    return common.run_importer(sources, find_pickles, functools.partial(import_pickle, ego_smoothing_s=ego_smoothing_s),
                               "ScenarioNet .pkl file")


def find_pickles(src: pathlib.Path) -> list[pathlib.Path]:
    if src.is_file():
        return [src]
    return sorted(p for p in src.rglob("*.pkl") if p.name not in NOT_SCENARIOS)


def _get(path, d, key: str, record: str, kind=None):
    if not isinstance(d, dict) or key not in d:
        raise common.SourceError(path, "missing", record, key)
    value = d[key]
    if kind is not None and not isinstance(value, kind):
        names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        raise common.SourceError(path, f"is {type(value).__name__}, expected {names}", record, key)
    return value


def _number(path, d: dict, key: str, record: str, default: float) -> float:
    value = d.get(key)
    if value is None:
        return float(default)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise common.SourceError(path, f"is {type(value).__name__}, expected a number", record, key) from None


def _array(path, value, record: str, field: str, num_steps: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise common.SourceError(path, "not numeric", record, field) from None
    if arr.ndim == 0 or arr.shape[0] != num_steps:
        raise common.SourceError(path, f"has shape {arr.shape}, expected {num_steps} steps first",
                                 record, field)
    return arr.reshape(num_steps, -1)


# ------------------------------------------------------------------ scenario
def import_pickle(path: pathlib.Path, ego_smoothing_s: float | None = None) -> tuple[types.Scenario, types.MapData]:
    """One ScenarioNet pickle -> (Scenario, MapData); raises common.SourceError on bad input.
    ego_smoothing_s: as `import_scenarionet`."""
    data = restricted_load(path)
    if not isinstance(data, dict):
        raise common.SourceError(path, f"top level is {type(data).__name__}, expected a dict")
    meta = _get(path, data, "metadata", "scenario", dict)
    tracks = _get(path, data, "tracks", "scenario", dict)
    features = _get(path, data, "map_features", "scenario", dict)
    sdc = str(_get(path, meta, "sdc_id", "metadata"))
    if sdc not in tracks:
        raise common.SourceError(path, f"ego track {sdc!r} is not in tracks", "metadata", "sdc_id")
    dataset = str(meta.get("dataset", "scenarionet")).lower()
    scene = next((str(v) for v in (data.get("id"), meta.get("scenario_id"), path.stem)
                  if isinstance(v, str) and v), path.stem)
    ego_state = _get(path, tracks[sdc], "state", f"track {sdc}", dict)
    ego_pos = _get(path, ego_state, "position", f"track {sdc}", (list, np.ndarray))
    dt_src = _number(path, meta, "sample_rate", "metadata", common.DT_S)
    num_src = int(_number(path, data, "length", "scenario", len(ego_pos)))
    if dt_src <= 0 or num_src < 1:
        raise common.SourceError(path, f"sample_rate {dt_src} s and length {num_src} must be positive",
                                 "scenario", "length")
    t_src = np.arange(num_src) * dt_src
    t_grid = np.arange(int(np.floor(t_src[-1] / common.DT_S + 1e-6)) + 1) * common.DT_S

    notes = []
    order = [sdc] + sorted(set(tracks) - {sdc}, key=str)
    rows, cats = [], []
    for tid in order:
        rows.append(_track(path, tid, tracks[tid], num_src, t_src, t_grid, dt_src))
        cats.append(int(C.EGO if tid == sdc else common.map_category(tracks[tid].get("type", ""), CATEGORIES)))
    ego = rows[0]
    if ego["valid"].any() and np.median(ego["length"][ego["valid"]]) < np.median(ego["width"][ego["valid"]]):
        ego["length"], ego["width"] = ego["width"], ego["length"]
        notes.append("ego length and width were swapped in the source; swapped back")
    offset = EGO_REAR_AXLE_TO_CENTRE_M.get(dataset, 0.0)
    ego["x"], ego["y"] = tracks_lib.shift_forward(ego["x"], ego["y"], ego["heading"], offset)

    smoothing_s = EGO_SMOOTHING_S.get(dataset, 0.0) if ego_smoothing_s is None else float(ego_smoothing_s)

    map_id = f"{common.sanitize_id(dataset)}-{common.sanitize_id(scene)}"
    map_data, map_notes = read_map(path, features, map_id, dataset)
    states = {} if data.get("dynamic_map_states") is None else data["dynamic_map_states"]
    if not isinstance(states, dict):
        raise common.SourceError(path, f"is {type(states).__name__}, expected dict", "scenario",
                                 "dynamic_map_states")
    lights = _traffic_lights(path, states, map_data, t_src, t_grid)
    track_meta = {str(t): tracks[t]["metadata"].get("type") for t in order
                  if isinstance(tracks[t].get("metadata"), dict)}
    metadata = {
        "source_paths": [str(path)], "dataset": dataset, "dataset_version": str(data.get("version", "")),
        "source_ids": {"scene": scene, "scenario_token": str(meta.get("scenario_token", "")),
                       "map": str(meta.get("map", "")), "sdc_id": sdc,
                       "track_ids": "track_ids are the source track ids (object tokens)"},
        "source_types": {k: str(v) for k, v in track_meta.items() if v is not None},
        "box_sizes": "source", "source_dt_s": dt_src,
        "velocities": ("smoothed finite differences (Savitzky-Golay)" if dataset in VELOCITY_FROM_POSITIONS
                       else "source"),
        "ego_box": f"source ego position moved {offset} m forward (rear axle -> box centre)",
        "ego_smoothing": (f"Savitzky-Golay fit (order {tracks_lib.SMOOTHING_POLYORDER}, {smoothing_s:g} s window) of "
                          "the ego's x, y and heading per valid run; import with --ego-smoothing-s 0 for "
                          "the raw poses" if smoothing_s > 0 else "none: the source's poses"),
        "traffic_lights": "from dynamic_map_states" if lights else "none in the source",
        "notes": notes + map_notes,
    }
    scenario = tracks_lib.finish_scenario(
        path, scenario_id=map_id, map_data=map_data, source=common.sanitize_id(dataset),
        track_ids=[common.sanitize_id(t) for t in order], categories=cats,
        tracks=tracks_lib.stack_tracks(rows), metadata=metadata, traffic_lights=lights,
        velocities_from_positions=dataset in VELOCITY_FROM_POSITIONS, ego_smoothing_s=smoothing_s)
    return scenario, map_data


def _track(path, tid, track, num_src, t_src, t_grid, dt_src) -> dict[str, np.ndarray]:
    """One source track on the 0.1 s grid, as (T,) arrays."""
    record = f"track {tid}"
    state = _get(path, track, "state", record, dict)
    valid = _array(path, _get(path, state, "valid", record), record, "state.valid", num_src)[:, 0] > 0.5
    pos = _array(path, _get(path, state, "position", record), record, "state.position", num_src)
    head = _array(path, _get(path, state, "heading", record), record, "state.heading", num_src)[:, 0]
    vel = _array(path, _get(path, state, "velocity", record), record, "state.velocity", num_src)
    cat = common.map_category(track.get("type", ""), CATEGORIES)
    default = DEFAULT_BOX_SIZES_M.get(cat, (1.0, 1.0))
    sizes = [_array(path, state[k], record, f"state.{k}", num_src)[:, 0] if k in state
             else np.full(num_src, d) for k, d in (("length", default[0]), ("width", default[1]))]
    for name, arr in (("position", pos[:, :2]), ("heading", head), ("velocity", vel[:, :2]),
                      ("length", sizes[0]), ("width", sizes[1])):
        common.require_finite(path, np.asarray(arr)[valid],
                              lambda i, idx=np.flatnonzero(valid): f"{record} step {idx[i]}", f"state.{name}")
    cols = np.stack([pos[:, 0], pos[:, 1], head, vel[:, 0], vel[:, 1], sizes[0], sizes[1]], -1)
    if abs(dt_src - common.DT_S) < 1e-6:
        grid, ok = cols, valid
    else:
        v = cols[valid].copy()
        v[:, 2] = np.unwrap(v[:, 2])
        grid, ok = (tracks_lib.interpolate_to_grid(t_src[valid], v, t_grid, 1.5 * dt_src, 0.01)
                    if valid.any() else (np.zeros((len(t_grid), 7)), np.zeros(len(t_grid), bool)))
    return dict(zip(("x", "y", "heading", "vx", "vy", "length", "width"), grid.T.copy()), valid=ok)


def _traffic_lights(path, states: dict, map_data: types.MapData, t_src, t_grid) -> dict[str, np.ndarray]:
    """lane id -> (T,) int8 TrafficLight from ScenarioNet ``dynamic_map_states``."""
    lane_ids = {ln.lane_id for ln in map_data.lanes}
    nearest = np.clip(np.searchsorted(t_src, t_grid - 1e-9), 0, len(t_src) - 1)
    out = {}
    for key, rec in states.items():
        record = f"dynamic_map_state {key}"
        lane = common.sanitize_id(rec.get("lane", key) if isinstance(rec, dict) else key)
        raw = _get(path, _get(path, rec, "state", record, dict), "object_state", record, (list, np.ndarray))
        if lane not in lane_ids or len(raw) != len(t_src):
            continue
        codes = np.array([next((v for k, v in LIGHT_STATES if k in str(s).upper()), types.TrafficLight.UNKNOWN)
                          for s in raw], dtype=np.int8)
        out[lane] = codes[nearest]
    return out


# ------------------------------------------------------------------ map
def read_map(path, features: dict, map_id: str, dataset: str) -> tuple[types.MapData, list[str]]:
    """ScenarioNet ``map_features`` -> (MapData, notes for metadata)."""
    lanes, areas, rings, notes = [], [], [], []
    placeholder = PLACEHOLDER_SPEED_LIMIT_KMH.get(dataset)
    given_graph = False
    for fid, feat in features.items():
        record = f"map_feature {fid}"
        kind = str(_get(path, feat, "type", record))
        if kind.startswith("LANE_") and kind != "LANE_BIKE_LANE":
            centre = _dedupe(lanes_lib.polyline_xy(path, _get(path, feat, "polyline", record), record, "polyline"))
            if len(centre) < 2:
                notes.append(f"lane {fid} has fewer than 2 distinct points; left out")
                continue
            polygon = feat.get("polygon")
            limit = _number(path, feat, "speed_limit_kmh", record, np.nan)
            given_graph |= bool(feat.get("exit_lanes") or feat.get("entry_lanes"))
            lanes.append(types.Lane(
                lane_id=common.sanitize_id(fid),
                kind="lane_connector" if dataset == "nuscenes" and polygon is None else "lane",
                roadblock_id="", centerline=centre, left_boundary=np.zeros((0, 2)),
                right_boundary=np.zeros((0, 2)),
                width=_width_from_polygon(path, polygon, centre, record),
                speed_limit=None if np.isnan(limit) or limit == placeholder else limit / 3.6,
                successors=[common.sanitize_id(x) for x in feat.get("exit_lanes") or []],
                predecessors=[common.sanitize_id(x) for x in feat.get("entry_lanes") or []],
                extra={"source_type": kind}))
        elif kind == "CROSSWALK" and feat.get("polygon") is not None:
            ring = lanes_lib.polyline_xy(path, feat["polygon"], record, "polygon", min_points=3)
            areas.append(types.MapArea(f"cw-{common.sanitize_id(fid)}", "crosswalk",
                                       shapely.make_valid(shapely.geometry.Polygon(ring))))
        elif str(fid).startswith("boundary_"):
            ring = lanes_lib.polyline_xy(path, _get(path, feat, "polyline", record), record, "polyline")
            if len(ring) >= 4 and np.allclose(ring[0], ring[-1]):
                rings.append(shapely.geometry.Polygon(ring))
    if not lanes:
        raise common.SourceError(path, "no lanes (LANE_* features with a polyline)", "map_features", "type")
    if not given_graph:
        lanes = lanes_lib.infer_neighbours(lanes_lib.infer_lane_graph(lanes))
        notes.append("lane graph inferred: successors from endpoint proximity (<= 1.5 m, <= 30 deg), "
                     "neighbours from parallel lanes 2-5 m to the side")
    lanes = _connector_widths(lanes)
    lanes = lanes_lib.assign_roadblocks(lanes)
    if rings:  # even-odd rule: a ring inside another ring is a hole
        surface = shapely.make_valid(shapely.geometry.Polygon())
        for ring in rings:
            surface = surface.symmetric_difference(shapely.make_valid(ring))
        for k, poly in enumerate(getattr(surface, "geoms", [surface])):
            if poly.geom_type == "Polygon" and poly.area > 1.0:
                areas.append(types.MapArea(f"da-{k}", "drivable_area", poly))
    return types.MapData(map_id=map_id, lanes=lanes, areas=areas), notes


def _dedupe(line: np.ndarray) -> np.ndarray:
    keep = np.concatenate([[True], np.hypot(*np.diff(line, axis=0).T) > 1e-3])
    return line[keep]


def _width_from_polygon(path, polygon, centre: np.ndarray, record: str) -> float | None:
    """Lane width [m]: twice the median distance from the centreline to the lane polygon edge."""
    if polygon is None:
        return None
    ring = lanes_lib.polyline_xy(path, polygon, record, "polygon", min_points=3)
    edge = shapely.geometry.LinearRing(ring)
    d = shapely.distance(edge, shapely.points(centre))
    return float(np.clip(2.0 * np.median(d), *LANE_WIDTH_RANGE_M))


def _connector_widths(lanes: list[types.Lane]) -> list[types.Lane]:
    """Lanes without a polygon take the mean width of the lanes they connect (else 3.5 m)."""
    width = {ln.lane_id: ln.width for ln in lanes}
    out = []
    for ln in lanes:
        if ln.width is None:
            linked = [width[i] for i in ln.predecessors + ln.successors if width.get(i) is not None]
            ln = dataclasses.replace(ln, width=float(np.mean(linked)) if linked
                                     else lanes_lib.DEFAULT_LANE_WIDTH_M)
        out.append(ln)
    return out
