"""One scenario's drive as arrays (`DriveLog`: the ego, the objects, the map around them, the
plans), its flat form (``name -> array``, ragged polylines as points + offsets) and its checks.
`mcap_log` writes and reads it as MCAP (Foxglove topics plus the exact arrays)."""

from __future__ import annotations

import dataclasses

import numpy as np


class DriveLogError(ValueError):
    """A drive log file that cannot be read (truncated, corrupt, not ours) or a bad DriveLog."""


@dataclasses.dataclass(frozen=True)
class Boxes:
    """Box tracks, shape (T,) (the ego) or (N, T) (objects) for every field.

    x, y: box centre [m], heading [rad], length, width [m] (float64 or float32);
    valid (bool): the object exists at that step.
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray

    @property
    def shape(self) -> tuple[int, ...]:
        return self.x.shape


@dataclasses.dataclass(frozen=True)
class MapLayers:
    """The map around a drive as plain polylines and polygons, map frame [m].

    Lanes (L): centreline, left and right boundary (P, 2) each (a boundary may be (0, 2)),
    ``is_connector`` and ``on_route`` (L,) bool. Polygons (K): ``polygon_kinds`` is
    ``"drivable"`` (the union of lanes and drivable areas) or a map-area kind (crosswalk,
    intersection, walkway, carpark, stop_line, drivable_area); ``polygon_exteriors`` (P, 2)
    rings (closed: first point repeated last), holes (P, 2) with ``hole_polygon`` (M,) int64
    naming their polygon, and ``polygon_triangles`` (Q, 3) int64: a triangulation of each
    polygon (holes cut out) for viewers, indices into ``polygon_vertices(k)``.
    """

    lane_ids: list[str]
    centerlines: list[np.ndarray]
    left_boundaries: list[np.ndarray]
    right_boundaries: list[np.ndarray]
    is_connector: np.ndarray
    on_route: np.ndarray
    polygon_kinds: list[str]
    polygon_exteriors: list[np.ndarray]
    polygon_holes: list[np.ndarray]
    hole_polygon: np.ndarray
    polygon_triangles: list[np.ndarray]

    def polygon_vertices(self, k: int) -> np.ndarray:
        """(V, 2) polygon k's exterior ring then its holes' rings, as stored, concatenated."""
        rings = [self.polygon_exteriors[k]] + [h for h, o in zip(self.polygon_holes, self.hole_polygon) if o == k]
        return np.concatenate(rings, axis=0)

    @classmethod
    def empty(cls) -> "MapLayers":
        return cls([], [], [], [], np.zeros(0, bool), np.zeros(0, bool), [], [], [],
                   np.zeros(0, np.int64), [])


@dataclasses.dataclass(frozen=True)
class DriveLog:
    """One scenario's drive (no batch axis). T steps, N objects (the ego excluded), H plan poses.

    times_s (T,) [s] from the scenario's step 0; simulated (T,) bool: steps the simulator
    drove (before them the ego is its log); ego Boxes (T,) as driven; ego_speed_mps (T,);
    expert Boxes (T,) or None: the logged ego; agents Boxes (N, T) as simulated, with
    agent_ids (N,) and agent_categories (N,) int8 (sim.types.ObjectCategory codes);
    light_lanes (K,) int64 index into ``map`` lanes, light_states (K, T) int8
    (sim.types.TrafficLight); plan_poses (T, H, 3) rear-axle x, y [m], heading [rad] in the
    map frame, plan_times_s (H,) [s] after each step, plan_valid (T,) bool: steps with a plan
    (all three None when plans were not recorded); metadata: free-form strings (planner, …).
    """

    scenario_id: str
    scenario_type: str
    map_id: str
    dt_s: float
    times_s: np.ndarray
    simulated: np.ndarray
    ego: Boxes
    ego_speed_mps: np.ndarray
    expert: Boxes | None
    agents: Boxes
    agent_ids: list[str]
    agent_categories: np.ndarray
    map: MapLayers
    light_lanes: np.ndarray
    light_states: np.ndarray
    plan_poses: np.ndarray | None = None
    plan_times_s: np.ndarray | None = None
    plan_valid: np.ndarray | None = None
    metadata: dict[str, str] = dataclasses.field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.times_s.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.agents.shape[0])

    @property
    def has_plans(self) -> bool:
        return self.plan_poses is not None

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array of the log by a flat name (ragged lists as ``.points`` + ``.offsets``)."""
        return flatten(self)[1]

    def validate(self) -> None:
        """Raise DriveLogError naming the first field whose shape or dtype is inconsistent."""
        validate(self)


