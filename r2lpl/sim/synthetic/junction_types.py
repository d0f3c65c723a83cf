"""Scenario types at signalised junctions: starting turns and traversals, people crossing, queues.

- starting_left_turn / starting_right_turn / starting_straight_traffic_light_intersection_traversal:
  the ego waits at (or creeps up to) the stop line, first in line or behind a short queue;
  its light turns green (or is green) and it turns left (yielding to oncoming traffic where
  lefts are permissive), turns right (yielding to people on the exit crosswalk) or crosses;
- waiting_for_pedestrian_to_cross: people step onto the crosswalk the ego is about to drive
  over (a right or permissive left turn's exit crosswalk, a mid-block crosswalk) as it
  approaches, or cross in front of it while it waits at a red light;
- `red_light_queue`: stationary_in_traffic at a red light (`road_types` registers the type, with its jam variant).
Background traffic fills the junction's arms (random movements, right of way, signals),
more enters at the map edges, and people cross on their walk phase.
"""

from __future__ import annotations

import math
import re

import numpy as np

from r2lpl.sim import types
from r2lpl.sim.synthetic import scenario_types as st
from r2lpl.sim.synthetic import surroundings

JUNCTION_MAPS = ("city-grid-0", "four-way-0", "t-junction-0")
ROUTE_NAME = re.compile(r"^(?:(?P<j>j\d\d)_)?(?P<frm>east|west|north|south)_to_(?P<to>east|west|north|south)_"
                        r"(?P<mv>straight|left_turn|right_turn)(?:_lane(?P<k>\d+))?$")
EGO_FRONT_M = types.EGO.length_m / 2


def movement_routes(layout, movements: tuple[str, ...]) -> list[tuple[str, str, str, str]]:
    """(route name, junction id, from arm, to arm) of every route of the given movements."""
    out = []
    for name in sorted(layout.routes):
        m = ROUTE_NAME.match(name)
        if m and m["mv"] in movements:
            out.append((name, m["j"] or "j0", m["frm"], m["to"]))
    return out


class JunctionSetup:
    """The ego on a junction movement: its path, the stop arc and the signal group."""

    def __init__(self, b: st.WorldBuilder, route_name: str, junction: str, frm: str, to: str):
        self.b, self.junction, self.frm, self.to = b, junction, frm, to
        road = b.road
        base = b.layout.routes[route_name]
        self.lanes = st.extend(road, base, st.path_length(road, base) + 400.0)
        self.path = b.path(self.lanes)
        starts = st.lane_starts(road, self.lanes)
        conn = next(l for l in self.lanes if road.is_connector[road.lane_index[l]])
        self.connector = conn
        self.stop_s = starts[conn]
        self.approach = self.lanes[:self.lanes.index(conn)]
        self.group = surroundings.signal_group_of(b.layout, conn)
        info = b.layout.meta["junctions"][junction]
        self.center = np.asarray(info["center"], np.float64)
        self.exit_crosswalk = info["arms"][to]["crosswalk"]
        self.own_crosswalk = info["arms"][frm]["crosswalk"]
        self.protected_left = bool(info["protected_left"])

    def queue(self, n: int, ego_gap_m: float) -> float:
        """n stopped vehicles ahead of the stop line; returns the ego's arc behind them."""
        b, rng = self.b, self.b.rng
        front = rear = self.stop_s - float(rng.uniform(0.3, 0.9))  # drivers stop within 1 m of the line
        for _ in range(n):
            size = st.sample_size(rng, "car" if rng.random() < 0.9 else "van")
            lanes = st.extend(b.road, self.approach, st.path_length(b.road, self.approach) + 400.0, rng)
            d = st.sample_driver(rng)
            b.add_vehicle(b.path(lanes), front - 0.5 * size[0], 0.0, d, size, force=True)
            rear = front - size[0]
            front = rear - d.min_gap_m * float(rng.uniform(0.8, 1.0))  # at rest, as IDM leaves them
        return rear - ego_gap_m - EGO_FRONT_M


def _background(b: st.WorldBuilder, setup: JunctionSetup, lights, density: float) -> None:
    rng = b.rng
    b.reserve(setup.lanes, 0.0, setup.stop_s + 5.0)  # the ego's approach: only what the type places
    surroundings.populate(b, setup.center, float(rng.uniform(70.0, 100.0)), gap_mean_m=density, lights=lights,
                          cyclist_fraction=0.03)
    surroundings.add_sources(b, setup.center, 200.0, per_minute=float(rng.uniform(4.0, 10.0)))
    surroundings.crosswalk_pedestrians(b, setup.center, 60.0, float(rng.uniform(0.2, 1.2)))


def _plan(scenario_type: str, b: st.WorldBuilder, setup: JunctionSetup, lights, meta: dict) -> st.Plan:
    return st.Plan(scenario_type, b.entry, b.world(lights), setup.lanes, None, meta)


