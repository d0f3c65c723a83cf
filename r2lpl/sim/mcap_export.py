"""Simulated drives as storage.mcap_log DriveLogs (one per scenario) and MCAP files.

The only sim module that imports storage: it turns a batched SimulationResult into
batch-free DriveLogs, each cut to its own scenario's steps and objects.
"""

from __future__ import annotations

import os
import pathlib
from typing import Sequence

import numpy as np
import scipy.spatial
import shapely

from r2lpl.sim import controller as controller_lib
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import runner
from r2lpl.sim import types
from r2lpl.storage import drive_log, mcap_log


MAP_MARGIN_M = 40.0  # [m] the map kept around everything that moves in a drive


def _triangles(poly: shapely.Polygon, vertices: np.ndarray) -> np.ndarray:
    """(Q, 3) int64 triangles covering the polygon (holes cut out), as indices into ``vertices``."""
    tris = shapely.get_parts(shapely.constrained_delaunay_triangles(poly))
    if len(tris) == 0 or len(vertices) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    corners = shapely.get_coordinates(tris).reshape(len(tris), 4, 2)[:, :3].reshape(-1, 2)
    dist, idx = scipy.spatial.cKDTree(vertices).query(corners)
    assert dist.max() < 1e-6, "the triangulation made a vertex the polygon does not have"
    return idx.reshape(-1, 3).astype(np.int64)


def valid_polygons(geom) -> list[shapely.Polygon]:
    """The non-empty polygons of ``geom``, each valid: ``shapely.clip_by_rect`` may return a
    self-intersecting polygon (a hole clipped onto the shell), which GEOS's constrained Delaunay
    refuses ("Unable to find shell join index"); ``make_valid`` repairs it with the same area."""
    out = []
    for poly in shapely.get_parts(geom):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        parts = [poly] if poly.is_valid else shapely.get_parts(shapely.make_valid(poly))
        for part in parts:
            if part.geom_type == "MultiPolygon":
                out.extend(q for q in shapely.get_parts(part) if not q.is_empty)
            elif part.geom_type == "Polygon" and not part.is_empty:
                out.append(part)
    return out


def map_layers(road_map: maps_lib.RoadMap, route_lanes: set[int],
               bounds: tuple[float, float, float, float] | None = None
               ) -> tuple[drive_log.MapLayers, np.ndarray]:
    """Lanes, the drivable surface and the map areas as plain arrays, cropped to ``bounds``
    (x0, y0, x1, y1) [m] when given: lanes that reach into it are kept whole, polygons are
    clipped. Returns the layers and the map lane index of each kept lane (L,)."""
    keep = []
    for i, lane in enumerate(road_map.lanes):
        c = np.asarray(lane.centerline).reshape(-1, 2)
        if bounds is None or (len(c) and ((c[:, 0] >= bounds[0]) & (c[:, 0] <= bounds[2])
                                          & (c[:, 1] >= bounds[1]) & (c[:, 1] <= bounds[3])).any()):
            keep.append(i)
    kinds, exteriors, holes, hole_polygon, triangles = [], [], [], [], []
    sources = [("drivable", road_map.drivable)] + [(a.kind, a.geometry) for a in road_map.data.areas]
    for kind, geom in sources:
        if bounds is not None:
            geom = shapely.clip_by_rect(geom, *bounds)
        for poly in valid_polygons(geom):
            kinds.append(kind)
            rings = [np.asarray(poly.exterior.coords, dtype=np.float64)[:, :2]]
            exteriors.append(rings[0])
            for ring in poly.interiors:
                rings.append(np.asarray(ring.coords, dtype=np.float64)[:, :2])
                holes.append(rings[-1])
                hole_polygon.append(len(kinds) - 1)
            triangles.append(_triangles(poly, np.concatenate(rings)))

    def xy(a: np.ndarray) -> np.ndarray:
        return np.asarray(a, dtype=np.float64).reshape(-1, 2)

    lanes = [road_map.lanes[i] for i in keep]
    layers = drive_log.MapLayers(
        lane_ids=[l.lane_id for l in lanes], centerlines=[xy(l.centerline) for l in lanes],
        left_boundaries=[xy(l.left_boundary) for l in lanes],
        right_boundaries=[xy(l.right_boundary) for l in lanes],
        is_connector=np.array([l.kind == "lane_connector" for l in lanes], dtype=bool),
        on_route=np.array([i in route_lanes for i in keep], dtype=bool),
        polygon_kinds=kinds, polygon_exteriors=exteriors, polygon_holes=holes,
        hole_polygon=np.array(hole_polygon, dtype=np.int64), polygon_triangles=triangles)
    return layers, np.array(keep, dtype=np.int64)


