"""What every scenario-type generator shares: maps, drivers, vehicles, paths, the world builder
(the traffic and people around the ego are `surroundings`).

A generator (`junction_types`, `road_types`) turns a seeded rng into a `Plan`: a map of the
split's catalog, the ego's path and start, the traffic `World` around it, the route the ego
is given and, for a lane change, the reference the expert follows. `BUILDERS` maps each of
the 14 types to its generator. A generator raises `Redraw` when its draw cannot make the
situation (e.g. the map has no second lane); the caller draws again with the next seed.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Callable

import numpy as np

from r2lpl.sim import agents as agents_lib
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import types
from r2lpl.sim.synthetic import layouts
from r2lpl.sim.synthetic import traffic as tr

EGO_DRIVER = tr.Driver(desired_speed_factor=1.0, headway_s=1.5, min_gap_m=1.5, accel_mps2=1.0, decel_mps2=2.0,
                       gap_acceptance_s=5.0, reaction_s=0.3)  # the ghost: close to the expert's IDM
STYLES = ("normal", "aggressive", "hesitant")
LANE_ID = re.compile(r"^(?P<road>.+)_(?P<d>[fb])(?P<k>\d+)_(?P<p>\d+)$")
SCENARIO_LENGTH_S = (tr.NUM_STEPS - 1) * tr.DT_S
PATH_MARGIN_M = 160.0  # [m] paths reach this far past the farthest a driver can get


class Redraw(Exception):
    """This draw cannot make the scenario type; draw again with the next seed."""


@dataclasses.dataclass(frozen=True)
class MapEntry:
    """A catalog map under its id in the written set (``c{catalog seed}-{name}``)."""

    map_id: str
    name: str
    layout: layouts.Layout
    road: maps_lib.RoadMap


@dataclasses.dataclass
class Plan:
    """One scenario before simulation."""

    scenario_type: str
    entry: MapEntry
    world: tr.World
    route_lane_ids: list[str]  # the ego's route (what planners are given)
    expert_reference: maps_lib.ReferencePath | None = None  # the expert's centreline, if not the route's
    meta: dict = dataclasses.field(default_factory=dict)


# ------------------------------------------------------------------------------ drivers


def sample_driver(rng: np.random.Generator, style: str | None = None, **overrides) -> tr.Driver:
    """A driver: mostly normal, some aggressive (short headway, small gaps), some hesitant."""
    if style is None:
        style = STYLES[int(rng.choice(3, p=[0.72, 0.18, 0.10]))]
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    if style == "aggressive":
        d = dict(desired_speed_factor=u(1.0, 1.1), headway_s=u(0.8, 1.1), min_gap_m=u(1.0, 1.8),
                 accel_mps2=u(1.6, 2.4), decel_mps2=u(2.5, 3.5), gap_acceptance_s=u(2.5, 3.5),
                 reaction_s=u(0.3, 0.6), politeness=u(0.0, 0.1), safe_decel_mps2=4.0, lane_change_s=u(2.5, 3.5))
    elif style == "hesitant":
        d = dict(desired_speed_factor=u(0.7, 0.88), headway_s=u(1.8, 2.5), min_gap_m=u(2.5, 4.0),
                 accel_mps2=u(0.7, 1.0), decel_mps2=u(1.2, 1.8), gap_acceptance_s=u(6.0, 8.0),
                 reaction_s=u(1.0, 1.8), politeness=u(0.5, 0.8), safe_decel_mps2=1.5, lane_change_s=u(5.0, 6.0))
    else:
        d = dict(desired_speed_factor=u(0.85, 1.02), headway_s=u(1.2, 1.7), min_gap_m=u(1.5, 2.5),
                 accel_mps2=u(1.0, 1.6), decel_mps2=u(1.6, 2.4), gap_acceptance_s=u(4.0, 5.5),
                 reaction_s=u(0.6, 1.0), politeness=u(0.2, 0.5), safe_decel_mps2=2.5, lane_change_s=u(3.5, 5.0))
    d.update(overrides)
    return tr.Driver(**d)


def sample_size(rng: np.random.Generator, kind: str = "car") -> tuple[float, float]:
    """(length, width) [m] of a car, van, bus or truck (long vehicles 10-15 m)."""
    if kind == "car":
        return float(rng.uniform(4.2, 5.0)), float(rng.uniform(1.75, 1.95))
    if kind == "van":
        return float(rng.uniform(5.0, 5.8)), float(rng.uniform(1.95, 2.1))
    if kind == "bus":
        return float(rng.uniform(11.5, 13.5)), 2.55
    return float(rng.uniform(10.0, 15.0)), 2.5  # truck


def long_vehicle_driver(rng: np.random.Generator, **overrides) -> tr.Driver:
    base = dict(desired_speed_factor=float(rng.uniform(0.75, 0.92)), headway_s=float(rng.uniform(1.6, 2.2)),
                min_gap_m=2.5, accel_mps2=float(rng.uniform(0.6, 0.9)), decel_mps2=1.6, max_decel_mps2=5.0,
                gap_acceptance_s=float(rng.uniform(5.0, 6.5)), reaction_s=1.0, politeness=0.6, lane_change_s=6.0)
    base.update(overrides)
    return tr.Driver(**base)


def cyclist_driver(rng: np.random.Generator) -> tr.Driver:
    return tr.Driver(desired_speed_factor=1.0, max_speed_mps=float(rng.uniform(3.5, 6.0)), headway_s=1.0,
                     min_gap_m=1.0, accel_mps2=0.8, decel_mps2=1.5, max_decel_mps2=4.0, gap_acceptance_s=5.0,
                     reaction_s=0.8)


# ------------------------------------------------------------------------------ lanes and paths


@dataclasses.dataclass(frozen=True)
class LaneRoutes:
    """Per map: every lane's full same-index lane chain (road, direction, k) and its neighbours."""

    chains: dict[tuple[str, str, int], list[str]]
    chain_of: dict[str, tuple[str, str, int]]


