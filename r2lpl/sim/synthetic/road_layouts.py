"""The non-junction layouts (`layouts`' conventions): a straight road, a curved road of arcs
and clothoid spirals, a lane drop, an on-ramp merge, and a road with a pick-up/drop-off lay-by
and a car park. Each is ``(map_id, rng, **params) -> layouts.Layout``, built with
`layouts.MapBuilder` and `layouts.add_road`; junctions and the city are `intersections`'.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from r2lpl.sim.synthetic import curves, layouts

SPIRAL_LENGTH_M = 15.0  # clothoid transitions into and out of arcs
TAPER_LENGTH_M = 50.0  # lane drop / merge taper
MERGE_ACCEL_LENGTH_M = 60.0
RAMP_DX_M, RAMP_DY_M, RAMP_LEAD_M = 120.0, 20.0, 60.0  # ramp bend: chord and straight lead-in
LAYBY_SHIFT_LENGTH_M = 20.0  # entry/exit S-curves of the pick-up lay-by
LAYBY_BAY_LENGTH_M = 40.0
LAYBY_SPEED_LIMIT_MPS = 6.0
CARPARK_DEPTH_M = 18.0
STALL_WIDTH_M, STALL_DEPTH_M = 2.6, 5.5
PICKUP_SPOT_SPACING_M = 8.0


def make_straight_road(map_id: str, rng: np.random.Generator, lanes_per_direction: int | None = None,
                       lane_width_m: float | None = None, speed_limit_mps: float | None = None,
                       length_m: float = 400.0, sidewalks: bool | None = None) -> layouts.Layout:
    """A straight two-way road along +x with 1–4 lanes each way (highway or street)."""
    n = int(layouts.param_or_draw(lanes_per_direction, lambda: rng.integers(1, 5)))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, *layouts.SPEED_LIMIT_RANGE_MPS)))
    walk = bool(layouts.param_or_draw(sidewalks, lambda: limit < 20.0))
    b = layouts.MapBuilder(map_id)
    road = layouts.add_road(b, "main", curves.chain(np.zeros(2), 0.0, [("line", length_m)]), n, n, w, limit,
                    sidewalks="both" if walk else "none")
    layouts.add_direction_routes(b, road)
    return b.layout(dict(layout="straight_road", lanes_per_direction=n, lane_width_m=w,
                         speed_limit_mps=limit, length_m=length_m, sidewalks=walk))


def make_curved_road(map_id: str, rng: np.random.Generator, min_radius_m: float | None = None,
                     lanes_per_direction: int | None = None, lane_width_m: float | None = None,
                     speed_limit_mps: float | None = None, bend_deg: float | None = None,
                     s_curve_deg: float | None = None) -> layouts.Layout:
    """A two-way road: straight, a left bend, straight, an S-curve (right then left), straight.

    Arcs are entered and left through clothoids. Both bends are sized so the tightest lane
    (the curb lane on the inside) has centreline radius ``min_radius_m`` (15–40 m); route
    ``tight_curve`` is forward lane 0, which takes the S-curve's right arc at that radius.
    """
    r_min = float(layouts.param_or_draw(min_radius_m, lambda: round(float(rng.uniform(15.0, 40.0)), 1)))
    n = int(layouts.param_or_draw(lanes_per_direction, lambda: rng.integers(1, 3)))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, 8.0, 16.0)))
    bend = math.radians(float(layouts.param_or_draw(bend_deg, lambda: round(float(rng.uniform(70.0, 110.0)), 1))))
    s_turn = math.radians(float(layouts.param_or_draw(s_curve_deg, lambda: round(float(rng.uniform(45.0, 75.0)), 1))))
    r_ref = r_min + (n - 0.5) * w  # the inside curb lane sits (n - 0.5) lane widths inwards

    def turn(angle: float, sign: float) -> list[tuple]:
        k = sign / r_ref
        spiral = min(SPIRAL_LENGTH_M, 0.3 * angle * r_ref)  # two spirals turn k * spiral
        arc = angle - abs(k) * spiral
        return [("spiral", spiral, 0.0, k), ("arc", r_ref, sign * arc), ("spiral", spiral, k, 0.0)]

    segments = ([("line", 60.0)] + turn(bend, 1.0) + [("line", 40.0)] + turn(s_turn, -1.0)
                + turn(s_turn, 1.0) + [("line", 60.0)])
    b = layouts.MapBuilder(map_id)
    road = layouts.add_road(b, "curve", curves.chain(np.zeros(2), 0.0, segments), n, n, w, limit)
    for k in range(n):
        b.add_route(f"forward_lane{k}", road.lane_route("f", k))
        b.add_route(f"backward_lane{k}", road.lane_route("b", k))
    b.add_route("tight_curve", road.lane_route("f", 0))
    b.add_route("tight_curve_backward", road.lane_route("b", 0))
    if n >= 2:
        b.add_route("lane_change_left", road.lane_route("f", 1))
        b.add_route("lane_change_left_start", road.lane_route("f", 0))
    return b.layout(dict(layout="curved_road", lanes_per_direction=n, lane_width_m=w,
                         speed_limit_mps=limit, min_lane_radius_m=r_min, reference_radius_m=r_ref,
                         bend_deg=round(math.degrees(bend), 3), s_curve_deg=round(math.degrees(s_turn), 3)))


def _taper(b: layouts.MapBuilder, lane_id: str, start: tuple[np.ndarray, float], end: tuple[np.ndarray, float],
           width_m: float, limit_mps: float, roadblock_id: str) -> str:
    b.add_lane(lane_id, curves.bezier(start[0], start[1], end[0], end[1], reach_m=width_m), width_m, limit_mps,
               roadblock_id)
    return lane_id


def make_lane_drop(map_id: str, rng: np.random.Generator, lanes: int | None = None,
                   lane_width_m: float | None = None, speed_limit_mps: float | None = None) -> layouts.Layout:
    """A road whose curb lane ends: it tapers into lane 1, which is its successor.

    Route ``lane_drop`` drives the dropped lane into lane 1; ``main_straight`` stays on lane 1.
    """
    n = int(layouts.param_or_draw(lanes, lambda: rng.integers(2, 4)))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, 11.0, 25.0)))
    approach, downstream = 120.0, 160.0
    pieces = curves.chain(np.zeros(2), 0.0, [("line", approach), ("line", TAPER_LENGTH_M), ("line", downstream)])
    s = np.r_[0.0, np.cumsum([p.length for p in pieces])]
    taper_piece = int(np.argmin(np.abs(s - approach)))
    b = layouts.MapBuilder(map_id)
    road = layouts.add_road(b, "main", pieces, n, n, w, limit, sidewalks="none",
                    present=lambda d, k, p: not (d == "f" and k == 0 and p >= taper_piece))
    before = road.forward[0][taper_piece - 1]
    target = road.forward[1][taper_piece]
    taper = _taper(b, f"main_f0_{taper_piece:02d}", b.curves[before].end, b.curves[target].end, w, limit,
                   f"main_f_{taper_piece:02d}")
    road.forward[0][taper_piece] = taper
    b.link(before, taper)
    b.link(taper, road.forward[1][taper_piece + 1])
    b.set_neighbours(target, taper)
    b.add_route("lane_drop", road.lane_route("f", 0) + road.forward[1][taper_piece + 1:])
    b.add_route("main_straight", road.lane_route("f", 1))
    b.add_route("lane_change_left", road.lane_route("f", 1))
    b.add_route("lane_change_left_start", road.lane_route("f", 0)[:taper_piece])
    for k in range(n):
        b.add_route(f"backward_lane{k}", road.lane_route("b", k))
    b.meta["taper_lane"] = taper
    return b.layout(dict(layout="lane_drop", lanes=n, lane_width_m=w, speed_limit_mps=limit,
                         taper_start_m=approach, taper_length_m=TAPER_LENGTH_M))


def make_merge(map_id: str, rng: np.random.Generator, lanes: int | None = None,
               opposite_lanes: int | None = None, lane_width_m: float | None = None,
               speed_limit_mps: float | None = None) -> layouts.Layout:
    """An on-ramp joining a main road from the right: ramp, acceleration lane, taper.

    The acceleration lane runs beside main lane 0 (neighbours both ways) and tapers into it;
    the taper's successor is main lane 0. Routes: ``merge`` (ramp → main lane 0),
    ``main_straight`` (main lane 0, the lane merging traffic joins), ``forward_lane{k}``.
    """
    n = int(layouts.param_or_draw(lanes, lambda: rng.integers(1, 4)))
    m = int(layouts.param_or_draw(opposite_lanes, lambda: n))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, 18.0, 30.0)))
    ramp_limit = round(min(limit, max(12.0, 0.7 * limit)), 1)
    approach, downstream = 120.0, 150.0
    pieces = curves.chain(np.zeros(2), 0.0, [("line", approach), ("line", MERGE_ACCEL_LENGTH_M),
                                      ("line", TAPER_LENGTH_M), ("line", downstream)])
    s = np.r_[0.0, np.cumsum([p.length for p in pieces])]
    accel_piece = int(np.argmin(np.abs(s - approach)))
    b = layouts.MapBuilder(map_id)
    main = layouts.add_road(b, "main", pieces, n, m, w, limit, sidewalks="none")
    accel_curve = pieces[accel_piece].offset(main.forward_offset_m(0) - w)
    b.add_lane("ramp_accel", accel_curve, w, limit, f"main_f_{accel_piece:02d}")
    b.set_neighbours(main.forward[0][accel_piece], "ramp_accel")
    taper = _taper(b, "ramp_taper", accel_curve.end, b.curves[main.forward[0][accel_piece + 1]].end, w,
                   limit, f"main_f_{accel_piece + 1:02d}")
    b.link("ramp_accel", taper)
    b.link(taper, main.forward[0][accel_piece + 2])
    b.set_neighbours(main.forward[0][accel_piece + 1], taper)
    # the ramp: a straight lead-in, then a near-circular Bézier that arrives parallel
    p_end, _ = accel_curve.start
    p_bend = p_end - np.array([RAMP_DX_M, RAMP_DY_M])
    lead_heading = 2.0 * math.atan2(RAMP_DY_M, RAMP_DX_M)
    lead_start = p_bend - RAMP_LEAD_M * np.array([math.cos(lead_heading), math.sin(lead_heading)])
    lead = curves.clothoid(lead_start, lead_heading, RAMP_LEAD_M, 0.0)
    ramp = layouts.add_road(b, "ramp", [lead, curves.bezier(lead.end[0], lead.end[1], p_end, 0.0, reach_m=w)], 1, 0, w,
                    ramp_limit, sidewalks="none")
    b.link(ramp.forward[0][-1], "ramp_accel")
    b.add_route("merge", ramp.lane_route("f", 0) + ["ramp_accel", taper]
                + main.lane_route("f", 0)[accel_piece + 2:])
    b.add_route("main_straight", main.lane_route("f", 0))
    for k in range(n):
        b.add_route(f"forward_lane{k}", main.lane_route("f", k))
    for k in range(m):
        b.add_route(f"backward_lane{k}", main.lane_route("b", k))
    if n >= 2:
        b.add_route("lane_change_left", main.lane_route("f", 1))
        b.add_route("lane_change_left_start", main.lane_route("f", 0))
    b.meta.update(accel_lane="ramp_accel", taper_lane=taper)
    return b.layout(dict(layout="merge", lanes=n, opposite_lanes=m, lane_width_m=w, speed_limit_mps=limit,
                         ramp_speed_limit_mps=ramp_limit, accel_start_m=approach,
                         accel_length_m=MERGE_ACCEL_LENGTH_M, taper_length_m=TAPER_LENGTH_M))


def make_pickup_dropoff(map_id: str, rng: np.random.Generator, lanes_per_direction: int | None = None,
                        lane_width_m: float | None = None, speed_limit_mps: float | None = None) -> layouts.Layout:
    """A street with a lay-by and a car park on its right, and a mid-block crosswalk after it.

    The lay-by forks off forward lane 0 (entry S-curve), runs beside the car park (bay) and
    rejoins lane 0 (exit S-curve). Routes: ``pickup_dropoff`` (through the lay-by),
    ``main_straight`` (lane 0 past it). ``meta["pickup_spots"]`` are stopping poses on the
    bay, ``meta["parking_stalls"]`` stall centres and headings in the car park.
    """
    n = int(layouts.param_or_draw(lanes_per_direction, lambda: rng.integers(1, 3)))
    w = float(layouts.param_or_draw(lane_width_m, lambda: layouts.draw_lane_width(rng)))
    limit = float(layouts.param_or_draw(speed_limit_mps, lambda: layouts.draw_speed_limit(rng, 8.0, 15.0)))
    x_fork = 100.0
    layby_len = 2 * LAYBY_SHIFT_LENGTH_M + LAYBY_BAY_LENGTH_M
    pieces = curves.chain(np.zeros(2), 0.0, [("line", x_fork), ("line", layby_len), ("line", 100.0)],
                   max_piece_m=layby_len)
    s = np.r_[0.0, np.cumsum([p.length for p in pieces])]
    p_fork = int(np.argmin(np.abs(s - x_fork)))
    b = layouts.MapBuilder(map_id)
    road = layouts.add_road(b, "main", pieces, n, n, w, limit, sidewalks="left")
    bay_y = road.forward_offset_m(0) - w
    lay_limit = min(limit, LAYBY_SPEED_LIMIT_MPS)
    a0 = b.curves[road.forward[0][p_fork - 1]].end
    bay = curves.clothoid(np.array([x_fork + LAYBY_SHIFT_LENGTH_M, bay_y]), 0.0, LAYBY_BAY_LENGTH_M, 0.0)
    a3 = b.curves[road.forward[0][p_fork]].end
    b.add_lane("layby_entry", curves.bezier(a0[0], a0[1], bay.xy[0], 0.0, reach_m=w), w, lay_limit, "layby_entry")
    b.add_lane("layby_bay", bay, w, lay_limit, "layby_bay")
    b.add_lane("layby_exit", curves.bezier(bay.xy[-1], 0.0, a3[0], a3[1], reach_m=w), w, lay_limit, "layby_exit")
    b.link(road.forward[0][p_fork - 1], "layby_entry")
    b.link("layby_entry", "layby_bay")
    b.link("layby_bay", "layby_exit")
    b.link("layby_exit", road.forward[0][p_fork + 1])
    top = bay_y - 0.5 * w  # the bay's right edge is the car park's near side
    x0, x1 = x_fork + LAYBY_SHIFT_LENGTH_M - 5.0, x_fork + LAYBY_SHIFT_LENGTH_M + LAYBY_BAY_LENGTH_M + 5.0
    carpark = shapely.box(x0, top - CARPARK_DEPTH_M, x1, top)
    b.add_area("carpark", "carpark_0", carpark)
    stalls = []
    for i in range(int((x1 - x0) // STALL_WIDTH_M)):
        cx = x0 + (i + 0.5) * STALL_WIDTH_M
        stalls.append(dict(id=f"stall_{i}", x=round(cx, 3), y=round(top - CARPARK_DEPTH_M + 0.5 * STALL_DEPTH_M, 3),
                           heading=round(math.pi / 2, 6)))
    spots = [dict(id=f"spot_{i}", x=round(float(bay.xy[0, 0] + d), 3), y=round(bay_y, 3), heading=0.0)
             for i, d in enumerate(np.arange(0.5 * PICKUP_SPOT_SPACING_M, LAYBY_BAY_LENGTH_M,
                                             PICKUP_SPOT_SPACING_M))]
    ref = road.reference
    right_walk = curves.strip_polygon(ref, road.right_edge_m, road.right_edge_m - layouts.SIDEWALK_WIDTH_M)
    layby = shapely.union_all([shapely.Polygon(np.concatenate([b.lanes[i].left_boundary, b.lanes[i].right_boundary[::-1]]))
                               for i in ("layby_entry", "layby_bay", "layby_exit")] + [carpark])
    b.add_area("walkway", "walkway_main_right", right_walk.difference(layby.buffer(0.01)))
    b.add_area("walkway", "walkway_carpark",
               shapely.box(x0, top - CARPARK_DEPTH_M - layouts.SIDEWALK_WIDTH_M, x1, top - CARPARK_DEPTH_M))
    cw = layouts.crosswalk_across(b, "crosswalk_midblock", road, s[p_fork + 1] + 25.0)
    layouts.add_direction_routes(b, road)
    b.add_route("pickup_dropoff", road.lane_route("f", 0)[:p_fork] + ["layby_entry", "layby_bay", "layby_exit"]
                + road.lane_route("f", 0)[p_fork + 1:])
    b.meta.update(parking_stalls=stalls, pickup_spots=spots, carpark="carpark_0", crosswalk=cw,
                  layby_lanes=["layby_entry", "layby_bay", "layby_exit"])
    return b.layout(dict(layout="pickup_dropoff", lanes_per_direction=n, lane_width_m=w,
                         speed_limit_mps=limit, layby_start_m=x_fork, layby_length_m=layby_len))
