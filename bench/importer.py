"""Lane-graph inference of the importers (sim/importers/lanes.py: successors from endpoint
proximity, same-direction neighbours, roadblocks), as a ScenarioNet log without a stored graph
runs it, on synthetic city grids of --sizes lanes: ``ms`` per size (median wall time of
--repeats) and ``growth_exponent``, the slope of log time over log lanes (goal: <= 1.3, and 4000
lanes in under 2 s; an all-pairs rule grows with exponent 2). ``cpu_ms`` and
``growth_exponent_cpu`` are the same from the process's CPU time, the figure to read on a
shared machine.

The grid: two-way roads of two lanes per direction every 100 m in x and in y, cut into 50 m
lanes of 11 points; the first N lanes in row order are kept, so each size is a whole city
block pattern, not a thinned one.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import _common

_common.single_core()

import numpy as np  # noqa: E402

from r2lpl.sim import types  # noqa: E402
from r2lpl.sim.importers import lanes as lanes_lib  # noqa: E402

BLOCK_M = 100.0  # [m] road spacing
LANE_PIECE_M = 50.0  # [m] length of one lane
OFFSETS_M = (1.75, 5.25)  # [m] lane centres right of each road's axis, per direction


def grid_lanes(num: int) -> list[types.Lane]:
    """``num`` lanes of a square city grid (no graph: successors, neighbours, roadblocks empty)."""
    per_road = 2 * 2 * len(OFFSETS_M) * BLOCK_M / LANE_PIECE_M  # lanes per road and per road of the grid
    roads = max(2, math.ceil(math.sqrt(num / per_road)))
    length = roads * BLOCK_M
    t = np.linspace(0.0, LANE_PIECE_M, 11)
    lanes = []
    for axis in (0, 1):  # roads along x, then along y
        for r in range(roads):
            for direction in (1.0, -1.0):
                for k, off in enumerate(OFFSETS_M):
                    for p in range(int(length // LANE_PIECE_M)):
                        along = p * LANE_PIECE_M + t if direction > 0 else length - p * LANE_PIECE_M - t
                        across = np.full_like(t, r * BLOCK_M - direction * off)  # right-hand traffic
                        xy = np.stack([along, across] if axis == 0 else [across, along], 1)
                        lanes.append(types.Lane(f"g{axis}-{r}-{int(direction > 0)}{k}-{p:03d}", "lane", "", xy,
                                                np.zeros((0, 2)), np.zeros((0, 2)), 3.5))
    assert len(lanes) >= num, (len(lanes), num)
    return lanes[:num]


def infer(lanes: list[types.Lane]) -> list[types.Lane]:
    return lanes_lib.assign_roadblocks(lanes_lib.infer_neighbours(lanes_lib.infer_lane_graph(lanes)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[250, 1000, 4000], help="lanes per grid")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per size (median)")
    args = ap.parse_args()
    ms, cpu_ms, linked = {}, {}, {}
    for n in args.sizes:
        lanes = grid_lanes(n)
        out = infer(lanes)  # also the warm-up
        wall, cpu = [], []
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            infer(lanes)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        ms[str(n)], cpu_ms[str(n)] = round(1e3 * statistics.median(wall), 1), round(1e3 * statistics.median(cpu), 1)
        linked[str(n)] = {"successors": sum(len(ln.successors) for ln in out),
                          "neighbours": sum((ln.left_neighbor is not None) + (ln.right_neighbor is not None)
                                            for ln in out),
                          "roadblocks": len({ln.roadblock_id for ln in out})}
        print(f"{n:6d} lanes: {ms[str(n)]:9.1f} ms wall, {cpu_ms[str(n)]:9.1f} ms cpu  {linked[str(n)]}", flush=True)
    _common.emit({"bench": "importer", "ms": ms, "cpu_ms": cpu_ms, "growth_exponent": slope(args.sizes, ms),
                  "growth_exponent_cpu": slope(args.sizes, cpu_ms), "links": linked,
                  "goal": {"growth_exponent": 1.3, "ms_4000": 2000.0}})


def slope(sizes: list[int], ms: dict[str, float]) -> float | None:
    """Least-squares slope of log time over log lanes (None for a single size)."""
    if len(sizes) < 2:
        return None
    return round(float(np.polyfit(np.log(sizes), np.log([ms[str(n)] for n in sizes]), 1)[0]), 3)


if __name__ == "__main__":
    main()
