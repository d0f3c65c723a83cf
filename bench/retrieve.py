"""Retrieved frames per second on one core (METHOD.md §5, goal >= 20 frames/s per core), K = 1024.

Mined states come from real rollouts: the constant-velocity planner drives highway scenes
(bench/_common.py: 50 vehicles on three lanes) closed loop (NR, lqr), `tasks.mine` mines them,
and `tasks.retrieve.retrieve_target` runs at up to --frames of the mined steps. The anchor
library is a deterministic synthetic fan of 1024 anchors (initial speed x acceleration x yaw
rate, + stop): a k-means library needs the synthetic world's maps, minutes to build here.

Per frame and stage: preselect, simulate (the 4 s tracker rollout of the preselected anchors),
score (Q), signals (c^ref, c^E, y, top 256). Both rollout controllers are timed: "lqr" (the
default: "feasible" = feasible under the tracker, as the method's code scores) and "none" (the
anchors scored as planned). Wall and CPU seconds; the machine may be shared.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import _common

_common.single_core()

from r2lpl.model import anchors  # noqa: E402
from r2lpl.sim import maps, runner, scorer  # noqa: E402
from r2lpl.sim import registry
from r2lpl.tasks import mine, retrieve, retrieve_rollout  # noqa: E402


def fan_library(k: int = 1024) -> anchors.AnchorLibrary:
    """Stop + (k - 1) anchors: 11 initial speeds x 3 accelerations x 31 yaw rates (denser near
    straight), integrated at 0.2 s; speeds never go below zero."""
    t = anchors.ANCHOR_TIMES_S
    speeds = np.linspace(0.0, 15.0, 11)
    accels = np.array([-2.0, 0.0, 1.5])
    u = np.linspace(-1.0, 1.0, 31)
    yaw_rates = 0.5 * np.sinh(3.0 * u) / np.sinh(3.0)  # [rad/s]
    v0, a, w = (g.reshape(-1) for g in np.meshgrid(speeds, accels, yaw_rates, indexing="ij"))
    v0, a, w = v0[:k - 1], a[:k - 1], w[:k - 1]
    v = np.maximum(v0[:, None] + a[:, None] * t[None], 0.0)  # (A, 20)
    h = w[:, None] * t[None]
    ds = v * anchors.ANCHOR_DT_S
    x, y = np.cumsum(ds * np.cos(h), 1), np.cumsum(ds * np.sin(h), 1)
    moving = np.stack([x, y, h], -1)
    poses = np.concatenate([np.zeros((1, 20, 3)), moving])
    return anchors.AnchorLibrary.create(poses, 0, {"k": int(len(poses)), "source": "bench-fan"})


def mined_states(num_scenarios: int, num_frames: int) -> tuple[runner.SimulationResult, np.ndarray, np.ndarray]:
    road = {"bench-road": maps.RoadMap(_common.highway_map())}
    scen = [_common.highway_scenario(i) for i in range(num_scenarios)]
    batch = runner.make_batch(scen, road)
    result = runner.simulate(batch, registry.make_planner("constant-velocity"), runner.SimConfig())
    _, frames = mine.mine_rollouts(result)
    pick = np.linspace(0, len(frames) - 1, min(num_frames, len(frames))).round().astype(int)
    print(f"mined {len(frames)} frames in {num_scenarios} rollouts "
          f"({int((frames.first_failure < batch.num_steps).sum())} failed); retrieving at {len(pick)}")
    return result, frames.row[pick], frames.step[pick]


def run(result, rows, steps, library, controller: str) -> dict:
    cfg = retrieve.RetrievalConfig(controller=controller)
    scenes = [retrieve_rollout.restore_scene(result.batch, s, result.ego_states[r, s], row=r) for r, s in zip(rows, steps)]
    retrieve.retrieve_target(scenes[0], library, cfg)  # warm-up: map grids, caches
    timings: dict[str, float] = {}
    wall0, cpu0 = time.perf_counter(), time.process_time()
    outcomes = [retrieve.retrieve_target(sc, library, cfg, timings) for sc in scenes]
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    # the rollout alone, on the same preselected anchors, splits "score" into simulate + Q
    sim_s, num_cand = 0.0, []
    for sc in scenes:
        amap = anchors.to_map_frame(library.poses, sc.ego_state[:3])
        ids = retrieve.preselect_anchors(amap, sc.route, sc.road_map, library.stop_index, cfg)
        num_cand.append(len(ids))
        t0 = time.perf_counter()
        scorer.rollout_candidates(sc.ego_state, amap[ids], library.times_s, 40, 0.1, controller)
        sim_s += time.perf_counter() - t0
    n = len(scenes)
    counts = retrieve_rollout.count_outcomes(outcomes)
    ms = {k: 1e3 * v / n for k, v in timings.items()}
    ms["simulate"] = 1e3 * sim_s / n
    ms["q"] = ms["score"] - ms["simulate"]
    return {"frames_per_s": n / wall, "cpu_frames_per_s": n / cpu, "ms": ms,
            "candidates": float(np.mean(num_cand)), "max_candidates": int(np.max(num_cand)),
            "retrieved": counts.retrieved, "unrecoverable": sum(counts.unrecoverable.values()),
            "by_class": counts.by_class, "outcomes": outcomes}


def agreement(a: list, b: list) -> tuple[float, float]:
    """Over frames both retrieve: the share with the same teacher anchor, and the mean |y* difference|."""
    pairs = [(x, y) for x, y in zip(a, b) if isinstance(x, retrieve.RetrievedTarget) and isinstance(y, retrieve.RetrievedTarget)]
    if not pairs:
        return float("nan"), float("nan")
    same = np.mean([x.teacher == y.teacher for x, y in pairs])
    return float(same), float(np.mean([abs(x.best_score - y.best_score) for x, y in pairs]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", type=int, default=8)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--controllers", default=",".join(retrieve.CONTROLLERS),
                    help="comma-separated rollout controllers to time (the default one always runs)")
    args = ap.parse_args()
    wanted = args.controllers.split(",")
    library = fan_library()
    result, rows, steps = mined_states(args.scenarios, args.frames)
    figures = {}
    print(f"{'controller':>10} {'frames/s':>9} {'cpu f/s':>8} {'cand':>6} {'preselect':>10} {'simulate':>9} "
          f"{'Q':>7} {'signals':>8} {'retrieved':>9} {'lost':>5}  classes")
    default = retrieve.RetrievalConfig().controller
    runs = {}
    for controller in (default, *(c for c in retrieve.CONTROLLERS if c != default and c in wanted)):
        r = runs[controller] = run(result, rows, steps, library, controller)
        m = r["ms"]
        print(f"{controller:>10} {r['frames_per_s']:9.1f} {r['cpu_frames_per_s']:8.1f} {r['candidates']:6.0f} "
              f"{m['preselect']:8.1f}ms {m['simulate']:7.1f}ms {m['q']:5.1f}ms {m['signals']:6.1f}ms "
              f"{r['retrieved']:>9} {r['unrecoverable']:>5}  {r['by_class']}")
        suffix = "" if controller == default else "_" + controller.replace("-", "_")
        figures[f"frames_per_s{suffix}"] = round(r["frames_per_s"], 2)
        figures[f"cpu_frames_per_s{suffix}"] = round(r["cpu_frames_per_s"], 2)
        for k in ("preselect", "simulate", "q", "signals"):
            figures[f"{k}_ms{suffix}"] = round(m[k], 2)
        figures[f"candidates{suffix}"] = round(r["candidates"], 1)
    for other in ("lqr", "lqr-batch"):
        if other != default and other in runs:
            same, dy = agreement(runs[default]["outcomes"], runs[other]["outcomes"])
            print(f"{default} vs {other}: same teacher anchor at {100 * same:.0f} % of the frames both retrieve, "
                  f"mean |y* difference| {dy:.3f}")
            figures[f"same_teacher_vs_{other.replace('-', '_')}"] = round(same, 3)
    figures.update({"k": library.size, "frames": len(rows), "goal_frames_per_s": 20, "controller": default})
    _common.emit(figures)


if __name__ == "__main__":
    main()
