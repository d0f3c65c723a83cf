"""Compiled inner loops (numba) of the simulator's hottest geometric queries (paths and maps),
one scalar loop per pair; those over candidate plans (the tracker, the scorer) are `plan_kernels`.

The array versions of these queries spent their time in dozens of short numpy passes over
(followers x objects) temporaries; here each pair is one pass of scalar code. The arithmetic
is the array code's, operation for operation and in the same precision (float32 where it was
float32), so results are identical to the last bit: a generated set is byte-identical to one
made by the array code (checked with ``cmp`` on synth-hard and synth-random ``--num 1``).
No fast-math: numba does not fuse multiply-adds or reorder without it.

- `newton_point`: projection of one point on a resampled path (`paths.BatchedPaths.project`);
- `corridor_leaders`: the leader-on-corridor search of `paths.corridor_leaders`, steps 1-4;
- `lane_hits`, `best_hits`: point-in-lane queries of `metric_maps.MetricLaneGrid.hits` and `LaneHits.best`;
- `distance_to_features`, `nearest_segment_distance`, `drivable_distance`: the signed distance
  raster of `maps.RoadMap` and its lookup;
- `nearest_path_points`: the nearest-point search of `maps.ReferencePath`;
- `hausdorff_distances`: the shape term d_H of `tasks.retrieve.expert_consistency`.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True)
# rows of the lane-segment table `lane_hits` reads (`metric_maps.MetricLaneGrid.table`), in this order
LANE_TABLE_FIELDS = ("sx", "sy", "dx", "dy", "lo", "hi", "left", "right", "s0", "len", "heading")


@numba.njit(**_JIT)
def newton_point(px, py, pc, ps, base, last, inv, spacing, x, y, st, iterations, tolerance, min_scale):
    """Newton steps of point (x, y) on the path row whose flat frame starts at ``base`` (last
    point index ``last``) from arc ``st``; returns (s, lateral, cos, sin) of the last step.

    A step from the nearest point moves by along / max(1 - curvature * lateral, min_scale); the
    point stops once a step is no larger than ``tolerance`` (see `BatchedPaths.project`)."""
    s = lateral = c = sn = st
    for it in range(iterations):
        u = st * inv + 0.5  # nearest point: floor(u + 0.5), clamped to the path
        if u < 0.0:
            u = 0.0
        i = min(np.int64(u), last)
        k = base + i
        dx, dy = x - px[k], y - py[k]
        ci, si = pc[k], ps[k]
        along, lat = dx * ci + dy * si, dy * ci - dx * si
        k1 = base + min(i + 1, last)
        curvature = (ci * ps[k1] - si * pc[k1]) * inv  # [1/m], 0 at the row's last point
        new = i * spacing + along / max(1.0 - curvature * lat, min_scale)
        s, lateral, c, sn = new, lat, ci, si
        if not abs(new - st) > tolerance:
            break
        st = new
    return s, lateral, c, sn


@numba.njit(**_JIT)
def project_points(px, py, pc, ps, num_points, rows, last, x, y, s_init, iterations, inv, spacing,
                   tolerance, min_scale):
    """`newton_point` for points (M,) on path rows (M,); last (M,) each row's last point index."""
    m = len(rows)
    s, lateral, c, sn = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    for j in range(m):
        s[j], lateral[j], c[j], sn[j] = newton_point(px, py, pc, ps, rows[j] * num_points, last[j], inv, spacing,
                                                     x[j], y[j], s_init[j], iterations, tolerance, min_scale)
    return s, lateral, c, sn


@numba.njit(**_JIT)
def frame_at(px, py, pc, ps, num_points, spacing, row, s):
    """Frame (x, y, cos, sin) at arc s of a path row, interpolated (`BatchedPaths.frame_at`)."""
    u = min(max(s / spacing, 0.0), num_points - 1)
    i = min(np.int64(u), num_points - 2)
    f = u - i
    k = row * num_points + i
    return (px[k] + f * (px[k + 1] - px[k]), py[k] + f * (py[k + 1] - py[k]),
            pc[k] + f * (pc[k + 1] - pc[k]), ps[k] + f * (ps[k + 1] - ps[k]))


