"""Procedural, seeded road layouts: the maps synthetic scenarios are placed on.

A layout is a `types.MapData` plus the names a scenario generator needs to use it: routes
(ordered lane ids connected through successors), crosswalks, walkways, stop lines, signal
groups and free-form `meta`. Many scenarios share one layout (``map_id``), as real logs
share a city. This module holds the map builder and multi-lane roads (lanes as offset curves
of `curves`' sampled reference lines); `road_layouts` builds the non-junction layouts
(straight, curves, merge, lane drop, pick-up/drop-off) with them, `intersections` the
junctions and the city.

Conventions
- Metres, radians; x east, y north. A road has a reference (divider) line; its *forward*
  lanes lie right of it and drive along it, *backward* lanes lie left and drive against it.
- Lane index k counts from the curb: k = 0 is the rightmost lane of its direction.
- Lane ids ``{road}_{f|b}{k}_{piece:02d}``; roadblocks ``{road}_{f|b}_{piece:02d}``.
- Boundaries are centreline ± half width along the exact normal, so they are offset curves
  of the centreline (concentric circles on arcs) with the same number of points.
- Every function takes an ``np.random.Generator``; the same seed gives identical arrays.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import shapely

from r2lpl.sim import geometry, types
from r2lpl.sim.synthetic.curves import Curve, curve_speed_limit, join_curves, polygon_parts, strip_polygon

# -- cross-section and speeds ---------------------------------------------------------------
LANE_WIDTH_RANGE_M = (3.2, 3.8)
SPEED_LIMIT_RANGE_MPS = (8.0, 30.0)
SIDEWALK_WIDTH_M = 3.0

CROSSWALK_WIDTH_M = 4.0


@dataclasses.dataclass
class Layout:
    """A map plus the named pieces scenario generators place the ego and traffic on."""

    map: types.MapData
    routes: dict[str, list[str]]  # name -> ordered lane ids, connected through successors
    crosswalks: dict[str, shapely.Polygon]  # id -> polygon (also map.areas kind "crosswalk")
    walkways: dict[str, shapely.Polygon]
    signals: dict[str, list[str]]  # signal group -> connector lane ids controlled together
    stop_lines: dict[str, shapely.Polygon]
    meta: dict[str, Any]  # parameters used and structure (junctions, stalls, ...), JSON-able

    @property
    def map_id(self) -> str:
        return self.map.map_id

    def lane(self, lane_id: str) -> types.Lane:
        for lane in self.map.lanes:
            if lane.lane_id == lane_id:
                return lane
        raise KeyError(f"map {self.map_id!r} has no lane {lane_id!r}")


# ------------------------------------------------------------------------------- builder


class MapBuilder:
    """Accumulates lanes, areas and names for one map; `layout()` returns the `Layout`."""

    def __init__(self, map_id: str):
        self.map_id = map_id
        self.lanes: dict[str, types.Lane] = {}
        self.curves: dict[str, Curve] = {}
        self.areas: list[types.MapArea] = []
        self.routes: dict[str, list[str]] = {}
        self.crosswalks: dict[str, shapely.Polygon] = {}
        self.walkways: dict[str, shapely.Polygon] = {}
        self.stop_lines: dict[str, shapely.Polygon] = {}
        self.signals: dict[str, list[str]] = {}
        self.meta: dict[str, Any] = {}

    def add_lane(self, lane_id: str, centre: Curve, width_m: float, speed_limit_mps: float,
                 roadblock_id: str, kind: str = "lane") -> types.Lane:
        assert lane_id not in self.lanes, f"{self.map_id}: duplicate lane id {lane_id}"
        half = 0.5 * width_m * centre.normal
        lane = types.Lane(
            lane_id=lane_id, kind=kind, roadblock_id=roadblock_id, centerline=centre.xy.copy(),
            left_boundary=centre.xy + half, right_boundary=centre.xy - half, width=float(width_m),
            speed_limit=curve_speed_limit(centre, speed_limit_mps))
        self.lanes[lane_id] = lane
        self.curves[lane_id] = centre
        return lane

    def link(self, a: str, b: str) -> None:
        """b follows a."""
        if b not in self.lanes[a].successors:
            self.lanes[a].successors.append(b)
        if a not in self.lanes[b].predecessors:
            self.lanes[b].predecessors.append(a)

    def set_neighbours(self, left: str, right: str) -> None:
        self.lanes[left].right_neighbor = right
        self.lanes[right].left_neighbor = left

    def add_area(self, kind: str, area_id: str, geom) -> list[str]:
        """Register a polygon (a multipolygon is split into ``{area_id}_{i}``); returns ids."""
        parts = polygon_parts(geom, min_area_m2=0.0) if kind == "stop_line" else polygon_parts(geom)
        ids = [area_id] if len(parts) == 1 else [f"{area_id}_{i}" for i in range(len(parts))]
        registry = {"crosswalk": self.crosswalks, "walkway": self.walkways,
                    "stop_line": self.stop_lines}.get(kind)
        for aid, poly in zip(ids, parts):
            assert all(a.area_id != aid for a in self.areas), f"{self.map_id}: duplicate area {aid}"
            self.areas.append(types.MapArea(aid, kind, poly))
            if registry is not None:
                registry[aid] = poly
        return ids

    def route_is_connected(self, route: Sequence[str]) -> bool:
        return all(b in self.lanes[a].successors for a, b in zip(route[:-1], route[1:]))

    def add_route(self, name: str, route: Sequence[str]) -> None:
        assert name not in self.routes, f"{self.map_id}: duplicate route {name}"
        assert self.route_is_connected(route), f"{self.map_id}: route {name} is not connected"
        self.routes[name] = list(route)

    def layout(self, meta: dict[str, Any]) -> Layout:
        return Layout(
            map=types.MapData(self.map_id, list(self.lanes.values()), list(self.areas)),
            routes=dict(self.routes), crosswalks=dict(self.crosswalks), walkways=dict(self.walkways),
            signals=dict(self.signals), stop_lines=dict(self.stop_lines), meta={**self.meta, **meta})


# --------------------------------------------------------------------------------- roads


@dataclasses.dataclass
class Road:
    """A multi-lane road along a reference line made of pieces (one lane per piece and lane)."""

    road_id: str
    pieces: list[Curve]
    lane_width_m: float
    forward: list[list[str | None]]  # [k][piece] lane id (None where the lane is absent)
    backward: list[list[str | None]]  # [k][piece], indexed by piece along the reference
    lateral_shift_m: float  # one-way roads are centred on their reference line

    @property
    def num_forward(self) -> int:
        return len(self.forward)

    @property
    def num_backward(self) -> int:
        return len(self.backward)

    @property
    def reference(self) -> Curve:
        return join_curves(self.pieces)

    @property
    def piece_start_s(self) -> np.ndarray:
        """(pieces + 1,) arc length [m] of each piece boundary along the reference."""
        return np.r_[0.0, np.cumsum([p.length for p in self.pieces])]

    def piece_at(self, s_m: float) -> int:
        return int(np.clip(np.searchsorted(self.piece_start_s, s_m + 1e-6) - 1, 0, len(self.pieces) - 1))

    def lane_route(self, direction: str, k: int) -> list[str]:
        """Lane k's ids in driving order ("f": along the reference, "b": against it)."""
        ids = self.forward[k] if direction == "f" else self.backward[k][::-1]
        return [i for i in ids if i is not None]

    def forward_offset_m(self, k: int) -> float:
        return -(self.num_forward - k - 0.5) * self.lane_width_m + self.lateral_shift_m

    def backward_offset_m(self, k: int) -> float:
        return (self.num_backward - k - 0.5) * self.lane_width_m + self.lateral_shift_m

    @property
    def right_edge_m(self) -> float:
        return -self.num_forward * self.lane_width_m + self.lateral_shift_m

    @property
    def left_edge_m(self) -> float:
        return self.num_backward * self.lane_width_m + self.lateral_shift_m


