"""Milliseconds per `scorer.score_candidates` call: 1024 candidates x 40 steps against 50 objects
on a curved three-lane road, one core (goal: <= 50 ms). Median of --repeats runs after a warm-up."""

from __future__ import annotations

import argparse
import time

import numpy as np

import _common

_common.single_core()

from r2lpl.sim import maps, scorer, types  # noqa: E402

LANE_WIDTH_M = 3.5


def curved_road(lanes: int = 3) -> types.MapData:
    """Three lanes: 120 m straight, a 60 deg left arc of radius 80 m, 150 m straight."""
    straight = np.stack([np.linspace(0.0, 120.0, 25), np.zeros(25)], 1)
    a = np.linspace(0.0, np.pi / 3, 40)[1:]
    arc = np.stack([120.0 + 80.0 * np.sin(a), 80.0 * (1 - np.cos(a))], 1)
    end = arc[-1] + np.linspace(0.0, 150.0, 31)[1:, None] * np.array([np.cos(np.pi / 3), np.sin(np.pi / 3)])
    centre = np.concatenate([straight, arc, end])
    d = np.gradient(centre, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1)[:, None]
    out = []
    for k in range(lanes):
        c = centre + normal * LANE_WIDTH_M * k
        out.append(types.Lane(f"l{k}", "lane", "rb", c, c + normal * LANE_WIDTH_M / 2, c - normal * LANE_WIDTH_M / 2,
                              LANE_WIDTH_M, 15.0, left_neighbor=f"l{k + 1}" if k + 1 < lanes else None,
                              right_neighbor=f"l{k - 1}" if k else None))
    return types.MapData("bench-curve", out)


def objects_on_lanes(road: maps.RoadMap, num: int, times: np.ndarray, ego_s: float, seed: int
                     ) -> tuple[types.Trajectory, np.ndarray]:
    """num objects (the first 45 vehicles moving along the lanes, then parked cones on lane 0's
    edge), each following its lane centreline at constant speed over `times`."""
    rng = np.random.default_rng(seed)
    tr = types.Trajectory.zeros((num, len(times)))
    cats = np.full(num, types.ObjectCategory.VEHICLE, dtype=np.int8)
    paths = [road.reference_path([f"l{k}"]) for k in range(3)]
    for i in range(num):
        vehicle = i < num - 5
        lane = rng.integers(0, 3) if vehicle else 0
        speed = rng.uniform(4.0, 14.0) if vehicle else 0.0
        s = ego_s + rng.uniform(-60.0, 120.0) + speed * times
        xy, h = paths[lane].interpolate(s)
        if not vehicle:  # a cone on the right edge of lane 0
            xy = xy + 1.4 * np.stack([np.sin(h), -np.cos(h)], -1)
            cats[i] = types.ObjectCategory.TRAFFIC_CONE
        tr.x[i], tr.y[i], tr.heading[i] = xy[:, 0], xy[:, 1], h
        tr.vx[i], tr.vy[i] = speed * np.cos(h), speed * np.sin(h)
        tr.length[i], tr.width[i] = (4.6, 1.9) if vehicle else (0.5, 0.5)
        tr.valid[i] = True
    return tr, cats


def candidates(route: maps.ReferencePath, s0: float, v0: float, num: int, steps: int, dt: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """num rear-axle candidates (C, T, 3) and speeds (C, T): target speeds x lateral offsets."""
    t = dt * np.arange(1, steps + 1)
    n_speed, n_lat = 32, num // 32
    target_v = np.repeat(np.linspace(0.0, 16.0, n_speed), n_lat)  # (C,)
    target_lat = np.tile(np.linspace(-2.0 * LANE_WIDTH_M, 2.0 * LANE_WIDTH_M, n_lat), n_speed)
    blend = np.clip(t / 3.0, 0.0, 1.0)  # reach the target in 3 s
    speed = v0 + (target_v[:, None] - v0) * blend[None]
    s = s0 + np.cumsum(speed * dt, axis=1)
    lat = target_lat[:, None] * (3 * blend**2 - 2 * blend**3)[None]
    xy, h = route.interpolate(s)
    normal = np.stack([-np.sin(h), np.cos(h)], -1)
    xy = xy + lat[..., None] * normal
    dlat = np.gradient(lat, dt, axis=1)
    heading = h + np.arctan2(dlat, np.maximum(speed, 0.1))
    return np.concatenate([xy, heading[..., None]], -1), speed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--objects", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    dt = 0.1
    road = maps.RoadMap(curved_road())
    route = road.reference_path(["l1"])
    ego_s, v0 = 100.0, 10.0
    times = dt * np.arange(1, args.steps + 1)
    agents, cats = objects_on_lanes(road, args.objects, times, ego_s, seed=0)
    poses, speed = candidates(route, ego_s, v0, args.candidates, args.steps, dt)

    def call() -> scorer.ScoreResult:
        return scorer.score_candidates(poses, speed, agents, cats, road, route)

    result = call()  # warm-up (builds the map's metric grid)
    seconds = _common.median_time(call, args.repeats, warmup=1)
    cpu = []  # CPU time per call: the same work without the waits of a shared machine
    for _ in range(args.repeats):
        t0 = time.process_time()
        call()
        cpu.append(time.process_time() - t0)
    ms = 1e3 * seconds
    print(f"{'candidates':>10} {'steps':>6} {'objects':>8} {'ms/call':>9} {'cpu ms':>7} {'us/cand-step':>13} "
          f"{'feasible':>9} {'best Q':>7}")
    print(f"{args.candidates:>10} {args.steps:>6} {args.objects:>8} {ms:9.1f} {1e3 * np.median(cpu):7.1f} "
          f"{1e3 * ms / (args.candidates * args.steps):13.2f} {np.mean(result.q > 0):9.2f} {result.q.max():7.3f}")
    for name, value in result.components.items():
        print(f"  mean {name:<22} {value.mean():.3f}")
    _common.emit({"ms_per_call": round(ms, 2), "cpu_ms_per_call": round(1e3 * float(np.median(cpu)), 2),
                  "candidates": args.candidates, "steps": args.steps,
                  "objects": args.objects})


if __name__ == "__main__":
    main()