@numba.njit(**_JIT)
def corridor_leaders(px, py, pc, ps, num_points, spacing, path_length, newton_iterations, projection_tol,
                     min_scale, newton_tol, prefilter_margin,
                     fb, row, s_f, ahead, width_f, length_f, exclude,
                     x, y, cos_h, sin_h, length, width, vx, vy, valid,
                     gap_out, speed_out, index_out):
    """The nearest object on each follower's corridor (`paths.corridor_leaders` steps 1-4).

    Followers (A,): scenario fb, path row, centre arc s_f [m], lookahead [m], box width and
    length [m], excluded object (-1 none). Objects (B, N): x, y [m], cos and sin of the heading,
    length, width [m], velocity [m/s], valid. Writes each follower's gap [m] (inf none), the
    leader's speed along the path [m/s] and its index (-1 none).
    """
    inv = 1.0 / spacing
    bsz, nsz = x.shape
    # per object: the circle radius [m]; float32 position relative to its scenario's origin
    radius = np.empty((bsz, nsz))
    ox32, oy32 = np.empty((bsz, nsz), np.float32), np.empty((bsz, nsz), np.float32)
    radius32 = np.empty((bsz, nsz), np.float32)
    for b in range(bsz):
        for n in range(nsz):
            radius[b, n] = 0.5 * np.sqrt(length[b, n] * length[b, n] + width[b, n] * width[b, n])
            radius32[b, n] = np.float32(radius[b, n])
            ox32[b, n] = np.float32(x[b, n] - x[b, 0]) if valid[b, n] else np.float32(np.nan)  # NaN fails
            oy32[b, n] = np.float32(y[b, n] - y[b, 0])
    zero32 = np.float32(0.0)
    for a in range(len(fb)):
        b, r = fb[a], row[a]
        base, last = r * num_points, np.int64(np.rint(path_length[r] * inv))
        sa, half_width, reach_m = s_f[a], 0.5 * width_f[a], ahead[a]
        # 1. the corridor's centreline lies in the ellipse with foci at its ends and major axis
        #    its arc R, so within sqrt(R^2 - chord^2) / 2 of the chord segment
        arc = min(reach_m, max(path_length[r] - sa, 0.0))
        sx, sy, _, _ = frame_at(px, py, pc, ps, num_points, spacing, r, sa)
        end_x, end_y, _, _ = frame_at(px, py, pc, ps, num_points, spacing, r, sa + arc)
        ux, uy = end_x - sx, end_y - sy
        chord = np.sqrt(ux * ux + uy * uy)
        ux, uy = ux / max(chord, 1e-9), uy / max(chord, 1e-9)
        bulge = 0.5 * np.sqrt(max(arc * arc - chord * chord, 0.0))
        # float32 relative to the origin: exact enough for a test with a margin
        sx32, sy32 = np.float32(sx - x[b, 0]), np.float32(sy - y[b, 0])
        ux32, uy32, chord32 = np.float32(ux), np.float32(uy), np.float32(chord)
        reach_add32 = np.float32(bulge + half_width + prefilter_margin)
        best = np.inf
        for n in range(nsz):
            dx = ox32[b, n] - sx32
            dy = oy32[b, n] - sy32
            along = dx * ux32
            along += dy * uy32
            along = max(along, zero32)
            along = min(along, chord32)
            dx -= along * ux32
            dy -= along * uy32
            d2 = dx * dx
            d2 += dy * dy
            reach = radius32[b, n] + reach_add32
            reach *= reach
            if not d2 < reach or n == exclude[a]:
                continue
            # 2. one Newton step from the chord length; the rest unless plainly off the corridor
            xo, yo, co, so = x[b, n], y[b, n], cos_h[b, n], sin_h[b, n]
            hl, hw = 0.5 * length[b, n], 0.5 * width[b, n]
            ex, ey = xo - sx, yo - sy
            s_init = sa + np.sqrt(ex * ex + ey * ey)
            s1, lat1, c1, sn1 = newton_point(px, py, pc, ps, base, last, inv, spacing, xo, yo, s_init, 1,
                                             projection_tol, min_scale)
            across1 = hl * abs(so * c1 - co * sn1) + hw * abs(co * c1 + so * sn1)
            r_o = radius[b, n]
            slack = newton_tol + 2.0 * abs(s1 - s_init)
            if not ((abs(lat1) - across1 < half_width + slack) and (s1 + r_o > sa - slack)
                    and (s1 - r_o < sa + reach_m + slack)):
                continue
            s_o, lateral, c, sn = newton_point(px, py, pc, ps, base, last, inv, spacing, xo, yo, s1,
                                               newton_iterations - 1, projection_tol, min_scale)
            # 3. a box overlapping the corridor ahead of the follower's centre; bumper-to-bumper gap
            cos_d = abs(co * c + so * sn)  # heading relative to the path tangent
            sin_d = abs(so * c - co * sn)
            along_extent = hl * cos_d + hw * sin_d
            across_extent = hl * sin_d + hw * cos_d
            if not ((s_o > sa) and (s_o >= 0.0) and (s_o <= path_length[r] + along_extent)
                    and (abs(lateral) - across_extent < half_width) and (s_o - along_extent < sa + reach_m)):
                continue
            gap = s_o - along_extent - sa - 0.5 * length_f[a]
            # 4. the nearest; on a tie the later object (as the array code's last write)
            if gap <= best:
                best = gap
                gap_out[a] = gap
                speed_out[a] = vx[b, n] * c + vy[b, n] * sn
                index_out[a] = n


