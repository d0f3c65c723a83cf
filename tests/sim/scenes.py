"""Tiny scenarios built in code for the sim tests (no files needed)."""

from __future__ import annotations

import numpy as np

from r2lpl.sim import types


def straight_map(map_id: str = "straight", length_m: float = 300.0, lanes: int = 2,
                 lane_width_m: float = 3.5, speed_limit_mps: float | None = 15.0) -> types.MapData:
    """A straight road along +x with `lanes` same-direction lanes, lane 0 at y = 0."""
    x = np.linspace(0.0, length_m, int(length_m // 5) + 1)
    out = []
    for k in range(lanes):
        c = np.stack([x, np.full_like(x, k * lane_width_m)], 1)
        half = np.array([0.0, lane_width_m / 2])
        out.append(types.Lane(
            lane_id=f"lane{k}", kind="lane", roadblock_id="rb0", centerline=c,
            left_boundary=c + half, right_boundary=c - half, width=lane_width_m,
            speed_limit=speed_limit_mps,
            left_neighbor=f"lane{k + 1}" if k + 1 < lanes else None,
            right_neighbor=f"lane{k - 1}" if k > 0 else None))
    return types.MapData(map_id, out)


def straight_scenario(scenario_id: str = "s0", speed_mps: float = 10.0, num_steps: int = 171,
                      current_step: int = 20, map_id: str = "straight", dt: float = 0.1,
                      others: list[dict] | None = None) -> types.Scenario:
    """Ego drives lane0 at constant speed from x = 20; `others` are extra tracks.

    Each entry of `others`: dict(x, y, heading=0, speed=0, length=4.5, width=2.0,
    category=VEHICLE) for a constant-velocity object valid at every step.
    """
    others = others or []
    n = 1 + len(others)
    tr = types.Trajectory.zeros((n, num_steps))
    t = np.arange(num_steps) * dt
    specs = [dict(x=20.0, y=0.0, speed=speed_mps, length=types.EGO.length_m,
                  width=types.EGO.width_m)] + others
    cats = [types.ObjectCategory.EGO]
    for i, o in enumerate(specs):
        h = o.get("heading", 0.0)
        v = o.get("speed", 0.0)
        tr.x[i] = o["x"] + v * np.cos(h) * t
        tr.y[i] = o["y"] + v * np.sin(h) * t
        tr.heading[i] = h
        tr.vx[i] = v * np.cos(h)
        tr.vy[i] = v * np.sin(h)
        tr.length[i] = o.get("length", 4.5)
        tr.width[i] = o.get("width", 2.0)
        tr.valid[i] = True
        if i:
            cats.append(o.get("category", types.ObjectCategory.VEHICLE))
    return types.Scenario(
        scenario_id=scenario_id, scenario_type="following_lane_with_lead", map_id=map_id, dt=dt,
        num_steps=num_steps, current_step=current_step, route_lane_ids=["lane0"],
        track_ids=["ego"] + [f"obj{i}" for i in range(1, n)],
        categories=np.array(cats, dtype=np.int8), tracks=tr, source="synthetic", split="test",
        seed=0, metadata={"made_by": "tests"})


def straight_set(num: int = 2) -> types.ScenarioSet:
    scen = [straight_scenario(f"s{i}", speed_mps=8.0 + i,
                              others=[dict(x=60.0 + 5 * i, y=3.5, speed=9.0)]) for i in range(num)]
    scen[0].traffic_lights = {"lane1": np.full(scen[0].num_steps, types.TrafficLight.GREEN, np.int8)}
    return types.ScenarioSet(scen, {"straight": straight_map()})
