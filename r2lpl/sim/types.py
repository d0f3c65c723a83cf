"""Array dataclasses for scenarios, maps and simulator state.

Batch dimensions come first; every value array has a boolean ``valid`` mask beside it.
Axis names used in shape comments: B scenarios, N objects, T steps, L lanes, P points.
Within one scenario the ego is always object 0.
Units: metres, seconds, radians (heading counter-clockwise from +x, wrapped to (-pi, pi]).
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np


class ObjectCategory(enum.IntEnum):
    """nuPlan's tracked-object types (FORMAT.md `category`)."""

    EGO = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    BICYCLE = 3
    TRAFFIC_CONE = 4
    BARRIER = 5
    CZONE_SIGN = 6
    GENERIC_OBJECT = 7

    @classmethod
    def from_name(cls, name: str) -> "ObjectCategory":
        return cls[name.upper()]

    @property
    def label(self) -> str:
        return self.name.lower()


CATEGORY_NAMES: tuple[str, ...] = tuple(c.label for c in ObjectCategory)
# Static object types: never "moving agents" for collision classification (METRICS.md).
STATIC_CATEGORIES: tuple[int, ...] = (
    ObjectCategory.TRAFFIC_CONE,
    ObjectCategory.BARRIER,
    ObjectCategory.CZONE_SIGN,
    ObjectCategory.GENERIC_OBJECT,
)
AGENT_CATEGORIES: tuple[int, ...] = (
    ObjectCategory.EGO,
    ObjectCategory.VEHICLE,
    ObjectCategory.PEDESTRIAN,
    ObjectCategory.BICYCLE,
)


class TrafficLight(enum.IntEnum):
    """Traffic-light state of a lane connector (FORMAT.md `state`)."""

    UNKNOWN = 0
    GREEN = 1
    YELLOW = 2
    RED = 3

    @classmethod
    def from_name(cls, name: str) -> "TrafficLight":
        return cls[name.upper()]


SCENARIO_TYPES: tuple[str, ...] = (
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal",
    "stopping_with_lead",
    "high_lateral_acceleration",
    "high_magnitude_speed",
    "low_magnitude_speed",
    "traversing_pickup_dropoff",
    "waiting_for_pedestrian_to_cross",
    "behind_long_vehicle",
    "stationary_in_traffic",
    "near_multiple_vehicles",
    "changing_lane",
    "following_lane_with_lead",
)
UNKNOWN_SCENARIO_TYPE = "unknown"


@dataclasses.dataclass(frozen=True)
class EgoVehicle:
    """nuPlan's Chrysler Pacifica; the rear axle is the ego's reference point."""

    length_m: float = 5.176
    width_m: float = 2.297
    front_from_rear_axle_m: float = 4.049
    rear_from_rear_axle_m: float = 1.127
    wheel_base_m: float = 3.089
    rear_axle_to_center_m: float = 1.461
    max_steering_angle_rad: float = np.pi / 3


EGO = EgoVehicle()


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Object box tracks, shape (..., N, T) for every field.

    x, y: box centre [m]; heading [rad]; vx, vy: centre velocity in the map frame [m/s];
    length, width: box size [m]; valid: observed at that step.
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray

    @property
    def shape(self) -> tuple[int, ...]:
        return self.x.shape

    @property
    def xy(self) -> np.ndarray:
        """(..., N, T, 2)"""
        return np.stack([self.x, self.y], axis=-1)

    @property
    def speed(self) -> np.ndarray:
        return np.hypot(self.vx, self.vy)

    @classmethod
    def zeros(cls, shape: tuple[int, ...]) -> "Trajectory":
        z = np.zeros(shape, dtype=np.float64)
        return cls(z, z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(),
                   np.zeros(shape, dtype=bool))

    def map(self, fn) -> "Trajectory":
        """Apply ``fn`` to every field (e.g. indexing or padding)."""
        return Trajectory(**{f.name: fn(getattr(self, f.name)) for f in dataclasses.fields(self)})

    @staticmethod
    def stack(trajs: list["Trajectory"], num_objects: int, num_steps: int) -> "Trajectory":
        """Stack per-scenario (N_i, T_i) tracks into (B, N, T), padding with invalid rows."""
        out = Trajectory.zeros((len(trajs), num_objects, num_steps))
        for b, t in enumerate(trajs):
            n, s = t.shape
            for f in dataclasses.fields(Trajectory):
                getattr(out, f.name)[b, :n, :s] = getattr(t, f.name)
        return out


@dataclasses.dataclass
class Lane:
    """One lane or lane connector (FORMAT.md lanes.parquet), polylines as (P, 2) arrays."""

    lane_id: str
    kind: str  # "lane" | "lane_connector"
    roadblock_id: str
    centerline: np.ndarray  # (P, 2) [m], in driving direction
    left_boundary: np.ndarray  # (P, 2) [m], may be (0, 2)
    right_boundary: np.ndarray  # (P, 2) [m], may be (0, 2)
    width: float | None = None  # [m], used where boundaries are empty
    speed_limit: float | None = None  # [m/s]
    predecessors: list[str] = dataclasses.field(default_factory=list)
    successors: list[str] = dataclasses.field(default_factory=list)
    left_neighbor: str | None = None
    right_neighbor: str | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class MapArea:
    """A polygonal map element (FORMAT.md map_areas.parquet)."""

    area_id: str
    kind: str  # drivable_area | intersection | crosswalk | walkway | carpark | stop_line
    geometry: Any  # shapely Polygon / MultiPolygon


MAP_AREA_KINDS: tuple[str, ...] = (
    "drivable_area", "intersection", "crosswalk", "walkway", "carpark", "stop_line",
)
DRIVABLE_AREA_KINDS: tuple[str, ...] = ("drivable_area", "intersection", "carpark")


@dataclasses.dataclass
class MapData:
    """The raw vector map of one ``map_id``; ``r2lpl.sim.maps.RoadMap`` builds queries on it."""

    map_id: str
    lanes: list[Lane]
    areas: list[MapArea] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Scenario:
    """One scenario as stored (FORMAT.md), with its tracks as (N, T) arrays; ego is object 0."""

    scenario_id: str
    scenario_type: str
    map_id: str
    dt: float  # [s]
    num_steps: int
    current_step: int
    route_lane_ids: list[str]
    track_ids: list[str]  # (N,), track_ids[0] is the ego track
    categories: np.ndarray  # (N,) int8 ObjectCategory
    tracks: Trajectory  # (N, T)
    traffic_lights: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    # lane connector id -> (T,) int8 TrafficLight per step
    source: str = "synthetic"
    split: str = ""
    seed: int | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)  # unknown columns, kept

    @property
    def ego_track_id(self) -> str:
        return self.track_ids[0]

    @property
    def num_objects(self) -> int:
        return len(self.track_ids)


@dataclasses.dataclass
class ScenarioSet:
    """A scenario set: scenarios and the maps they refer to (by ``map_id``)."""

    scenarios: list[Scenario]
    maps: dict[str, MapData]

    def __len__(self) -> int:
        return len(self.scenarios)

    def by_id(self, scenario_id: str) -> Scenario:
        for s in self.scenarios:
            if s.scenario_id == scenario_id:
                return s
        raise KeyError(f"scenario {scenario_id!r} is not in this set")


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians to (-pi, pi]."""
    out = np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi
    return np.where(out == -np.pi, np.pi, out)