@numba.njit(**_JIT)
def lane_hits(local, cell32, grid_x, grid_y, cell_table, cell_count, table, seg_lane, no_lane, with_fields,
              lane, s, lateral, heading):
    """`metric_maps.MetricLaneGrid.hits` per point: every listed segment of the point's cell whose
    accepted rectangle contains it (float32, as the grid's table). local (P, 2) float32 points
    relative to the grid origin; table (F, S + 1) with rows LANE_TABLE_FIELDS. Fills lane (P, M)
    (no_lane where not inside) and, with ``with_fields``, the arc s along the lane, the lateral
    offset and the lane heading of every listed segment."""
    zero32 = np.float32(0.0)
    for j in range(local.shape[0]):
        px, py = local[j, 0], local[j, 1]
        if not (np.isfinite(px) and np.isfinite(py)):
            continue
        cx, cy = np.int64(np.floor(px / cell32)), np.int64(np.floor(py / cell32))
        if cx < 0 or cy < 0 or cx >= grid_x or cy >= grid_y:
            continue
        cid = cx * grid_y + cy
        for q in range(cell_count[cid]):
            g = cell_table[cid, q]
            rx, ry = px - table[0, g], py - table[1, g]
            along = rx * table[2, g] + ry * table[3, g]
            lat = ry * table[2, g] - rx * table[3, g]
            inside = (along >= table[4, g]) and (along <= table[5, g]) and (lat <= table[6, g]) and (-lat <= table[7, g])
            lane[j, q] = seg_lane[g] if inside else no_lane
            if with_fields:
                s[j, q] = table[8, g] + min(max(along, zero32), table[9, g])
                lateral[j, q] = lat
                heading[j, q] = table[10, g]


@numba.njit(**_JIT)
def best_hits(lane, s, lateral, lane_heading, heading, use_heading, out_lane, out_s, out_heading, out_lateral):
    """`metric_maps.LaneHits.best` per point: the hit with the smallest |lateral| + 10 |heading
    difference| (float32, the difference wrapped to [-pi, pi]); the first on a tie; only points in
    several lanes are ranked. Writes lane (NO_LANE = -1 none), s, lane heading and lateral offset
    (NaN none)."""
    two_pi = np.float32(2.0 * np.pi)
    ten = np.float32(10.0)
    for j in range(lane.shape[0]):
        k, count = 0, 0
        for q in range(lane.shape[1]):
            if lane[j, q] >= 0:
                if count == 0:
                    k = q
                count += 1
        if count > 1:
            best = np.float32(np.inf)
            for q in range(lane.shape[1]):
                if lane[j, q] < 0:
                    continue
                cost = abs(lateral[j, q])
                if use_heading:
                    dh = lane_heading[j, q] - heading[j]
                    dh -= two_pi * np.rint(dh / two_pi)
                    cost += ten * abs(dh)
                if cost < best:
                    best, k = cost, q
        out_lane[j] = lane[j, k]
        if lane[j, k] < 0:
            out_s[j], out_heading[j], out_lateral[j] = np.nan, np.nan, np.nan
        else:
            out_s[j], out_heading[j] = np.float64(s[j, k]), np.float64(lane_heading[j, k])
            out_lateral[j] = np.float64(lateral[j, k])


