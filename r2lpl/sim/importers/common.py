"""Shared helpers for the real-data importers (FORMAT.md).

Errors a user causes with a bad source are ``SourceError`` (one line naming the file,
the record and the field). The rest are pure geometry / time-series helpers (polylines by
arc length come from sim/geometry.py): mid-lines of lane boundaries, lane-graph and
neighbour inference over a spatial index, map matching of the logged ego drive to a route
(a Viterbi pass over nearby lanes), resampling tracks to the 10 Hz grid, finite-difference
velocities and the Savitzky-Golay fit of a noisy ego track. Units: metres, seconds, radians.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
from typing import Callable, Iterable

import numpy as np
import scipy.signal
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import shapely

from r2lpl.sim import geometry, types

DT_S = 0.1  # [s] every scenario we make is on this grid
CURRENT_STEP = 20  # 2 s of history where the log is long enough
LICENCE = "CC BY-NC-SA 4.0"
DEFAULT_LANE_WIDTH_M = 3.5
JUMP_SPEED_MPS = 3.0  # [m/s] one-step speed this far off its neighbours is a position glitch
TAIL_GLITCH_STEPS = 10  # a glitch in the last second ends the scenario there
EDGE_MISMATCH_MPS = 1.0  # [m/s] position-difference vs logged speed, tolerated at the log ends
SMOOTHING_POLYORDER = 3  # the ego-pose Savitzky-Golay fit is cubic (keeps a steady jerk)
ROUTE_SEARCH_RADIUS_M = 8.0  # lanes farther than this from every ego pose are not candidates


class SourceError(ValueError):
    """A source file that cannot be imported: names the file, the record and the field."""

    def __init__(self, path: pathlib.Path | str, problem: str, record: str | None = None,
                 field: str | None = None):
        parts = [str(path)]
        if record is not None:
            parts.append(str(record))
        if field is not None:
            parts.append(f"field {field!r}")
        super().__init__(": ".join(parts + [problem]))


# ------------------------------------------------------------------ ids and categories
_ID_BAD_CHARS = re.compile(r"[^A-Za-z0-9._\-]+")


def sanitize_id(raw: object) -> str:
    """A stable id made only of ``[A-Za-z0-9._-]`` (other runs become ``_``)."""
    out = _ID_BAD_CHARS.sub("_", str(raw).strip()).strip("_")
    return out or "unnamed"


def map_category(raw: str, table: dict[str, types.ObjectCategory]) -> types.ObjectCategory:
    """Look ``raw`` up case-insensitively; unknown kinds are generic (static) objects."""
    return table.get(str(raw).upper(), types.ObjectCategory.GENERIC_OBJECT)


def require_finite(path, values: np.ndarray, record_of: Callable[[int], str], field: str) -> None:
    """Raise a SourceError naming the first row of ``values`` (K, ...) that is NaN/inf."""
    bad = ~np.isfinite(np.asarray(values, dtype=np.float64).reshape(len(values), -1)).all(axis=1)
    if bad.any():
        raise SourceError(path, "NaN or infinite value", record_of(int(np.argmax(bad))), field)


# ------------------------------------------------------------------ polylines
def polyline_xy(path, points, record: str, field: str, min_points: int = 2) -> np.ndarray:
    """(P, 2) float array from a list of {x, y[, z]} dicts or a (P, >=2) array; checked."""
    try:
        if len(points) and isinstance(points[0], dict):
            arr = np.array([[p["x"], p["y"]] for p in points], dtype=np.float64)
        else:
            arr = np.asarray(points, dtype=np.float64).reshape(len(points), -1)[:, :2]
    except (KeyError, TypeError, ValueError) as exc:
        raise SourceError(path, f"not a polyline of x, y points ({exc})", record, field) from None
    if len(arr) < min_points:
        raise SourceError(path, f"has {len(arr)} points, needs at least {min_points}", record, field)
    if not np.isfinite(arr).all():
        raise SourceError(path, "NaN or infinite coordinate", record, field)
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


# ------------------------------------------------------------------ time series
def interpolate_to_grid(t_src: np.ndarray, values: np.ndarray, t_grid: np.ndarray,
                        max_gap_s: float = 0.25, tol_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of samples (K,) x (K, D) onto grid times (T,).

    A grid time is valid when it lies between two samples at most ``max_gap_s`` apart or
    within ``tol_s`` of a sample. Angles must be unwrapped by the caller.
    """
    order = np.argsort(t_src, kind="stable")
    t, v = np.asarray(t_src, dtype=np.float64)[order], np.asarray(values, dtype=np.float64)[order]
    out = np.stack([np.interp(t_grid, t, v[:, d]) for d in range(v.shape[1])], axis=-1)
    i = np.clip(np.searchsorted(t, t_grid), 1, max(len(t) - 1, 1))
    if len(t) > 1:
        inside = (t_grid >= t[0]) & (t_grid <= t[-1]) & (t[i] - t[i - 1] <= max_gap_s)
    else:
        inside = np.zeros(len(t_grid), dtype=bool)
    j = np.clip(np.searchsorted(t, t_grid), 0, len(t) - 1)
    near = np.minimum(np.abs(t[j] - t_grid), np.abs(t[np.maximum(j - 1, 0)] - t_grid)) <= tol_s
    return out, inside | near