def add_road(b: MapBuilder, road_id: str, pieces: list[Curve], num_forward: int, num_backward: int,
             lane_width_m: float, speed_limit_mps: float, sidewalks: str = "both",
             present: Callable[[str, int, int], bool] | None = None) -> Road:
    """Lanes along ``pieces``: successors along each lane, neighbours across, shared roadblocks.

    ``sidewalks``: "both", "left", "right" or "none" — walkway strips beyond the road edges.
    ``present(direction, k, piece)`` may leave out lanes (e.g. after a lane drop).
    """
    present = present or (lambda d, k, p: True)
    shift = 0.5 * num_forward * lane_width_m if num_backward == 0 else 0.0
    road = Road(road_id, pieces, lane_width_m,
                [[None] * len(pieces) for _ in range(num_forward)],
                [[None] * len(pieces) for _ in range(num_backward)], shift)
    for p, piece in enumerate(pieces):
        for k in range(num_forward):
            if present("f", k, p):
                lid = f"{road_id}_f{k}_{p:02d}"
                b.add_lane(lid, piece.offset(road.forward_offset_m(k)), lane_width_m, speed_limit_mps,
                           f"{road_id}_f_{p:02d}")
                road.forward[k][p] = lid
        for k in range(num_backward):
            if present("b", k, p):
                lid = f"{road_id}_b{k}_{p:02d}"
                b.add_lane(lid, piece.offset(road.backward_offset_m(k)).reversed(), lane_width_m,
                           speed_limit_mps, f"{road_id}_b_{p:02d}")
                road.backward[k][p] = lid
    for lanes, along in ((road.forward, True), (road.backward, False)):
        for k, ids in enumerate(lanes):
            for p in range(len(pieces) - 1):
                a, c = ids[p], ids[p + 1]
                if a and c:
                    b.link(a, c) if along else b.link(c, a)
            if k + 1 < len(lanes):
                for p in range(len(pieces)):
                    if ids[p] and lanes[k + 1][p]:
                        b.set_neighbours(lanes[k + 1][p], ids[p])
    ref = road.reference
    if sidewalks in ("both", "right"):
        b.add_area("walkway", f"walkway_{road_id}_right",
                   strip_polygon(ref, road.right_edge_m, road.right_edge_m - SIDEWALK_WIDTH_M))
    if sidewalks in ("both", "left"):
        b.add_area("walkway", f"walkway_{road_id}_left",
                   strip_polygon(ref, road.left_edge_m, road.left_edge_m + SIDEWALK_WIDTH_M))
    return road