@numba.njit(**_JIT)
def distance_to_features(feature, scale):
    """Euclidean distance from every cell of a 2-D grid to the nearest True cell of ``feature``
    (nx, ny), in cells times ``scale`` (float64). The squared distance is exact in int64
    (Felzenszwalb & Huttenlocher's two passes: down each column, then the lower envelope of
    parabolas along each row, intersections compared as integer fractions; both passes walk
    memory in order), so the result is ``scipy.ndimage.distance_transform_edt(~feature) * scale``
    to the last bit: both are exact, and the sum of two squared integers is exact in float64
    (`maps.RoadMap._build_sdf`). Needs at least one True cell."""
    nx, ny = feature.shape
    none = np.int64(1) << np.int64(62)  # no feature in the column
    g = np.empty((nx, ny), np.int64)  # squared distance down the column
    last = np.full(ny, -1, np.int64)
    for i in range(nx):
        for j in range(ny):
            if feature[i, j]:
                last[j] = i
                g[i, j] = 0
            elif last[j] >= 0:
                g[i, j] = (i - last[j]) * (i - last[j])
            else:
                g[i, j] = none
    last[:] = -1
    for i in range(nx - 1, -1, -1):
        for j in range(ny):
            if feature[i, j]:
                last[j] = i
            elif last[j] >= 0 and (last[j] - i) * (last[j] - i) < g[i, j]:
                g[i, j] = (last[j] - i) * (last[j] - i)
    out = np.empty((nx, ny), np.float64)
    v = np.empty(ny, np.int64)  # columns of the parabolas of the envelope
    zn = np.empty(ny, np.int64)  # z[k] = zn[k] / zd[k]: where parabola k starts to be lowest
    zd = np.empty(ny, np.int64)
    for i in range(nx):
        k = -1
        for q in range(ny):
            if g[i, q] == none:
                continue
            fq = g[i, q] + q * q
            num, den = np.int64(0), np.int64(1)
            while k >= 0:
                num = fq - (g[i, v[k]] + v[k] * v[k])
                den = 2 * (q - v[k])
                if k > 0 and num * zd[k] <= zn[k] * den:  # s <= z[k]: parabola k is never lowest
                    k -= 1
                else:
                    break
            k += 1
            v[k], zn[k], zd[k] = q, num, den
        top, k = k, 0
        for p in range(ny):
            while k < top and zn[k + 1] < p * zd[k + 1]:
                k += 1
            out[i, p] = np.sqrt(np.float64((p - v[k]) * (p - v[k]) + g[i, v[k]])) * scale
    return out


@numba.njit(**_JIT)
def _point_to_segment(px, py, ax, ay, bx, by):
    """GEOS's `Distance::pointToSegment` [m], operation for operation (so shapely's distances to
    the last bit)."""
    if ax == bx and ay == by:
        return np.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    len2 = (bx - ax) * (bx - ax) + (by - ay) * (by - ay)
    r = ((px - ax) * (bx - ax) + (py - ay) * (by - ay)) / len2
    if r <= 0.0:
        return np.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    if r >= 1.0:
        return np.sqrt((px - bx) * (px - bx) + (py - by) * (py - by))
    s = ((ay - py) * (bx - ax) - (ax - px) * (by - ay)) / len2
    return abs(s) * np.sqrt(len2)


@numba.njit(**_JIT)
def nearest_segment_distance(px, py, seg, lo_x, lo_y, cell_m, grid_x, grid_y, cell_start, cell_segs):
    """Distance [m] of each point (px, py) to the nearest segment seg (S, 4) = (ax, ay, bx, by):
    `shapely.STRtree(segments).query_nearest(points, return_distance=True)`'s distances to the
    last bit (the same GEOS arithmetic; the minimum does not depend on which tie wins). Segments
    are listed per grid cell (CSR: cell_start (grid_x * grid_y + 1), cell_segs) of every cell their
    bounding box touches; rings of cells around the point are searched until no unvisited cell can
    hold a nearer segment."""
    out = np.empty(px.shape[0], np.float64)
    for j in range(px.shape[0]):
        cx = min(max(np.int64(np.floor((px[j] - lo_x) / cell_m)), 0), grid_x - 1)
        cy = min(max(np.int64(np.floor((py[j] - lo_y) / cell_m)), 0), grid_y - 1)
        best = np.inf
        ring = 0
        while True:
            for ix in range(cx - ring, cx + ring + 1):
                if ix < 0 or ix >= grid_x:
                    continue
                step = 1 if (ix == cx - ring or ix == cx + ring) else 2 * ring
                iy = cy - ring
                while iy <= cy + ring:
                    if iy >= 0 and iy < grid_y:
                        cid = ix * grid_y + iy
                        for q in range(cell_start[cid], cell_start[cid + 1]):
                            g = cell_segs[q]
                            d = _point_to_segment(px[j], py[j], seg[g, 0], seg[g, 1], seg[g, 2], seg[g, 3])
                            if d < best:
                                best = d
                    iy += max(step, 1)
            # every cell outside rings 0..ring lies at least ring cells from the point (the grid
            # clamps points beyond it to its border cells, which only makes them farther)
            if best <= ring * cell_m or (cx - ring <= 0 and cy - ring <= 0 and cx + ring >= grid_x - 1
                                         and cy + ring >= grid_y - 1):
                break
            ring += 1
        out[j] = best
    return out