def velocity_from_positions(x: np.ndarray, y: np.ndarray, valid: np.ndarray,
                            dt: float = DT_S, window: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed finite-difference velocity [m/s] of (T,) positions, per contiguous valid run
    (Savitzky-Golay derivative, quadratic, ``window`` steps; shorter runs use np.gradient)."""
    vx, vy = np.zeros_like(x), np.zeros_like(y)
    for start, stop in valid_runs(valid):
        n = stop - start
        if n < 2:
            continue
        w = min(window, n if n % 2 else n - 1)
        for src, dst in ((x, vx), (y, vy)):
            seg = src[start:stop]
            dst[start:stop] = (scipy.signal.savgol_filter(seg, w, 2, deriv=1, delta=dt)
                               if w >= 5 else np.gradient(seg, dt))
    return vx, vy


def smooth_poses(x: np.ndarray, y: np.ndarray, heading: np.ndarray, valid: np.ndarray, window_s: float,
                 dt: float = DT_S, polyorder: int = SMOOTHING_POLYORDER) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky-Golay fit of a (T,) drive's x, y [m] and heading [rad] over a window_s [s] window,
    per contiguous valid run (heading unwrapped first; not wrapped back).

    For sources whose poses are annotated boxes with centimetres of jitter (nuScenes), whose
    second differences then reach tens of m/s^2. ``window_s <= 0`` returns the inputs
    themselves (the raw poses, untouched); a run shorter than the window is fitted over the
    longest odd window it holds, and one of at most ``polyorder + 1`` steps is left raw.
    """
    if window_s <= 0.0:
        return x, y, heading
    x, y, heading = (np.array(a, dtype=np.float64) for a in (x, y, heading))
    steps = int(round(window_s / dt)) + 1
    steps += 1 - steps % 2  # an odd number of samples: window_s = 3 s -> 31 steps
    for start, stop in valid_runs(valid):
        w = min(steps, (stop - start) if (stop - start) % 2 else (stop - start) - 1)
        if w <= polyorder + 1:
            continue
        for arr, unwrap in ((x, False), (y, False), (heading, True)):
            seg = np.unwrap(arr[start:stop]) if unwrap else arr[start:stop]
            arr[start:stop] = scipy.signal.savgol_filter(seg, w, polyorder)
    return x, y, heading


def valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the contiguous True runs of a (T,) mask."""
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def stack_tracks(rows: list[dict[str, np.ndarray]]) -> types.Trajectory:
    """(N, T) Trajectory from per-track dicts of (T,) arrays (missing velocity fields: zeros)."""
    num_steps = len(rows[0]["x"])
    out = types.Trajectory.zeros((len(rows), num_steps))
    for i, row in enumerate(rows):
        for f in dataclasses.fields(types.Trajectory):
            if f.name in row:
                getattr(out, f.name)[i] = row[f.name]
    return out


def shift_forward(x: np.ndarray, y: np.ndarray, heading: np.ndarray, offset_m: float):
    """Move points ``offset_m`` along their heading (rear axle -> box centre)."""
    return x + offset_m * np.cos(heading), y + offset_m * np.sin(heading)


# ------------------------------------------------------------------ scenario assembly
def finish_scenario(path, *, scenario_id: str, map_data: types.MapData, source: str,
                    track_ids: list[str], categories: list[int], tracks: types.Trajectory,
                    metadata: dict, traffic_lights: dict[str, np.ndarray] | None = None,
                    velocities_from_positions: bool = False, ego_smoothing_s: float = 0.0) -> types.Scenario:
    """Trim to the longest span where the ego (row 0) is valid, without log ends where its
    positions contradict its logged velocities and before any ego position jump in the
    last second; drop empty tracks, smooth the ego's poses over ``ego_smoothing_s`` [s] if
    positive (`smooth_poses`, after the jump checks, which need the raw steps), derive
    velocities if asked (else keep the source's), pick ``current_step`` and the route, and
    build the Scenario."""
    assert categories[0] == types.ObjectCategory.EGO
    if len(set(track_ids)) != len(track_ids):
        dup = sorted({t for t in track_ids if track_ids.count(t) > 1})[0]
        raise SourceError(path, "two source tracks map to this id", f"track {dup}", "track_id")
    notes = metadata.setdefault("notes", [])
    runs = valid_runs(tracks.valid[0])
    if not runs:
        raise SourceError(path, "the ego is never observed", f"track {track_ids[0]}", "valid")
    start, stop = max(runs, key=lambda r: r[1] - r[0])
    if not velocities_from_positions:
        a, b = consistent_span(*(getattr(tracks, f)[0, start:stop] for f in ("x", "y", "vx", "vy")))
        if (a, b) != (0, stop - start):
            notes.append(f"the logged ego's positions disagree with its velocities by > "
                         f"{EDGE_MISMATCH_MPS} m/s in the first/last second (a source smoothing "
                         f"artefact): source steps [{start}, {start + a}) and [{start + b}, {stop}) dropped")
            start, stop = start + a, start + b
    jumps = start + ego_position_jumps(tracks.xy[0, start:stop], tracks.heading[0, start:stop])
    tail = jumps[jumps >= stop - TAIL_GLITCH_STEPS]
    if len(tail):
        notes.append(f"the logged ego jumps at source step {int(tail[0])} near the end "
                     f"(a source artefact): trimmed there")
        stop = int(tail[0])
    if len(jumps) > len(tail):
        notes.append(f"the logged ego jumps at source steps {jumps[jumps < stop].tolist()} "
                     "(a source artefact, kept as logged)")
    if stop - start < 2:
        raise SourceError(path, "the ego is observed at fewer than 2 consecutive steps",
                          f"track {track_ids[0]}", "valid")
    if (start, stop) != (0, tracks.shape[1]):
        notes.append(f"kept source steps [{start}, {stop}) where the ego is known")
    tracks = tracks.map(lambda a: a[:, start:stop])
    keep = np.flatnonzero(tracks.valid.any(axis=1) | (np.arange(len(track_ids)) == 0))
    tracks = tracks.map(lambda a: a[keep])
    if ego_smoothing_s > 0.0:
        ex, ey, eh = smooth_poses(tracks.x[0], tracks.y[0], tracks.heading[0], tracks.valid[0], ego_smoothing_s)
        tracks = dataclasses.replace(tracks, x=tracks.x.copy(), y=tracks.y.copy(), heading=tracks.heading.copy())
        tracks.x[0], tracks.y[0], tracks.heading[0] = ex, ey, eh
    if velocities_from_positions:
        vel = [velocity_from_positions(x, y, v) for x, y, v in zip(tracks.x, tracks.y, tracks.valid)]
        tracks = dataclasses.replace(tracks, vx=np.array([v[0] for v in vel]),
                                     vy=np.array([v[1] for v in vel]))
    for name in ("x", "y", "heading", "vx", "vy", "length", "width"):
        if not np.isfinite(getattr(tracks, name)[tracks.valid]).all():
            raise SourceError(path, "NaN or infinite value in a valid step", None, name)
    tracks = dataclasses.replace(tracks, heading=types.wrap_angle(tracks.heading))
    tracks = tracks.map(lambda a: a if a.dtype == bool else np.where(tracks.valid, a, 0.0))
    num_steps = stop - start
    route = route_from_ego(map_data.lanes, tracks.xy[0], tracks.heading[0])
    if not route:
        raise SourceError(path, f"the logged ego never comes within {ROUTE_SEARCH_RADIUS_M} m of a "
                          "lane in its driving direction, so no route can be derived",
                          f"track {track_ids[0]}", "position")
    lights = {k: v[start:stop] for k, v in (traffic_lights or {}).items()}
    if not notes:
        del metadata["notes"]
    metadata = {"licence": LICENCE, **metadata, "source_step_offset": int(start)}
    return types.Scenario(
        scenario_id=scenario_id, scenario_type=types.UNKNOWN_SCENARIO_TYPE,
        map_id=map_data.map_id, dt=DT_S, num_steps=int(num_steps),
        current_step=int(min(CURRENT_STEP, num_steps // 2)), route_lane_ids=route,
        track_ids=[track_ids[i] for i in keep],
        categories=np.asarray([categories[i] for i in keep], dtype=np.int8),
        tracks=tracks, traffic_lights=lights, source=source, metadata=metadata)


def consistent_span(x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray,
                    edge_steps: int = 10) -> tuple[int, int]:
    """[start, stop) of a (T,) drive without its edge steps where the one-step position
    speed and the mean of the two logged speeds differ by more than EDGE_MISMATCH_MPS
    (only the first/last ``edge_steps`` steps are examined)."""
    speed = np.hypot(vx, vy)
    bad = np.abs(np.hypot(np.diff(x), np.diff(y)) / DT_S - 0.5 * (speed[1:] + speed[:-1])) > EDGE_MISMATCH_MPS
    head = np.flatnonzero(bad[:edge_steps])
    tail = np.flatnonzero(bad[-edge_steps:]) + max(len(bad) - edge_steps, 0)
    start = int(head[-1]) + 1 if len(head) else 0
    stop = int(tail[0]) + 1 if len(tail) else len(x)
    return (start, stop) if stop - start >= 2 else (0, len(x))


def ego_position_jumps(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Steps k where the (T, 2) drive's signed one-step speed from k-1 to k (along the
    heading) differs from its 5-step median by more than JUMP_SPEED_MPS: a position
    glitch (e.g. a jump backwards), not driving; it would fail every comfort metric."""
    step = np.diff(xy, axis=0)
    speed = (step[:, 0] * np.cos(heading[1:]) + step[:, 1] * np.sin(heading[1:])) / DT_S  # (T-1,) [m/s]
    if len(speed) < 5:
        return np.zeros(0, dtype=np.int64)
    median = scipy.signal.medfilt(speed, 5)
    return np.flatnonzero(np.abs(speed - median) > JUMP_SPEED_MPS) + 1


def run_importer(sources: Iterable[pathlib.Path], find_units: Callable[[pathlib.Path], list[pathlib.Path]],
                 import_unit: Callable[[pathlib.Path], tuple[types.Scenario, types.MapData]],
                 what: str) -> tuple[types.ScenarioSet, list[str]]:
    """Import every unit found under each source; one "PATH: reason" per rejected unit."""
    scenarios, maps, rejected = [], {}, []
    for src in map(pathlib.Path, sources):
        if not src.exists():
            rejected.append(f"{src}: does not exist")
            continue
        units = find_units(src)
        if not units:
            rejected.append(f"{src}: no {what} found here")
        for unit in units:
            try:
                scenario, map_data = import_unit(unit)
            except SourceError as exc:
                rejected.append(str(exc))
                continue
            except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
                rejected.append(f"{unit}: cannot be read ({type(exc).__name__}: {exc})")
                continue
            if any(s.scenario_id == scenario.scenario_id for s in scenarios):
                rejected.append(f"{unit}: scenario {scenario.scenario_id!r} was already imported "
                                "from another source")
                continue
            scenarios.append(scenario)
            maps[map_data.map_id] = map_data
    return types.ScenarioSet(scenarios=scenarios, maps=maps), rejected