def _starting(rng: np.random.Generator, catalog, scenario_type: str, movement: str) -> st.Plan:
    entry = catalog.pick(rng, JUNCTION_MAPS)
    b = st.WorldBuilder(entry, rng)
    routes = movement_routes(entry.layout, (movement,))
    if not routes:
        raise st.Redraw(f"{entry.map_id} has no {movement} route")
    setup = JunctionSetup(b, *routes[int(rng.integers(len(routes)))])
    waiting = rng.random() < 0.75
    if waiting:  # red now, green in 0.3-3 s after the current step
        lights = surroundings.lights_for(entry.layout, rng, setup.group, float(rng.uniform(2.3, 5.0)))
        s0 = setup.queue(int(rng.choice(3, p=[0.6, 0.3, 0.1])), float(rng.uniform(2.0, 3.5)))
        v0 = 0.0
    else:  # green for a while, the ego rolls up slowly
        lights = surroundings.lights_for(entry.layout, rng, setup.group, -float(rng.uniform(0.0, 6.0)))
        s0 = setup.stop_s - EGO_FRONT_M - float(rng.uniform(8.0, 20.0))
        v0 = float(rng.uniform(0.5, 2.0))
    if s0 < 5.0:
        raise st.Redraw("approach too short for the queue")
    b.set_ego(setup.path, s0, v0)
    density = float(rng.uniform(12.0, 45.0))
    if movement == "left_turn" and not setup.protected_left:
        density *= 0.7  # permissive lefts: oncoming traffic to yield to
    _background(b, setup, lights, density)
    if movement == "right_turn" and rng.random() < 0.35:  # people on the exit crosswalk
        for k in range(int(rng.integers(1, 3))):
            surroundings.crossing_pedestrian(b, setup.exit_crosswalk, reverse=bool(rng.random() < 0.5),
                                             approach_m=float(rng.uniform(0.0, 6.0)), start_step=int(rng.integers(0, 60)))
    return _plan(scenario_type, b, setup, lights, dict(variant="waiting" if waiting else "rolling",
                                                       junction=setup.junction, movement=movement,
                                                       protected_left=setup.protected_left))


@st.register("starting_left_turn")
def starting_left_turn(rng, catalog) -> st.Plan:
    return _starting(rng, catalog, "starting_left_turn", "left_turn")


@st.register("starting_right_turn")
def starting_right_turn(rng, catalog) -> st.Plan:
    return _starting(rng, catalog, "starting_right_turn", "right_turn")


@st.register("starting_straight_traffic_light_intersection_traversal")
def starting_straight(rng, catalog) -> st.Plan:
    return _starting(rng, catalog, "starting_straight_traffic_light_intersection_traversal", "straight")


@st.register("waiting_for_pedestrian_to_cross")
def waiting_for_pedestrian_to_cross(rng, catalog) -> st.Plan:
    u = rng.random()
    if u < 0.3:
        return _midblock_pedestrians(rng, catalog)
    entry = catalog.pick(rng, JUNCTION_MAPS)
    b = st.WorldBuilder(entry, rng)
    if u < 0.8:  # a turn: people step onto the exit crosswalk as the ego comes
        routes = movement_routes(entry.layout, ("right_turn", "left_turn"))
        junctions = entry.layout.meta["junctions"]
        routes = [r for r in routes if "left" not in r[0] or not junctions[r[1]]["protected_left"]]
        if not routes:
            raise st.Redraw("no turn with people on its green")
        setup = JunctionSetup(b, *routes[int(rng.integers(len(routes)))])
        lights = surroundings.lights_for(entry.layout, rng, setup.group, -float(rng.uniform(0.0, 3.0)))
        s0 = setup.stop_s - EGO_FRONT_M - float(rng.uniform(12.0, 35.0))
        b.set_ego(setup.path, max(s0, 3.0), float(rng.uniform(4.0, 8.0)))
        _pedestrians_ahead(b, setup.exit_crosswalk, b.pose(setup.path, setup.stop_s + 25.0)[:2], (10.0, 18.0))
        variant = "turn"
    else:  # at a red light: people cross in front of the waiting ego
        routes = movement_routes(entry.layout, ("straight", "right_turn", "left_turn"))
        setup = JunctionSetup(b, *routes[int(rng.integers(len(routes)))])
        walk = surroundings.walk_group(entry.layout, setup.own_crosswalk)
        if walk is None:
            raise st.Redraw("no walk phase for the ego's crosswalk")
        lights = surroundings.lights_for(entry.layout, rng, walk, -float(rng.uniform(0.0, 3.0)))
        s0 = setup.queue(0, 0.0) - float(rng.uniform(0.3, 1.5))
        b.set_ego(setup.path, s0, 0.0)
        for k in range(int(rng.integers(2, 5))):
            surroundings.crossing_pedestrian(b, setup.own_crosswalk, reverse=bool(rng.random() < 0.5),
                                             approach_m=float(rng.uniform(0.0, 4.0)), start_step=int(rng.integers(0, 30)),
                                             wait_for_gap=False)
        variant = "red_light"
    _background(b, setup, lights, float(rng.uniform(20.0, 50.0)))
    return _plan("waiting_for_pedestrian_to_cross", b, setup, lights, dict(variant=variant, junction=setup.junction))


