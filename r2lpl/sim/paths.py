"""Lane-graph paths for IDM agents and the IDM planner, and the leader-on-corridor query.

METRICS.md "Simulation protocol", R mode: an agent is snapped to the lane whose heading is
closest, its path extends by the lowest-curvature successor, and its leader is the nearest object
on its path corridor. The devkit builds these from shapely objects per agent and step
(idm_agents_builder.py, idm_agent.py, idm_agent_manager.py); here paths are built once as padded
arrays resampled every ``spacing_m``, and the per-step query is array code over (B, F)
followers and (B, N) objects:
1. prefilter: an object can touch the corridor [s, s + lookahead] only if its centre is within
   width/2 + its radius + sqrt(arc^2 - chord^2)/2 of the corridor's chord (arc >= chord);
2. project the pairs left on the path by Newton steps from the chord length (a lower bound of
   the arc, so steps walk forward onto the nearest point); pairs plainly off the corridor after
   the first step are dropped; paths folding back in U-turns tighter than ~10 m may mis-project;
3. keep boxes overlapping the corridor (|lateral| - box half-extent across < width/2) whose centre
   is ahead of the follower's centre: leader = smallest bumper-to-bumper gap along the path,
   speed = its velocity along the path tangent there.
Red lights: a connector on the path whose light is RED is a stopped leader at its start while the
follower's centre is before that start (the devkit puts the connector's stop lines into its
occupancy map; once the centre is past, the agent is in the intersection and goes on).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from r2lpl.sim import geometry, kernels
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import types

PATH_SPACING_M = 1.0  # [m] between path points
NEWTON_ITERATIONS = 4  # projection steps: centimetres after 4 from the chord, bends to 135 deg
PREFILTER_MARGIN_M = 0.5  # [m] slack for interpolation in the circle prefilter
# [m] slack for the pairs ruled out after the first Newton step, plus twice that step: the
# lateral offset measured at the chord guess errs by less than the step for bends up to 135 deg
NEWTON_TOLERANCE_M = 0.5
MIN_NEWTON_SCALE = 0.25  # floor of 1 - curvature * lateral: points near a bend's centre
PROJECTION_TOLERANCE_M = 0.02  # [m] a point whose Newton step is smaller stops stepping
MAX_PATH_LANES = 64  # guard against lane-graph cycles
MIN_LANE_LENGTH_M = 1.0  # [m] floor when turning a heading change into a curvature


@dataclasses.dataclass(frozen=True)
class BatchedPaths:
    """Paths resampled every ``spacing_m`` from their start; A rows, P points (padded).

    frame (4, A, P): x, y [m] and the unit tangent (cos, sin of the heading) at each point
    (component first, so that gathers of one component are contiguous);
    lane (A, P): lane index in the row's map, -1 past the end; speed_limit_mps (A, P): NaN unknown;
    length_m (A,): arc length of the last real point (points past it repeat it);
    stop_s_m (A, C): arc length of the start of each lane connector entered along the path (NaN
    padding), stop_lane (A, C): its lane index (-1 padding). Point k lies at arc k * spacing_m.
    """

    frame: np.ndarray
    lane: np.ndarray
    speed_limit_mps: np.ndarray
    length_m: np.ndarray
    stop_s_m: np.ndarray
    stop_lane: np.ndarray
    spacing_m: float

    @property
    def num_points(self) -> int:  # P
        return self.frame.shape[2]

    @property
    def s(self) -> np.ndarray:
        """(P,) arc length [m] of every point index."""  # uniform: rows need no arc array
        return np.arange(self.num_points) * self.spacing_m

    @property
    def poses(self) -> np.ndarray:
        """(A, P, 3) x, y [m], heading [rad] of every point."""
        f = self.frame
        return np.stack([f[0], f[1], np.arctan2(f[3], f[2])], -1)

    def frame_at(self, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Frames (4, ...) (x, y, cos, sin) at arc lengths s (...) of path rows (...), interpolated."""
        u = np.clip(np.asarray(s, dtype=np.float64) / self.spacing_m, 0.0, self.num_points - 1)
        i = np.minimum(u.astype(np.int64), self.num_points - 2)
        f = u - i
        k = np.asarray(rows) * self.num_points + i
        flat = self.frame.reshape(4, -1)
        p0 = np.take(flat, k, axis=1)
        return p0 + f * (np.take(flat, k + 1, axis=1) - p0)

    def pose_at(self, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Poses (..., 3) (x, y, heading) at arc lengths s (...) of path rows (...), interpolated."""
        p = self.frame_at(rows, s)
        return np.stack([p[0], p[1], np.arctan2(p[3], p[2])], -1)

    def value_at(self, field: np.ndarray, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """A per-point field (A, P) at the point nearest arc length s of path rows."""
        i = np.clip(np.rint(np.asarray(s) / self.spacing_m), 0, self.num_points - 1).astype(np.int64)
        return field[rows, i]

    def project(self, rows: np.ndarray, x: np.ndarray, y: np.ndarray, s_init: np.ndarray,
                iterations: int = NEWTON_ITERATIONS) -> tuple[np.ndarray, ...]:
        """Project points (M,) on path rows (M,) from arc guesses s_init (M,) by Newton steps.

        A step from the nearest point moves by along / (1 - curvature * lateral), the Newton step
        of the squared distance (exact on a circle), so it converges quadratically on bends too;
        points stop stepping once a step is below PROJECTION_TOLERANCE_M. Returns arc length s
        [m] (unclipped: < 0 before the start, > length_m past the end), signed lateral offset [m]
        (left +) and the unit tangent (cos, sin), all three at the nearest point of the last step
        (`kernels.newton_point`).
        """
        rows = np.ascontiguousarray(rows, dtype=np.int64).reshape(-1)
        f64 = lambda v: np.ascontiguousarray(np.broadcast_to(v, rows.shape), dtype=np.float64)  # noqa: E731
        return kernels.project_points(*self._flat_frame(), self.num_points, rows, self.last_point[rows], f64(x),
                                      f64(y), f64(s_init), int(iterations), 1.0 / self.spacing_m, self.spacing_m,
                                      PROJECTION_TOLERANCE_M, MIN_NEWTON_SCALE)

    def _flat_frame(self) -> tuple[np.ndarray, ...]:
        """x, y, cos, sin of every point, each flat (A P,) (row-major)."""
        return tuple(np.ascontiguousarray(f).reshape(-1) for f in self.frame)

    @property
    def last_point(self) -> np.ndarray:
        """(A,) index of each row's last real point."""
        return np.rint(self.length_m * (1.0 / self.spacing_m)).astype(np.int64)


# ----------------------------------------------------------------------------- building


def snap_to_lane(road: maps_lib.RoadMap, xy: np.ndarray, heading: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Lane (M,) and arc length on it (M,) [m] for points (M, 2) with headings (M,).

    Among lanes whose surface contains the point (plain lanes first, connectors only where no
    plain lane does, as the devkit's LANE-then-INTERSECTION layers), the one whose heading is
    closest; maps.NO_LANE where none contains it.
    """
    c = road.lane_candidates(xy)
    lane, inside = c["lane"], c["inside"]
    connector = road.is_connector[np.where(lane >= 0, lane, 0)]
    plain = inside & ~connector
    pool = np.where(plain.any(-1, keepdims=True), plain, inside)
    dh = np.abs(types.wrap_angle(c["heading"] - np.asarray(heading)[:, None]))
    cost = np.where(pool, dh + 1e-3 * np.abs(c["lateral"]), np.inf)  # offset breaks ties
    best = np.argmin(cost, axis=-1)[:, None]
    found = np.isfinite(np.take_along_axis(cost, best, -1)[:, 0])
    lane_out = np.where(found, np.take_along_axis(lane, best, -1)[:, 0], maps_lib.NO_LANE)
    return lane_out, np.where(found, np.take_along_axis(c["s"], best, -1)[:, 0], np.nan)


def lane_curvature(road: maps_lib.RoadMap, lane: int) -> float:
    """Mean |curvature| [1/m] of a lane: |end heading - start heading| / length."""
    if len(road.lanes[lane].centerline) < 2:
        return 0.0
    h = maps_lib.polyline_heading(road.lanes[lane].centerline)
    return abs(float(types.wrap_angle(h[-2] - h[0]))) / max(float(road.lane_length[lane]), MIN_LANE_LENGTH_M)


def lane_sequence(road: maps_lib.RoadMap, lane: int, length_m: float) -> list[int]:
    """``lane`` then lowest-curvature successors until the lanes sum to ``length_m`` (or a dead end)."""
    seq, total = [int(lane)], float(road.lane_length[lane])
    while total < length_m and len(seq) < MAX_PATH_LANES:
        successors = road.successors[seq[-1]]
        if not successors:
            break
        nxt = min(successors, key=lambda j: lane_curvature(road, j))
        seq.append(int(nxt))
        total += float(road.lane_length[nxt])
    return seq


def _chain(road: maps_lib.RoadMap, seq: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joined centrelines of lanes ``seq``: points (R, 2), their arc (R,), lane start arcs (len(seq),)."""
    pts, starts, total = [], [], 0.0
    for i in seq:
        c = road.lanes[i].centerline
        joint = float(np.linalg.norm(c[0] - pts[-1][-1])) if pts else 0.0  # 0 where lanes connect
        total += joint
        starts.append(total)
        total += float(geometry.segment_lengths(c).sum())
        pts.append(c[1:] if pts and joint < 1e-3 and len(c) > 1 else c)
    xy = np.concatenate(pts)
    xy = xy[geometry.distinct_points(xy, 1e-9)]
    s = geometry.arc_length(xy)
    return xy, s, np.array(starts)


@dataclasses.dataclass(frozen=True)
class LaneChain:
    """Lanes joined end to end, resampled every spacing_m from the first lane's start; G points.

    frame (G, 4): x, y [m], unit tangent; lane (G,), speed_limit_mps (G,); length_m: arc of the
    last point; stop_s_m (C,), stop_lane (C,): start arc and lane of every connector after the first.
    """

    lanes: list[int]
    frame: np.ndarray
    lane: np.ndarray
    speed_limit_mps: np.ndarray
    length_m: float
    stop_s_m: np.ndarray
    stop_lane: np.ndarray


def _resample(road: maps_lib.RoadMap, seq: list[int], xy: np.ndarray, s_raw: np.ndarray,
              starts: np.ndarray, spacing_m: float) -> LaneChain:
    """A LaneChain from joined centreline points (R, 2) at arcs s_raw, lane seq starting at starts."""
    if len(xy) < 2:  # a degenerate one-point lane: give it a stub along +x
        xy, s_raw = np.stack([xy[0], xy[0] + [spacing_m, 0.0]]), np.array([0.0, spacing_m])
    n = max(2, int(np.floor(s_raw[-1] / spacing_m + 1e-9)) + 1)
    q = np.arange(n) * spacing_m
    x, y = (np.ascontiguousarray(v) for v in geometry.interpolate_at_arc_length(q, s_raw, xy).T)
    if q[-1] > s_raw[-1]:  # shorter than one spacing: continue along the last segment
        d = (xy[-1] - xy[-2]) / max(np.linalg.norm(xy[-1] - xy[-2]), 1e-9)
        x[-1], y[-1] = xy[0, 0] + q[-1] * d[0], xy[0, 1] + q[-1] * d[1]
    gx, gy = np.gradient(x), np.gradient(y)
    norm = np.maximum(np.hypot(gx, gy), 1e-12)
    lanes = np.asarray(seq, dtype=np.int64)
    lane_of = lanes[np.clip(np.searchsorted(starts, q, side="right") - 1, 0, len(seq) - 1)]
    is_stop = road.is_connector[lanes[1:]]
    return LaneChain(list(seq), np.stack([x, y, gx / norm, gy / norm], 1), lane_of.astype(np.int32),
                     road.speed_limit[lane_of].astype(np.float32), float(q[-1]),
                     starts[1:][is_stop], lanes[1:][is_stop])


def lane_chain(road: maps_lib.RoadMap, lane: int, length_m: float,
               spacing_m: float = PATH_SPACING_M) -> LaneChain:
    """`lane_sequence` from ``lane`` over ``length_m``, resampled every spacing_m (>= 2 points)."""
    seq = lane_sequence(road, lane, length_m)
    return _resample(road, seq, *_chain(road, seq), spacing_m)


def route_chain(road: maps_lib.RoadMap, ref: maps_lib.ReferencePath,
                spacing_m: float = PATH_SPACING_M) -> LaneChain:
    """A route ReferencePath as a LaneChain; each later lane starts where its first point projects
    (ReferencePath.lane_index lags a lane's start by up to one centreline vertex)."""
    runs = np.r_[0, np.flatnonzero(np.diff(ref.lane_index) != 0) + 1]
    seq = [int(i) for i in ref.lane_index[runs]]
    first = np.array([road.lanes[i].centerline[0] for i in seq[1:]]).reshape(-1, 2)
    starts = np.r_[0.0, ref.project(first)[0] if len(first) else np.zeros(0)]
    return _resample(road, seq, ref.xy, ref.s, np.maximum.accumulate(starts), spacing_m)


def paths_on_chains(chains: list[LaneChain], chain_of: np.ndarray, s_start_m: np.ndarray,
                    length_m: np.ndarray, spacing_m: float = PATH_SPACING_M) -> BatchedPaths:
    """Rows (A,): chain ``chain_of`` from arc ``s_start_m`` on, ``length_m`` long at most.

    One vectorised interpolation into the chains' grids (all at spacing_m); each row has at
    least 2 points; connector stops are relative to the row's start and lie on the row.
    """
    sizes = np.array([len(c.frame) for c in chains], dtype=np.int64)
    offset = np.r_[0, np.cumsum(sizes)[:-1]]
    grid = np.ascontiguousarray(np.concatenate([c.frame for c in chains]).T)  # (4, G)
    grid_lane = np.concatenate([c.lane for c in chains])
    grid_limit = np.concatenate([c.speed_limit_mps for c in chains])
    chain_len = np.array([c.length_m for c in chains])[chain_of]
    s0 = np.clip(np.asarray(s_start_m, dtype=np.float64), 0.0, chain_len)
    room = np.minimum(np.asarray(length_m, dtype=np.float64), chain_len - s0)
    n = np.maximum(np.floor(room / spacing_m + 1e-9).astype(np.int64) + 1, 2)
    p = int(n.max(initial=2))
    u = s0 / spacing_m
    i0 = np.floor(u).astype(np.int64)
    frac = (u - i0)[:, None]
    k = np.minimum(np.arange(p)[None, :], (n - 1)[:, None])  # padding repeats the last point
    last = (offset + sizes - 1)[chain_of][:, None]
    lo = np.minimum(offset[chain_of][:, None] + i0[:, None] + k, last)  # (A, P)
    hi = np.minimum(lo + 1, last)
    # linear interpolation in place (A, P, 4 is the big array here); the interpolated tangent
    # is not renormalised: between points 1 m apart its length differs from 1 by < 1e-3
    frame = np.take(grid, hi, axis=1)  # (4, A, P)
    low = np.take(grid, lo, axis=1)
    frame -= low
    frame *= frac
    frame += low
    del low
    nearest = np.where(frac < 0.5, lo, hi)
    lane = np.where(np.arange(p)[None, :] < n[:, None], grid_lane[nearest], maps_lib.NO_LANE)
    length = (n - 1) * spacing_m
    c = max([len(ch.stop_s_m) for ch in chains] + [1])
    stop_s = np.full((len(chains), c), np.nan)
    stop_lane = np.full((len(chains), c), maps_lib.NO_LANE, dtype=np.int64)
    for j, ch in enumerate(chains):
        stop_s[j, :len(ch.stop_s_m)] = ch.stop_s_m
        stop_lane[j, :len(ch.stop_lane)] = ch.stop_lane
    rel = stop_s[chain_of] - s0[:, None]
    on_row = (rel > 0) & (rel <= length[:, None])  # NaN padding fails both
    return BatchedPaths(frame, lane.astype(np.int32), grid_limit[nearest], length,
                        np.where(on_row, rel, np.nan),
                        np.where(on_row, stop_lane[chain_of], maps_lib.NO_LANE), spacing_m)


@dataclasses.dataclass(frozen=True)
class SinglePath:
    """One path before stacking: poses (P, 3) x, y [m], heading [rad] (unwrapped), lane (P,),
    connector stops: arc (C,) [m] from the path start and lane (C,)."""

    poses: np.ndarray
    lane: np.ndarray
    stop_s_m: np.ndarray
    stop_lane: np.ndarray


def path_from_reference(road: maps_lib.RoadMap, ref: maps_lib.ReferencePath,
                        spacing_m: float = PATH_SPACING_M) -> SinglePath:
    """A route ReferencePath resampled every spacing_m (`route_chain`), as one SinglePath."""
    ch = route_chain(road, ref, spacing_m)
    heading = np.unwrap(np.arctan2(ch.frame[:, 3], ch.frame[:, 2]))
    return SinglePath(np.stack([ch.frame[:, 0], ch.frame[:, 1], heading], 1), ch.lane, ch.stop_s_m,
                      ch.stop_lane)


def stack_paths(paths: list[SinglePath], roads: list[maps_lib.RoadMap],
                spacing_m: float = PATH_SPACING_M) -> BatchedPaths:
    """Pad single paths (points spacing_m apart, each with its scenario's RoadMap) into rows."""
    chains = []
    for sp, road in zip(paths, roads):
        h = sp.poses[:, 2]
        limit = np.where(sp.lane >= 0, road.speed_limit[np.maximum(sp.lane, 0)], np.nan)
        chains.append(LaneChain([], np.stack([sp.poses[:, 0], sp.poses[:, 1], np.cos(h), np.sin(h)], 1),
                                sp.lane, limit.astype(np.float32), (len(sp.poses) - 1) * spacing_m,
                                sp.stop_s_m, sp.stop_lane))
    a = len(chains)
    return paths_on_chains(chains, np.arange(a), np.zeros(a), np.full(a, np.inf), spacing_m)


# ----------------------------------------------------------------------------- per-step queries


@dataclasses.dataclass(frozen=True)
class Leaders:
    """Nearest object on each follower's corridor; shape (B, F)."""

    gap_m: np.ndarray  # bumper to bumper along the path [m]; inf where none
    speed_mps: np.ndarray  # its velocity along the path tangent [m/s]; 0 where none
    index: np.ndarray  # its object index, -1 where none


def corridor_leaders(path: BatchedPaths, rows: np.ndarray, s: np.ndarray, length_m: np.ndarray,
                     width_m: np.ndarray, lookahead_m: np.ndarray, valid: np.ndarray,
                     objects: types.Trajectory, exclude: np.ndarray | None = None) -> Leaders:
    """Leaders of followers (B, F) on path ``rows`` at arc ``s`` among objects (B, N) (one step).

    length_m, width_m: follower box size; the corridor is width_m wide and runs from the
    follower's centre to s + lookahead_m. Only ``valid`` followers are searched. ``objects``
    fields are (B, N) (invalid ones ignored); ``exclude`` (B, F) is an object index that is never
    a follower's leader (itself), -1 none.
    """
    (bsz, fsz), nsz = rows.shape, objects.shape[-1]
    leaders = Leaders(np.full((bsz, fsz), np.inf), np.zeros((bsz, fsz)), np.full((bsz, fsz), -1))
    idx = np.flatnonzero(valid)  # followers searched, compacted to (A,)
    if len(idx) == 0 or nsz == 0:
        return leaders
    excluded = np.full(len(idx), -1, np.int64) if exclude is None else np.take(exclude, idx)
    out = np.full(len(idx), np.inf), np.zeros(len(idx)), np.full(len(idx), -1, np.int64)
    kernels.corridor_leaders(
        *path._flat_frame(), path.num_points, path.spacing_m, path.length_m, NEWTON_ITERATIONS,
        PROJECTION_TOLERANCE_M, MIN_NEWTON_SCALE, NEWTON_TOLERANCE_M, PREFILTER_MARGIN_M,
        idx // fsz, np.take(rows, idx), np.take(s, idx), np.take(lookahead_m, idx), np.take(width_m, idx),
        np.take(length_m, idx), excluded.astype(np.int64), objects.x, objects.y, np.cos(objects.heading),
        np.sin(objects.heading), objects.length, objects.width, objects.vx, objects.vy, objects.valid, *out)
    leaders.gap_m.reshape(-1)[idx], leaders.speed_mps.reshape(-1)[idx], leaders.index.reshape(-1)[idx] = out
    return leaders


def stop_light_index(path: BatchedPaths, rows: np.ndarray, light_lanes: np.ndarray) -> np.ndarray:
    """(B, F, C) index into light_lanes (B, K) of every connector stop on path rows (B, F); -1 none."""
    stop_lane = path.stop_lane[rows]  # (B, F, C)
    eq = (stop_lane[..., None] == light_lanes[:, None, None, :]) & (stop_lane[..., None] >= 0)
    return np.where(eq.any(-1), eq.argmax(-1), -1)


def red_light_gap(path: BatchedPaths, rows: np.ndarray, s: np.ndarray, front_m: np.ndarray,
                  light_index: np.ndarray, light_states: np.ndarray) -> np.ndarray:
    """Gap [m] (B, F) from the front bumper to the nearest RED connector start ahead; inf none.

    light_index (B, F, C) from `stop_light_index`; light_states (B, K) TrafficLight codes now.
    A stop counts while the follower's centre s is before it.
    """
    return gap_to_stops(red_stops(path, rows, light_index, light_states), s, front_m)


def red_stops(path: BatchedPaths, rows: np.ndarray, light_index: np.ndarray, light_states: np.ndarray
              ) -> np.ndarray:
    """(B, F, C) arc [m] of every connector start on path rows (B, F) whose light is RED; NaN others.

    Fixed while the lights are (`gap_to_stops` then answers every step of a rollout).
    """
    state = light_states[np.arange(rows.shape[0])[:, None, None], np.maximum(light_index, 0)]
    red = (light_index >= 0) & (state == types.TrafficLight.RED)
    return np.where(red, path.stop_s_m[rows], np.nan)


def gap_to_stops(stop_s_m: np.ndarray, s: np.ndarray, front_m: np.ndarray) -> np.ndarray:
    """Gap [m] (B, F) from the front bumper to the nearest stop (B, F, C) (NaN none) ahead of the
    centre s (B, F); inf where there is none."""
    ahead = stop_s_m > s[..., None]  # NaN fails
    if not ahead.any():  # no red light ahead anywhere (the usual case)
        return np.full(ahead.shape[:-1], np.inf)
    gap = np.where(ahead, stop_s_m - (s + front_m)[..., None], np.inf)
    return gap.min(axis=-1, initial=np.inf)


def path_end_gap(path: BatchedPaths, rows: np.ndarray, s: np.ndarray, front_m: np.ndarray) -> np.ndarray:
    """Gap [m] from the front bumper to the end of the path: a stopped leader there (devkit)."""
    return path.length_m[rows] - (s + front_m)
