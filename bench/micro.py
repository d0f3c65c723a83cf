"""Small per-call costs on one core, each the median of --repeats runs after a warm-up:

- `controller.track` (LQR + bicycle step) for B = 256 states, plans of 4 s at 0.1 s, 4 s at 0.2 s
  and 8 s at 0.1 s (ms per call; the median of --repeats loops of 50 calls);
- `pdm.PDMPlanner.plan` for B = 1 and B = 64 highway scenes of the ego and 8 vehicles (ms per call);
- `metrics.evaluate_episodes` for B = 64 random drives x 150 steps with up to 11 objects each (ms);
- `synthetic.layout_catalog` (every catalog map, seed 0): the first call in this process and the
  median after it (s; goal: < 2 s);
- `tasks.common.Progress.advance` between two progress lines (us per call, over 200 000 calls;
  goal: < 5 us, a rollout batch or a retrieved frame costs milliseconds).

`scorer.score_candidates` is `bench/q_score.py` (``--objects 8`` for 1024 x 40 x 8)."""

from __future__ import annotations

import argparse
import time

import numpy as np

import _common

_common.single_core()

from r2lpl.sim import controller, maps, metrics, pdm, runner, types  # noqa: E402
from r2lpl.sim import synthetic  # noqa: E402
from r2lpl.tasks import common  # noqa: E402

DT_S = 0.1  # [s] simulation step
LANE_WIDTH_M = 3.5
TRACK_BATCH = 256
TRACK_PLANS = {"4s_dt0p1": np.arange(1, 41) * 0.1, "4s_dt0p2": np.arange(1, 21) * 0.2,
               "8s_dt0p1": np.arange(1, 81) * 0.1}  # [s] plan times after now
TRACK_CALLS = 50  # calls per timed loop: one call is ~0.1 ms
PROGRESS_CALLS = 200_000
V = types.ObjectCategory


def track_ms(repeats: int) -> dict:
    """ms per `controller.track` call for B = 256 random headings and speeds along gently curving plans."""
    rng = np.random.default_rng(0)
    states = np.zeros((TRACK_BATCH, controller.NUM_STATES))
    states[:, controller.StateIndex.HEADING] = rng.uniform(-np.pi, np.pi, TRACK_BATCH)
    states[:, controller.StateIndex.VELOCITY] = rng.uniform(0.0, 15.0, TRACK_BATCH)
    out = {}
    for label, times in TRACK_PLANS.items():
        dist = states[:, controller.StateIndex.VELOCITY, None] * times  # [m]
        heading = states[:, controller.StateIndex.HEADING, None] + 0.01 * dist  # 0.01 rad/m
        plans = np.stack([dist * np.cos(heading), dist * np.sin(heading), heading], axis=-1)

        def loop() -> None:
            for _ in range(TRACK_CALLS):
                controller.track(states, plans, times, DT_S)

        out[f"track_b{TRACK_BATCH}_{label}_ms_per_call"] = 1e3 * _common.median_time(loop, repeats) / TRACK_CALLS
    return out


def pdm_ms(repeats: int) -> dict:
    """ms per PDM plan call at the first simulated step of B = 1 and 64 highway scenes (ego + 8)."""
    scen = [_common.highway_scenario(i, num_objects=9, num_steps=22, seed=1) for i in range(64)]
    road_maps = {"bench-road": maps.RoadMap(_common.highway_map())}
    out = {}
    for size in (1, 64):
        obs = runner.first_observation(runner.make_batch(scen[:size], road_maps))
        planner = pdm.PDMPlanner()
        out[f"pdm_plan_b{size}_ms_per_call"] = 1e3 * _common.median_time(lambda: planner.plan(obs), repeats)
    return out


def box_tracks(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length_m, width_m, valid: np.ndarray,
               dt: float) -> types.Trajectory:
    """(B, N, T) box-centre tracks from positions [m] and headings [rad]; velocity by finite differences."""
    size = lambda a: np.broadcast_to(np.asarray(a, dtype=np.float64)[..., None], x.shape).copy()  # noqa: E731
    return types.Trajectory(x, y, heading, np.gradient(x, dt, axis=-1), np.gradient(y, dt, axis=-1),
                            size(length_m), size(width_m), valid)


