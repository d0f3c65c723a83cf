"""Map queries over one `MapData`: lane polygons, drivable surface, fast point queries.

`RoadMap` is built once per ``map_id`` and answers, for many points at once:
- signed distance to the drivable surface (a rasterised signed distance field, bilinear),
- point-to-lane assignment (a uniform grid over centreline segments),
- lane attributes (speed limit, kind, graph) and route reference paths.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.ndimage
import scipy.spatial
import shapely
from PIL import Image, ImageDraw

from r2lpl.sim import geometry, kernels, types

DEFAULT_LANE_WIDTH_M = 3.5
SDF_MARGIN_M = 30.0  # raster extends this far beyond the drivable surface
SDF_MAX_CELLS = 24_000_000
SDF_RESOLUTION_M = 0.1
SDF_EXACT_BAND_M = 0.8  # cells this close to the edge get exact distances
LANE_GRID_CELL_M = 4.0
REFERENCE_SPACING_M = 0.25
PATH_GRID_CELL_M = 2.0  # [m] cell of a reference path's nearest-point grid
NO_LANE = -1


def lane_polygon(lane: types.Lane) -> shapely.Polygon:
    """Lane surface: left boundary + reversed right boundary, else the centreline ± width/2."""
    if len(lane.left_boundary) >= 2 and len(lane.right_boundary) >= 2:
        ring = np.concatenate([lane.left_boundary, lane.right_boundary[::-1]])
        poly = shapely.Polygon(ring)
        if not poly.is_valid:
            poly = shapely.make_valid(poly).buffer(0)
        return poly
    half = 0.5 * (lane.width or DEFAULT_LANE_WIDTH_M)
    return shapely.LineString(lane.centerline).buffer(half, cap_style="flat")


def _half_widths(lane: types.Lane, mids: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right half-widths [m] at segment midpoints (distance to each boundary)."""
    default = 0.5 * (lane.width or DEFAULT_LANE_WIDTH_M)
    out = []
    for bound in (lane.left_boundary, lane.right_boundary):
        if len(bound) >= 2:
            d = shapely.distance(shapely.LineString(bound), shapely.points(mids))
            out.append(np.maximum(d, 0.5))
        else:
            out.append(np.full(len(mids), default))
    return out[0], out[1]


