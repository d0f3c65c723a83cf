"""Scenarios per second of the synthetic world's generator: ``--num`` scenarios of each of the
14 types (split synth-random), traffic, the privileged expert's closed-loop drive, re-simulation
and every check included; map building is timed apart (maps are built once per process)."""

from __future__ import annotations

import argparse
import time

import _common

_common.single_core()

from r2lpl.sim import types  # noqa: E402
from r2lpl.sim.synthetic import splits  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--num", type=int, default=3, help="scenarios per type")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--split", default="synth-random", choices=splits.SPLITS)
    args = ap.parse_args()
    t0 = time.perf_counter()
    splits.build_maps(splits.CATALOG_SEEDS, args.workers)
    maps_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    scenario_set, report = splits.generate_split_with_report(args.split, num=args.num, workers=args.workers)
    gen_s = time.perf_counter() - t0
    candidates = sum(report.candidates.values())
    print(f"{'type':<56} {'kept':>4} {'draws':>5} {'rejected':>8} {'discarded':>9}")
    for t in types.SCENARIO_TYPES:
        print(f"{t:<56} {report.counts[t]:>4} {report.attempts[t]:>5} {report.rejected[t]:>8} {report.discarded[t]:>9}")
    draws = sum(report.attempts.values())
    print(f"{'all':<56} {report.total:>4} {draws:>5} {sum(report.rejected.values()):>8} "
          f"{sum(report.discarded.values()):>9}")
    print(f"maps {maps_s:.1f} s; {candidates} scenarios in {gen_s:.1f} s with {args.workers} worker(s): "
          f"{candidates / gen_s:.2f} scenarios/s, {draws / gen_s:.2f} draws/s")
    _common.emit({"scenarios_per_s": round(candidates / gen_s, 3), "draws_per_s": round(draws / gen_s, 3),
                  "maps_s": round(maps_s, 1), "workers": args.workers, "scenarios": candidates,
                  "split": args.split})


if __name__ == "__main__":
    main()
