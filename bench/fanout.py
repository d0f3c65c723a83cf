"""Evaluation fan-out: throughput (scenarios/s) of the `evaluate` flow with 1 and 2 worker
processes (ProcessPoolTaskRunner) on a small generated set, the speed-up, and the catalog's
registration overhead per artifact (median ms of `Catalog.register_artifact`, as bench/catalog.py
times it, here on the store the flows just filled).

Each configuration runs on a fresh store (nothing cached) against a private Prefect server on
127.0.0.1 (analytics off); wall time includes the worker processes' start-up, as a user sees it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="r2lpl-bench-prefect-"))

import _common  # noqa: E402

_common.single_core()

from r2lpl.sim import format as fmt  # noqa: E402
from r2lpl.sim import types  # noqa: E402


def bench_set(num: int, num_objects: int) -> types.ScenarioSet:
    """Seeded highway scenarios on one map (bench/_common)."""
    return types.ScenarioSet([_common.highway_scenario(i, num_objects=num_objects) for i in range(num)],
                             {"bench-road": _common.highway_map()})


def run_evaluate(set_dir: str, store: str, workers: int, shards: int, planner: str) -> float:
    from r2lpl.pipeline import flows

    over = [f"scenarios.path={set_dir}", f"evaluate.planners=[{planner}]", "evaluate.agents=[log]",
            "evaluate.batch_size=4", f"evaluate.shards={shards}", "runner.task_runner=processes",
            f"runner.workers={workers}"]
    t0 = time.perf_counter()
    flows.evaluate(run="bench", store=store, preset="tiny", overrides=over)
    return time.perf_counter() - t0


def register_ms(store: str, repeats: int) -> float:
    from r2lpl.storage import catalog as catalog_lib
    from r2lpl.storage import resume
    from r2lpl.storage import store as store_lib

    cat, st = catalog_lib.Catalog(store), store_lib.Store(store)
    row = cat.query("SELECT path FROM artifacts WHERE stage = 'evaluate-shard' LIMIT 1").column("path")[0].as_py()
    f = store_lib.ArtifactFile(rel_path=row, sha256=st.sha256(row), rows=None, bytes=os.path.getsize(st.abspath(row)))
    key, code = resume.stage_key("bench", {}, [], resume.code_version()), resume.code_version()
    cat.stage_started("bench", 0, "bench", key)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        cat.register_artifact("bench", 0, "bench", str(i), "rows", f, "parquet", key, code)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", type=int, default=24)
    ap.add_argument("--objects", type=int, default=20, help="objects per scenario")
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--planner", default="idm")
    ap.add_argument("--registrations", type=int, default=100)
    args = ap.parse_args()
    from prefect.testing.utilities import prefect_test_harness

    with tempfile.TemporaryDirectory() as tmp, prefect_test_harness(server_startup_timeout=60):
        set_dir = str(fmt.write_scenario_set(bench_set(args.scenarios, args.objects), f"{tmp}/set"))
        seconds = {w: run_evaluate(set_dir, f"{tmp}/store-{w}", w, args.shards, args.planner) for w in (1, 2)}
        reg = register_ms(f"{tmp}/store-1", args.registrations)
    rate = {w: args.scenarios / s for w, s in seconds.items()}
    speedup = seconds[1] / seconds[2]
    for w in (1, 2):
        print(f"evaluate flow, {w} worker process(es): {args.scenarios} scenarios ({args.planner}, NR, "
              f"{args.shards} shards) in {seconds[w]:.1f} s = {rate[w]:.2f} scenarios/s")
    print(f"speed-up with 2 workers: {speedup:.2f}x (ideal 2.0; includes worker start-up, {os.cpu_count()} cores)")
    print(f"catalog registration: median {reg:.2f} ms per artifact over {args.registrations} calls")
    _common.emit({"scenarios_per_s_1_worker": round(rate[1], 3), "scenarios_per_s_2_workers": round(rate[2], 3),
                  "speedup_2_workers": round(speedup, 3), "register_ms": round(reg, 3)})


if __name__ == "__main__":
    main()
