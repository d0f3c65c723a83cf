"""Sampled planar curves with exact tangents: the geometry road layouts are built from.

Lines, arcs and clothoids (`clothoid`, `chain`), cubic Béziers between two poses (`bezier`),
offset bands (`strip_polygon`) and curvature-based speed limits. Points are spaced so that
offset curves up to a road's reach stay within CURVE_SPACING_M of each other and turn at most
CURVE_MAX_TURN_RAD per interval. Metres, radians; x east, y north.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import shapely

from r2lpl.sim import types

# -- sampling -------------------------------------------------------------------------------
STRAIGHT_SPACING_M = 2.0  # centreline point spacing on straights (format asks <= 5 m)
CURVE_SPACING_M = 0.5  # spacing on curves, at the road's outermost edge (asks <= ~1 m)
CURVE_MAX_TURN_RAD = math.radians(1.0)  # heading change between consecutive points
ROAD_REACH_M = 20.0  # farthest lane/walkway edge from a reference line, for curve spacing
SPIRAL_SUBSTEP_M = 0.01  # integration step for clothoids
BEZIER_DENSE_SAMPLES = 2049
MAX_LANE_LENGTH_M = 60.0  # longer road pieces are split into lanes of at most this length

# -- speeds on curves ---------------------------------------------------------------------
CURVE_LATERAL_ACCEL_MPS2 = 3.0  # lane speed limit <= sqrt(a * R_min) on curves
MIN_CURVE_SPEED_LIMIT_MPS = 4.0


@dataclasses.dataclass(frozen=True)
class Curve:
    """A sampled planar curve with its exact tangent heading; xy (P, 2) [m], heading (P,) [rad]."""

    xy: np.ndarray
    heading: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        """(P, 2) unit normals pointing left of the direction of travel."""
        return np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1)

    def offset(self, d_m: float) -> "Curve":
        """The offset curve d_m to the left (negative: right); same heading, same points."""
        return Curve(self.xy + d_m * self.normal, self.heading.copy())

    def reversed(self) -> "Curve":
        return Curve(self.xy[::-1].copy(), types.wrap_angle(self.heading[::-1] + np.pi))

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.xy, axis=0), axis=1).sum())

    @property
    def end(self) -> tuple[np.ndarray, float]:
        return self.xy[-1].copy(), float(self.heading[-1])

    @property
    def start(self) -> tuple[np.ndarray, float]:
        return self.xy[0].copy(), float(self.heading[0])


def join_curves(curves: Sequence[Curve]) -> Curve:
    """Concatenate curves that meet end to start (duplicate joint points dropped)."""
    xy, h = [curves[0].xy], [curves[0].heading]
    for c in curves[1:]:
        same = np.linalg.norm(c.xy[0] - xy[-1][-1]) < 1e-9
        xy.append(c.xy[1:] if same else c.xy)
        h.append(c.heading[1:] if same else c.heading)
    return Curve(np.concatenate(xy), np.concatenate(h))


def _interval_count(length_m: float, max_curvature: float, reach_m: float) -> int:
    if max_curvature < 1e-12:
        return max(1, math.ceil(length_m / STRAIGHT_SPACING_M - 1e-9))
    spacing = CURVE_SPACING_M / (1.0 + max_curvature * reach_m)
    return max(1, math.ceil(length_m / spacing), math.ceil(max_curvature * length_m / CURVE_MAX_TURN_RAD))


def clothoid(xy0: np.ndarray, heading0: float, length_m: float, k0: float, k1: float | None = None,
             reach_m: float = ROAD_REACH_M) -> Curve:
    """A curve whose curvature [1/m] goes linearly from k0 to k1 (line, arc or clothoid).

    Lines and arcs are evaluated in closed form; clothoids by fine trapezoidal integration.
    ``reach_m`` sets the spacing so offset curves up to that far stay within CURVE_SPACING_M.
    """
    k1 = k0 if k1 is None else k1
    n = _interval_count(length_m, max(abs(k0), abs(k1)), reach_m)
    s = np.linspace(0.0, length_m, n + 1)
    heading = heading0 + k0 * s + (k1 - k0) * s**2 / (2.0 * length_m)
    x0, y0 = float(xy0[0]), float(xy0[1])
    if abs(k1 - k0) < 1e-12 and abs(k0) < 1e-12:
        xy = np.stack([x0 + s * np.cos(heading0), y0 + s * np.sin(heading0)], axis=1)
    elif abs(k1 - k0) < 1e-12:
        xy = np.stack([x0 + (np.sin(heading) - np.sin(heading0)) / k0,
                       y0 - (np.cos(heading) - np.cos(heading0)) / k0], axis=1)
    else:
        sub = max(1, math.ceil(length_m / n / SPIRAL_SUBSTEP_M))
        sf = np.linspace(0.0, length_m, n * sub + 1)
        hf = heading0 + k0 * sf + (k1 - k0) * sf**2 / (2.0 * length_m)
        ds = np.diff(sf)
        cx = np.r_[0.0, np.cumsum(0.5 * (np.cos(hf[1:]) + np.cos(hf[:-1])) * ds)]
        cy = np.r_[0.0, np.cumsum(0.5 * (np.sin(hf[1:]) + np.sin(hf[:-1])) * ds)]
        xy = np.stack([x0 + cx[::sub], y0 + cy[::sub]], axis=1)
    xy[0] = xy0
    return Curve(xy, types.wrap_angle(heading))


def bezier(p0: np.ndarray, heading0: float, p3: np.ndarray, heading3: float,
           reach_m: float = 2.0) -> Curve:
    """A cubic Bézier from pose (p0, heading0) to pose (p3, heading3), tangent at both ends.

    Control points sit on the end tangents: where the tangents meet ahead, at the fraction
    of the way to their intersection that makes a symmetric turn a near-circular arc;
    otherwise (parallel or diverging tangents, e.g. an S-shaped taper) at a third of the chord.
    Points are placed so each interval is <= CURVE_SPACING_M long and turns <= 1 degree.
    """
    p0, p3 = np.asarray(p0, np.float64), np.asarray(p3, np.float64)
    u0 = np.array([math.cos(heading0), math.sin(heading0)])
    u3 = np.array([math.cos(heading3), math.sin(heading3)])
    chord = p3 - p0
    det = u0[0] * u3[1] - u0[1] * u3[0]
    k0 = k3 = float(np.linalg.norm(chord)) / 3.0
    if abs(det) > math.sin(math.radians(10.0)):
        a = (chord[0] * u3[1] - chord[1] * u3[0]) / det  # X = p0 + a u0 = p3 - b u3
        b = (u0[0] * chord[1] - u0[1] * chord[0]) / det
        if a > 0 and b > 0:
            turn = abs(float(types.wrap_angle(heading3 - heading0)))
            alpha = 4.0 / 3.0 * math.tan(turn / 4.0) / math.tan(turn / 2.0)
            k0, k3 = alpha * a, alpha * b
    ctrl = np.stack([p0, p0 + k0 * u0, p3 - k3 * u3, p3])

    def evaluate(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = t[:, None]
        pts = ((1 - t) ** 3 * ctrl[0] + 3 * (1 - t) ** 2 * t * ctrl[1]
               + 3 * (1 - t) * t**2 * ctrl[2] + t**3 * ctrl[3])
        der = (3 * (1 - t) ** 2 * (ctrl[1] - ctrl[0]) + 6 * (1 - t) * t * (ctrl[2] - ctrl[1])
               + 3 * t**2 * (ctrl[3] - ctrl[2]))
        return pts, np.arctan2(der[:, 1], der[:, 0])

    td = np.linspace(0.0, 1.0, BEZIER_DENSE_SAMPLES)
    pd, hd = evaluate(td)
    seg = np.linalg.norm(np.diff(pd, axis=0), axis=1)
    turn = np.abs(np.diff(np.unwrap(hd)))
    kappa = float(np.max(turn / np.maximum(seg, 1e-12)))
    spacing = CURVE_SPACING_M / (1.0 + kappa * reach_m)
    measure = np.r_[0.0, np.cumsum(seg / spacing + turn / CURVE_MAX_TURN_RAD)]
    n = max(2, math.ceil(measure[-1] * 1.05))
    t = np.interp(np.linspace(0.0, measure[-1], n + 1), measure, td)
    t[0], t[-1] = 0.0, 1.0
    pts, h = evaluate(t)
    pts[0], pts[-1] = p0, p3
    h[0], h[-1] = heading0, heading3
    return Curve(pts, types.wrap_angle(h))


def chain(xy0: np.ndarray, heading0: float, segments: Sequence[tuple], reach_m: float = ROAD_REACH_M,
          max_piece_m: float = MAX_LANE_LENGTH_M) -> list[Curve]:
    """Pieces of a reference line built segment after segment from pose (xy0, heading0).

    Segments: ("line", length_m), ("arc", radius_m, angle_rad) (angle > 0 turns left),
    ("spiral", length_m, k0, k1) (curvature [1/m] linear from k0 to k1). A segment longer than
    ``max_piece_m`` is split into equal pieces. Each piece starts exactly at the previous
    piece's last point and heading, so pieces meet bit-for-bit.
    """
    pieces: list[Curve] = []
    xy, h = np.asarray(xy0, np.float64), float(heading0)
    for seg in segments:
        if seg[0] == "line":
            length, k0, k1 = seg[1], 0.0, 0.0
        elif seg[0] == "arc":
            length, k0 = seg[1] * abs(seg[2]), math.copysign(1.0 / seg[1], seg[2])
            k1 = k0
        elif seg[0] == "spiral":
            length, k0, k1 = seg[1], seg[2], seg[3]
        else:
            raise ValueError(f"unknown segment kind {seg[0]!r}")
        parts = max(1, math.ceil(length / max_piece_m - 1e-9))
        for i in range(parts):
            ka = k0 + (k1 - k0) * i / parts
            kb = k0 + (k1 - k0) * (i + 1) / parts
            piece = clothoid(xy, h, length / parts, ka, kb, reach_m)
            pieces.append(piece)
            xy, h = piece.end
    return pieces


def strip_polygon(curve: Curve, d0_m: float, d1_m: float) -> shapely.Polygon:
    """The band between the offset curves at d0_m and d1_m (left +) of ``curve``."""
    ring = np.concatenate([curve.offset(d0_m).xy, curve.offset(d1_m).xy[::-1]])
    poly = shapely.Polygon(ring)
    if not poly.is_valid:
        poly = largest_polygon(shapely.make_valid(poly))
    return poly


def largest_polygon(geom) -> shapely.Polygon:
    parts = [g for g in shapely.get_parts(geom) if g.geom_type == "Polygon"]
    return max(parts, key=lambda g: g.area)


def polygon_parts(geom, min_area_m2: float = 1.0) -> list[shapely.Polygon]:
    """The polygons of a (multi)polygon result, tiny slivers dropped, in a stable order."""
    parts = [g for g in shapely.get_parts(geom) if g.geom_type == "Polygon" and g.area >= min_area_m2]
    return sorted(parts, key=lambda g: (round(g.centroid.x, 3), round(g.centroid.y, 3)))


def max_curvature(curve: Curve) -> float:
    """Largest |curvature| [1/m] between consecutive points, from the exact headings."""
    seg = np.linalg.norm(np.diff(curve.xy, axis=0), axis=1)
    turn = np.abs(types.wrap_angle(np.diff(curve.heading)))
    return float(np.max(turn / np.maximum(seg, 1e-9))) if len(seg) else 0.0


def curve_speed_limit(curve: Curve, road_limit_mps: float) -> float:
    """The road limit, lowered on tight curves to sqrt(CURVE_LATERAL_ACCEL_MPS2 * R_min)."""
    k = max_curvature(curve)
    if k < 1e-6:
        return round(road_limit_mps, 2)
    advisory = max(MIN_CURVE_SPEED_LIMIT_MPS, math.sqrt(CURVE_LATERAL_ACCEL_MPS2 / k))
    return round(min(road_limit_mps, advisory), 1)