_lane_routes: dict[int, tuple[maps_lib.RoadMap, LaneRoutes]] = {}


def lane_routes(road: maps_lib.RoadMap) -> LaneRoutes:
    hit = _lane_routes.get(id(road))
    if hit is not None and hit[0] is road:
        return hit[1]
    groups: dict[tuple[str, str, int], list[tuple[int, str]]] = {}
    for lane in road.lanes:
        m = LANE_ID.match(lane.lane_id)
        if lane.kind != "lane" or m is None:
            continue
        groups.setdefault((m["road"], m["d"], int(m["k"])), []).append((int(m["p"]), lane.lane_id))
    chains, chain_of = {}, {}
    for key, items in groups.items():
        ids = [i for _, i in sorted(items, reverse=key[1] == "b")]
        run = [ids[0]]
        for nxt in ids[1:]:  # keep the connected run from the first piece
            if road.lane_index[nxt] in road.successors[road.lane_index[run[-1]]]:
                run.append(nxt)
            else:
                break
        chains[key] = run
        for i in run:
            chain_of[i] = key
    out = LaneRoutes(chains, chain_of)
    _lane_routes[id(road)] = (road, out)
    return out


def extend(road: maps_lib.RoadMap, lanes: list[str], length_m: float, rng: np.random.Generator | None = None,
           turn_weights: dict[str, float] | None = None) -> list[str]:
    """``lanes`` continued through successors until they are length_m long (or a dead end).

    Without rng the lowest-curvature successor (straight on); with rng a random movement at
    junctions by ``turn_weights`` (straight, left, right).
    """
    from r2lpl.sim.synthetic import conflicts as conflicts_lib

    weights = turn_weights or {"straight": 0.6, "left": 0.2, "right": 0.2}
    out = list(lanes)
    total = sum(float(road.lane_length[road.lane_index[i]]) for i in out)
    while total < length_m and len(out) < 64:
        succ = road.successors[road.lane_index[out[-1]]]
        if not succ:
            break
        if len(succ) == 1 or rng is None:
            nxt = min(succ, key=lambda j: _turn_amount(road, j))
        else:
            w = np.array([weights.get(conflicts_lib.turn_of(road.lanes[j]), 0.1) if road.is_connector[j]
                          else (1.0 if _turn_amount(road, j) < 0.2 else 0.15) for j in succ])
            nxt = succ[int(rng.choice(len(succ), p=w / w.sum()))]
        out.append(road.lane_ids[int(nxt)])
        total += float(road.lane_length[nxt])
    return out


