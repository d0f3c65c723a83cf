"""Where lanes of one map cross or merge, and who yields there: the traffic's right of way.

The synthetic traffic (`traffic`) needs two things the lane graph does not say: where two
lanes share road (a junction's connectors crossing each other, two lanes merging into one)
and which of two drivers waits. `lane_conflicts(layout, road)` answers both once per map:

- crossings: connectors of one junction from different approach lanes whose centrelines
  cross away from their ends (`intersections.connectors_conflict`'s rule);
- merges: lanes with a common successor from different predecessors (connectors entering one
  exit lane, a taper or lay-by exit rejoining a lane); the conflict starts where their
  centrelines come within MERGE_DISTANCE_M of each other.

Right of way (a signalised junction separates conflicting phases, so this matters inside one
phase: permissive lefts, turns merging into one exit): straight before right before left;
at a merge of plain lanes the lane that shifts sideways (a taper, a lay-by exit) yields.
The yielding driver waits at its stop point: the connector's start (the stop line) inside a
junction, MERGE_STOP_BACK_M before the conflict on a merge.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import weakref

import numpy as np
import shapely

from r2lpl.sim import maps as maps_lib
from r2lpl.sim import types
from r2lpl.sim.synthetic import layouts

MERGE_DISTANCE_M = 2.5  # [m] centrelines this close: two cars side by side touch
MERGE_STOP_BACK_M = 3.0  # [m] a merging driver waits this far before the conflict
ENDPOINT_RADIUS_M = 0.5  # [m] crossings this close to a connector's end do not count
STRAIGHT_MAX_TURN_RAD = math.radians(30.0)
TURN_RANK = {"straight": 0, "right": 1, "left": 2}  # lower goes first

_cache: "weakref.WeakKeyDictionary[maps_lib.RoadMap, dict]" = weakref.WeakKeyDictionary()


@dataclasses.dataclass(frozen=True)
class LaneConflict:
    """Lanes a and b (lane indices) meet at arcs s_a, s_b [m] along each; yielder: 'a', 'b' or ''."""

    a: int
    b: int
    s_a: float
    s_b: float
    yielder: str
    stop_a: float  # [m] arc on a where a waits when it yields
    stop_b: float


def turn_of(lane: types.Lane) -> str:
    """straight | left | right from the heading change along the centreline."""
    h = maps_lib.polyline_heading(lane.centerline)
    turn = float(types.wrap_angle(h[-2] - h[0])) if len(h) > 2 else 0.0
    if abs(turn) < STRAIGHT_MAX_TURN_RAD:
        return "straight"
    return "left" if turn > 0 else "right"


def sideways_shift(lane: types.Lane) -> float:
    """|lateral displacement| [m] of the lane's end in its start frame (tapers shift a lane width)."""
    c = lane.centerline
    h = maps_lib.polyline_heading(c)[0]
    d = c[-1] - c[0]
    return abs(-d[0] * math.sin(h) + d[1] * math.cos(h))


def _arc(line: shapely.LineString, point) -> float:
    return float(line.project(point))


def _crossing(la: types.Lane, lb: types.Lane) -> tuple[float, float] | None:
    a, b = shapely.LineString(la.centerline), shapely.LineString(lb.centerline)
    hit = a.intersection(b)
    if hit.is_empty:
        return None
    ends = np.concatenate([la.centerline[[0, -1]], lb.centerline[[0, -1]]])
    pts = shapely.get_coordinates(hit)
    far = np.min(np.linalg.norm(pts[:, None] - ends[None], axis=-1), axis=1) > ENDPOINT_RADIUS_M
    if not far.any():
        return None
    arcs = [(_arc(a, shapely.Point(p)), _arc(b, shapely.Point(p))) for p in pts[far]]
    return min(arcs)


def _merge_start(la: types.Lane, lb: types.Lane) -> tuple[float, float]:
    """Arcs on a and b where the centrelines first come within MERGE_DISTANCE_M (a's points)."""
    b = shapely.LineString(lb.centerline)
    a = shapely.LineString(la.centerline)
    pts = shapely.points(la.centerline)
    close = np.flatnonzero(shapely.distance(pts, b) < MERGE_DISTANCE_M)
    i = int(close[0]) if len(close) else len(la.centerline) - 1
    p = shapely.Point(la.centerline[i])
    return _arc(a, p), _arc(b, p)


