"""Scenario-steps per second of the closed-loop runner: log-replay planner, lqr controller,
all metrics, at batch 1 and batch 256 on one core (DESIGN.md: >= 50 000 at batch 256)."""

from __future__ import annotations

import argparse

import _common

_common.single_core()

from r2lpl.sim import maps, runner  # noqa: E402
from r2lpl.sim import registry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--objects", type=int, default=50)
    args = ap.parse_args()
    road = {"bench-road": maps.RoadMap(_common.highway_map())}
    scenarios = [_common.highway_scenario(i, args.objects) for i in range(args.batch)]
    cfg = runner.SimConfig(controller="lqr", agents="log")
    planner = registry.make_planner("log-replay")
    steps_per_scenario = scenarios[0].num_steps - scenarios[0].current_step - 1

    def run(batch_scenarios):
        batch = runner.make_batch(batch_scenarios, road)
        return runner.simulate(batch, planner, cfg)

    t1 = _common.median_time(lambda: run(scenarios[:1]), args.repeats)
    tb = _common.median_time(lambda: run(scenarios), args.repeats)
    sps1 = steps_per_scenario / t1
    spsb = steps_per_scenario * args.batch / tb
    print(f"{'batch':>6} {'seconds':>9} {'scenario-steps/s':>17}")
    print(f"{1:>6} {t1:9.3f} {sps1:17.0f}")
    print(f"{args.batch:>6} {tb:9.3f} {spsb:17.0f}")
    print(f"batched / batch-1 per-step throughput: {spsb / sps1:.1f}x")
    _common.emit({"steps_per_s_batch1": round(sps1, 1), f"steps_per_s_batch{args.batch}": round(spsb, 1),
                  "ratio": round(spsb / sps1, 2), "objects": args.objects})


if __name__ == "__main__":
    main()
