"""Shared helpers for the bench scripts: a reproducible scene and a timing helper."""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from typing import Callable

import numpy as np

from r2lpl.sim import types


_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_limits: list = []  # the threadpoolctl limiter, kept for the life of the process


def single_core() -> None:
    """Pin BLAS, OpenMP and torch to one thread: the goals are per core.

    numpy is loaded by now (this module imports it) and its BLAS read the environment when it
    loaded, so setting variables alone would not reach it: threadpoolctl sets the thread count
    of every pool loaded so far, torch (when loaded) is told directly, and the variables reach
    the libraries loaded later (torch's OpenMP among them) and worker processes.
    """
    import threadpoolctl

    for var in _THREAD_VARIABLES:
        os.environ[var] = "1"
    _limits.append(threadpoolctl.threadpool_limits(limits=1))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def thread_counts() -> dict:
    """The threads this process runs with now: per thread-pool kind (``blas``, ``openmp``) the
    largest count of any loaded library of that kind, and torch's intra-op threads (when loaded)."""
    import threadpoolctl

    out: dict = {}
    for pool in threadpoolctl.threadpool_info():
        out[pool["user_api"]] = max(out.get(pool["user_api"], 0), pool["num_threads"])
    if "torch" in sys.modules:
        out["torch"] = sys.modules["torch"].get_num_threads()
    return out


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def highway_map(map_id: str = "bench-road", length_m: float = 800.0, lanes: int = 3) -> types.MapData:
    x = np.linspace(0.0, length_m, int(length_m // 5) + 1)
    out = []
    for k in range(lanes):
        c = np.stack([x, np.full_like(x, 3.5 * k)], 1)
        out.append(types.Lane(f"l{k}", "lane", "rb", c, c + [0, 1.75], c - [0, 1.75], 3.5, 20.0,
                              left_neighbor=f"l{k + 1}" if k + 1 < lanes else None,
                              right_neighbor=f"l{k - 1}" if k else None))
    return types.MapData(map_id, out)


def highway_scenario(i: int, num_objects: int = 50, num_steps: int = 171, seed: int = 0,
                     map_id: str = "bench-road") -> types.Scenario:
    """Ego on lane 0 with `num_objects - 1` vehicles on three lanes, all at constant speed."""
    rng = np.random.default_rng(seed + i)
    t = np.arange(num_steps) * 0.1
    tr = types.Trajectory.zeros((num_objects, num_steps))
    speeds = np.r_[rng.uniform(8, 14), rng.uniform(6, 16, num_objects - 1)]
    x0 = np.r_[50.0, rng.uniform(0, 400, num_objects - 1)]
    lane = np.r_[0, rng.integers(0, 3, num_objects - 1)]
    for k in range(num_objects):
        tr.x[k] = x0[k] + speeds[k] * t
        tr.y[k] = 3.5 * lane[k]
        tr.vx[k] = speeds[k]
        tr.length[k] = types.EGO.length_m if k == 0 else 4.6
        tr.width[k] = types.EGO.width_m if k == 0 else 1.9
        tr.valid[k] = True
    cats = np.full(num_objects, types.ObjectCategory.VEHICLE, dtype=np.int8)
    cats[0] = types.ObjectCategory.EGO
    return types.Scenario(f"bench-{i}", "high_magnitude_speed", map_id, 0.1, num_steps, 20, ["l0"],
                          ["ego"] + [f"v{k}" for k in range(1, num_objects)], cats, tr)


def emit(figures: dict) -> None:
    """The last line of every bench script: one JSON object of its figures, with ``threads``, the
    thread counts it ran with (`thread_counts`), after a line saying them."""
    threads = thread_counts()
    print("threads: " + ", ".join(f"{k} {v}" for k, v in sorted(threads.items())))
    sys.stdout.flush()
    print(json.dumps({**figures, "threads": threads}, sort_keys=True))


def registration_ms(cat, files: list, repeats: int, per_stage: int = 4) -> dict:
    """Catalog cost of registering artifacts as the pipeline does (tasks.common.run_stage): a stage
    attempt's files go in with its completion, one transaction. Times, per attempt (median ms),
    `stage_finished` with ``per_stage`` files and with none; the difference over ``per_stage`` is
    what one more artifact costs (``marginal``). ``standalone`` is one `register_artifact` call in
    a session of its own, with a commit of its own."""
    from r2lpl.storage import catalog as catalog_lib
    from r2lpl.storage import resume

    code = resume.code_version()
    with_files, without, alone = [], [], []
    for i in range(repeats):
        for n, out in ((per_stage, with_files), (0, without)):
            key = resume.stage_key("bench", {"attempt": i, "n": n}, [], code)
            cat.stage_started("bench", 0, "bench", key, shard=str(i))
            records = [catalog_lib.ArtifactRecord("bench", 0, "bench", str(i), f"part{j}", files[(i + j) % len(files)],
                                                  "parquet", key, code) for j in range(n)]
            t0 = time.perf_counter()
            cat.stage_finished("bench", 0, "bench", key, "completed", shard=str(i), artifacts=records)
            out.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        cat.register_artifact("bench", 0, "bench", f"alone{i}", "part", files[i % len(files)], "parquet", "alone", code)
        alone.append((time.perf_counter() - t0) * 1e3)
    med = {name: statistics.median(v) for name, v in
           (("finish_with_files", with_files), ("finish_without", without), ("standalone", alone))}
    med["marginal"] = max(0.0, (med["finish_with_files"] - med["finish_without"]) / per_stage)
    med["per_stage"] = per_stage
    return med
