"""Map queries for the metrics (sim/metrics.py, the scorer, PDM, the synthetic expert): lanes
at many points, the speed limit a lane is scored against, intersection areas.

The metrics look up lanes for ~10^5 points per batch (ego centre and corners every step).
`MetricLaneGrid` answers `maps.RoadMap.lane_candidates`' question with the same acceptance
rules, on a finer grid (fewer candidate segments per point) and a packed float32 segment table
(one gather), several times faster. Each query's tables are built lazily, once per RoadMap
(`metric_lane_grid`, `metric_speed_limit`, `in_intersection`).
"""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np
import shapely

from r2lpl.sim import kernels, maps

METRIC_GRID_CELL_M = 1.0
METRIC_GRID_MAX_CELLS = 4_000_000
_SEG_FIELDS = kernels.LANE_TABLE_FIELDS  # the table's rows, in the order the kernel reads them
_F = {name: i for i, name in enumerate(_SEG_FIELDS)}


@dataclasses.dataclass(frozen=True)
class LaneHits:
    """Lanes whose surface contains each point, shapes (..., M); ``lane`` is maps.NO_LANE where not."""

    lane: np.ndarray  # (..., M) lane index or maps.NO_LANE
    s: np.ndarray  # (..., M) arc length along that lane [m]
    lateral: np.ndarray  # (..., M) signed offset from its centreline, left + [m]
    heading: np.ndarray  # (..., M) centreline heading there [rad]

    def best(self, heading: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """(lane, s, lane heading, lateral offset [m]) of the best hit per point, as
        `RoadMap.assign_lanes` ranks them:
        the smallest |lateral| + 10 |heading difference|; only points in several lanes are ranked."""
        shape, m = self.lane.shape[:-1], self.lane.shape[-1]
        num = int(np.prod(shape))
        flat = lambda a: np.ascontiguousarray(a).reshape(num, m)  # noqa: E731
        use_heading = heading is not None
        h = (np.broadcast_to(np.asarray(heading, dtype=self.heading.dtype), shape).reshape(-1) if use_heading
             else np.zeros(0, self.heading.dtype))
        lane, s, lane_heading, lateral = np.empty(num, np.int64), np.empty(num), np.empty(num), np.empty(num)
        kernels.best_hits(flat(self.lane), flat(self.s), flat(self.lateral), flat(self.heading),
                          np.ascontiguousarray(h), use_heading, lane, s, lane_heading, lateral)
        return lane.reshape(shape), s.reshape(shape), lane_heading.reshape(shape), lateral.reshape(shape)


class MetricLaneGrid:
    """Point-in-lane queries for the metrics; same acceptance rules as `RoadMap.lane_candidates`."""

    def __init__(self, road: maps.RoadMap, cell_m: float = METRIC_GRID_CELL_M):
        n = len(road.seg_start)
        self.origin = (np.minimum(road.seg_start, road.seg_end).min(0) - 10.0) if n else np.zeros(2)
        first = road.seg_s0 == 0.0
        last = road.seg_s0 + road.seg_len >= road.lane_length[road.seg_lane] - 1e-6 if n else np.zeros(0, bool)
        # Accepted along-segment range: 1 cm past lane ends, 0.5 m past inner joints (as lane_candidates).
        lo = np.where(first, -0.01, np.where(last, 0.0, -0.5))
        hi = road.seg_len + np.where(last, 0.01, np.where(first, 0.0, 0.5))
        table = np.zeros((len(_SEG_FIELDS), n + 1), dtype=np.float32)  # (F, S + 1), field-major
        table[_F["sx"], :n] = road.seg_start[:, 0] - self.origin[0]
        table[_F["sy"], :n] = road.seg_start[:, 1] - self.origin[1]
        table[_F["dx"], :n], table[_F["dy"], :n] = road.seg_dir[:, 0], road.seg_dir[:, 1]
        table[_F["lo"], :n], table[_F["hi"], :n] = lo, hi
        table[_F["left"], :n], table[_F["right"], :n] = road.seg_left_w, road.seg_right_w
        table[_F["s0"], :n], table[_F["len"], :n] = road.seg_s0, road.seg_len
        table[_F["heading"], :n] = road.seg_heading
        table[_F["lo"], n], table[_F["hi"], n] = 1.0, -1.0  # padding row: never inside
        self.table = table
        self.seg_lane = np.r_[road.seg_lane, maps.NO_LANE].astype(np.int64)
        # register each segment in the cells that meet its accepted rectangle (bounding-box
        # cells, then a test in the segment frame with the cell's half-diagonal as slack)
        reach = (np.maximum(road.seg_left_w, road.seg_right_w) + 0.5)[:, None]
        lo_xy = np.minimum(road.seg_start, road.seg_end) - reach - self.origin
        hi_xy = np.maximum(road.seg_start, road.seg_end) + reach - self.origin
        if n:  # a coarser grid for very large maps, as the SDF does
            area = float(np.prod(hi_xy.max(0) - lo_xy.min(0)))
            cell_m = max(cell_m, float(np.sqrt(area / METRIC_GRID_MAX_CELLS)))
        self.cell_m = cell_m
        bmin = np.floor(lo_xy / cell_m).astype(np.int64)
        bmax = np.floor(hi_xy / cell_m).astype(np.int64)
        self.shape = (int(bmax[:, 0].max(initial=0)) + 2, int(bmax[:, 1].max(initial=0)) + 2)
        span = bmax - bmin + 1
        count = span[:, 0] * span[:, 1]
        seg = np.repeat(np.arange(n), count)
        k = np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count)
        cx = bmin[seg, 0] + k // span[seg, 1]
        cy = bmin[seg, 1] + k % span[seg, 1]
        slack = cell_m * np.sqrt(0.5)
        qx = (cx + 0.5) * cell_m - table[_F["sx"], seg]
        qy = (cy + 0.5) * cell_m - table[_F["sy"], seg]
        along = qx * table[_F["dx"], seg] + qy * table[_F["dy"], seg]
        lat = qy * table[_F["dx"], seg] - qx * table[_F["dy"], seg]
        near = (along >= table[_F["lo"], seg] - slack) & (along <= table[_F["hi"], seg] + slack)
        near &= (lat <= table[_F["left"], seg] + slack) & (-lat <= table[_F["right"], seg] + slack)
        seg, cx, cy = seg[near], cx[near], cy[near]
        cells = cx * self.shape[1] + cy
        order = np.argsort(cells, kind="stable")
        cells, seg = cells[order], seg[order]
        num_cells = self.shape[0] * self.shape[1]
        per_cell = np.bincount(cells, minlength=num_cells)
        width = max(1, int(per_cell.max(initial=1)))
        cell_table = np.full((num_cells, width), n, dtype=np.int32)  # padded with the dummy row
        rank = np.arange(len(cells)) - (np.cumsum(per_cell) - per_cell)[cells]
        cell_table[cells, rank] = seg
        self.cell_table = cell_table
        self.cell_count = per_cell.astype(np.int64)  # (cells,) segments listed per cell

    def hits(self, xy: np.ndarray, lanes_only: bool = False) -> LaneHits:
        """Every lane whose surface contains each point of (..., 2); arrays (..., M).

        Each point tests the segments its cell lists (`kernels.lane_hits`: most cells list one or
        two, a few many), so the work follows the real counts, not the widest cell. With
        ``lanes_only`` only ``lane`` is filled (s, lateral, heading are None).
        """
        pts = np.asarray(xy, dtype=np.float64)
        shape = pts.shape[:-1]
        local = (pts.reshape(-1, 2) - self.origin).astype(np.float32)
        m = self.cell_table.shape[1]
        lane = np.full((len(local), m), maps.NO_LANE, dtype=np.int64)
        size = (0, m) if lanes_only else (len(local), m)
        outs = [np.zeros(size, np.float32) for _ in range(3)]
        kernels.lane_hits(local, np.float32(self.cell_m), self.shape[0], self.shape[1], self.cell_table,
                          self.cell_count, self.table, self.seg_lane, maps.NO_LANE, not lanes_only, lane, *outs)
        lane = lane.reshape(shape + (m,))
        if lanes_only:
            return LaneHits(lane, None, None, None)
        return LaneHits(lane, *(o.reshape(shape + (m,)) for o in outs))


