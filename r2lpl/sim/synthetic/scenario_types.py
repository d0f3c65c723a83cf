"""What every scenario-type generator shares: maps, drivers, vehicles, background traffic, people.

A generator (`junction_types`, `road_types`) turns a seeded rng into a `Plan`: a map of the
split's catalog, the ego's path and start, the traffic `World` around it, the route the ego
is given and, for a lane change, the reference the expert follows. `BUILDERS` maps each of
the 14 types to its generator. A generator raises `Redraw` when its draw cannot make the
situation (e.g. the map has no second lane); the caller draws again with the next seed.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Callable

import numpy as np

from r2lpl.sim import agents as agents_lib
from r2lpl.sim import geometry
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import metric_maps
from r2lpl.sim import types
from r2lpl.sim.synthetic import intersections, layouts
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


# ------------------------------------------------------------------------------ background traffic


def populate(b: WorldBuilder, center: np.ndarray, radius_m: float, gap_mean_m: float, gap_min_m: float = 7.0,
             time_gap_s: float = 1.0, long_fraction: float = 0.04, cyclist_fraction: float = 0.0,
             mobil: bool = False, lane_filter: Callable[[types.Lane], bool] | None = None,
             turn_weights: dict | None = None, style: str | None = None,
             lights: dict[str, np.ndarray] | None = None) -> list[tr.VehicleSpec]:
    """Vehicles on every plain lane within radius_m of ``center``, spaced
    gap_min + time_gap x the lane's limit + Exp(gap_mean) apart.

    Each drives a random walk through the lane graph (or, with ``mobil``, its lane's full
    chain with lane changes allowed; the curb lane's drivers are slower); its speed starts
    consistent with the gap ahead and the lights.
    """
    rng, road = b.rng, b.road
    need = max_travel_m(road)
    placed = []
    for li, lane in enumerate(road.lanes):
        if lane.kind != "lane" or (lane_filter is not None and not lane_filter(lane)):
            continue
        c = lane.centerline
        if np.min(np.linalg.norm(c - center, axis=1)) > radius_m:
            continue
        length = float(road.lane_length[li])
        spacing = gap_min_m + time_gap_s * float(lane.speed_limit or 10.0)
        curb = mobil and lane.right_neighbor is None and lane.left_neighbor is not None
        s = float(rng.uniform(0.0, spacing + gap_mean_m))
        while s < length:
            xy, _ = _lane_point(lane, s)
            if np.linalg.norm(xy - center) <= radius_m and not b.is_reserved(lane.lane_id, s):
                v = _background_vehicle(b, lane.lane_id, s, need, long_fraction, cyclist_fraction, mobil,
                                        turn_weights, style, slower=0.9 if curb else 1.0)
                if v is not None:
                    placed.append(v)
            s += spacing + float(rng.exponential(gap_mean_m))
    settle_speeds(b, placed, lights)
    return placed


def _lane_point(lane: types.Lane, s: float) -> tuple[np.ndarray, float]:
    c = lane.centerline
    arc = geometry.arc_length(c)
    i = int(np.clip(np.searchsorted(arc, s) - 1, 0, len(c) - 2))
    f = (s - arc[i]) / max(arc[i + 1] - arc[i], 1e-9)
    d = c[i + 1] - c[i]
    return c[i] + f * d, math.atan2(d[1], d[0])


def _background_vehicle(b: WorldBuilder, lane_id: str, s: float, need: float, long_fraction: float,
                        cyclist_fraction: float, mobil: bool, turn_weights, style, slower: float = 1.0
                        ) -> tr.VehicleSpec | None:
    rng = b.rng
    u = rng.random()
    kind = "cyclist" if u < cyclist_fraction else ("truck" if u < cyclist_fraction + long_fraction else
                                                  ("van" if rng.random() < 0.15 else "car"))
    where = mobil_path(b, lane_id) if (mobil and kind != "cyclist") else None
    if where is not None:
        path, s0 = where
        s_path = s0 + s
    else:
        path, s_path = b.path(extend(b.road, [lane_id], need + s, rng, turn_weights)), s
    if kind == "cyclist":
        width = float(b.road.lanes[b.road.lane_index[lane_id]].width or 3.5)
        return b.add_vehicle(path, s_path, 4.0, cyclist_driver(rng), (1.8, 0.7), prefix="cyc",
                             category=int(types.ObjectCategory.BICYCLE), lateral_m=-(0.5 * width - 0.7))
    if kind == "truck":
        return b.add_vehicle(path, s_path, 8.0, long_vehicle_driver(rng, mobil=where is not None),
                             sample_size(rng, "truck"))
    d = sample_driver(rng, style, mobil=where is not None)
    if slower != 1.0:
        d = dataclasses.replace(d, desired_speed_factor=d.desired_speed_factor * slower)
    return b.add_vehicle(path, s_path, 8.0, d, sample_size(rng, kind))


def settle_speeds(b: WorldBuilder, vehicles: list[tr.VehicleSpec], lights: dict[str, np.ndarray] | None = None
                  ) -> None:
    """Start speeds: the desired speed, capped by the gap to the next vehicle ahead on the path
    (IDM equilibrium) and by the distance to a red connector ahead (comfortable stop)."""
    every = ([b.ego] if b.ego is not None else []) + list(b.vehicles)
    if not every or not vehicles:
        return
    xy = np.array([b.pose(o.path, o.s_m)[:2] for o in every])
    half = np.array([0.5 * o.length_m for o in every])
    for v in vehicles:
        ref = b.reference(v.path)
        limit = _limit_at(b, v.path, v.s_m)
        want = min(v.driver.desired_speed_factor * limit, v.driver.max_speed_mps)
        so, lat, _ = ref.project(xy)
        ahead = (np.abs(lat) < 1.6) & (so - v.s_m > 0.0) & (so - v.s_m < 120.0)
        ahead &= np.array([o is not v for o in every])
        if ahead.any():
            best = float(np.min(so[ahead] - v.s_m - half[ahead])) - 0.5 * v.length_m
            want = min(want, max(0.0, (best - v.driver.min_gap_m) / v.driver.headway_s))
        if lights:
            starts = lane_starts(b.road, b.paths[v.path].lanes) if b.paths[v.path].reference is None else {}
            for lid, s0 in starts.items():
                state = lights.get(lid)
                if state is not None and state[0] != types.TrafficLight.GREEN and s0 > v.s_m:
                    d = s0 - v.s_m - 0.5 * v.length_m - 1.0
                    want = min(want, math.sqrt(2.0 * 1.5 * max(d, 0.0)))
                    break
        v.speed_mps = float(max(0.0, want))


def _limit_at(b: WorldBuilder, path: int, s: float) -> float:
    ref = b.reference(path)
    i = int(np.clip(np.searchsorted(ref.s, s), 0, len(ref.s) - 1))
    lim = metric_maps.metric_speed_limit(b.road)[ref.lane_index[i]]
    return float(lim) if np.isfinite(lim) and lim > 0 else 10.0


def add_sources(b: WorldBuilder, center: np.ndarray, reach_m: float, per_minute: float, mobil: bool = False,
                turn_weights: dict | None = None) -> None:
    """Vehicles entering at map edges (lanes with no predecessor) within reach_m, Poisson arrivals."""
    rng, road = b.rng, b.road
    need = max_travel_m(road)
    for li, lane in enumerate(road.lanes):
        if lane.kind != "lane" or road.predecessors[li] or np.linalg.norm(lane.centerline[0] - center) > reach_m:
            continue
        t = float(rng.exponential(60.0 / per_minute))
        while t < SCENARIO_LENGTH_S - 2.0:
            where = mobil_path(b, lane.lane_id) if mobil else None
            path, s0 = where if where is not None else (b.path(extend(road, [lane.lane_id], need, rng,
                                                                        turn_weights)), 0.0)
            limit = _limit_at(b, path, s0 + 1.0)
            d = sample_driver(rng, mobil=where is not None)
            v = tr.VehicleSpec(b.new_id("veh"), path, s0 + 1.0, d.desired_speed_factor * limit * 0.9,
                               *sample_size(rng, "car"), driver=d, spawn_step=int(round(t / tr.DT_S)))
            b.vehicles.append(v)
            t += float(rng.exponential(60.0 / per_minute))


# ------------------------------------------------------------------------------ signals and people


def signal_group_of(layout: layouts.Layout, connector_id: str) -> str | None:
    for group, ids in layout.signals.items():
        if connector_id in ids:
            return group
    return None


def walk_group(layout: layouts.Layout, crosswalk_id: str) -> str | None:
    """The signal group under which people cross ``crosswalk_{junction}_{arm}``: a through group
    of the other axis (the one parallel to the crosswalk). None for an unsignalised crosswalk."""
    m = re.match(r"^crosswalk_(?P<j>.+)_(?P<arm>east|west|north|south)$", crosswalk_id)
    if m is None or m["j"] not in layout.meta.get("signal_plans", {}):
        return None
    for group in layout.meta["signal_plans"][m["j"]]:
        axis, kind = group[len(m["j"]) + 1:].split("_", 1)
        if m["arm"][0] not in axis and kind in ("straight_right", "all"):
            return group
    return None


def lights_for(layout: layouts.Layout, rng: np.random.Generator, group: str | None = None,
               green_at_s: float | None = None) -> dict[str, np.ndarray]:
    """Connector -> (T,) light states; ``group`` turns green at green_at_s (negative: green since)."""
    if not layout.signals:
        return {}
    offsets = None
    if group is not None and green_at_s is not None:
        offsets = intersections.green_phase_offset(layout, group, at_time_s=max(green_at_s, 0.0),
                                                   green_elapsed_s=max(-green_at_s, 0.0))
    return intersections.traffic_light_cycle(layout, tr.NUM_STEPS, tr.DT_S, rng, phase_offset_s=offsets)


def crossing_pedestrian(b: WorldBuilder, crosswalk_id: str, reverse: bool = False, approach_m: float = 0.0,
                        start_step: int = 0, trigger_m: float = math.nan, signal: bool = True,
                        speed_mps: float | None = None, spread_m: float | None = None,
                        wait_for_gap: bool = True) -> tr.PedestrianSpec:
    """A person walking across ``crosswalk_id`` curb to curb (waiting at the first curb)."""
    rng = b.rng
    a, c = (np.asarray(p, np.float64) for p in b.layout.meta["crosswalk_axes"][crosswalk_id])
    if reverse:
        a, c = c, a
    u = (c - a) / max(np.linalg.norm(c - a), 1e-9)
    n = np.array([-u[1], u[0]])
    off = (float(rng.uniform(-1.2, 1.2)) if spread_m is None else spread_m) * n
    wp = np.stack([a - (0.5 + approach_m) * u, a - 0.5 * u, c + 0.5 * u, c + float(rng.uniform(1.5, 4.0)) * u]) + off
    group = walk_group(b.layout, crosswalk_id) if signal else None
    ped = tr.PedestrianSpec(b.new_id("ped"), wp, float(rng.uniform(1.0, 1.6)) if speed_mps is None else speed_mps,
                            gate=1, start_step=start_step, signal_group=group, wait_for_gap=wait_for_gap,
                            ego_trigger_m=trigger_m, crossing_point=0.5 * (a + c) + off,
                            length_m=float(rng.uniform(0.45, 0.7)), width_m=float(rng.uniform(0.45, 0.7)))
    b.pedestrians.append(ped)
    return ped


def crosswalk_pedestrians(b: WorldBuilder, center: np.ndarray, radius_m: float, mean_per_crosswalk: float) -> None:
    """A few people on or at every crosswalk within radius_m, crossing when their signal allows."""
    rng = b.rng
    for cw_id in sorted(b.layout.meta.get("crosswalk_axes", {})):
        a, c = (np.asarray(p) for p in b.layout.meta["crosswalk_axes"][cw_id])
        if np.linalg.norm(0.5 * (a + c) - center) > radius_m:
            continue
        for _ in range(int(rng.poisson(mean_per_crosswalk))):
            crossing_pedestrian(b, cw_id, reverse=bool(rng.random() < 0.5), approach_m=float(rng.uniform(0.0, 12.0)),
                                start_step=int(rng.integers(0, 120)))


def cones_across(b: WorldBuilder, path: int, s_lo: float, s_hi: float, side: float, count: int = 6) -> None:
    """A lane closure: cones on a taper from the lane's edge to across it, a barrier at the end."""
    for i in range(count):
        frac = i / max(count - 1, 1)
        s = s_lo + frac * (s_hi - s_lo)
        x, y, h = b.pose(path, s)
        off = side * (1.6 - 2.0 * frac)  # from the lane's edge inwards (side: +1 left edge, -1 right)
        b.add_static(x - off * math.sin(h), y + off * math.cos(h), h, (0.4, 0.4),
                     int(types.ObjectCategory.TRAFFIC_CONE), "cone")
    x, y, h = b.pose(path, s_hi + 2.0)
    b.add_static(x, y, h + math.pi / 2, (0.4, 2.4), int(types.ObjectCategory.BARRIER), "barrier")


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