def lane_conflicts(layout: layouts.Layout, road: maps_lib.RoadMap) -> dict[tuple[int, int], LaneConflict]:
    """(lane a, lane b) -> LaneConflict, both orders present; built once per RoadMap."""
    cached = _cache.get(road)
    if cached is not None:
        return cached
    lanes = road.lanes
    junction_of: dict[str, str] = {}
    for group, ids in layout.signals.items():
        jid = layout.meta["signal_junction"][group]
        for cid in ids:
            junction_of[cid] = jid
    out: dict[tuple[int, int], LaneConflict] = {}

    def add(i: int, j: int, s_i: float, s_j: float, yielder: str, stop_i: float, stop_j: float) -> None:
        out[(i, j)] = LaneConflict(i, j, s_i, s_j, yielder, stop_i, stop_j)
        flip = {"a": "b", "b": "a", "": ""}[yielder]
        out[(j, i)] = LaneConflict(j, i, s_j, s_i, flip, stop_j, stop_i)

    # crossings and merges inside junctions
    by_junction: dict[str, list[int]] = {}
    for cid, jid in junction_of.items():
        if cid in road.lane_index:
            by_junction.setdefault(jid, []).append(road.lane_index[cid])
    for jid in sorted(by_junction):
        for i, j in itertools.combinations(sorted(by_junction[jid]), 2):
            la, lb = lanes[i], lanes[j]
            if la.predecessors == lb.predecessors:
                continue  # one approach lane: they diverge
            rank_a, rank_b = TURN_RANK[turn_of(la)], TURN_RANK[turn_of(lb)]
            yielder = "" if rank_a == rank_b else ("a" if rank_a > rank_b else "b")
            if set(la.successors) & set(lb.successors):
                s_i, s_j = _merge_start(la, lb)
                add(i, j, s_i, s_j, yielder or ("a" if la.lane_id > lb.lane_id else "b"), 0.0, 0.0)
                continue
            hit = _crossing(la, lb)
            if hit is not None:
                add(i, j, hit[0], hit[1], yielder, 0.0, 0.0)

    # merges of plain lanes (tapers, lay-by exits): a common successor, different predecessors
    into: dict[int, list[int]] = {}
    for i, lane in enumerate(lanes):
        if lane.kind != "lane" or lane.lane_id in junction_of:
            continue
        for succ in road.successors[i]:
            into.setdefault(int(succ), []).append(i)
    for succ in sorted(into):
        for i, j in itertools.combinations(sorted(into[succ]), 2):
            la, lb = lanes[i], lanes[j]
            yielder = "a" if sideways_shift(la) > sideways_shift(lb) else "b"
            if yielder == "a":
                s_i, s_j = _merge_start(la, lb)
            else:
                s_j, s_i = _merge_start(lb, la)
            add(i, j, s_i, s_j, yielder, max(0.0, s_i - MERGE_STOP_BACK_M), max(0.0, s_j - MERGE_STOP_BACK_M))
    _cache[road] = out
    return out


@dataclasses.dataclass(frozen=True)
class PathConflict:
    """Path i yields to path j where they meet: arcs along each path [m], i's stop arc."""

    i: int
    j: int
    s_i: float
    s_j: float
    stop_i: float


def path_conflicts(lane_starts: list[dict[int, float]], table: dict[tuple[int, int], LaneConflict]
                   ) -> list[PathConflict]:
    """Yield relations between paths given each path's {lane index: start arc on the path}."""
    out = []
    for i, j in itertools.permutations(range(len(lane_starts)), 2):
        for la, start_a in lane_starts[i].items():
            for lb, start_b in lane_starts[j].items():
                c = table.get((la, lb))
                if c is None or c.yielder != "a":
                    continue
                out.append(PathConflict(i, j, start_a + c.s_a, start_b + c.s_b, start_a + c.stop_a))
    return out
