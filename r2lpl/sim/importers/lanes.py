"""A source map's lanes for the real-data importers (FORMAT.md): polylines read and checked,
mid-lines of lane boundaries, lane-graph and neighbour inference over a spatial index, and
map matching of the logged ego drive to a route (a Viterbi pass over nearby lanes).
Polylines by arc length come from sim/geometry.py. Units: metres, radians.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import shapely

from r2lpl.sim import geometry, types
from r2lpl.sim.importers import common

DEFAULT_LANE_WIDTH_M = 3.5
ROUTE_SEARCH_RADIUS_M = 8.0  # lanes farther than this from every ego pose are not candidates


# ------------------------------------------------------------------ polylines
def polyline_xy(path, points, record: str, field: str, min_points: int = 2) -> np.ndarray:
    """(P, 2) float array from a list of {x, y[, z]} dicts or a (P, >=2) array; checked."""
    try:
        if len(points) and isinstance(points[0], dict):
            arr = np.array([[p["x"], p["y"]] for p in points], dtype=np.float64)
        else:
            arr = np.asarray(points, dtype=np.float64).reshape(len(points), -1)[:, :2]
    except (KeyError, TypeError, ValueError) as exc:
        raise common.SourceError(path, f"not a polyline of x, y points ({exc})", record, field) from None
    if len(arr) < min_points:
        raise common.SourceError(path, f"has {len(arr)} points, needs at least {min_points}", record, field)
    if not np.isfinite(arr).all():
        raise common.SourceError(path, "NaN or infinite coordinate", record, field)
    return arr


def mid_line(left: np.ndarray, right: np.ndarray, spacing_m: float = 1.0) -> np.ndarray:
    """Centreline as the mean of both boundaries resampled to one point count by arc length."""
    length = max(geometry.arc_length_hypot(left)[-1], geometry.arc_length_hypot(right)[-1])
    num = max(len(left), len(right), int(np.ceil(length / spacing_m)) + 1, 2)
    return 0.5 * (geometry.resample_by_count(left, num) + geometry.resample_by_count(right, num))


def mean_separation(left: np.ndarray, right: np.ndarray) -> float:
    """Mean distance [m] between two boundaries resampled to 20 points (a lane width)."""
    gap = geometry.resample_by_count(left, 20) - geometry.resample_by_count(right, 20)
    return float(np.mean(np.hypot(*gap.T)))


def project_to_polyline(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point of a (P, 2) polyline for each of (K, 2) points.

    Returns distance [m] (K,), heading of the nearest segment [rad] (K,) and signed
    lateral offset [m] (K,) (positive: the point is left of the driving direction).
    """
    a, b = line[:-1], line[1:]  # (S, 2)
    ab = b - a
    seg_len2 = np.maximum(np.einsum("sd,sd->s", ab, ab), 1e-12)
    ap = points[:, None, :] - a[None]  # (K, S, 2)
    u = np.clip(np.einsum("ksd,sd->ks", ap, ab) / seg_len2, 0.0, 1.0)
    d = np.hypot(*(ap - u[..., None] * ab).transpose(2, 0, 1))  # (K, S)
    j = np.argmin(d, axis=1)
    k = np.arange(len(points))
    cross = ab[j, 0] * ap[k, j, 1] - ab[j, 1] * ap[k, j, 0]
    return d[k, j], np.arctan2(ab[j, 1], ab[j, 0]), np.sign(cross) * d[k, j]


def heading_at_ends(line: np.ndarray) -> tuple[float, float]:
    """Heading [rad] of the first and of the last segment of a (P, 2) polyline."""
    d0, d1 = line[1] - line[0], line[-1] - line[-2]
    return float(np.arctan2(d0[1], d0[0])), float(np.arctan2(d1[1], d1[0]))


def angle_diff(a, b) -> np.ndarray:
    """|a - b| wrapped to [0, pi]."""
    return np.abs(types.wrap_angle(np.asarray(a) - np.asarray(b)))


# ------------------------------------------------------------------ lane graph
# Both inferences look only at lane pairs a spatial index returns (endpoints within the gap,
# centrelines within the offset), so a map of L lanes costs O(L) pairs, not L^2; each
# returned pair is then tested with exactly the arithmetic of the all-pairs rule.
_INDEX_SLACK_M = 1e-3  # [m] the index over-fetches by this much; the exact test decides


