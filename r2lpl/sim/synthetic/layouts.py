"""Procedural, seeded road layouts: the maps synthetic scenarios are placed on.

A layout is a `types.MapData` plus the names a scenario generator needs to use it: routes
(ordered lane ids connected through successors), crosswalks, walkways, stop lines, signal
groups and free-form `meta`. Many scenarios share one layout (``map_id``), as real logs
share a city. This module holds the map builder, multi-lane roads (lanes as offset curves of
`curves`' sampled reference lines) and the non-junction layouts (straight, curves, merge,
lane drop, pick-up/drop-off); `intersections` builds junctions and the city.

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
from r2lpl.sim.synthetic.curves import (Curve, bezier, chain, clothoid, curve_speed_limit, join_curves,
                                        polygon_parts, strip_polygon)

# -- cross-section and speeds ---------------------------------------------------------------
LANE_WIDTH_RANGE_M = (3.2, 3.8)
SPEED_LIMIT_RANGE_MPS = (8.0, 30.0)
SIDEWALK_WIDTH_M = 3.0

# -- non-junction layouts -------------------------------------------------------------------
SPIRAL_LENGTH_M = 15.0  # clothoid transitions into and out of arcs
TAPER_LENGTH_M = 50.0  # lane drop / merge taper
MERGE_ACCEL_LENGTH_M = 60.0
RAMP_DX_M, RAMP_DY_M, RAMP_LEAD_M = 120.0, 20.0, 60.0  # ramp bend: chord and straight lead-in
LAYBY_SHIFT_LENGTH_M = 20.0  # entry/exit S-curves of the pick-up lay-by
LAYBY_BAY_LENGTH_M = 40.0
LAYBY_SPEED_LIMIT_MPS = 6.0
CARPARK_DEPTH_M = 18.0
STALL_WIDTH_M, STALL_DEPTH_M = 2.6, 5.5
PICKUP_SPOT_SPACING_M = 8.0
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


# ------------------------------------------------------------------------------- layouts


def make_straight_road(map_id: str, rng: np.random.Generator, lanes_per_direction: int | None = None,
                       lane_width_m: float | None = None, speed_limit_mps: float | None = None,
                       length_m: float = 400.0, sidewalks: bool | None = None) -> Layout:
    """A straight two-way road along +x with 1–4 lanes each way (highway or street)."""
    n = int(param_or_draw(lanes_per_direction, lambda: rng.integers(1, 5)))
    w = float(param_or_draw(lane_width_m, lambda: draw_lane_width(rng)))
    limit = float(param_or_draw(speed_limit_mps, lambda: draw_speed_limit(rng, *SPEED_LIMIT_RANGE_MPS)))
    walk = bool(param_or_draw(sidewalks, lambda: limit < 20.0))
    b = MapBuilder(map_id)
    road = add_road(b, "main", chain(np.zeros(2), 0.0, [("line", length_m)]), n, n, w, limit,
                    sidewalks="both" if walk else "none")
    add_direction_routes(b, road)
    return b.layout(dict(layout="straight_road", lanes_per_direction=n, lane_width_m=w,
                         speed_limit_mps=limit, length_m=length_m, sidewalks=walk))


def make_curved_road(map_id: str, rng: np.random.Generator, min_radius_m: float | None = None,
                     lanes_per_direction: int | None = None, lane_width_m: float | None = None,
                     speed_limit_mps: float | None = None, bend_deg: float | None = None,
                     s_curve_deg: float | None = None) -> Layout:
    """A two-way road: straight, a left bend, straight, an S-curve (right then left), straight.

    Arcs are entered and left through clothoids. Both bends are sized so the tightest lane
    (the curb lane on the inside) has centreline radius ``min_radius_m`` (15–40 m); route
    ``tight_curve`` is forward lane 0, which takes the S-curve's right arc at that radius.
    """
    r_min = float(param_or_draw(min_radius_m, lambda: round(float(rng.uniform(15.0, 40.0)), 1)))
    n = int(param_or_draw(lanes_per_direction, lambda: rng.integers(1, 3)))
    w = float(param_or_draw(lane_width_m, lambda: draw_lane_width(rng)))
    limit = float(param_or_draw(speed_limit_mps, lambda: draw_speed_limit(rng, 8.0, 16.0)))
    bend = math.radians(float(param_or_draw(bend_deg, lambda: round(float(rng.uniform(70.0, 110.0)), 1))))
    s_turn = math.radians(float(param_or_draw(s_curve_deg, lambda: round(float(rng.uniform(45.0, 75.0)), 1))))
    r_ref = r_min + (n - 0.5) * w  # the inside curb lane sits (n - 0.5) lane widths inwards

    def turn(angle: float, sign: float) -> list[tuple]:
        k = sign / r_ref
        spiral = min(SPIRAL_LENGTH_M, 0.3 * angle * r_ref)  # two spirals turn k * spiral
        arc = angle - abs(k) * spiral
        return [("spiral", spiral, 0.0, k), ("arc", r_ref, sign * arc), ("spiral", spiral, k, 0.0)]

    segments = ([("line", 60.0)] + turn(bend, 1.0) + [("line", 40.0)] + turn(s_turn, -1.0)
                + turn(s_turn, 1.0) + [("line", 60.0)])
    b = MapBuilder(map_id)
    road = add_road(b, "curve", chain(np.zeros(2), 0.0, segments), n, n, w, limit)
    for k in range(n):
        b.add_route(f"forward_lane{k}", road.lane_route("f", k))
        b.add_route(f"backward_lane{k}", road.lane_route("b", k))
    b.add_route("tight_curve", road.lane_route("f", 0))
    b.add_route("tight_curve_backward", road.lane_route("b", 0))
    if n >= 2:
        b.add_route("lane_change_left", road.lane_route("f", 1))
        b.add_route("lane_change_left_start", road.lane_route("f", 0))
    return b.layout(dict(layout="curved_road", lanes_per_direction=n, lane_width_m=w,
                         speed_limit_mps=limit, min_lane_radius_m=r_min, reference_radius_m=r_ref,
                         bend_deg=round(math.degrees(bend), 3), s_curve_deg=round(math.degrees(s_turn), 3)))


def _taper(b: MapBuilder, lane_id: str, start: tuple[np.ndarray, float], end: tuple[np.ndarray, float],
           width_m: float, limit_mps: float, roadblock_id: str) -> str:
    b.add_lane(lane_id, bezier(start[0], start[1], end[0], end[1], reach_m=width_m), width_m, limit_mps,
               roadblock_id)
    return lane_id


def make_lane_drop(map_id: str, rng: np.random.Generator, lanes: int | None = None,
                   lane_width_m: float | None = None, speed_limit_mps: float | None = None) -> Layout:
    """A road whose curb lane ends: it tapers into lane 1, which is its successor.

    Route ``lane_drop`` drives the dropped lane into lane 1; ``main_straight`` stays on lane 1.
    """
    n = int(param_or_draw(lanes, lambda: rng.integers(2, 4)))
    w = float(param_or_draw(lane_width_m, lambda: draw_lane_width(rng)))
    limit = float(param_or_draw(speed_limit_mps, lambda: draw_speed_limit(rng, 11.0, 25.0)))
    approach, downstream = 120.0, 160.0
    pieces = chain(np.zeros(2), 0.0, [("line", approach), ("line", TAPER_LENGTH_M), ("line", downstream)])
    s = np.r_[0.0, np.cumsum([p.length for p in pieces])]
    taper_piece = int(np.argmin(np.abs(s - approach)))
    b = MapBuilder(map_id)
    road = add_road(b, "main", pieces, n, n, w, limit, sidewalks="none",
                    present=lambda d, k, p: not (d == "f" and k == 0 and p >= taper_piece))
    before = road.forward[0][taper_piece - 1]
    target = road.forward[1][taper_piece]
    taper = _taper(b, f"main_f0_{taper_piece:02d}", b.curves[before].end, b.curves[target].end, w, limit,
                   f"main_f_{taper_piece:02d}")
    road.forward[0][taper_piece] = taper
    b.link(before, taper)
    b.link(taper, road.forward[1][taper_piece + 1])
    b.set_neighbours(target, taper)
    b.add_route("lane_drop", road.lane_route("f", 0) + road.forward[1][taper_piece + 1:])
    b.add_route("main_straight", road.lane_route("f", 1))
    b.add_route("lane_change_left", road.lane_route("f", 1))
    b.add_route("lane_change_left_start", road.lane_route("f", 0)[:taper_piece])
    for k in range(n):
        b.add_route(f"backward_lane{k}", road.lane_route("b", k))
    b.meta["taper_lane"] = taper
    return b.layout(dict(layout="lane_drop", lanes=n, lane_width_m=w, speed_limit_mps=limit,
                         taper_start_m=approach, taper_length_m=TAPER_LENGTH_M))


def make_merge(map_id: str, rng: np.random.Generator, lanes: int | None = None,
               opposite_lanes: int | None = None, lane_width_m: float | None = None,
               speed_limit_mps: float | None = None) -> Layout:
    """An on-ramp joining a main road from the right: ramp, acceleration lane, taper.

    The acceleration lane runs beside main lane 0 (neighbours both ways) and tapers into it;
    the taper's successor is main lane 0. Routes: ``merge`` (ramp → main lane 0),
    ``main_straight`` (main lane 0, the lane merging traffic joins), ``forward_lane{k}``.
    """
    n = int(param_or_draw(lanes, lambda: rng.integers(1, 4)))
    m = int(param_or_draw(opposite_lanes, lambda: n))
    w = float(param_or_draw(lane_width_m, lambda: draw_lane_width(rng)))
    limit = float(param_or_draw(speed_limit_mps, lambda: draw_speed_limit(rng, 18.0, 30.0)))
    ramp_limit = round(min(limit, max(12.0, 0.7 * limit)), 1)
    approach, downstream = 120.0, 150.0
    pieces = chain(np.zeros(2), 0.0, [("line", approach), ("line", MERGE_ACCEL_LENGTH_M),
                                      ("line", TAPER_LENGTH_M), ("line", downstream)])
    s = np.r_[0.0, np.cumsum([p.length for p in pieces])]
    accel_piece = int(np.argmin(np.abs(s - approach)))
    b = MapBuilder(map_id)
    main = add_road(b, "main", pieces, n, m, w, limit, sidewalks="none")
    accel_curve = pieces[accel_piece].offset(main.forward_offset_m(0) - w)
    b.add_lane("ramp_accel", accel_curve, w, limit, f"main_f_{accel_piece:02d}")
    b.set_neighbours(main.forward[0][accel_piece], "ramp_accel")
    taper = _taper(b, "ramp_taper", accel_curve.end, b.curves[main.forward[0][accel_piece + 1]].end, w,
                   limit, f"main_f_{accel_piece + 1:02d}")
    b.link("ramp_accel", taper)
    b.link(taper, main.forward[0][accel_piece + 2])
    b.set_neighbours(main.forward[0][accel_piece + 1], taper)
    # the ramp: a straight lead-in, then a near-circular Bézier that arrives parallel
    p_end, _ = accel_curve.start
    p_bend = p_end - np.array([RAMP_DX_M, RAMP_DY_M])
    lead_heading = 2.0 * math.atan2(RAMP_DY_M, RAMP_DX_M)
    lead_start = p_bend - RAMP_LEAD_M * np.array([math.cos(lead_heading), math.sin(lead_heading)])
    lead = clothoid(lead_start, lead_heading, RAMP_LEAD_M, 0.0)
    ramp = add_road(b, "ramp", [lead, bezier(lead.end[0], lead.end[1], p_end, 0.0, reach_m=w)], 1, 0, w,
                    ramp_limit, sidewalks="none")
    b.link(ramp.forward[0][-1], "ramp_accel")
    b.add_route("merge", ramp.lane_route("f", 0) + ["ramp_accel", taper]
                + main.lane_route("f", 0)[accel_piece + 2:])
    b.add_route("main_straight", main.lane_route("f", 0))
    for k in range(n):
        b.add_route(f"forward_lane{k}", main.lane_route("f", k))
    for k in range(m):
        b.add_route(f"backward_lane{k}", main.lane_route("b", k))
    if n >= 2:
        b.add_route("lane_change_left", main.lane_route("f", 1))
        b.add_route("lane_change_left_start", main.lane_route("f", 0))
    b.meta.update(accel_lane="ramp_accel", taper_lane=taper)
    return b.layout(dict(layout="merge", lanes=n, opposite_lanes=m, lane_width_m=w, speed_limit_mps=limit,
                         ramp_speed_limit_mps=ramp_limit, accel_start_m=approach,
                         accel_length_m=MERGE_ACCEL_LENGTH_M, taper_length_m=TAPER_LENGTH_M))


def make_pickup_dropoff(map_id: str, rng: np.random.Generator, lanes_per_direction: int | None = None,
                        lane_width_m: float | None = None, speed_limit_mps: float | None = None) -> Layout:
    """A street with a lay-by and a car park on its right, and a mid-block crosswalk after it.

    The lay-by forks off forward lane 0 (entry S-curve), runs beside the car park (bay) and
    rejoins lane 0 (exit S-curve). Routes: ``pickup_dropoff`` (through the lay-by),
    ``main_straight`` (lane 0 past it). ``meta["pickup_spots"]`` are stopping poses on the
    bay, ``meta["parking_stalls"]`` stall centres and headings in the car park.
    """
    n = int(param_or_draw(lanes_per_direction, lambda: rng.integers(1, 3)))
    w = float(param_or_draw(lane_width_m, lambda: draw_lane_width(rng)))
    limit = float(param_or_draw(speed_limit_mps, lambda: draw_speed_limit(rng, 8.0, 15.0)))
    x_fork = 100.0
    layby_len = 2 * LAYBY_SHIFT_LENGTH_M + LAYBY_BAY_LENGTH_M
    pieces = chain(np.zeros(2), 0.0, [("line", x_fork), ("line", layby_len), ("line", 100.0)],
                   max_piece_m=layby_len)
    s = np.r_[0.0, np.cumsum([p.length for p in pieces])]
    p_fork = int(np.argmin(np.abs(s - x_fork)))
    b = MapBuilder(map_id)
    road = add_road(b, "main", pieces, n, n, w, limit, sidewalks="left")
    bay_y = road.forward_offset_m(0) - w
    lay_limit = min(limit, LAYBY_SPEED_LIMIT_MPS)
    a0 = b.curves[road.forward[0][p_fork - 1]].end
    bay = clothoid(np.array([x_fork + LAYBY_SHIFT_LENGTH_M, bay_y]), 0.0, LAYBY_BAY_LENGTH_M, 0.0)
    a3 = b.curves[road.forward[0][p_fork]].end
    b.add_lane("layby_entry", bezier(a0[0], a0[1], bay.xy[0], 0.0, reach_m=w), w, lay_limit, "layby_entry")
    b.add_lane("layby_bay", bay, w, lay_limit, "layby_bay")
    b.add_lane("layby_exit", bezier(bay.xy[-1], 0.0, a3[0], a3[1], reach_m=w), w, lay_limit, "layby_exit")
    b.link(road.forward[0][p_fork - 1], "layby_entry")
    b.link("layby_entry", "layby_bay")
    b.link("layby_bay", "layby_exit")
    b.link("layby_exit", road.forward[0][p_fork + 1])
    top = bay_y - 0.5 * w  # the bay's right edge is the car park's near side
    x0, x1 = x_fork + LAYBY_SHIFT_LENGTH_M - 5.0, x_fork + LAYBY_SHIFT_LENGTH_M + LAYBY_BAY_LENGTH_M + 5.0
    carpark = shapely.box(x0, top - CARPARK_DEPTH_M, x1, top)
    b.add_area("carpark", "carpark_0", carpark)
    stalls = []
    for i in range(int((x1 - x0) // STALL_WIDTH_M)):
        cx = x0 + (i + 0.5) * STALL_WIDTH_M
        stalls.append(dict(id=f"stall_{i}", x=round(cx, 3), y=round(top - CARPARK_DEPTH_M + 0.5 * STALL_DEPTH_M, 3),
                           heading=round(math.pi / 2, 6)))
    spots = [dict(id=f"spot_{i}", x=round(float(bay.xy[0, 0] + d), 3), y=round(bay_y, 3), heading=0.0)
             for i, d in enumerate(np.arange(0.5 * PICKUP_SPOT_SPACING_M, LAYBY_BAY_LENGTH_M,
                                             PICKUP_SPOT_SPACING_M))]
    ref = road.reference
    right_walk = strip_polygon(ref, road.right_edge_m, road.right_edge_m - SIDEWALK_WIDTH_M)
    layby = shapely.union_all([shapely.Polygon(np.concatenate([b.lanes[i].left_boundary, b.lanes[i].right_boundary[::-1]]))
                               for i in ("layby_entry", "layby_bay", "layby_exit")] + [carpark])
    b.add_area("walkway", "walkway_main_right", right_walk.difference(layby.buffer(0.01)))
    b.add_area("walkway", "walkway_carpark",
               shapely.box(x0, top - CARPARK_DEPTH_M - SIDEWALK_WIDTH_M, x1, top - CARPARK_DEPTH_M))
    cw = crosswalk_across(b, "crosswalk_midblock", road, s[p_fork + 1] + 25.0)
    add_direction_routes(b, road)
    b.add_route("pickup_dropoff", road.lane_route("f", 0)[:p_fork] + ["layby_entry", "layby_bay", "layby_exit"]
                + road.lane_route("f", 0)[p_fork + 1:])
    b.meta.update(parking_stalls=stalls, pickup_spots=spots, carpark="carpark_0", crosswalk=cw,
                  layby_lanes=["layby_entry", "layby_bay", "layby_exit"])
    return b.layout(dict(layout="pickup_dropoff", lanes_per_direction=n, lane_width_m=w,
                         speed_limit_mps=limit, layby_start_m=x_fork, layby_length_m=layby_len))