@dataclasses.dataclass(frozen=True)
class ReferencePath:
    """A polyline resampled every REFERENCE_SPACING_M; shapes (P, 2), (P,), (P,)."""

    xy: np.ndarray  # (P, 2) [m]
    heading: np.ndarray  # (P,) [rad]
    s: np.ndarray  # (P,) arc length [m]
    lane_index: np.ndarray  # (P,) lane of each point

    @functools.cached_property
    def _tree(self) -> scipy.spatial.cKDTree:
        return scipy.spatial.cKDTree(self.xy)

    @functools.cached_property
    def _grid(self) -> tuple:
        """The path's points bucketed in square cells of PATH_GRID_CELL_M for
        `kernels.nearest_path_points`: (x, y, cell start (C + 1,), points by cell (P,), origin x,
        origin y, cell size, cells along x, cells along y)."""
        xy = np.ascontiguousarray(self.xy, dtype=np.float64)
        lo = xy.min(0)
        ij = np.floor((xy - lo) / PATH_GRID_CELL_M).astype(np.int64)
        nx, ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
        cell = ij[:, 0] * ny + ij[:, 1]
        order = np.argsort(cell, kind="stable").astype(np.int64)
        start = np.searchsorted(cell[order], np.arange(nx * ny + 1)).astype(np.int64)
        return (np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), start, order, float(lo[0]),
                float(lo[1]), PATH_GRID_CELL_M, nx, ny)

    def nearest_point(self, xy: np.ndarray, compiled: bool = True) -> np.ndarray:
        """(M,) index of the path point nearest each of the points (M, 2): a compiled grid search
        (`kernels.nearest_path_points`), or with ``compiled`` False the k-d tree; the same nearest
        distance (ties may pick another point at it; tested)."""
        if not compiled or len(xy) == 0:
            return self._tree.query(xy)[1]
        out = np.empty(len(xy), np.int64)
        kernels.nearest_path_points(*self._grid, np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), out)
        return out

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length s [m], signed lateral offset [m] (left +) and path heading at points (...,2)."""
        pts = np.asarray(xy, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        i = self.nearest_point(flat)
        h = self.heading[i]
        d = flat - self.xy[i]
        along = d[:, 0] * np.cos(h) + d[:, 1] * np.sin(h)
        lat = -d[:, 0] * np.sin(h) + d[:, 1] * np.cos(h)
        s = self.s[i] + along
        shape = pts.shape[:-1]
        return s.reshape(shape), lat.reshape(shape), h.reshape(shape)

    def interpolate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (..., 2) and headings (...) at arc lengths s, clamped to the path."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.s[-1])
        i = np.clip(np.searchsorted(self.s, s), 0, len(self.s) - 1)
        return geometry.interpolate_at_arc_length(s, self.s, self.xy), self.heading[i]


def polyline_heading(points: np.ndarray) -> np.ndarray:
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.r_[h, h[-1:]]


def _distance_to(feature: np.ndarray, res: float) -> np.ndarray:
    """Euclidean distance [m] of every cell (of side ``res`` [m]) to the nearest True cell of
    ``feature``: the bits of ``scipy.ndimage.distance_transform_edt(~feature) * res``, 2-3x
    sooner (kernels)."""
    if not feature.any():
        return scipy.ndimage.distance_transform_edt(~feature) * res
    return kernels.distance_to_features(feature, float(res))


def _nearest_segment_distance(x: np.ndarray, y: np.ndarray, segs: np.ndarray, cell_m: float = 2.0) -> np.ndarray:
    """Distance [m] of points (x, y) to the nearest segment segs (S, 4) = (ax, ay, bx, by): the bits
    of ``shapely.STRtree(segments).query_nearest(points, return_distance=True)`` (the same GEOS
    arithmetic in kernels), several times sooner: segments are listed per cell of a grid."""
    lo = np.minimum(segs[:, :2], segs[:, 2:]).min(0)
    c0 = np.floor((np.minimum(segs[:, :2], segs[:, 2:]) - lo) / cell_m).astype(np.int64)  # (S, 2)
    c1 = np.floor((np.maximum(segs[:, :2], segs[:, 2:]) - lo) / cell_m).astype(np.int64)
    grid_x, grid_y = c1.max(0) + 1
    span = c1 - c0 + 1
    seg = np.repeat(np.arange(len(segs)), span[:, 0] * span[:, 1])
    k = np.arange(len(seg)) - np.repeat(np.cumsum(span[:, 0] * span[:, 1]) - span[:, 0] * span[:, 1],
                                        span[:, 0] * span[:, 1])  # index within the segment's box
    cid = (c0[seg, 0] + k // span[seg, 1]) * grid_y + c0[seg, 1] + k % span[seg, 1]
    order = np.argsort(cid, kind="stable")
    cell_start = np.searchsorted(cid[order], np.arange(grid_x * grid_y + 1))
    return kernels.nearest_segment_distance(
        np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
        np.ascontiguousarray(segs, dtype=np.float64), float(lo[0]), float(lo[1]), float(cell_m),
        int(grid_x), int(grid_y), cell_start.astype(np.int64), seg[order].astype(np.int64))


class RoadMap:
    """Query structure for one map. Build with `RoadMap(map_data)`; immutable afterwards."""

    def __init__(self, data: types.MapData, sdf_resolution_m: float = SDF_RESOLUTION_M):
        self.data = data
        self.map_id = data.map_id
        self.lanes = list(data.lanes)
        self.lane_ids = [l.lane_id for l in self.lanes]
        self.lane_index = {lid: i for i, lid in enumerate(self.lane_ids)}
        n = len(self.lanes)
        self.is_connector = np.array([l.kind == "lane_connector" for l in self.lanes], dtype=bool)
        self.speed_limit = np.array(
            [np.nan if l.speed_limit is None else l.speed_limit for l in self.lanes], dtype=np.float64)
        self.roadblock = np.unique([l.roadblock_id for l in self.lanes], return_inverse=True)[1] \
            if n else np.zeros(0, dtype=np.int64)
        self.lane_polygons = [lane_polygon(l) for l in self.lanes]
        areas = [a.geometry for a in data.areas if a.kind in types.DRIVABLE_AREA_KINDS]
        self.drivable = shapely.union_all(self.lane_polygons + areas)
        self._build_graph()
        self._build_segments()
        self._build_sdf(sdf_resolution_m)

    # -- lane graph ---------------------------------------------------------------------
    def _build_graph(self) -> None:
        succ = [[self.lane_index[s] for s in l.successors if s in self.lane_index] for l in self.lanes]
        pred = [[self.lane_index[p] for p in l.predecessors if p in self.lane_index] for l in self.lanes]
        for i, ss in enumerate(succ):  # make the graph symmetric whichever side the source filled
            for j in ss:
                if i not in pred[j]:
                    pred[j].append(i)
        for i, pp in enumerate(pred):
            for j in pp:
                if i not in succ[j]:
                    succ[j].append(i)
        self.successors, self.predecessors = succ, pred
        keys = [i * len(self.lanes) + j for i, ss in enumerate(succ) for j in ss]
        keys += [j * len(self.lanes) + i for i, ss in enumerate(succ) for j in ss]
        self._linked_keys = np.unique(np.array(keys, dtype=np.int64))

    def lanes_linked(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """True where lane a == b or one is the other's successor (vectorised over arrays)."""
        a, b = np.asarray(a), np.asarray(b)
        key = a.astype(np.int64) * len(self.lanes) + b
        return (a == b) | np.isin(key, self._linked_keys)

    # -- segments and point-to-lane assignment --------------------------------------------
    def _build_segments(self) -> None:
        starts, ends, lane, s0, lw, rw = [], [], [], [], [], []
        for i, l in enumerate(self.lanes):
            c = l.centerline
            d = np.diff(c, axis=0)
            length = np.linalg.norm(d, axis=1)
            ok = length > 1e-6
            mids = 0.5 * (c[:-1] + c[1:])
            normals = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(length, 1e-9)[:, None]
            left, right = _half_widths(l, mids, normals)
            cum = np.r_[0.0, np.cumsum(length)][:-1]
            starts.append(c[:-1][ok]); ends.append(c[1:][ok]); lane.append(np.full(ok.sum(), i))
            s0.append(cum[ok]); lw.append(left[ok]); rw.append(right[ok])
        cat = (lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape))
        self.seg_start = cat(starts, (0, 2))
        self.seg_end = cat(ends, (0, 2))
        self.seg_lane = cat(lane, (0,)).astype(np.int64)
        self.seg_s0 = cat(s0, (0,))
        self.seg_left_w = cat(lw, (0,))
        self.seg_right_w = cat(rw, (0,))
        d = self.seg_end - self.seg_start
        self.seg_len = np.linalg.norm(d, axis=1)
        self.seg_dir = d / np.maximum(self.seg_len, 1e-9)[:, None]
        self.seg_heading = np.arctan2(d[:, 1], d[:, 0])
        self.lane_length = np.zeros(len(self.lanes))
        np.add.at(self.lane_length, self.seg_lane, self.seg_len)
        # uniform grid: every segment registered in the cells its widened box touches
        if len(self.seg_start) == 0:
            lo = np.zeros(2)
        else:
            lo = np.minimum(self.seg_start, self.seg_end).min(0) - 10.0
        self._grid_lo = lo
        reach = np.maximum(self.seg_left_w, self.seg_right_w) + 0.5
        bmin = np.floor((np.minimum(self.seg_start, self.seg_end) - reach[:, None] - lo) / LANE_GRID_CELL_M).astype(np.int64)
        bmax = np.floor((np.maximum(self.seg_start, self.seg_end) + reach[:, None] - lo) / LANE_GRID_CELL_M).astype(np.int64)
        self._grid_shape = (int(bmax[:, 0].max(initial=0)) + 2, int(bmax[:, 1].max(initial=0)) + 2)
        cells, segs = [], []
        for k in range(len(bmin)):
            gx, gy = np.meshgrid(np.arange(bmin[k, 0], bmax[k, 0] + 1), np.arange(bmin[k, 1], bmax[k, 1] + 1))
            c = (gx * self._grid_shape[1] + gy).ravel()
            cells.append(c); segs.append(np.full(len(c), k))
        cells = np.concatenate(cells) if cells else np.zeros(0, np.int64)
        segs = np.concatenate(segs) if segs else np.zeros(0, np.int64)
        order = np.argsort(cells, kind="stable")
        cells, segs = cells[order], segs[order]
        num_cells = self._grid_shape[0] * self._grid_shape[1]
        counts = np.bincount(cells, minlength=num_cells)
        width = max(1, int(counts.max(initial=1)))
        table = np.full((num_cells, width), -1, dtype=np.int64)
        start = np.r_[0, np.cumsum(counts)[:-1]]
        rank = np.arange(len(cells)) - start[cells]
        table[cells, rank] = segs
        self._cell_segments = table  # (cells, M) segment ids, -1 padded

    def lane_candidates(self, xy: np.ndarray) -> dict[str, np.ndarray]:
        """For points (..., 2): every centreline segment whose lane surface contains the point.

        Returns arrays of shape (..., M): ``lane`` (lane index or NO_LANE), ``inside`` (bool),
        ``lateral`` (signed offset from the centreline, left +, [m]), ``s`` (arc length along
        the lane [m]), ``heading`` (segment heading [rad]).
        """
        pts = np.asarray(xy, dtype=np.float64)
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 2)
        cell = np.floor((flat - self._grid_lo) / LANE_GRID_CELL_M).astype(np.int64)
        ok = (cell[:, 0] >= 0) & (cell[:, 1] >= 0) & (cell[:, 0] < self._grid_shape[0]) & (
            cell[:, 1] < self._grid_shape[1])
        cid = np.where(ok, cell[:, 0] * self._grid_shape[1] + cell[:, 1], 0)
        seg = np.where(ok[:, None], self._cell_segments[cid], -1)  # (P, M)
        valid = seg >= 0
        sg = np.where(valid, seg, 0)
        d = flat[:, None, :] - self.seg_start[sg]
        along = (d * self.seg_dir[sg]).sum(-1)
        lat = d[..., 1] * self.seg_dir[sg][..., 0] - d[..., 0] * self.seg_dir[sg][..., 1]
        seg_len = self.seg_len[sg]
        first = self.seg_s0[sg] == 0.0
        last = self.seg_s0[sg] + seg_len >= self.lane_length[self.seg_lane[sg]] - 1e-6
        within = ((along >= 0) | first & (along >= -0.01)) & ((along <= seg_len) | last & (along <= seg_len + 0.01))
        # Segment joints leave small wedges on the outside of bends: accept a small overshoot.
        within |= (along >= -0.5) & (along <= seg_len + 0.5) & ~first & ~last
        inside = valid & within & (lat <= self.seg_left_w[sg]) & (-lat <= self.seg_right_w[sg])
        lane = np.where(valid, self.seg_lane[sg], NO_LANE)
        m = seg.shape[1]
        return {
            "lane": lane.reshape(shape + (m,)),
            "inside": inside.reshape(shape + (m,)),
            "lateral": lat.reshape(shape + (m,)),
            "s": (self.seg_s0[sg] + np.clip(along, 0, seg_len)).reshape(shape + (m,)),
            "heading": self.seg_heading[sg].reshape(shape + (m,)),
        }

    def assign_lanes(self, xy: np.ndarray, heading: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Best lane for points (...,2): lane index (NO_LANE if on none), arc length s, lateral.

        Among lanes containing the point, the one whose heading is closest to ``heading``
        (when given), then the one with the smallest lateral offset.
        """
        c = self.lane_candidates(xy)
        cost = np.abs(c["lateral"])
        if heading is not None:
            dh = np.abs(types.wrap_angle(c["heading"] - np.asarray(heading)[..., None]))
            cost = cost + 10.0 * dh
        cost = np.where(c["inside"], cost, np.inf)
        best = np.argmin(cost, axis=-1)[..., None]
        found = np.take_along_axis(cost, best, -1)[..., 0] < np.inf
        lane = np.where(found, np.take_along_axis(c["lane"], best, -1)[..., 0], NO_LANE)
        s = np.take_along_axis(c["s"], best, -1)[..., 0]
        lat = np.take_along_axis(c["lateral"], best, -1)[..., 0]
        return lane, np.where(found, s, np.nan), np.where(found, lat, np.nan)

    # -- drivable surface ---------------------------------------------------------------
    def _build_sdf(self, resolution_m: float) -> None:
        if self.drivable.is_empty:
            lo, hi = np.zeros(2), np.ones(2)
        else:
            b = np.array(self.drivable.bounds)
            lo, hi = b[:2] - SDF_MARGIN_M, b[2:] + SDF_MARGIN_M
        span = hi - lo
        res = max(resolution_m, float(np.sqrt(span[0] * span[1] / SDF_MAX_CELLS)))
        nx, ny = (np.ceil(span / res).astype(int) + 1)
        img = Image.new("L", (int(nx), int(ny)), 0)
        draw = ImageDraw.Draw(img)

        def px(coords) -> list[tuple[float, float]]:
            c = (np.asarray(coords)[:, :2] - lo) / res
            return [tuple(p) for p in c]

        polys = shapely.get_parts(self.drivable) if not self.drivable.is_empty else []
        for poly in polys:
            if poly.geom_type != "Polygon":
                continue
            draw.polygon(px(poly.exterior.coords), fill=1)
            for hole in poly.interiors:
                draw.polygon(px(hole.coords), fill=0)
        inside = np.asarray(img, dtype=bool).T  # (nx, ny): index [ix, iy]
        # PIL's fill is inclusive at the outline; decide the cells along the edge exactly.
        edge = scipy.ndimage.binary_dilation(inside, iterations=2) & ~scipy.ndimage.binary_erosion(
            inside, iterations=2)
        ex, ey = np.nonzero(edge)
        inside[ex, ey] = shapely.contains_xy(self.drivable, lo[0] + ex * res, lo[1] + ey * res)
        outside_d = _distance_to(inside, res)
        inside_d = _distance_to(~inside, res)
        # cell centres: half a cell from the boundary on either side
        sdf = np.where(inside, -(inside_d - 0.5 * res), outside_d - 0.5 * res)
        # Near the edge, where the compliance thresholds live, use exact distances: the
        # raster alone is off by up to ~0.9 cell.
        bx, by = np.nonzero(np.abs(sdf) < SDF_EXACT_BAND_M)
        if len(bx) and not self.drivable.is_empty:
            rings = shapely.get_rings(shapely.get_parts(self.drivable))
            coords = [np.asarray(r.coords) for r in rings]
            segs = np.concatenate([np.concatenate([c[:-1, :2], c[1:, :2]], 1) for c in coords if len(c) > 1])
            dist = _nearest_segment_distance(lo[0] + bx * res, lo[1] + by * res, segs)
            sdf[bx, by] = np.where(inside[bx, by], -dist, dist)
        self._sdf = sdf.astype(np.float32)
        self._sdf_lo, self._sdf_res = lo, res

    def distance_to_drivable(self, xy: np.ndarray) -> np.ndarray:
        """Signed distance [m] of points (...,2) to the drivable edge: > 0 outside, < 0 inside."""
        pts = np.asarray(xy, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        out = np.empty(len(flat))
        kernels.drivable_distance(self._sdf, float(self._sdf_lo[0]), float(self._sdf_lo[1]), float(self._sdf_res),
                                  np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1]), out)
        return out.reshape(pts.shape[:-1])

    def distance_to_drivable_array(self, xy: np.ndarray) -> np.ndarray:
        """`distance_to_drivable` as array code (bilinear raster lookup plus the distance beyond
        the raster): the compiled kernel's reference, bit for bit (tested)."""
        pts = np.asarray(xy, dtype=np.float64)
        g = (pts - self._sdf_lo) / self._sdf_res
        nx, ny = self._sdf.shape
        gx = np.clip(g[..., 0], 0, nx - 1.001)
        gy = np.clip(g[..., 1], 0, ny - 1.001)
        ix, iy = gx.astype(np.int64), gy.astype(np.int64)
        fx, fy = gx - ix, gy - iy
        f = self._sdf
        v = (f[ix, iy] * (1 - fx) * (1 - fy) + f[ix + 1, iy] * fx * (1 - fy)
             + f[ix, iy + 1] * (1 - fx) * fy + f[ix + 1, iy + 1] * fx * fy)
        beyond = np.hypot(g[..., 0] - gx, g[..., 1] - gy) * self._sdf_res  # outside the raster
        return v + beyond

    # -- routes -------------------------------------------------------------------------
    def reference_path(self, lane_ids: list[str]) -> ReferencePath:
        """The route's centreline as one path: route lanes' centrelines joined in order.

        Cached per route: many scenarios of a map share routes, and the path's KD-tree."""
        key = tuple(lane_ids)
        cache = self.__dict__.setdefault("_reference_paths", {})
        if key not in cache:
            cache[key] = self._reference_path(lane_ids)
        return cache[key]

    def _reference_path(self, lane_ids: list[str]) -> ReferencePath:
        idx = [self.lane_index[l] for l in lane_ids if l in self.lane_index]
        if not idx:
            raise ValueError(f"map {self.map_id!r}: route has no lane of this map")
        pts, owner = [], []
        for k, i in enumerate(idx):
            c = self.lanes[i].centerline
            if k > 0 and np.linalg.norm(c[0] - pts[-1][-1]) < 1e-3:
                c = c[1:]
            pts.append(c); owner.append(np.full(len(c), i))
        raw = np.concatenate(pts)
        lane_of = np.concatenate(owner)
        keep = geometry.distinct_points(raw, 1e-6)
        raw, lane_of = raw[keep], lane_of[keep]
        s_raw = geometry.arc_length(raw)
        xy = geometry.resample_by_spacing(raw, REFERENCE_SPACING_M)
        s = geometry.arc_length(xy)
        li = lane_of[np.clip(np.searchsorted(s_raw, s, side="right") - 1, 0, len(lane_of) - 1)]
        return ReferencePath(xy=xy, heading=polyline_heading(xy), s=s, lane_index=li)