def _midblock_pedestrians(rng, catalog) -> st.Plan:
    entry = catalog.pick(rng, ("pickup-0",))
    b = st.WorldBuilder(entry, rng)
    layout = entry.layout
    name = "forward_lane1" if ("forward_lane1" in layout.routes and rng.random() < 0.4) else "main_straight"
    lanes = layout.routes[name]
    path = b.path(lanes)
    cw = layout.meta["crosswalk"]
    axis = np.asarray(layout.meta["crosswalk_axes"][cw])
    cross_s = float(b.reference(path).project(axis.mean(0))[0])
    v0 = float(rng.uniform(5.0, 9.0))
    s0 = cross_s - float(rng.uniform(35.0, 70.0))
    b.set_ego(path, s0, v0)
    _pedestrians_ahead(b, cw, b.pose(path, cross_s)[:2], (14.0, 24.0))
    b.reserve(lanes, s0 - 10.0, cross_s + 10.0)
    center = np.asarray(b.pose(path, s0 + 40.0)[:2])
    surroundings.populate(b, center, 110.0, gap_mean_m=float(rng.uniform(25.0, 60.0)))
    _park_pickup(b, rng)
    return st.Plan("waiting_for_pedestrian_to_cross", entry, b.world({}), lanes, None, dict(variant="midblock"))


def _pedestrians_ahead(b: st.WorldBuilder, crosswalk: str, ego_lane_xy, near_trigger_m: tuple[float, float]) -> None:
    """1-3 people stepping onto ``crosswalk`` as the ego comes: from the curb next to the ego's lane
    (trigger near_trigger_m ahead) or from the far curb (earlier: they must cross the other lanes)."""
    rng = b.rng
    axis = np.asarray(b.layout.meta["crosswalk_axes"][crosswalk])
    start_near = np.linalg.norm(axis[0] - ego_lane_xy) < np.linalg.norm(axis[1] - ego_lane_xy)
    near_side = rng.random() < 0.6
    reverse = (not start_near) if near_side else start_near
    width = float(np.linalg.norm(axis[1] - axis[0]))
    trigger = float(rng.uniform(*near_trigger_m)) + (0.0 if near_side else 0.6 * width * 4.0)
    n = int(rng.integers(1, 4))
    spread = np.sort(rng.uniform(-1.4, 1.4, n))
    speed = float(rng.uniform(1.0, 1.4))
    for k, off in enumerate(spread):
        surroundings.crossing_pedestrian(b, crosswalk, reverse=bool(reverse), approach_m=0.4 * k, trigger_m=trigger + 2.0 * k,
                                         signal=False, wait_for_gap=False, spread_m=float(off),
                                         speed_mps=speed * float(rng.uniform(0.9, 1.1)))


def _park_pickup(b: st.WorldBuilder, rng: np.random.Generator, occupancy: float = 0.5) -> None:
    """Parked cars in the car park's stalls."""
    for stall in b.layout.meta.get("parking_stalls", []):
        if rng.random() < occupancy:
            size = st.sample_size(rng, "car")
            b.add_static(stall["x"], stall["y"], stall["heading"] + (math.pi if rng.random() < 0.5 else 0.0), size,
                         int(types.ObjectCategory.VEHICLE), "parked", force=False)


def red_light_queue(rng, catalog) -> st.Plan:
    """stationary_in_traffic at a junction: the ego queued at a red light (road_types registers the type)."""
    entry = catalog.pick(rng, JUNCTION_MAPS)
    b = st.WorldBuilder(entry, rng)
    routes = movement_routes(entry.layout, ("straight", "right_turn", "left_turn"))
    setup = JunctionSetup(b, *routes[int(rng.integers(len(routes)))])
    lights = surroundings.lights_for(entry.layout, rng, setup.group, float(rng.uniform(5.0, 14.0)))
    s0 = setup.queue(int(rng.integers(2, 6)), float(rng.uniform(1.7, 2.5)))
    if s0 < 5.0:
        raise st.Redraw("queue longer than the approach")
    b.set_ego(setup.path, s0, 0.0)
    _background(b, setup, lights, float(rng.uniform(12.0, 35.0)))
    return _plan("stationary_in_traffic", b, setup, lights, dict(variant="red_light_queue", junction=setup.junction))