# ---------------------------------------------------------------------------------------------
# flat arrays <-> DriveLog

BOX_FIELDS = tuple(f.name for f in dataclasses.fields(Boxes))
RAGGED = ("centerlines", "left_boundaries", "right_boundaries", "polygon_exteriors",
           "polygon_holes", "polygon_triangles")
RAGGED_TAIL = {"polygon_triangles": (3,)}  # the rest are (P, 2) points [m]
_ALLOWED_DTYPES = {"<f8", "<f4", "|b1", "|i1", "<i8"}


def _ragged(parts: list[np.ndarray], name: str, tail: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    dtypes = {np.asarray(p).dtype for p in parts}
    if len(dtypes) > 1:
        raise DriveLogError(f"map.{name}: one dtype for every part, got {sorted(map(str, dtypes))}")
    dtype = dtypes.pop() if dtypes else np.dtype(np.int64 if name == "polygon_triangles" else np.float64)
    for i, p in enumerate(parts):
        if p.ndim != 1 + len(tail) or p.shape[1:] != tail:
            raise DriveLogError(f"map.{name}[{i}]: shape {p.shape}, expected (P, {', '.join(map(str, tail))})")
    points = np.concatenate(parts, axis=0) if parts else np.zeros((0,) + tail, dtype)
    offsets = np.cumsum([0] + [len(p) for p in parts]).astype(np.int64)
    return points, offsets


def flatten(log: DriveLog) -> tuple[dict, dict[str, np.ndarray]]:
    header = {
        "scenario_id": log.scenario_id, "scenario_type": log.scenario_type, "map_id": log.map_id,
        "dt_s": float(log.dt_s), "agent_ids": list(log.agent_ids), "lane_ids": list(log.map.lane_ids),
        "polygon_kinds": list(log.map.polygon_kinds), "has_expert": log.expert is not None,
        "has_plans": log.has_plans, "metadata": dict(log.metadata),
    }
    arrays: dict[str, np.ndarray] = {
        "times_s": log.times_s, "simulated": log.simulated, "ego_speed_mps": log.ego_speed_mps,
        "agent_categories": log.agent_categories, "light_lanes": log.light_lanes,
        "light_states": log.light_states, "map.is_connector": log.map.is_connector,
        "map.on_route": log.map.on_route, "map.hole_polygon": log.map.hole_polygon,
    }
    for group in ("ego", "expert", "agents"):
        boxes = getattr(log, group)
        if boxes is not None:
            arrays.update({f"{group}.{f}": getattr(boxes, f) for f in BOX_FIELDS})
    for name in RAGGED:
        points, offsets = _ragged(list(getattr(log.map, name)), name, RAGGED_TAIL.get(name, (2,)))
        arrays[f"map.{name}.points"] = points
        arrays[f"map.{name}.offsets"] = offsets
    if log.has_plans:
        arrays.update({"plan_poses": log.plan_poses, "plan_times_s": log.plan_times_s,
                       "plan_valid": log.plan_valid})
    return header, {k: np.asarray(v) for k, v in arrays.items()}


def unflatten(header: dict, arrays: dict[str, np.ndarray]) -> DriveLog:
    def boxes(group: str) -> Boxes:
        return Boxes(**{f: arrays[f"{group}.{f}"] for f in BOX_FIELDS})

    def ragged(name: str) -> list[np.ndarray]:
        pts, off = arrays[f"map.{name}.points"], arrays[f"map.{name}.offsets"]
        return [pts[off[i]:off[i + 1]] for i in range(len(off) - 1)]

    layers = MapLayers(
        lane_ids=list(header["lane_ids"]), centerlines=ragged("centerlines"),
        left_boundaries=ragged("left_boundaries"), right_boundaries=ragged("right_boundaries"),
        is_connector=arrays["map.is_connector"], on_route=arrays["map.on_route"],
        polygon_kinds=list(header["polygon_kinds"]), polygon_exteriors=ragged("polygon_exteriors"),
        polygon_holes=ragged("polygon_holes"), hole_polygon=arrays["map.hole_polygon"],
        polygon_triangles=ragged("polygon_triangles"))
    plans = header["has_plans"]
    return DriveLog(
        scenario_id=header["scenario_id"], scenario_type=header["scenario_type"],
        map_id=header["map_id"], dt_s=float(header["dt_s"]), times_s=arrays["times_s"],
        simulated=arrays["simulated"], ego=boxes("ego"), ego_speed_mps=arrays["ego_speed_mps"],
        expert=boxes("expert") if header["has_expert"] else None, agents=boxes("agents"),
        agent_ids=list(header["agent_ids"]), agent_categories=arrays["agent_categories"],
        map=layers, light_lanes=arrays["light_lanes"], light_states=arrays["light_states"],
        plan_poses=arrays["plan_poses"] if plans else None,
        plan_times_s=arrays["plan_times_s"] if plans else None,
        plan_valid=arrays["plan_valid"] if plans else None, metadata=dict(header["metadata"]))


def validate(log: DriveLog) -> None:
    t = log.times_s.shape
    if log.times_s.ndim != 1:
        raise DriveLogError(f"times_s: shape {t}, expected (T,)")
    n = len(log.agent_ids)
    expect = {"simulated": t, "ego_speed_mps": t, "agent_categories": (n,),
              "light_states": (len(log.light_lanes),) + t, "map.is_connector": (len(log.map.lane_ids),),
              "map.on_route": (len(log.map.lane_ids),)}
    for g, shape in (("ego", t), ("expert", t), ("agents", (n,) + t)):
        expect.update({f"{g}.{f}": shape for f in BOX_FIELDS})
    if log.has_plans:
        if log.plan_times_s is None or log.plan_valid is None or log.plan_poses.ndim != 3:
            raise DriveLogError("plan_poses, plan_times_s and plan_valid: give all three or none")
        expect.update({"plan_poses": t + (len(log.plan_times_s), 3), "plan_valid": t})
    _, arrays = flatten(log)
    for name, a in arrays.items():
        if a.dtype.str not in _ALLOWED_DTYPES:
            raise DriveLogError(f"{name}: dtype {a.dtype} is not one of float64, float32, bool, int8, int64")
        if name in expect and a.shape != expect[name]:
            raise DriveLogError(f"{name}: shape {a.shape}, expected {expect[name]}")
        is_flag = name.endswith("valid") or name in ("simulated", "map.is_connector", "map.on_route")
        if is_flag != (a.dtype == bool):
            raise DriveLogError(f"{name}: dtype {a.dtype}, expected {'bool' if is_flag else 'numbers'}")
    if len(log.map.polygon_exteriors) != len(log.map.polygon_kinds) or \
            len(log.map.polygon_triangles) != len(log.map.polygon_kinds):
        raise DriveLogError("map: polygon_kinds, polygon_exteriors and polygon_triangles differ in length")
    if len(log.map.hole_polygon) != len(log.map.polygon_holes):
        raise DriveLogError("map: hole_polygon and polygon_holes differ in length")
    for k, tri in enumerate(log.map.polygon_triangles):
        if len(tri) and (tri.min() < 0 or tri.max() >= len(log.map.polygon_vertices(k))):
            raise DriveLogError(f"map.polygon_triangles[{k}]: index outside the polygon's vertices")
    for j, lane in enumerate(log.light_lanes):
        if not 0 <= lane < len(log.map.lane_ids):
            raise DriveLogError(f"light_lanes[{j}]: lane {lane} is not in the map's {len(log.map.lane_ids)} lanes")
    if not (len(log.map.centerlines) == len(log.map.left_boundaries) == len(log.map.right_boundaries)
            == len(log.map.lane_ids)):
        raise DriveLogError("map: lane_ids, centerlines and boundaries differ in length")