def infer_lane_graph(lanes: list[types.Lane], max_gap_m: float = 1.5,
                     max_heading_diff_rad: float = np.radians(30.0)) -> list[types.Lane]:
    """Successors/predecessors from endpoint proximity: A -> B where A's end lies within
    ``max_gap_m`` of B's start and the headings there agree within ``max_heading_diff_rad``."""
    if not lanes:
        return []
    starts = np.array([ln.centerline[0] for ln in lanes])  # (L, 2)
    ends = np.array([ln.centerline[-1] for ln in lanes])
    h = np.array([heading_at_ends(ln.centerline) for ln in lanes])  # (L, 2) start, end
    near = scipy.spatial.cKDTree(starts).query_ball_point(ends, max_gap_m + _INDEX_SLACK_M)
    a = np.repeat(np.arange(len(lanes)), [len(n) for n in near])  # (M,) candidate pairs a -> b
    b = np.fromiter((j for n in near for j in n), dtype=np.int64, count=len(a))
    gap = np.hypot(ends[a, 0] - starts[b, 0], ends[a, 1] - starts[b, 1])
    ok = (gap <= max_gap_m) & (angle_diff(h[a, 1], h[b, 0]) <= max_heading_diff_rad) & (a != b)
    a, b = a[ok], b[ok]
    ids = [ln.lane_id for ln in lanes]
    succ, pred = [[] for _ in lanes], [[] for _ in lanes]
    for i, j in sorted(zip(a.tolist(), b.tolist())):  # successors in lane order
        succ[i].append(ids[j])
    for i, j in sorted(zip(b.tolist(), a.tolist())):  # predecessors in lane order
        pred[i].append(ids[j])
    return [dataclasses.replace(ln, successors=succ[i], predecessors=pred[i]) for i, ln in enumerate(lanes)]


def infer_neighbours(lanes: list[types.Lane], min_offset_m: float = 2.0, max_offset_m: float = 5.0,
                     max_heading_diff_rad: float = np.radians(15.0)) -> list[types.Lane]:
    """Same-direction left/right neighbours of ``kind == "lane"`` lanes: the nearest other
    lane whose centreline passes beside this lane's midpoint at a lane-width offset (one
    with a centreline vertex within ``max_offset_m + 50`` m of that midpoint)."""
    cand = [i for i, ln in enumerate(lanes) if ln.kind == "lane"]
    out = list(lanes)
    if not cand:
        return out
    lines = [lanes[i].centerline for i in cand]
    mids = np.concatenate([geometry.resample_by_count(line, 3)[1:2] for line in lines])  # (C, 2) half the arc length
    tree = shapely.STRtree(shapely.linestrings(np.concatenate(lines),
                                               indices=np.repeat(np.arange(len(lines)), [len(c) for c in lines])))
    q, t = tree.query(shapely.points(mids), predicate="dwithin", distance=max_offset_m + _INDEX_SLACK_M)
    order = np.lexsort((q, t))  # (M,) pairs grouped by lane t: the midpoint of lane q beside lane t
    q, t = q[order], t[order]
    dist, head, lat, vertex, near_end = (np.empty(len(q)) for _ in range(5))
    begin = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
    for a, b in zip(begin, np.r_[begin[1:], len(t)]):  # one projection per lane, of every midpoint near it
        other, mid = lines[t[a]], mids[q[a:b]]  # (P, 2), (K, 2)
        dist[a:b], head[a:b], lat[a:b] = project_to_polyline(mid, other)
        vertex[a:b] = np.min(np.hypot(other[None, :, 0] - mid[:, None, 0], other[None, :, 1] - mid[:, None, 1]), 1)
        near_end[a:b] = np.minimum(np.hypot(other[0, 0] - mid[:, 0], other[0, 1] - mid[:, 1]),
                                   np.hypot(other[-1, 0] - mid[:, 0], other[-1, 1] - mid[:, 1]))
    own = q == t  # every midpoint lies on its own lane: the heading there
    assert own.sum() == len(lines)
    h_mid = np.empty(len(lines))
    h_mid[q[own]] = head[own]
    ok = (~own & (vertex <= max_offset_m + 50.0) & (min_offset_m <= dist) & (dist <= max_offset_m)
          & (near_end > dist + 1e-6)  # beside, not beyond either end of the other lane
          & (angle_diff(head, h_mid[q]) <= max_heading_diff_rad))
    i, k, d, right = q[ok], t[ok], dist[ok], (lat[ok] > 0).astype(np.int64)  # lat > 0: the other is right
    order = np.lexsort((k, d, right, i))  # per lane and side: the nearest, then the first in lane order
    i, k, right = i[order], k[order], right[order]
    first = np.ones(len(i), dtype=bool)
    first[1:] = (i[1:] != i[:-1]) | (right[1:] != right[:-1])
    neighbour = np.full((len(lines), 2), -1)  # (C, [left, right]) index into cand
    neighbour[i[first], right[first]] = k[first]
    for c, idx in enumerate(cand):
        left, right_ = (lanes[cand[n]].lane_id if n >= 0 else None for n in neighbour[c])
        out[idx] = dataclasses.replace(lanes[idx], left_neighbor=left, right_neighbor=right_)
    return out


