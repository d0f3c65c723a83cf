"""Milliseconds of catalog bookkeeping per artifact, on a catalog already holding --prefill
artifacts (goal: <= 5 ms median): as the pipeline registers them, with their stage attempt's
completion in one transaction (tasks.common.run_stage; ``register_ms`` is what one more file
adds to that commit), and as one `Catalog.register_artifact` call in a short session of its
own (attach, insert, commit, detach: ``register_standalone_ms``, bounded below by the disk's
fsync). The view side is timed too: one `Catalog.query` over a view of --files Parquet files.

Every commit also publishes the readers' snapshot (catalog.snapshot.duckdb, so that readers never
take the writer's lock): ``snapshot_ms`` is what that adds per commit, the median of a stage
completion with publishing less the median without (interleaved, on the same catalog), and
``snapshot_publish_ms`` the publish alone (copy the three tables into a new file, fsync, rename)."""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time


import _common

_common.single_core()

from r2lpl.storage import catalog as catalog_lib, resume, schemas, store as store_lib  # noqa: E402


def fsync_ms(folder: str, repeats: int = 50) -> float:
    """Median cost of a 4 KiB write + fsync on the same disk: the floor of any durable commit, so
    the figure can be read on a busy machine (a registration needs about one or two)."""
    times = []
    with open(f"{folder}/fsync.probe", "wb") as f:
        for _ in range(repeats):
            t0 = time.perf_counter()
            f.write(b"x" * 4096)
            f.flush()
            os.fsync(f.fileno())
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


class _NoSnapshot(catalog_lib.Catalog):
    def _publish(self, cur) -> None:
        pass


def snapshot_cost(cat: catalog_lib.Catalog, repeats: int) -> dict:
    """Median ms per commit of a stage attempt's completion with and without the readers' snapshot,
    and of the publish alone, on the catalog as it is (interleaved: a load change hits both)."""
    bare = _NoSnapshot(cat.root)
    code = resume.code_version()
    times: dict[str, list[float]] = {"with": [], "without": [], "publish": [], "publish_cpu": []}
    for i in range(repeats):
        for name, c in (("with", cat), ("without", bare)):
            key = resume.stage_key("bench-snapshot", {"attempt": i, "who": name}, [], code)
            c.stage_started("bench", 0, "bench-snapshot", key, shard=str(i))
            t0 = time.perf_counter()
            c.stage_finished("bench", 0, "bench-snapshot", key, "completed", shard=str(i))
            times[name].append((time.perf_counter() - t0) * 1e3)
        with bare._session(read_only=False) as cur:
            cur.execute("USE memory")
            t0, cpu0 = time.perf_counter(), time.process_time()
            cat._publish(cur)
            times["publish"].append((time.perf_counter() - t0) * 1e3)
            times["publish_cpu"].append((time.process_time() - cpu0) * 1e3)  # load-independent part
    med = {k: statistics.median(v) for k, v in times.items()}
    med["added"] = med["with"] - med["without"]
    med["bytes"] = cat.snapshot_path.stat().st_size
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--registrations", type=int, default=300, help="timed register_artifact calls")
    ap.add_argument("--prefill", type=int, default=2000, help="artifacts registered before timing")
    ap.add_argument("--files", type=int, default=50, help="Parquet files behind the timed view query")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        store = store_lib.Store(tmp)
        cat = catalog_lib.Catalog(tmp)
        code = resume.code_version()
        key = resume.stage_key("rollout", {"bench": True}, [], code)
        events = schemas.placeholder_rows("rollout_events", 2)
        files = [store.write_parquet(store.artifact_path("bench", r, "rollout", "rollout_events", s), events)
                 for r in range(5) for s in range(args.files // 5)]
        cat.stage_started("bench", 0, "rollout", key)
        with cat._session(read_only=False) as cur:  # prefill in one go: only the per-call cost is timed
            cur.execute(f"INSERT INTO {catalog_lib.ALIAS}.artifacts (run, round, stage, shard, name, path, format, "
                        "sha256, num_rows, num_bytes, key, code_version) SELECT 'old', i % 10, 'rollout', "
                        "i::VARCHAR, 'rollout_steps', 'old/p' || i, 'parquet', repeat('0', 64), 1, 1, 'k' || i, "
                        f"'x' FROM range({args.prefill}) t(i)")
        times_ms = []
        cpu0 = time.process_time()
        for i in range(args.registrations):
            f = files[i % len(files)]
            t0 = time.perf_counter()
            cat.register_artifact("bench", i % 5, "rollout", str(i), "rollout_events", f, "parquet", key, code)
            times_ms.append((time.perf_counter() - t0) * 1e3)
        cpu_ms = (time.process_time() - cpu0) * 1e3 / args.registrations  # load-independent part
        query_ms = _common.median_time(
            lambda: cat.query("SELECT round, count(*) FROM rollout_events GROUP BY round"), repeats=10) * 1e3
        disk_ms = fsync_ms(tmp)
        staged = _common.registration_ms(cat, files, args.registrations // 3)
        snapshot = snapshot_cost(cat, args.registrations // 3)
        total = cat.query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py()
    times_ms.sort()
    median_ms = statistics.median(times_ms)
    p90_ms = times_ms[int(0.9 * (len(times_ms) - 1))]
    print(f"registered with its stage's completion: {staged['marginal']:.2f} ms per artifact (finishing an attempt: "
          f"{staged['finish_without']:.2f} ms with no file, {staged['finish_with_files']:.2f} ms with "
          f"{staged['per_stage']}); goal <= 5 ms: {'met' if staged['marginal'] <= 5 else 'NOT met'}")
    print(f"register_artifact alone (own commit): median {median_ms:.2f} ms, p90 {p90_ms:.2f} ms, max "
          f"{times_ms[-1]:.2f} ms over {args.registrations} calls (catalog ends with {total} artifacts)")
    print(f"CPU time per registration: {cpu_ms:.2f} ms (wall minus this is waiting: disk, other processes)")
    print(f"disk: write + fsync {disk_ms:.2f} ms (register / fsync = {median_ms / disk_ms:.1f})")
    print(f"view query over {len(files)} files: {query_ms:.1f} ms (median of 10, views made per session)")
    print(f"readers' snapshot: +{snapshot['added']:.2f} ms per commit (stage completion {snapshot['with']:.2f} ms "
          f"with it, {snapshot['without']:.2f} ms without; the publish alone {snapshot['publish']:.2f} ms, "
          f"{snapshot['publish_cpu']:.2f} ms of it CPU; "
          f"file {snapshot['bytes'] / 1e6:.2f} MB for {total} artifacts)")
    _common.emit({"register_ms": round(staged["marginal"], 3), "stage_finish_ms": round(staged["finish_without"], 3),
                  "register_standalone_ms": round(median_ms, 3), "register_p90_ms": round(p90_ms, 3), "fsync_ms": round(disk_ms, 3), "register_cpu_ms": round(cpu_ms, 3),
                  "view_query_ms": round(query_ms, 1), "registrations": args.registrations,
                  "snapshot_ms": round(snapshot["added"], 3), "snapshot_publish_ms": round(snapshot["publish"], 3),
                  "snapshot_publish_cpu_ms": round(snapshot["publish_cpu"], 3),
                  "commit_with_snapshot_ms": round(snapshot["with"], 3),
                  "commit_without_snapshot_ms": round(snapshot["without"], 3), "snapshot_bytes": snapshot["bytes"]})


if __name__ == "__main__":
    main()