_METRIC_CACHE: "weakref.WeakKeyDictionary[maps.RoadMap, dict]" = weakref.WeakKeyDictionary()


def _metric_cache(road: maps.RoadMap) -> dict:
    return _METRIC_CACHE.setdefault(road, {})


def metric_lane_grid(road: maps.RoadMap) -> MetricLaneGrid:
    """The map's `MetricLaneGrid`, built on first use."""
    cache = _metric_cache(road)
    if "grid" not in cache:
        cache["grid"] = MetricLaneGrid(road)
    return cache["grid"]


def metric_speed_limit(road: maps.RoadMap) -> np.ndarray:
    """(L,) speed limit [m/s] the speed-limit metric applies on each lane, NaN where none.

    As the devkit: a lane's own limit; a lane connector's is the largest limit of its
    predecessor and successor lanes, and unknown if any of them is unknown (or it has none).
    """
    cache = _metric_cache(road)
    if "speed_limit" not in cache:
        out = road.speed_limit.copy()
        for i in np.flatnonzero(road.is_connector):
            edges = road.predecessors[i] + road.successors[i]
            limits = road.speed_limit[edges] if edges else np.array([np.nan])
            out[i] = np.nan if np.isnan(limits).any() else limits.max()
        cache["speed_limit"] = out
    return cache["speed_limit"]


def in_intersection(road: maps.RoadMap, xy: np.ndarray) -> np.ndarray:
    """True where points (..., 2) lie in one of the map's ``intersection`` areas."""
    cache = _metric_cache(road)
    if "intersection" not in cache:
        areas = [a.geometry for a in road.data.areas if a.kind == "intersection"]
        geom = shapely.union_all(areas) if areas else None
        if geom is not None:
            shapely.prepare(geom)
        cache["intersection"] = geom
    geom = cache["intersection"]
    pts = np.asarray(xy, dtype=np.float64)
    if geom is None:
        return np.zeros(pts.shape[:-1], dtype=bool)
    return shapely.contains_xy(geom, pts[..., 0], pts[..., 1])


def has_intersection_areas(road: maps.RoadMap) -> bool:
    return any(a.kind == "intersection" for a in road.data.areas)
