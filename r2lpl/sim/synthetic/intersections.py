"""Junctions (4-way, T), the small city grid that composes them, and traffic-light cycles.

A junction joins the ends of arm roads (`layouts.Road`) at its *mouths*. Along each arm,
measured from the junction centre: the crossing road's edge, CORNER_CLEARANCE_M, a
crosswalk CROSSWALK_WIDTH_M wide, STOP_LINE_SETBACK_M, then the mouth, where approach lanes
end at a stop line and exit lanes start. Lane connectors (kind "lane_connector") join each
approach lane's end to an exit lane's start with a tangent cubic Bézier (straight, left,
right; no U-turns). The "intersection" area is the arms' road strips inside the mouths plus
every connector; walkways fill the corners between the arms' sidewalks.

Signals: opposite arms form an axis (east–west, north–south; a T's stem is an axis alone).
With protected lefts an axis has a ``straight_right`` and a ``left`` group, else one
``all`` group (permissive lefts). ``meta["signal_plans"][junction]`` lists the groups in
phase order; one phase is green at a time (then yellow, then all-red), so groups whose
connectors cross are never green together.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import shapely

from r2lpl.sim import types
from r2lpl.sim.synthetic import curves, layouts

CORNER_CLEARANCE_M = 1.5  # crossing road's edge -> crosswalk
STOP_LINE_SETBACK_M = 1.0  # crosswalk -> stop line (end of the approach lane)
STOP_LINE_DEPTH_M = 0.5
CROSSWALK_OVERHANG_M = 0.3  # crosswalks reach this far past the road surface onto walkways
MOUTH_CLEARANCE_M = CORNER_CLEARANCE_M + layouts.CROSSWALK_WIDTH_M + STOP_LINE_SETBACK_M
ARM_LENGTH_M = 100.0
STRAIGHT_MAX_TURN_RAD = math.radians(45.0)
U_TURN_MIN_RAD = math.radians(135.0)
OPPOSITE_MIN_RAD = math.radians(150.0)
CONFLICT_ENDPOINT_RADIUS_M = 0.5  # centreline crossings this close to an end do not count

DEFAULT_GREEN_S = 15.0
DEFAULT_YELLOW_S = 3.0
DEFAULT_ALL_RED_S = 1.0

COMPASS: tuple[tuple[str, float], ...] = (
    ("east", 0.0), ("north", math.pi / 2), ("west", math.pi), ("south", -math.pi / 2))
MOVEMENTS = ("straight", "left_turn", "right_turn")


def _unit(h: float) -> np.ndarray:
    return np.array([math.cos(h), math.sin(h)])


@dataclasses.dataclass
class Arm:
    """One road end at a junction; ``at_start``: the junction is at the road's start.

    In the arm's outward frame (pointing away from the junction) exit lanes lie on the
    right, approach lanes on the left.
    """

    name: str
    road: layouts.Road
    at_start: bool

    def __post_init__(self) -> None:
        assert self.road.lateral_shift_m == 0.0, "junction arms are two-way roads"

    @property
    def incoming(self) -> list[list[str]]:
        """Per approach lane (curb first): its lane ids in driving order, ending at the mouth."""
        d, n = ("b", self.road.num_backward) if self.at_start else ("f", self.road.num_forward)
        return [self.road.lane_route(d, k) for k in range(n)]

    @property
    def outgoing(self) -> list[list[str]]:
        d, n = ("f", self.road.num_forward) if self.at_start else ("b", self.road.num_backward)
        return [self.road.lane_route(d, k) for k in range(n)]

    @property
    def mouth(self) -> tuple[np.ndarray, float]:
        """Reference point at the mouth and the outward heading [rad]."""
        if self.at_start:
            return self.road.pieces[0].start
        xy, h = self.road.pieces[-1].end
        return xy, float(types.wrap_angle(h + math.pi))

    @property
    def right_width_m(self) -> float:
        return len(self.outgoing) * self.road.lane_width_m

    @property
    def left_width_m(self) -> float:
        return len(self.incoming) * self.road.lane_width_m


def mouth_distances(headings: Sequence[float], half_widths_m: Sequence[float]) -> list[float]:
    """Distance [m] from the junction centre to each arm's mouth.

    An arm's mouth lies beyond the widest crossing arm (|sin| of the angle between them
    > 0.5) by MOUTH_CLEARANCE_M, leaving room for the crosswalk and the stop line.
    """
    out = []
    for i, h in enumerate(headings):
        crossing = [half_widths_m[j] for j, g in enumerate(headings)
                    if j != i and abs(math.sin(g - h)) > 0.5]
        out.append(max(crossing, default=0.0) + MOUTH_CLEARANCE_M)
    return out


def _frame_box(xy: np.ndarray, h: float, along: tuple[float, float], lateral: tuple[float, float]
               ) -> shapely.Polygon:
    """Rectangle in the frame at (xy, h): along [a0, a1] x lateral [l0, l1] (left +)."""
    u, n = _unit(h), _unit(h + math.pi / 2)
    (a0, a1), (l0, l1) = along, lateral
    return shapely.Polygon([xy + a0 * u + l0 * n, xy + a1 * u + l0 * n,
                            xy + a1 * u + l1 * n, xy + a0 * u + l1 * n])


def _lane_polygon(lane: types.Lane) -> shapely.Polygon:
    return shapely.Polygon(np.concatenate([lane.left_boundary, lane.right_boundary[::-1]]))


def build_junction(b: layouts.MapBuilder, junction_id: str, center: np.ndarray, arms: Sequence[Arm],
                   protected_left: bool, route_prefix: str = "") -> dict[tuple[str, str, int, int], str]:
    """Connectors, signals, areas and routes of one junction; returns (from, to, k_in, k_out) -> id.

    Routes ``{prefix}{from}_to_{to}_{movement}`` run the whole approach lane, the connector
    and the whole exit lane; straights use the curb lanes (``..._straight_lane{k}`` the others),
    lefts the innermost lanes, rights the curb lanes.
    """
    center = np.asarray(center, np.float64)
    axis_of: dict[str, str] = {}
    for i, a in enumerate(arms):
        if a.name in axis_of:
            continue
        partner = next((c for c in arms[i + 1:] if c.name not in axis_of and abs(
            types.wrap_angle(a.mouth[1] - c.mouth[1])) > OPPOSITE_MIN_RAD), None)
        axis = a.name[0] + (partner.name[0] if partner else "")
        axis_of[a.name] = axis
        if partner:
            axis_of[partner.name] = axis
    single = {ax for ax in axis_of.values() if len(ax) == 1}
    groups: dict[str, list[str]] = {}
    for ax in dict.fromkeys(axis_of.values()):
        names = ["all"] if (not protected_left or ax in single) else ["straight_right", "left"]
        for g in names:
            groups[f"{junction_id}_{ax}_{g}"] = []

    connectors: dict[tuple[str, str, int, int], str] = {}
    for a in arms:
        incoming = a.incoming
        if not incoming:
            continue
        h_in = a.mouth[1] + math.pi
        for c in arms:
            outgoing = c.outgoing
            if c is a or not outgoing:
                continue
            turn = float(types.wrap_angle(c.mouth[1] - h_in))
            if abs(turn) > U_TURN_MIN_RAD:
                continue
            if abs(turn) < STRAIGHT_MAX_TURN_RAD:
                movement, pairs = "straight", [(k, k) for k in range(min(len(incoming), len(outgoing)))]
            elif turn > 0:
                movement, pairs = "left_turn", [(len(incoming) - 1, len(outgoing) - 1)]
            else:
                movement, pairs = "right_turn", [(0, 0)]
            ax = axis_of[a.name]
            if ax in single or not protected_left:
                group = f"{junction_id}_{ax}_all"
            else:
                group = f"{junction_id}_{ax}_{'left' if movement == 'left_turn' else 'straight_right'}"
            for k_in, k_out in pairs:
                lane_in, lane_out = incoming[k_in][-1], outgoing[k_out][0]
                (p0, h0), (p3, h3) = b.curves[lane_in].end, b.curves[lane_out].start
                width = 0.5 * (b.lanes[lane_in].width + b.lanes[lane_out].width)
                limit = min(b.lanes[lane_in].speed_limit, b.lanes[lane_out].speed_limit)
                cid = f"{junction_id}_{a.name[0]}{k_in}_to_{c.name[0]}{k_out}"
                b.add_lane(cid, curves.bezier(p0, h0, p3, h3, reach_m=width), width, limit,
                           f"{junction_id}_{a.name[0]}_to_{c.name[0]}", kind="lane_connector")
                b.link(lane_in, cid)
                b.link(cid, lane_out)
                connectors[(a.name, c.name, k_in, k_out)] = cid
                groups[group].append(cid)
                name = f"{route_prefix}{a.name}_to_{c.name}_{movement}"
                if k_in > 0 and movement == "straight":
                    name += f"_lane{k_in}"
                b.add_route(name, incoming[k_in] + [cid] + outgoing[k_out])

    groups = {g: ids for g, ids in groups.items() if ids}
    b.signals.update(groups)
    b.meta.setdefault("signal_plans", {})[junction_id] = list(groups)
    b.meta.setdefault("signal_junction", {}).update({g: junction_id for g in groups})

    # -- areas -----------------------------------------------------------------------
    strips, outer_pts = [], []
    for a in arms:
        xy, h = a.mouth
        dist = float(np.linalg.norm(xy - center))
        strips.append(_frame_box(center, h, (0.0, dist), (-a.right_width_m, a.left_width_m)))
        n = _unit(h + math.pi / 2)
        outer_pts += [xy - (a.right_width_m + layouts.SIDEWALK_WIDTH_M) * n,
                      xy + (a.left_width_m + layouts.SIDEWALK_WIDTH_M) * n]
    conn_polys = [_lane_polygon(b.lanes[cid]) for cid in connectors.values()]
    box = shapely.union_all(strips + conn_polys)
    box = shapely.Polygon(curves.largest_polygon(box).exterior)  # no pin-holes between connectors
    b.add_area("intersection", f"intersection_{junction_id}", box)
    arm_meta: dict[str, Any] = {}
    surface = box.buffer(CROSSWALK_OVERHANG_M)
    for a in arms:
        xy, h = a.mouth
        dist = float(np.linalg.norm(xy - center))
        reach = a.right_width_m + a.left_width_m + 10.0
        far, near = dist - STOP_LINE_SETBACK_M, dist - STOP_LINE_SETBACK_M - layouts.CROSSWALK_WIDTH_M
        band = _frame_box(center, h, (near, far), (-reach, reach))
        cw_id = f"crosswalk_{junction_id}_{a.name}"
        b.add_area("crosswalk", cw_id, curves.largest_polygon(band.intersection(surface)))
        mid = center + 0.5 * (near + far) * _unit(h)
        n = _unit(h + math.pi / 2)
        axis_line = shapely.LineString([mid - reach * n, mid + reach * n]).intersection(b.crosswalks[cw_id])
        ends = shapely.get_coordinates(axis_line)[[0, -1]]  # curb to curb, across the arm
        b.meta.setdefault("crosswalk_axes", {})[cw_id] = ends.round(3).tolist()
        info: dict[str, Any] = dict(crosswalk=cw_id, mouth_distance_m=round(dist, 3),
                                    incoming=[r[-1] for r in a.incoming], outgoing=[r[0] for r in a.outgoing])
        if a.incoming:
            ends = [b.lanes[r[-1]] for r in a.incoming]
            pts = np.concatenate([[l.left_boundary[-1], l.right_boundary[-1]] for l in ends])
            lat = (pts - xy) @ n
            pa, pb = pts[np.argmin(lat)], pts[np.argmax(lat)]
            back = STOP_LINE_DEPTH_M * _unit(h)
            sl_id = f"stop_line_{junction_id}_{a.name}"
            b.add_area("stop_line", sl_id, shapely.Polygon([pa, pb, pb + back, pa + back]))
            info["stop_line"] = sl_id
        arm_meta[a.name] = info
    corners = shapely.MultiPoint(np.array(outer_pts)).convex_hull.difference(box)
    b.add_area("walkway", f"walkway_{junction_id}_corners", corners)
    b.meta.setdefault("junctions", {})[junction_id] = dict(
        center=center.round(3).tolist(), protected_left=protected_left, arms=arm_meta,
        signal_groups=list(groups))
    return connectors


def _arm_roads(b: layouts.MapBuilder, center: np.ndarray, specs: Sequence[tuple[str, float, int]],
               lane_width_m: float, speed_limit_mps: float, arm_length_m: float) -> list[Arm]:
    """Straight two-way arm roads, one per (name, outward heading, lanes per direction)."""
    dist = mouth_distances([h for _, h, _ in specs], [n * lane_width_m for _, _, n in specs])
    arms = []
    for (name, h, n), d in zip(specs, dist):
        start = center + d * _unit(h)
        road = layouts.add_road(b, f"{name}_arm", curves.chain(start, h, [("line", arm_length_m)]), n, n,
                                lane_width_m, speed_limit_mps)
        arms.append(Arm(name, road, at_start=True))
    return arms


def make_four_way(map_id: str, rng: np.random.Generator, lanes_ew: int | None = None,
                  lanes_ns: int | None = None, lane_width_m: float | None = None,
                  speed_limit_mps: float | None = None, protected_left: bool | None = None,
                  arm_length_m: float = ARM_LENGTH_M) -> layouts.Layout:
    """A signalised 4-way junction at the origin; east–west 1–3 lanes, north–south 1–2 each way.

    Routes ``{from}_to_{to}_{straight|left_turn|right_turn}``, e.g. ``north_to_east_left_turn``.
    """
    n_ew = int(layouts.param_or_draw(lanes_ew, lambda: rng.integers(1, 4)))
    n_ns = int(layouts.param_or_draw(lanes_ns, lambda: rng.integers(1, 3)))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, 11.0, 17.0)))
    protected = bool(layouts.param_or_draw(protected_left, lambda: rng.random() < 0.5))
    b = layouts.MapBuilder(map_id)
    specs = [(name, h, n_ew if name in ("east", "west") else n_ns) for name, h in COMPASS]
    arms = _arm_roads(b, np.zeros(2), specs, w, limit, arm_length_m)
    build_junction(b, "j0", np.zeros(2), arms, protected)
    return b.layout(dict(layout="four_way", lanes_ew=n_ew, lanes_ns=n_ns, lane_width_m=w,
                         speed_limit_mps=limit, protected_left=protected, arm_length_m=arm_length_m))


def make_t_junction(map_id: str, rng: np.random.Generator, lanes_main: int | None = None,
                    lanes_stem: int | None = None, lane_width_m: float | None = None,
                    speed_limit_mps: float | None = None, protected_left: bool | None = None,
                    arm_length_m: float = ARM_LENGTH_M) -> layouts.Layout:
    """A signalised T: an east–west through road and a stem to the south."""
    n_main = int(layouts.param_or_draw(lanes_main, lambda: rng.integers(1, 3)))
    n_stem = int(layouts.param_or_draw(lanes_stem, lambda: rng.integers(1, 3)))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, 11.0, 17.0)))
    protected = bool(layouts.param_or_draw(protected_left, lambda: rng.random() < 0.5))
    b = layouts.MapBuilder(map_id)
    specs = [("east", 0.0, n_main), ("west", math.pi, n_main), ("south", -math.pi / 2, n_stem)]
    arms = _arm_roads(b, np.zeros(2), specs, w, limit, arm_length_m)
    build_junction(b, "j0", np.zeros(2), arms, protected)
    return b.layout(dict(layout="t_junction", lanes_main=n_main, lanes_stem=n_stem, lane_width_m=w,
                         speed_limit_mps=limit, protected_left=protected, arm_length_m=arm_length_m))


def make_city_grid(map_id: str, rng: np.random.Generator, block_m: float | None = None,
                   lanes_rows: int | None = None, lanes_cols: int | None = None,
                   lane_width_m: float | None = None, speed_limit_mps: float | None = None,
                   stub_length_m: float = 80.0) -> layouts.Layout:
    """A 2x2 grid of 4-way junctions ``j{col}{row}`` ``block_m`` apart, with outer stubs.

    Rows (east–west roads ``r{row}_west|mid|east``) and columns (north–south roads
    ``c{col}_south|mid|north``). Routes: every junction movement ``j{c}{r}_{from}_to_{to}_*``
    and through routes ``row{r}_eastbound|westbound``, ``col{c}_northbound|southbound``.
    Each junction draws protected or permissive lefts.
    """
    block = float(layouts.param_or_draw(block_m, lambda: round(float(rng.uniform(130.0, 170.0)), 1)))
    n_r = int(layouts.param_or_draw(lanes_rows, lambda: rng.integers(1, 3)))
    n_c = int(layouts.param_or_draw(lanes_cols, lambda: rng.integers(1, 3)))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, 11.0, 15.0)))
    protected = {f"j{c}{r}": bool(rng.random() < 0.5) for c in range(2) for r in range(2)}
    d_ew, d_ns = mouth_distances([0.0, math.pi / 2], [n_r * w, n_c * w])
    b = layouts.MapBuilder(map_id)
    roads: dict[str, layouts.Road] = {}

    def road(name: str, start: tuple[float, float], h: float, length: float, n: int) -> None:
        roads[name] = layouts.add_road(b, name, curves.chain(np.array(start), h, [("line", length)]), n, n,
                                       w, limit)

    for r in range(2):
        y = r * block
        road(f"r{r}_west", (-d_ew, y), math.pi, stub_length_m, n_r)
        road(f"r{r}_mid", (d_ew, y), 0.0, block - 2 * d_ew, n_r)
        road(f"r{r}_east", (block + d_ew, y), 0.0, stub_length_m, n_r)
    for c in range(2):
        x = c * block
        road(f"c{c}_south", (x, -d_ns), -math.pi / 2, stub_length_m, n_c)
        road(f"c{c}_mid", (x, d_ns), math.pi / 2, block - 2 * d_ns, n_c)
        road(f"c{c}_north", (x, block + d_ns), math.pi / 2, stub_length_m, n_c)
    conn = {}
    for c, r in itertools.product(range(2), range(2)):
        jid = f"j{c}{r}"
        arms = [
            Arm("east", roads[f"r{r}_mid"] if c == 0 else roads[f"r{r}_east"], True),
            Arm("north", roads[f"c{c}_mid"] if r == 0 else roads[f"c{c}_north"], True),
            Arm("west", roads[f"r{r}_west"] if c == 0 else roads[f"r{r}_mid"], c == 0),
            Arm("south", roads[f"c{c}_south"] if r == 0 else roads[f"c{c}_mid"], r == 0),
        ]
        conn[jid] = build_junction(b, jid, np.array([c * block, r * block]), arms, protected[jid],
                                   route_prefix=f"{jid}_")
    for r in range(2):
        west, mid, east = (roads[f"r{r}_{p}"] for p in ("west", "mid", "east"))
        b.add_route(f"row{r}_eastbound", west.lane_route("b", 0) + [conn[f"j0{r}"][("west", "east", 0, 0)]]
                    + mid.lane_route("f", 0) + [conn[f"j1{r}"][("west", "east", 0, 0)]] + east.lane_route("f", 0))
        b.add_route(f"row{r}_westbound", east.lane_route("b", 0) + [conn[f"j1{r}"][("east", "west", 0, 0)]]
                    + mid.lane_route("b", 0) + [conn[f"j0{r}"][("east", "west", 0, 0)]] + west.lane_route("f", 0))
        if n_r >= 2:
            b.add_route(f"row{r}_lane_change_left", mid.lane_route("f", 1))
            b.add_route(f"row{r}_lane_change_left_start", mid.lane_route("f", 0))
    for c in range(2):
        south, mid, north = (roads[f"c{c}_{p}"] for p in ("south", "mid", "north"))
        b.add_route(f"col{c}_northbound", south.lane_route("b", 0) + [conn[f"j{c}0"][("south", "north", 0, 0)]]
                    + mid.lane_route("f", 0) + [conn[f"j{c}1"][("south", "north", 0, 0)]] + north.lane_route("f", 0))
        b.add_route(f"col{c}_southbound", north.lane_route("b", 0) + [conn[f"j{c}1"][("north", "south", 0, 0)]]
                    + mid.lane_route("b", 0) + [conn[f"j{c}0"][("north", "south", 0, 0)]] + south.lane_route("f", 0))
    return b.layout(dict(layout="city_grid", block_m=block, lanes_rows=n_r, lanes_cols=n_c, lane_width_m=w,
                         speed_limit_mps=limit, stub_length_m=stub_length_m, protected_left=protected))


# ------------------------------------------------------------------------- traffic lights


def traffic_light_cycle(layout: layouts.Layout, num_steps: int, dt: float, rng: np.random.Generator,
                        phase_offset_s: float | dict[str, float] | None = None,
                        green_s: float = DEFAULT_GREEN_S, yellow_s: float = DEFAULT_YELLOW_S,
                        all_red_s: float = DEFAULT_ALL_RED_S) -> dict[str, np.ndarray]:
    """Connector id -> (num_steps,) int8 `types.TrafficLight` codes for every signal group.

    Each junction runs its plan's groups in turn (green, yellow, all-red); the others are
    red. ``phase_offset_s`` is the time into the cycle at step 0: one value for every
    junction, a dict per junction id, or None (missing junctions too) for a uniform draw
    from ``rng`` in sorted junction order.
    """
    period = green_s + yellow_s + all_red_s
    t = np.arange(num_steps) * dt
    out: dict[str, np.ndarray] = {}
    for jid, plan in sorted(layout.meta.get("signal_plans", {}).items()):
        cycle = len(plan) * period
        if isinstance(phase_offset_s, dict) and jid in phase_offset_s:
            offset = float(phase_offset_s[jid])
        elif phase_offset_s is None or isinstance(phase_offset_s, dict):
            offset = float(rng.uniform(0.0, cycle))
        else:
            offset = float(phase_offset_s)
        tau = np.mod(t + offset, cycle)
        active = np.minimum((tau // period).astype(np.int64), len(plan) - 1)
        within = tau - active * period
        for i, group in enumerate(plan):
            state = np.full(num_steps, types.TrafficLight.RED, dtype=np.int8)
            on = active == i
            state[on & (within < green_s)] = types.TrafficLight.GREEN
            state[on & (within >= green_s) & (within < green_s + yellow_s)] = types.TrafficLight.YELLOW
            for cid in layout.signals[group]:
                out[cid] = state.copy()
    return out


def green_phase_offset(layout: layouts.Layout, group: str, at_time_s: float, green_elapsed_s: float = 0.0,
                       green_s: float = DEFAULT_GREEN_S, yellow_s: float = DEFAULT_YELLOW_S,
                       all_red_s: float = DEFAULT_ALL_RED_S) -> dict[str, float]:
    """{junction: offset} so that ``group`` has been green ``green_elapsed_s`` at ``at_time_s``.

    A negative ``green_elapsed_s`` makes the group turn green that much later (it is red
    before). Pass the result as ``traffic_light_cycle(..., phase_offset_s=...)``.
    """
    jid = layout.meta["signal_junction"][group]
    plan = layout.meta["signal_plans"][jid]
    period = green_s + yellow_s + all_red_s
    cycle = len(plan) * period
    return {jid: float(np.mod(plan.index(group) * period + green_elapsed_s - at_time_s, cycle))}


def conflicting_groups(layout: layouts.Layout) -> set[tuple[str, str]]:
    """Pairs (sorted) of signal groups at one junction whose connectors cross or merge.

    Two connectors conflict where their centrelines cross away from their ends or they
    enter the same exit lane from different approaches.
    """
    lanes = {l.lane_id: l for l in layout.map.lanes}
    out = set()
    for g1, g2 in itertools.combinations(sorted(layout.signals), 2):
        if layout.meta["signal_junction"][g1] != layout.meta["signal_junction"][g2]:
            continue
        if any(connectors_conflict(lanes[a], lanes[c]) for a in layout.signals[g1] for c in layout.signals[g2]):
            out.add((g1, g2))
    return out


def connectors_conflict(a: types.Lane, c: types.Lane) -> bool:
    """True where two connectors from different approach lanes cross or share an exit lane."""
    if a.predecessors == c.predecessors:
        return False  # same approach lane: they diverge
    if set(a.successors) & set(c.successors):
        return True
    hit = shapely.LineString(a.centerline).intersection(shapely.LineString(c.centerline))
    if hit.is_empty:
        return False
    ends = np.concatenate([a.centerline[[0, -1]], c.centerline[[0, -1]]])
    pts = shapely.get_coordinates(hit)
    return bool(np.any(np.min(np.linalg.norm(pts[:, None] - ends[None], axis=-1), axis=1)
                       > CONFLICT_ENDPOINT_RADIUS_M))