def random_episodes(rng: np.random.Generator, road: maps.RoadMap, batch: int, num_steps: int,
                    max_objects: int = 11) -> metrics.EpisodeInputs:
    """`batch` drives on `road`: the ego at a constant speed with a small yaw rate from one of three
    lanes, 1 to `max_objects` vehicles, pedestrians, bicycles or cones each (the rest invalid rows)
    entering within the first third, and an expert at another constant speed along the ego's lane."""
    t = DT_S * np.arange(num_steps)  # [s]
    v = rng.uniform(0.0, 14.0, (batch, 1))  # [m/s]
    heading = rng.uniform(-0.05, 0.05, (batch, 1)) * t  # [rad]
    step = lambda a: np.concatenate([np.zeros((batch, 1)), np.cumsum(a[:, :-1] * DT_S, 1)], 1)  # noqa: E731
    x = rng.uniform(0.0, 50.0, (batch, 1)) + step(v * np.cos(heading))
    y = rng.choice([0.0, LANE_WIDTH_M, 2 * LANE_WIDTH_M], (batch, 1)) + step(v * np.sin(heading))
    ones = np.ones((batch, 1, num_steps), bool)
    ego = box_tracks(x[:, None], y[:, None], heading[:, None], types.EGO.length_m, types.EGO.width_m, ones, DT_S)
    expert_x = x[:, :1] + rng.uniform(0.0, 14.0, (batch, 1)) * t
    expert = box_tracks(expert_x[:, None], np.broadcast_to(y[:, :1], x.shape)[:, None].copy(),
                        np.zeros((batch, 1, num_steps)), types.EGO.length_m, types.EGO.width_m, ones, DT_S)

    n = 1 + max_objects  # object 0: the ego's slot, ignored
    cats = rng.choice(np.array([V.VEHICLE, V.PEDESTRIAN, V.BICYCLE, V.TRAFFIC_CONE], np.int8), (batch, n))
    speed = np.where(cats == V.TRAFFIC_CONE, 0.0, rng.uniform(0.0, 14.0, (batch, n)))  # [m/s]
    oh = rng.choice([0.0, 0.0, np.pi, np.pi / 2], (batch, n))  # [rad]
    ox = x[:, :1, None] + rng.uniform(-20.0, 60.0, (batch, n, 1)) + (speed * np.cos(oh))[..., None] * t
    oy = rng.uniform(-3.0, 10.0, (batch, n, 1)) + (speed * np.sin(oh))[..., None] * t
    valid = t >= DT_S * rng.integers(0, num_steps // 3, (batch, n, 1))
    valid &= (np.arange(n) < 1 + rng.integers(1, max_objects + 1, (batch, 1)))[..., None]  # present objects
    valid[:, 0] = False
    cats = np.where(valid.any(-1), cats, V.GENERIC_OBJECT).astype(np.int8)
    cats[:, 0] = V.EGO
    agents = box_tracks(ox, np.broadcast_to(oy, ox.shape).copy(), np.broadcast_to(oh[..., None], ox.shape).copy(),
                        rng.uniform(0.5, 5.0, (batch, n)), rng.uniform(0.5, 2.2, (batch, n)), valid, DT_S)
    route = road.reference_path(["l0"])
    return metrics.EpisodeInputs(ego=ego, ego_speed=np.broadcast_to(v, (batch, num_steps)).copy(), ego_accel=None,
                                 agents=agents, categories=cats, expert=expert, maps=[road] * batch,
                                 routes=[route] * batch, dt=DT_S)


def straight_road(lanes: int = 3, speed_limit_mps: float = 15.0) -> maps.RoadMap:
    """Lanes l0, l1, l2 along +x at y = 0, 3.5, 7 m, x from -50 to 400 m."""
    x = np.linspace(-50.0, 400.0, 91)
    half = np.array([0.0, LANE_WIDTH_M / 2])
    out = [types.Lane(f"l{k}", "lane", "rb", c, c + half, c - half, LANE_WIDTH_M, speed_limit_mps)
           for k in range(lanes) for c in [np.stack([x, np.full_like(x, LANE_WIDTH_M * k)], 1)]]
    return maps.RoadMap(types.MapData("bench-straight", out))


def metrics_ms(repeats: int) -> dict:
    batch = random_episodes(np.random.default_rng(3), straight_road(), 64, 150)
    return {"evaluate_episodes_b64_t150_ms": 1e3 * _common.median_time(lambda: metrics.evaluate_episodes(batch),
                                                                        repeats)}


def catalog_s(repeats: int) -> dict:
    t0 = time.perf_counter()
    synthetic.layout_catalog(0)
    first = time.perf_counter() - t0
    return {"layout_catalog_first_s": first,
            "layout_catalog_s": _common.median_time(lambda: synthetic.layout_catalog(0), repeats, warmup=0)}


class _NoLines:
    """A logger that counts the lines it is given (none are expected: one line per hour)."""

    def __init__(self):
        self.lines = 0

    def info(self, fmt, *args):
        self.lines += 1


def progress_us(repeats: int) -> dict:
    log = _NoLines()
    p = common.Progress("bench", PROGRESS_CALLS * (repeats + 1), every_s=3600.0, log=log)

    def loop() -> None:
        for _ in range(PROGRESS_CALLS):
            p.advance()

    us = 1e6 * _common.median_time(loop, repeats) / PROGRESS_CALLS
    return {"progress_advance_us_per_call": us, "progress_lines": log.lines}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    figures: dict = {}
    for part in (track_ms, pdm_ms, metrics_ms, catalog_s, progress_us):
        got = part(args.repeats)
        for name, value in got.items():
            print(f"{name:<40} {value:10.4g}")
        figures.update({k: round(v, 4) if isinstance(v, float) else v for k, v in got.items()})
    _common.emit(figures)


if __name__ == "__main__":
    main()