def _turn_amount(road: maps_lib.RoadMap, j: int) -> float:
    h = maps_lib.polyline_heading(road.lanes[j].centerline)
    return abs(float(types.wrap_angle(h[-2] - h[0]))) if len(h) > 2 else 0.0


def lane_starts(road: maps_lib.RoadMap, lanes: list[str]) -> dict[str, float]:
    """Start arc [m] of each lane along the joined lanes."""
    out, total = {}, 0.0
    for i in lanes:
        out.setdefault(i, total)
        total += float(road.lane_length[road.lane_index[i]])
    return out


def path_length(road: maps_lib.RoadMap, lanes: list[str]) -> float:
    return float(sum(road.lane_length[road.lane_index[i]] for i in lanes))


def max_travel_m(road: maps_lib.RoadMap, factor: float = 1.15) -> float:
    limits = road.speed_limit[np.isfinite(road.speed_limit)]
    return factor * float(limits.max(initial=10.0)) * SCENARIO_LENGTH_S + PATH_MARGIN_M


# ------------------------------------------------------------------------------ world builder


class WorldBuilder:
    """Accumulates paths, vehicles, people and objects of one scenario, keeping boxes apart."""

    def __init__(self, entry: MapEntry, rng: np.random.Generator):
        self.entry, self.rng = entry, rng
        self.road, self.layout = entry.road, entry.layout
        self.paths: list[tr.PathSpec] = []
        self._path_index: dict[tuple, int] = {}
        self._refs: dict[int, maps_lib.ReferencePath] = {}
        self.vehicles: list[tr.VehicleSpec] = []
        self.pedestrians: list[tr.PedestrianSpec] = []
        self.statics: list[tr.StaticSpec] = []
        self.boxes: list[np.ndarray] = []  # (5,) x, y, heading, length, width at step 0
        self.reserved: dict[str, list[tuple[float, float]]] = {}  # lane id -> arcs kept free
        self.ego: tr.VehicleSpec | None = None
        self._count: dict[str, int] = {}

    def new_id(self, prefix: str) -> str:
        n = self._count.get(prefix, 0)
        self._count[prefix] = n + 1
        return f"{prefix}{n:03d}"

    def path(self, lanes: list[str], reference: maps_lib.ReferencePath | None = None) -> int:
        key = tuple(lanes) if reference is None else ("ref", id(reference))
        if key not in self._path_index:
            self._path_index[key] = len(self.paths)
            self.paths.append(tr.PathSpec(list(lanes), reference))
        return self._path_index[key]

    def reference(self, path: int) -> maps_lib.ReferencePath:
        if path not in self._refs:
            spec = self.paths[path]
            self._refs[path] = spec.reference or self.road.reference_path(spec.lanes)
        return self._refs[path]

    def pose(self, path: int, s: float) -> tuple[float, float, float]:
        xy, h = self.reference(path).interpolate(np.array(s))
        return float(xy[0]), float(xy[1]), float(h)

    def free(self, box: np.ndarray, margin_m: float = 1.0) -> bool:
        if not self.boxes:
            return True
        grown = box.copy()
        grown[3:] += 2 * margin_m
        return not bool(agents_lib.boxes_overlap(np.array(self.boxes), grown[None]).any())

    def reserve(self, lanes: list[str], s_lo: float, s_hi: float) -> None:
        """Keep background traffic off arcs [s_lo, s_hi] of the joined ``lanes``."""
        starts = lane_starts(self.road, lanes)
        for lid, s0 in starts.items():
            length = float(self.road.lane_length[self.road.lane_index[lid]])
            lo, hi = max(s_lo - s0, 0.0), min(s_hi - s0, length)
            if lo < hi:
                self.reserved.setdefault(lid, []).append((lo, hi))

    def is_reserved(self, lane_id: str, s: float) -> bool:
        return any(lo <= s <= hi for lo, hi in self.reserved.get(lane_id, ()))

    def set_ego(self, path: int, s_m: float, speed_mps: float, driver: tr.Driver = EGO_DRIVER) -> tr.VehicleSpec:
        x, y, h = self.pose(path, s_m)
        self.ego = tr.VehicleSpec("ego", path, s_m, speed_mps, types.EGO.length_m, types.EGO.width_m, driver,
                                  category=int(types.ObjectCategory.EGO))
        self.boxes.append(np.array([x, y, h, types.EGO.length_m, types.EGO.width_m]))
        return self.ego

    def add_vehicle(self, path: int, s_m: float, speed_mps: float, driver: tr.Driver, size: tuple[float, float],
                    prefix: str = "veh", force: bool = False, margin_m: float = 1.0, **kw) -> tr.VehicleSpec | None:
        """A vehicle at arc s_m of ``path``; None where its box would touch another (unless force)."""
        x, y, h = self.pose(path, s_m)
        box = np.array([x, y, h, size[0], size[1]])
        if not force and not self.free(box, margin_m):
            return None
        cat = kw.pop("category", int(types.ObjectCategory.VEHICLE))
        v = tr.VehicleSpec(self.new_id(prefix), path, s_m, speed_mps, size[0], size[1], driver, category=cat, **kw)
        self.vehicles.append(v)
        self.boxes.append(box)
        return v

    def add_static(self, x: float, y: float, heading: float, size: tuple[float, float], category: int,
                   prefix: str, force: bool = True) -> tr.StaticSpec | None:
        box = np.array([x, y, heading, size[0], size[1]])
        if not force and not self.free(box, 0.3):
            return None
        s = tr.StaticSpec(self.new_id(prefix), x, y, heading, size[0], size[1], category)
        self.statics.append(s)
        self.boxes.append(box)
        return s

    def world(self, lights: dict[str, np.ndarray]) -> tr.World:
        assert self.ego is not None, "set_ego before building the world"
        return tr.World(self.layout, self.road, self.paths, self.ego, self.vehicles, self.pedestrians,
                        self.statics, lights)