def add_direction_routes(b: MapBuilder, road: Road, prefix: str = "") -> None:
    """forward_lane{k}, backward_lane{k}, main_straight and the lane-change routes of a road.

    ``lane_change_left`` is the lane to end on; ``lane_change_left_start`` the lane beside it
    the ego starts on (its right neighbour). Likewise ``lane_change_right``.
    """
    for k in range(road.num_forward):
        b.add_route(f"{prefix}forward_lane{k}", road.lane_route("f", k))
    for k in range(road.num_backward):
        b.add_route(f"{prefix}backward_lane{k}", road.lane_route("b", k))
    b.add_route(f"{prefix}main_straight", road.lane_route("f", 0))
    if road.num_forward >= 2:
        b.add_route(f"{prefix}lane_change_left", road.lane_route("f", 1))
        b.add_route(f"{prefix}lane_change_left_start", road.lane_route("f", 0))
        b.add_route(f"{prefix}lane_change_right", road.lane_route("f", 0))
        b.add_route(f"{prefix}lane_change_right_start", road.lane_route("f", 1))


def crosswalk_across(b: MapBuilder, area_id: str, road: Road, s_m: float) -> str:
    """A crosswalk across the whole road at arc length s_m, reaching onto both sidewalks."""
    ref = road.reference
    s = geometry.arc_length(ref.xy)
    i = int(np.clip(np.searchsorted(s, s_m), 0, len(s) - 1))
    xy, h = ref.xy[i], ref.heading[i]
    u, n = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
    lo, hi = road.right_edge_m - 0.5, road.left_edge_m + 0.5
    half = 0.5 * CROSSWALK_WIDTH_M
    poly = shapely.Polygon([xy - half * u + lo * n, xy + half * u + lo * n,
                            xy + half * u + hi * n, xy - half * u + hi * n])
    b.add_area("crosswalk", area_id, poly)
    b.meta.setdefault("crosswalk_axes", {})[area_id] = [
        (xy + lo * n).round(3).tolist(), (xy + hi * n).round(3).tolist()]
    return area_id


# --------------------------------------------------------------------------- parameters


def draw_lane_width(rng: np.random.Generator) -> float:
    return round(float(rng.uniform(*LANE_WIDTH_RANGE_M)), 2)


def draw_speed_limit(rng: np.random.Generator, lo: float, hi: float) -> float:
    return round(float(rng.uniform(lo, hi)), 1)


def param_or_draw(value, draw: Callable[[], Any]):
    """The caller's value, or a fresh draw from the rng where it is None (a given value draws nothing)."""
    return draw() if value is None else value