def _drive_bounds(*tracks: types.Trajectory, margin_m: float) -> tuple[float, float, float, float]:
    xs = np.concatenate([t.x[t.valid].ravel() for t in tracks])
    ys = np.concatenate([t.y[t.valid].ravel() for t in tracks])
    if not len(xs):
        return (-margin_m, -margin_m, margin_m, margin_m)
    return (float(xs.min() - margin_m), float(ys.min() - margin_m),
            float(xs.max() + margin_m), float(ys.max() + margin_m))


def _boxes(tr: types.Trajectory, idx) -> drive_log.Boxes:
    return drive_log.Boxes(**{f: np.ascontiguousarray(getattr(tr, f)[idx], dtype=bool if f == "valid" else np.float64)
                             for f in ("x", "y", "heading", "length", "width", "valid")})


def drive_logs(result: runner.SimulationResult, metadata: dict[str, str] | None = None,
               map_margin_m: float | None = MAP_MARGIN_M, rows: Sequence[int] | None = None) -> list[drive_log.DriveLog]:
    """One DriveLog per scenario of the batch: its own steps (0 … num_steps-1) and objects,
    and its map cropped to ``map_margin_m`` around every valid ego, logged-ego and object position
    (None: the whole map). ``metadata`` (e.g. planner, controller) goes into each log."""
    batch = result.batch
    out = []
    velocity = result.ego_states[..., controller_lib.StateIndex.VELOCITY]  # (B, T)
    for b, scenario in enumerate(batch.scenarios):
        if rows is not None and b not in rows:
            continue
        o, n_obj = int(batch.offset[b]), scenario.num_objects
        steps = slice(o, o + scenario.num_steps)
        simulated = result.simulated[b, steps].copy()
        ego = result.ego.map(lambda a: a[b, 0, steps])
        speed = np.where(simulated, velocity[b, steps], ego.speed)
        road_map = batch.maps[b]
        route = set(int(i) for i in np.unique(batch.routes[b].lane_index) if i >= 0)
        agents = result.agents.map(lambda a: a[b, 1:n_obj, steps])
        expert = batch.log.map(lambda a: a[b, 0, steps])
        bounds = None if map_margin_m is None else _drive_bounds(ego, expert, agents, margin_m=map_margin_m)
        layers, kept = map_layers(road_map, route, bounds)
        kept_index = {int(i): j for j, i in enumerate(kept)}
        lights = [(kept_index[road_map.lane_index[k]], v) for k, v in sorted(scenario.traffic_lights.items())
                  if road_map.lane_index[k] in kept_index]
        plans = {}
        if result.plans is not None:
            t = np.arange(batch.num_steps)[steps]
            plans = dict(plan_poses=np.ascontiguousarray(result.plans[b, steps], dtype=np.float64),
                         plan_times_s=np.asarray(result.plan_times_s, dtype=np.float64).copy(),
                         plan_valid=simulated & (t < batch.end[b] - 1))  # steps the planner was called
        meta = {"score": repr(float(result.metrics.score[b])), "source": scenario.source,
                "split": scenario.split, **(metadata or {})}
        out.append(drive_log.DriveLog(
            scenario_id=scenario.scenario_id, scenario_type=scenario.scenario_type, map_id=scenario.map_id,
            dt_s=float(batch.dt), times_s=np.arange(scenario.num_steps, dtype=np.float64) * batch.dt,
            simulated=simulated, ego=_boxes(ego, slice(None)), ego_speed_mps=np.asarray(speed, np.float64),
            expert=_boxes(expert, slice(None)), agents=_boxes(agents, slice(None)),
            agent_ids=list(scenario.track_ids[1:]),
            agent_categories=np.asarray(batch.categories[b, 1:n_obj], dtype=np.int8),
            map=layers, light_lanes=np.array([j for j, _ in lights], dtype=np.int64),
            light_states=np.array([v for _, v in lights], dtype=np.int8).reshape(len(lights), scenario.num_steps),
            metadata={k: str(v) for k, v in meta.items()}, **plans))
    return out


def write_drive_logs(result: runner.SimulationResult, out_dir: str | os.PathLike,
                     metadata: dict[str, str] | None = None, rows: Sequence[int] | None = None) -> list[pathlib.Path]:
    """Write ``<out_dir>/<scenario_id>.mcap`` for every scenario of the batch (or those of the
    batch ``rows``), atomic each."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [mcap_log.write_drive(out / f"{log.scenario_id}.mcap", log)
            for log in drive_logs(result, metadata, rows=None if rows is None else set(rows))]
