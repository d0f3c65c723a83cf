"""Evaluation fan-out: throughput (scenarios/s) of the `evaluate` flow with 1 and 2 worker
processes (ProcessPoolTaskRunner) on a small generated set, the speed-up, and the catalog's
registration overhead per artifact on the store the flows just filled: what one more file costs
a stage attempt, registered with its completion in one transaction as tasks.common.run_stage
does (``register_ms``), beside a registration in a commit of its own (bench/_common.registration_ms).

Each configuration runs on a fresh store (nothing cached) against a private Prefect server on
127.0.0.1 (analytics off); wall time includes the worker processes' start-up, as a user sees it.
"""

from __future__ import annotations

import argparse
import os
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


def registration(store: str, repeats: int) -> dict:
    from r2lpl.storage import catalog as catalog_lib
    from r2lpl.storage import store as store_lib

    cat, st = catalog_lib.Catalog(store), store_lib.Store(store)
    paths = cat.query("SELECT DISTINCT path FROM artifacts WHERE format = 'parquet' ORDER BY path").column("path")
    files = [store_lib.ArtifactFile(rel_path=p.as_py(), sha256=st.sha256(p.as_py()), rows=None,
                                    bytes=os.path.getsize(st.abspath(p.as_py()))) for p in paths]
    return _common.registration_ms(cat, files, repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", type=int, default=24)
    ap.add_argument("--objects", type=int, default=20, help="objects per scenario")
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--planner", default="idm")
    ap.add_argument("--registrations", type=int, default=100, help="timed stage attempts")
    args = ap.parse_args()
    from prefect.testing.utilities import prefect_test_harness

    with tempfile.TemporaryDirectory() as tmp, prefect_test_harness(server_startup_timeout=60):
        set_dir = str(fmt.write_scenario_set(bench_set(args.scenarios, args.objects), f"{tmp}/set"))
        seconds = {w: run_evaluate(set_dir, f"{tmp}/store-{w}", w, args.shards, args.planner) for w in (1, 2)}
        reg = registration(f"{tmp}/store-1", args.registrations)
    rate = {w: args.scenarios / s for w, s in seconds.items()}
    speedup = seconds[1] / seconds[2]
    for w in (1, 2):
        print(f"evaluate flow, {w} worker process(es): {args.scenarios} scenarios ({args.planner}, NR, "
              f"{args.shards} shards) in {seconds[w]:.1f} s = {rate[w]:.2f} scenarios/s")
    print(f"speed-up with 2 workers: {speedup:.2f}x (ideal 2.0; includes worker start-up, {os.cpu_count()} cores)")
    print(f"catalog registration, medians of {args.registrations} stage attempts: finishing an attempt takes "
          f"{reg['finish_without']:.2f} ms with no file and {reg['finish_with_files']:.2f} ms with {reg['per_stage']}, "
          f"so {reg['marginal']:.2f} ms per artifact (goal <= 5: {'met' if reg['marginal'] <= 5 else 'NOT met'}); "
          f"a registration in a commit of its own: {reg['standalone']:.2f} ms")
    _common.emit({"scenarios_per_s_1_worker": round(rate[1], 3), "scenarios_per_s_2_workers": round(rate[2], 3),
                  "speedup_2_workers": round(speedup, 3), "register_ms": round(reg["marginal"], 3),
                  "register_standalone_ms": round(reg["standalone"], 3),
                  "stage_finish_ms": round(reg["finish_without"], 3)})


if __name__ == "__main__":
    main()