def assign_roadblocks(lanes: list[types.Lane]) -> list[types.Lane]:
    """Roadblock = the lanes linked by same-direction neighbour chains; id of its smallest lane."""
    node = {lane_id: k for k, lane_id in enumerate(dict.fromkeys(ln.lane_id for ln in lanes))}
    ids = list(node)
    edges = [(node[ln.lane_id], node[n]) for ln in lanes for n in (ln.left_neighbor, ln.right_neighbor)
             if n in node]
    a, b = (np.array(x, dtype=np.int64) for x in zip(*edges)) if edges else (np.zeros(0, np.int64),) * 2
    graph = scipy.sparse.coo_array((np.ones(len(a)), (a, b)), shape=(len(ids), len(ids)))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    smallest: dict[int, str] = {}
    for k, lab in enumerate(label.tolist()):
        smallest[lab] = min(smallest.get(lab, ids[k]), ids[k])
    return [dataclasses.replace(ln, roadblock_id=f"rb-{smallest[label[node[ln.lane_id]]]}") for ln in lanes]


# ------------------------------------------------------------------ route
def route_from_ego(lanes: list[types.Lane], xy: np.ndarray, heading: np.ndarray,
                   heading_weight_m: float = 10.0) -> list[str]:
    """Ordered lanes the logged ego drives through (map matching).

    Each pose (T, 2) with heading (T,) costs, per candidate lane, its distance to the
    centreline plus ``heading_weight_m * (1 - cos dh)`` (opposite lanes excluded); a
    Viterbi pass adds a cost per lane change that is small along the lane graph and large
    across it, so the result is a connected path wherever the graph allows. Repeats are
    collapsed and graph gaps are bridged by the shortest successor path.
    """
    dist = np.full((len(xy), len(lanes)), np.inf)
    lo, hi = xy.min(axis=0) - ROUTE_SEARCH_RADIUS_M, xy.max(axis=0) + ROUTE_SEARCH_RADIUS_M
    for j, ln in enumerate(lanes):
        if (ln.centerline.max(axis=0) < lo).any() or (ln.centerline.min(axis=0) > hi).any():
            continue  # bounding boxes apart: no pose can be within the search radius
        d, h, _ = project_to_polyline(xy, ln.centerline)
        cos = np.cos(heading - h)
        dist[:, j] = np.where(cos > 0.0, d + heading_weight_m * (1.0 - cos), np.inf)
    cand = np.flatnonzero((dist <= ROUTE_SEARCH_RADIUS_M).any(axis=0))
    if len(cand) == 0:
        return []
    emit = np.minimum(dist[:, cand], 1e3)  # (T, C)
    ids = [lanes[j].lane_id for j in cand]
    by_id = {ln.lane_id: ln for ln in lanes}
    trans = np.full((len(cand), len(cand)), 100.0)  # unconnected jump [m-equivalent]
    for a, la in enumerate(ids):
        lane = by_id[la]
        for b, lb in enumerate(ids):
            if a == b:
                trans[a, b] = 0.0
            elif lb in lane.successors:
                trans[a, b] = 1.0
            elif lb in (lane.left_neighbor, lane.right_neighbor):
                trans[a, b] = 4.0
    cost, back = emit[0].copy(), np.zeros(emit.shape, dtype=np.int64)
    for t in range(1, len(emit)):
        total = cost[:, None] + trans  # (from, to)
        back[t] = np.argmin(total, axis=0)
        cost = total[back[t], np.arange(len(cand))] + emit[t]
    path = [int(np.argmin(cost))]
    for t in range(len(emit) - 1, 0, -1):
        path.append(int(back[t, path[-1]]))
    seq = [ids[c] for c in reversed(path)]
    route = [seq[0]] + [b for a, b in zip(seq, seq[1:]) if a != b]
    return _bridge_gaps(route, by_id)


def _bridge_gaps(route: list[str], by_id: dict[str, types.Lane], max_depth: int = 4) -> list[str]:
    """Insert the shortest successor path between consecutive route lanes that are not linked."""
    out = route[:1]
    for b in route[1:]:
        a = by_id[out[-1]]
        if b not in a.successors and b not in (a.left_neighbor, a.right_neighbor):
            paths = {a.lane_id: []}  # lane -> lanes after a on the way to it (breadth first)
            for _ in range(max_depth):
                paths = {**{s: p + [s] for q, p in paths.items() for s in by_id[q].successors
                            if s not in paths}, **paths}
                if b in paths:
                    out.extend(paths[b][:-1])
                    break
        out.append(b)
    return out
