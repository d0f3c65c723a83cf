"""AnchorPlanner cost per preset on one CPU thread: parameters, forward milliseconds for a batch
of 64 scenes (median of --repeats after a warm-up; goal for `cpu`: <= 100 ms), FLOPs per scene
(torch.utils.flop_counter: matmuls and attention, elementwise ops not counted) and the achieved
FLOP/s against this machine's peak, measured as a 2048^3 fp32 matmul on one thread.

Scenes: 64 highway scenarios with 50 vehicles each (bench/_common.py), features built by
r2lpl.model.features from the runner's own first observation."""

from __future__ import annotations

import argparse
import statistics
import time

import _common

_common.single_core()

import torch  # noqa: E402
from torch.utils import flop_counter  # noqa: E402

from r2lpl.model import features, planner  # noqa: E402
from r2lpl.sim import maps, planners, runner  # noqa: E402

PEAK_N = 2048  # matmul size for the peak: large enough to run at the BLAS kernel's speed


def peak_flops(repeats: int = 5) -> float:
    """FLOP/s of one fp32 (N, N) @ (N, N) matmul on one thread (median)."""
    a, b = torch.randn(PEAK_N, PEAK_N), torch.randn(PEAK_N, PEAK_N)
    s = _common.median_time(lambda: a @ b, repeats, warmup=2)
    return 2.0 * PEAK_N ** 3 / s


def first_observation(batch_size: int) -> planners.Observation:
    """The runner's observation at the first simulated step of `batch_size` highway scenes."""
    scen = [_common.highway_scenario(i, num_steps=22) for i in range(batch_size)]
    road_maps = {"bench-road": maps.RoadMap(_common.highway_map())}
    return runner.first_observation(runner.make_batch(scen, road_maps))


def bench_preset(name: str, obs: planners.Observation, repeats: int) -> dict:
    cfg = planner.PlannerConfig.preset(name)
    feats_np = features.build_features(obs, cfg.features)
    feat_ms = _common.median_time(lambda: features.build_features(obs, cfg.features), 3) * 1e3
    feats = feats_np.to_torch()
    torch.manual_seed(0)
    model = planner.AnchorPlanner(cfg, 0.1 * torch.randn(cfg.num_anchors, 20, 3)).eval()
    b = feats.batch_size
    with torch.no_grad():
        with flop_counter.FlopCounterMode(display=False) as fc:
            model(feats)
        flops = fc.get_total_flops() / b
        # the FLOP-counting pass above was the warm-up; time wall clock and the thread's CPU time
        # (the latter shows what preemption by other processes on a shared host added)
        wall, cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            model(feats)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    s = statistics.median(wall)
    return {"params": model.num_params(), "ms_per_batch64": s * 1e3, "flops_per_scene": flops,
            "thread_cpu_ms_per_batch64": statistics.median(cpu) * 1e3,
            "achieved_flops": flops * b / s, "features_ms_per_batch64": feat_ms}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=9, help="timed forwards of the cpu preset")
    ap.add_argument("--paper-repeats", type=int, default=1, help="timed forwards of the paper preset")
    ap.add_argument("--presets", default="cpu,paper", help="comma-separated presets to time (the paper "
                    "preset's forward takes minutes on a shared core)")
    args = ap.parse_args()
    presets = args.presets.split(",")
    torch.set_num_threads(1)
    peak = peak_flops()
    print(f"peak: {peak / 1e9:.1f} GFLOP/s (fp32 {PEAK_N}^3 matmul, 1 thread)")
    obs = first_observation(args.batch)
    out = {}
    for name, reps in (("cpu", args.repeats), ("paper", args.paper_repeats)):
        if name not in presets:
            continue
        r = bench_preset(name, obs, reps)
        out[name] = r
        print(f"{name}: {r['params'] / 1e6:.2f} M params, {r['ms_per_batch64']:.1f} ms / batch of {args.batch} "
              f"(median of {reps}; thread CPU time {r['thread_cpu_ms_per_batch64']:.1f} ms), {r['flops_per_scene'] / 1e9:.3f} GFLOP / scene, "
              f"{r['achieved_flops'] / 1e9:.1f} GFLOP/s = {100 * r['achieved_flops'] / peak:.0f}% of peak; "
              f"features {r['features_ms_per_batch64']:.1f} ms / batch")
    _common.emit({
        **{f"{k}_ms_per_batch64": round(v["ms_per_batch64"], 1) for k, v in out.items()},
        "thread_cpu_ms_per_batch64": {k: round(v["thread_cpu_ms_per_batch64"], 1) for k, v in out.items()},
        "params": {k: v["params"] for k, v in out.items()},
        "flops": {k: round(v["flops_per_scene"]) for k, v in out.items()},
        "achieved_fraction_of_peak": {k: round(v["achieved_flops"] / peak, 3) for k, v in out.items()},
        "features_ms_per_batch64": {k: round(v["features_ms_per_batch64"], 1) for k, v in out.items()},
        "peak_gflops_1thread": round(peak / 1e9, 1),
        "batch": args.batch,
    })


if __name__ == "__main__":
    main()