def mobil_path(b: WorldBuilder, lane_id: str) -> tuple[int, float] | None:
    """(path of the lane's full chain with its neighbour chains linked, arc of the lane's start)."""
    routes = lane_routes(b.road)
    key = routes.chain_of.get(lane_id)
    if key is None:
        return None
    road_id, d, k = key
    idx = b.path(routes.chains[key])
    for side, kk in (("left", k + 1), ("right", k - 1)):
        other = routes.chains.get((road_id, d, kk))
        if other is not None:
            setattr(b.paths[idx], side, b.path(other))
    for kk in range(8):  # link every parallel chain to its neighbours
        ck = routes.chains.get((road_id, d, kk))
        if ck is None:
            continue
        i = b.path(ck)
        left, right = routes.chains.get((road_id, d, kk + 1)), routes.chains.get((road_id, d, kk - 1))
        b.paths[i].left = b.path(left) if left else -1
        b.paths[i].right = b.path(right) if right else -1
    return idx, lane_starts(b.road, routes.chains[key])[lane_id]


# ------------------------------------------------------------------------------ registry

Builder = Callable[[np.random.Generator, "object"], Plan]
BUILDERS: dict[str, Builder] = {}


def register(scenario_type: str):
    assert scenario_type in types.SCENARIO_TYPES, scenario_type

    def deco(fn: Builder) -> Builder:
        BUILDERS[scenario_type] = fn
        return fn
    return deco


def builders() -> dict[str, Builder]:
    """Every type's generator (world imports the modules that register them: junction_types,
    road_types; this module imports neither, so no import runs back up to it)."""
    assert set(BUILDERS) == set(types.SCENARIO_TYPES), sorted(set(types.SCENARIO_TYPES) - set(BUILDERS))
    return BUILDERS