@numba.njit(**_JIT)
def drivable_distance(sdf, lo_x, lo_y, res, x, y, out):
    """`maps.RoadMap.distance_to_drivable` per point (x, y (P,) [m]): the bilinear signed distance
    raster ``sdf`` (float32) at the point, clamped to the raster, plus the distance beyond it.
    The array code's arithmetic, in its order: the same bits."""
    nx, ny = sdf.shape
    for j in range(x.shape[0]):
        g0, g1 = (x[j] - lo_x) / res, (y[j] - lo_y) / res
        gx = min(max(g0, 0.0), nx - 1.001)
        gy = min(max(g1, 0.0), ny - 1.001)
        ix, iy = np.int64(gx), np.int64(gy)
        fx, fy = gx - ix, gy - iy
        v = (np.float64(sdf[ix, iy]) * (1 - fx) * (1 - fy) + np.float64(sdf[ix + 1, iy]) * fx * (1 - fy)
             + np.float64(sdf[ix, iy + 1]) * (1 - fx) * fy + np.float64(sdf[ix + 1, iy + 1]) * fx * fy)
        out[j] = v + np.hypot(g0 - gx, g1 - gy) * res


@numba.njit(**_JIT)
def nearest_path_points(px, py, cell_start, cell_points, ox, oy, cell, nx, ny, x, y, out):
    """`maps.ReferencePath.project`'s nearest-point search: for each query (x, y (M,)), the index of
    the nearest path point (px, py (P,)), by rings of grid cells around the query's cell (points
    sorted by cell: cell_points[cell_start[c]:cell_start[c + 1]], cell c = ix * ny + iy) until no
    unvisited cell can hold a nearer point. Ties go to the first point found. Fills out (M,)."""
    for q in range(x.shape[0]):
        qx, qy = x[q], y[q]
        cx = np.int64(np.floor((qx - ox) / cell))
        cy = np.int64(np.floor((qy - oy) / cell))
        # rings needed to reach the grid at all, and to cover it
        reach = max(max(-cx, cx - (nx - 1)), max(-cy, cy - (ny - 1)), 0)
        last = reach + max(nx, ny)
        best, best_i = np.inf, -1
        r = reach
        while r <= last:
            xlo, xhi = max(cx - r, 0), min(cx + r, nx - 1)
            ylo, yhi = max(cy - r, 0), min(cy + r, ny - 1)
            for i in range(xlo, xhi + 1):
                edge = i == cx - r or i == cx + r
                j = ylo
                while j <= yhi:
                    if edge or j == cy - r or j == cy + r:
                        c = i * ny + j
                        for k in range(cell_start[c], cell_start[c + 1]):
                            p = cell_points[k]
                            dx, dy = px[p] - qx, py[p] - qy
                            d = dx * dx + dy * dy
                            if d < best:
                                best, best_i = d, p
                        j += 1
                    else:  # inside the ring: jump to its far side
                        j = cy + r if cy + r > j else j + 1
            # every point of ring r + 1 and beyond is at least r cells away
            if best_i >= 0 and np.sqrt(best) <= r * cell:
                break
            r += 1
        out[q] = best_i


@numba.njit(**_JIT)
def hausdorff_distances(paths, ref, out):
    """Symmetric Hausdorff distance [m] of each path's points (C, V, >= 2) to the reference points
    (V', >= 2), x and y: the larger of the two directed distances, the Euclidean norm of the
    difference as np.linalg.norm writes it (sqrt of dx^2 + dy^2; sqrt taken once per path, after
    the extrema: it is monotone, so the same bits). NaN propagates as np.min / np.max do. Fills out (C,)."""
    num, npts, nref = paths.shape[0], paths.shape[1], ref.shape[0]
    to_path = np.empty(nref)  # per reference point, the nearest squared distance to this path
    for c in range(num):
        to_path[:] = np.inf
        worst = -np.inf  # directed path -> reference
        for i in range(npts):
            nearest = np.inf
            for j in range(nref):
                dx, dy = paths[c, i, 0] - ref[j, 0], paths[c, i, 1] - ref[j, 1]
                d2 = dx * dx + dy * dy
                nearest = np.minimum(nearest, d2)
                to_path[j] = np.minimum(to_path[j], d2)
            worst = np.maximum(worst, nearest)
        back = -np.inf  # directed reference -> path
        for j in range(nref):
            back = np.maximum(back, to_path[j])
        out[c] = np.maximum(np.sqrt(worst), np.sqrt(back))
