"""Catalog: tables, views over the Parquet files, moved stores, concurrent processes."""

from __future__ import annotations

import multiprocessing
import shutil
import contextlib
import subprocess
import sys
import time

import duckdb
import pyarrow as pa
import pytest

from r2lpl.storage import catalog as catalog_lib, schemas, store as store_lib
from r2lpl.storage import sql as sql_lib


def _mined(n: int, step0: int = 0) -> pa.Table:
    return schemas.conform("mined_frames", pa.table({
        "scenario_id": [f"s{i}" for i in range(n)], "scenario_type": ["merge"] * n,
        "step": list(range(step0, step0 + n)), "reasons": [["risk"]] * n, "primary_reason": ["risk"] * n,
        "min_ttc_s": [0.7] * n, "failure_step": [None] * n, "steps_to_failure": [None] * n,
        "ego_x_m": [1.0] * n, "ego_y_m": [2.0] * n, "ego_heading_rad": [0.0] * n, "ego_speed_mps": [5.0] * n}))


def _put(store, cat, round_: int, n: int, shard=None, run: str = "demo", key: str = "k") -> store_lib.ArtifactFile:
    rel = store.artifact_path(run, round_, "mine", "mined_frames", shard)
    f = store.write_parquet(rel, _mined(n))
    cat.register_artifact(run, round_, "mine", shard, "mined_frames", f, "parquet", key, "v0")
    return f


def test_tables_have_the_designed_columns(tmp_path) -> None:
    cat = catalog_lib.Catalog(tmp_path)
    cat.init()
    cols = lambda t: cat.query(f"SELECT column_name FROM duckdb_columns() WHERE table_name = '{t}' "  # noqa: E731
                               "AND database_name = 'catalog' ORDER BY column_index").column(0).to_pylist()
    assert cols("runs") == ["run", "config", "created", "updated"]
    assert cols("artifacts") == ["id", "run", "round", "stage", "shard", "name", "path", "format", "sha256",
                                 "num_rows", "num_bytes", "key", "code_version", "created"]
    assert cols("stage_runs") == ["id", "run", "round", "stage", "shard", "key", "status", "started", "ended",
                                  "error", "flow_run_id", "host", "pid", "pid_start", "abandoned"]


def test_views_with_no_files_are_empty_with_the_schemas_columns(tmp_path) -> None:
    cat = catalog_lib.Catalog(tmp_path)
    cat.init()
    for table in catalog_lib.VIEWS:
        out = cat.query(f"SELECT * FROM {table}")
        assert out.num_rows == 0
        assert out.schema.names == schemas.view_schema(table).names, table
        assert out.schema.types == schemas.view_schema(table).types, table


def test_register_run_and_artifacts_and_the_latest_row_per_path_wins(tmp_path) -> None:
    store, cat = store_lib.Store(tmp_path), catalog_lib.Catalog(tmp_path)
    cat.register_run("demo", {"preset": "tiny", "rounds": 2})
    cat.register_run("demo", {"preset": "tiny", "rounds": 3})
    runs = cat.query("SELECT run, config->>'rounds' AS rounds FROM runs").to_pylist()
    assert runs == [{"run": "demo", "rounds": "3"}]
    f0 = _put(store, cat, 1, 2, shard=0)
    _put(store, cat, 1, 3, shard=1)
    f0b = _put(store, cat, 1, 4, shard=0)  # recomputed shard 0
    rows = cat.find_artifacts("k")
    assert [(r.path, r.num_rows) for r in rows] == [(f0.rel_path, 4), (store.artifact_path(
        "demo", 1, "mine", "mined_frames", 1), 3)]
    assert rows[0].file == f0b and f0b.sha256 != f0.sha256
    assert cat.query("SELECT count(*) AS n FROM artifacts").column("n").to_pylist() == [3]  # append-only


def test_a_new_rounds_file_shows_up_in_the_view_without_registration(tmp_path) -> None:
    store, cat = store_lib.Store(tmp_path), catalog_lib.Catalog(tmp_path)
    _put(store, cat, 0, 2, shard=0)
    q = "SELECT run, round, shard, count(*) AS n FROM mined_frames GROUP BY ALL ORDER BY round, shard"
    assert cat.query(q).to_pylist() == [{"run": "demo", "round": 0, "shard": "0", "n": 2}]
    store.write_parquet(store.artifact_path("demo", 1, "mine", "mined_frames"), _mined(5))  # not registered
    assert cat.query(q).to_pylist()[-1] == {"run": "demo", "round": 1, "shard": None, "n": 5}
    with cat.connect() as con:  # inside one session too: every query re-expands the glob
        before = con.execute("SELECT count(*) FROM mined_frames").fetchone()[0]
        store.write_parquet(store.artifact_path("demo", 2, "mine", "mined_frames", 0), _mined(1))
        assert con.execute("SELECT count(*) FROM mined_frames").fetchone()[0] == before + 1
    # Other names in the stage folder never join the view.
    store.write_parquet("demo/round=1/mine/mined_frames_stats.parquet", pa.table({"x": [1]}))
    assert "x" not in cat.query("SELECT * FROM mined_frames").column_names


def test_a_moved_store_still_answers_the_views_and_resolves_paths(tmp_path) -> None:
    store, cat = store_lib.Store(tmp_path / "a"), catalog_lib.Catalog(tmp_path / "a")
    f = _put(store, cat, 1, 3, shard=0)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    shutil.rmtree(tmp_path / "a")
    moved, moved_store = catalog_lib.Catalog(tmp_path / "b"), store_lib.Store(tmp_path / "b")
    out = moved.query("SELECT m.path, count(*) AS n, any_value(a.sha256) AS sha FROM mined_frames m "
                      "JOIN artifacts a USING (path) GROUP BY ALL").to_pylist()
    assert out == [{"path": f.rel_path, "n": 3, "sha": f.sha256}]
    assert moved_store.sha256(moved.find_artifacts("k")[0].path) == f.sha256


def test_stage_runs_record_status_times_error_and_flow_run(tmp_path) -> None:
    cat = catalog_lib.Catalog(tmp_path)
    a = cat.stage_started("demo", 1, "rollout", "k1", flow_run_id="fr-1", shard=3)
    cat.stage_finished("demo", 1, "rollout", "k1", "failed", error="boom\nTraceback ...")
    b = cat.stage_started("demo", 1, "rollout", "k1", flow_run_id="fr-2", shard=3)
    cat.stage_finished("demo", 1, "rollout", "k1", "completed")
    c = cat.stage_finished("demo", 2, "rollout", "k1", "cached", flow_run_id="fr-3")
    rows = cat.query("SELECT id, shard, status, error, flow_run_id, ended >= started AS ordered "
                     "FROM stage_runs ORDER BY id").to_pylist()
    assert [r["id"] for r in rows] == [a, b, c]
    assert [(r["status"], r["flow_run_id"], r["shard"]) for r in rows] == [
        ("failed", "fr-1", "3"), ("completed", "fr-2", "3"), ("cached", "fr-3", None)]
    assert rows[0]["error"] == "boom Traceback ..." and all(r["ordered"] for r in rows)
    with pytest.raises(ValueError, match="status"):
        cat.stage_finished("demo", 1, "rollout", "k1", "done")
    with pytest.raises(ValueError, match="stage_started first"):
        cat.stage_finished("demo", 1, "rollout", "k9", "completed")


def test_a_completed_attempt_registers_its_files_in_the_same_transaction(tmp_path) -> None:
    store, cat = store_lib.Store(tmp_path), catalog_lib.Catalog(tmp_path)
    files = [store.write_parquet(store.artifact_path("demo", 1, "mine", "mined_frames", s), _mined(2 + s))
             for s in range(3)]
    records = [catalog_lib.ArtifactRecord("demo", 1, "mine", s, "mined_frames", f, "parquet", "k1", "v0")
               for s, f in enumerate(files)]
    start = cat.stage_started("demo", 1, "mine", "k1")
    with pytest.raises(ValueError, match="only a completed attempt"):
        cat.stage_finished("demo", 1, "mine", "k1", "failed", artifacts=records)
    start = cat.stage_started("demo", 1, "mine", "k1")
    done = cat.stage_finished("demo", 1, "mine", "k1", "completed", artifacts=records)
    rows = cat.query("SELECT id, shard, path, num_rows FROM artifacts ORDER BY id").to_pylist()
    assert [(r["shard"], r["path"], r["num_rows"]) for r in rows] == [
        (str(s), f.rel_path, 2 + s) for s, f in enumerate(files)]  # in the order given
    assert done == start and all(r["id"] > start for r in rows)  # inside the attempt's window
    assert [r.path for r in cat.attempt_artifacts("k1")[1]] == [f.rel_path for f in files]
    ids = cat.register_artifacts(records[:2])
    assert ids == sorted(ids) and len(ids) == 2 and cat.register_artifacts([]) == []


def test_read_only_queries_refuse_writes_and_bad_sql_is_one_line(tmp_path) -> None:
    cat = catalog_lib.Catalog(tmp_path)
    cat.init()
    for sql in ("INSERT INTO runs (run, config) VALUES ('x', '{}')", "COPY artifacts TO 'x.csv'",
                f"ATTACH '{tmp_path / 'y.duckdb'}' AS y", "SELECT 1; DELETE FROM artifacts"):
        with pytest.raises(catalog_lib.ReadOnlyQueryError, match="read-only"):
            cat.query(sql)
    assert not (tmp_path / "x.csv").exists()
    for sql in ("SELEC 1", "SELECT * FROM no_such_table", "SELECT nope FROM artifacts"):
        with pytest.raises(catalog_lib.CatalogQueryError) as e:
            cat.query(sql)
        assert "\n" not in str(e.value) and str(e.value).startswith("SQL: ")
    with pytest.raises(catalog_lib.CatalogMissingError, match="no catalog"):
        catalog_lib.Catalog(tmp_path / "nowhere").query("SELECT 1")
    assert not (tmp_path / "nowhere").exists()


def _writer(root: str, n: int) -> None:
    store, cat = store_lib.Store(root), catalog_lib.Catalog(root)
    for i in range(n):
        _put(store, cat, i % 3, 2, shard=i, key=f"k{i}")


def _reader(root: str, stop, out) -> None:
    cat = catalog_lib.Catalog(root)
    seen, errors = [], []
    while not stop.is_set() or not seen:
        try:
            seen.append(cat.query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py())
            cat.query("SELECT round, count(*) FROM mined_frames GROUP BY round")
        except Exception as e:  # noqa: BLE001 - the test wants to see any error at all
            errors.append(f"{type(e).__name__}: {e}")
    out.put((seen, errors))


def test_two_readers_and_a_writer_in_separate_processes_see_no_lock_error(tmp_path) -> None:
    root = str(tmp_path)
    catalog_lib.Catalog(root).init()
    ctx = multiprocessing.get_context("spawn")
    out, stop, n = ctx.Queue(), ctx.Event(), 40
    readers = [ctx.Process(target=_reader, args=(root, stop, out)) for _ in range(2)]
    writer = ctx.Process(target=_writer, args=(root, n))
    for p in readers:
        p.start()
    time.sleep(1.0)  # let the readers start querying before the writer's first registration
    writer.start()
    writer.join(120)
    stop.set()
    results = [out.get(timeout=120) for _ in readers]
    for p in readers:
        p.join(60)
    assert writer.exitcode == 0
    for seen, errors in results:
        assert errors == []
        assert seen == sorted(seen)  # counts only grow
        assert len(set(seen)) > 2, seen  # the reader queried while the writer was registering
    assert catalog_lib.Catalog(root).query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py() == n


@contextlib.contextmanager
def _lock_held(path):
    """Another process holding the catalog file's lock (it attaches the file and waits)."""
    holder = subprocess.Popen([sys.executable, "-c", (
        "import duckdb, sys, time; c = duckdb.connect(); "
        f"c.execute(\"ATTACH '{path}' AS x\"); print('held', flush=True); time.sleep(30)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield
    finally:
        holder.kill()
        holder.wait()


def test_a_lock_held_too_long_is_one_clear_error(tmp_path) -> None:
    cat = catalog_lib.Catalog(tmp_path, lock_timeout_s=0.3)
    cat.init()
    with _lock_held(cat.path), pytest.raises(catalog_lib.CatalogLockedError, match="locked by another process"):
        cat.register_run("demo", {})
    cat.register_run("demo", {})  # and works once the lock is gone


def test_table_names_ignore_literals_comments_and_cte_names() -> None:
    def names(sql: str):
        return sql_lib.table_names(duckdb.connect().extract_statements(sql))

    assert names("SELECT * FROM mined_frames WHERE primary_reason <> 'runs' -- artifacts") == {"mined_frames"}
    assert names("/* stage_runs */ WITH runs AS (SELECT 1 AS x) SELECT * FROM runs, Targets") == {"targets"}
    # parameters and USING joins, which DuckDB's get_table_names cannot bind, go by the parse tree
    assert names("SELECT s.round FROM scores s JOIN runs r USING (run) WHERE s.run = $run") == {"scores", "runs"}
    assert names("SELECT * FROM catalog.artifacts; DESCRIBE memory") == {"artifacts", "memory"}
    assert names("SHOW TABLES") == set() and names("EXPLAIN SELECT * FROM memory WHERE run = $run") is None


def test_a_catalog_name_in_a_literal_or_comment_does_not_attach_the_catalog(tmp_path) -> None:
    store, cat = store_lib.Store(tmp_path), catalog_lib.Catalog(tmp_path, lock_timeout_s=0.3)
    _put(store, cat, 1, 3)
    with _lock_held(cat.path):
        got = cat.query("/* from the artifacts table */ SELECT count(*) AS n FROM mined_frames "
                        "WHERE primary_reason <> 'runs' AND run = $run -- stage_runs", params={"run": "demo"})
        assert got.column("n").to_pylist() == [3]  # the view alone: the file's lock was never asked for
        # readers attach the snapshot the writer publishes, never the locked file, so naming a
        # catalog table works too while a writer holds it
        assert cat.query("SELECT count(*) AS n FROM artifacts").column("n").to_pylist() == [1]


# ----------------------------------------------------------------------------- damaged files, readers, dead attempts


def test_a_truncated_parquet_file_is_left_out_of_its_view_with_a_warning_and_other_queries_work(
        tmp_path, caplog) -> None:
    store, cat = store_lib.Store(tmp_path), catalog_lib.Catalog(tmp_path)
    cat.register_run("demo", {})
    whole = _put(store, cat, 1, 2, shard=0)
    cut = _put(store, cat, 1, 3, shard=1)
    path = tmp_path / cut.rel_path
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    garbage = tmp_path / store.artifact_path("demo", 2, "mine", "mined_frames")  # never registered
    garbage.parent.mkdir(parents=True)
    garbage.write_bytes(b"not parquet at all")
    with caplog.at_level("WARNING", logger="r2lpl.storage.catalog"):
        assert cat.query("SELECT count(*) AS n FROM runs").column("n").to_pylist() == [1]  # every view made
        rows = cat.query("SELECT path, count(*) AS n FROM mined_frames GROUP BY path").to_pylist()
    assert rows == [{"path": whole.rel_path, "n": 2}]
    assert any(cut.rel_path in m and "truncated" in m for m in caplog.messages), caplog.messages
    assert any(garbage.name in m for m in cat.skipped) and len(cat.skipped) == 2
    with cat.connect() as con:  # a notebook session too
        assert con.execute("SELECT count(*) FROM mined_frames").fetchone()[0] == 2
    cat.register_artifact("demo", 1, "mine", 1, "mined_frames", store.write_parquet(cut.rel_path, _mined(3)),
                          "parquet", "k2", "v0")  # recomputed: back in the view
    assert cat.query("SELECT count(*) AS n FROM mined_frames").column("n").to_pylist() == [5]


_HELD_READER = """
import sys
from r2lpl.storage import catalog as catalog_lib
with catalog_lib.Catalog(sys.argv[1]).connect() as con:
    print(con.execute("SELECT count(*) FROM artifacts").fetchone()[0], flush=True)
    sys.stdin.readline()  # the session stays open until the test says
    print(con.execute("SELECT count(*) FROM artifacts").fetchone()[0], flush=True)
"""


def test_a_read_session_held_open_neither_stalls_nor_fails_the_writer(tmp_path) -> None:
    store = store_lib.Store(tmp_path)
    cat = catalog_lib.Catalog(tmp_path, lock_timeout_s=1.0)  # a writer that gives up after 1 s
    _put(store, cat, 0, 2, shard=0)
    reader = subprocess.Popen([sys.executable, "-c", _HELD_READER, str(tmp_path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "1"
        # the session stays open until the writes are done: a write that waited for it to close
        # would wait for ever, so gives up after its 1 s and raises
        for i in range(1, 6):
            _put(store, cat, 0, 2, shard=i, key=f"k{i}")
            cat.stage_started("demo", 0, "mine", f"k{i}")
        assert reader.poll() is None, "the reader must still be holding its session"
        reader.stdin.write("done\n")
        reader.stdin.flush()
        # the reader's session keeps the catalog as of its start: one consistent state
        assert reader.stdout.readline().strip() == "1"
    finally:
        reader.kill()
        reader.wait()
    assert cat.query("SELECT count(*) AS n FROM artifacts").column("n").to_pylist() == [6]  # a new session: all


def test_an_attempt_left_running_by_a_killed_process_is_abandoned_by_the_next_attempt(tmp_path) -> None:
    cat = catalog_lib.Catalog(tmp_path)
    killed = subprocess.run([sys.executable, "-c", (
        "import os, sys; from r2lpl.storage import catalog as c; "
        "c.Catalog(sys.argv[1]).stage_started('demo', 1, 'rollout', 'k1', shard='0'); "
        "os.kill(os.getpid(), 9)"), str(tmp_path)])
    assert killed.returncode == -9
    other = cat.stage_started("demo", 1, "rollout", "k2", shard="1")  # another shard: not its business
    status = lambda: {r["id"]: r["status"]  # noqa: E731
                      for r in cat.query("SELECT id, status FROM stage_runs").to_pylist()}
    assert sorted(status().values()) == ["running", "running"]
    again = cat.stage_started("demo", 1, "rollout", "k1", shard="0")
    rows = cat.query("SELECT id, status, pid, host, abandoned, error FROM stage_runs ORDER BY id").to_pylist()
    dead = rows[0]
    assert dead["status"] == "abandoned" and dead["abandoned"] is not None and dead["pid"] > 0 and dead["host"]
    assert "was gone" in dead["error"]
    assert status()[other] == status()[again] == "running"  # live attempts of this process stay live

    # a shard that could not record its end (the catalog locked too long) is given up, not live
    def locked(*args, **kwargs):
        raise catalog_lib.CatalogLockedError("locked")

    cat._stage_finished = locked
    with pytest.raises(catalog_lib.CatalogLockedError):
        cat.stage_finished("demo", 1, "rollout", "k2", "failed", shard="1")
    del cat._stage_finished
    assert status()[other] == "running"
    cat.stage_started("demo", 1, "rollout", "k2", shard="1")
    assert status()[other] == "abandoned"
    assert cat.abandon_dead("demo") == []  # nothing else is dead


def _targets_rows(teachers: list, classes: list, reasons: list, discard: list) -> pa.Table:
    rows = []
    for i, (t, c, g, d) in enumerate(zip(teachers, classes, reasons, discard)):
        row = {f.name: None for f in schemas.SCHEMAS["targets"]}
        row.update(sample_id=f"s/{i}", scenario_id=f"s{i}", scenario_type="merge", step=i, reasons=[g],
                   primary_reason=g, state_class=c, deviation_position_m=0.0, deviation_heading_rad=0.0,
                   deviation_speed_mps=0.0, deviation_progress_m=0.0, num_candidates=10, num_valid=0 if d else 5,
                   discarded=d is not None, discard_reason=d, mode="r2",
                   target_ids=[] if d else [t, 99], target_scores=[] if d else [0.9, 0.8],
                   ego_x_m=0.0, ego_y_m=0.0, ego_heading_rad=0.0, ego_speed_mps=0.0, ego_state=[0.0] * 7,
                   history_x_m=[], history_y_m=[], history_heading_rad=[])
        rows.append(row)
    return schemas.conform("targets", pa.Table.from_pylist(rows, schema=schemas.SCHEMAS["targets"]))


def test_the_round_diagnostics_view_gives_teacher_shares_counts_and_the_train_figures(tmp_path) -> None:
    store = store_lib.Store(tmp_path)
    cat = catalog_lib.Catalog(tmp_path)
    cat.init()
    # round 1: 10 kept targets (teacher 7 six times, 3 twice, 4 and 5 once) and 2 discarded frames
    teachers = [7] * 6 + [3] * 2 + [4, 5] + [0, 0]
    classes = ["far"] * 7 + ["near"] * 3 + ["far", "near"]
    reasons = ["failure"] * 5 + ["risk"] * 5 + ["risk", "conflict"]
    discard = [None] * 10 + ["low_best_score", "no_valid_anchor"]
    f = store.write_parquet(store.artifact_path("demo", 1, "retrieve", "targets", "0"),
                            _targets_rows(teachers, classes, reasons, discard))
    cat.register_artifact("demo", 1, "retrieve", "0", "targets", f, "parquet", "k1", "v0")
    # round 2: 12 distinct teachers, one each: top-10 holds 10 / 12
    f2 = store.write_parquet(store.artifact_path("demo", 2, "retrieve", "targets", "0"),
                             _targets_rows(list(range(12)), ["recoverable"] * 12, ["conflict"] * 12, [None] * 12))
    cat.register_artifact("demo", 2, "retrieve", "0", "targets", f2, "parquet", "k2", "v0")
    diag = {f.name: None for f in schemas.SCHEMAS["train_diagnostics"]}
    diag.update(num_new=10, num_trained=9, num_held_out=1, held_out_scenarios=1, teacher_target="soft",
                der_target="logits", q_y_entropy=0.5, expert_top1_before=0.3, expert_top1_after=0.2)
    f3 = store.write_parquet(store.artifact_path("demo", 1, "train", "train_diagnostics"), schemas.conform(
        "train_diagnostics", pa.Table.from_pylist([diag], schema=schemas.SCHEMAS["train_diagnostics"])))
    cat.register_artifact("demo", 1, "train", None, "train_diagnostics", f3, "parquet", "k3", "v0")
    out = {r["round"]: r for r in cat.query("SELECT * FROM round_diagnostics ORDER BY round").to_pylist()}
    r1, r2 = out[1], out[2]
    assert type(r1["kept_targets"]) is int and type(r1["teacher_top1_share"]) is float  # plain SQL types
    assert r1["mined_frames"] == 12 and r1["kept_targets"] == 10 and r1["distinct_teachers"] == 4
    assert r1["teacher_top1_share"] == pytest.approx(0.6) and r1["teacher_top10_share"] == pytest.approx(1.0)
    assert (r1["kept_far"], r1["kept_near"], r1["kept_recoverable"]) == (7, 3, 0)
    assert (r1["kept_failure"], r1["kept_risk"], r1["kept_conflict"]) == (5, 5, 0)
    assert (r1["discarded_low_best_score"], r1["discarded_no_valid_anchor"], r1["discarded_no_expert_future"]) == (1, 1, 0)
    assert r1["q_y_entropy"] == 0.5 and r1["expert_top1_before"] == 0.3 and r1["expert_top1_after"] == 0.2
    assert r2["teacher_top1_share"] == pytest.approx(1 / 12) and r2["teacher_top10_share"] == pytest.approx(10 / 12)
    assert r2["kept_recoverable"] == 12 and r2["num_trained"] is None  # no train file for round 2


def _zero(t: pa.DataType):
    """A filler value of a non-nullable column the test does not look at."""
    if pa.types.is_boolean(t):
        return False
    if pa.types.is_string(t):
        return ""
    if pa.types.is_list(t):
        return []
    return 0


def _rollout_rows(scenario_id: str, anchors: list, accel_mps2: list, probability: float) -> list[dict]:
    from r2lpl.sim.controller import StateIndex  # the view's column of ego_state follows it

    rows = []
    for step, (a, acc) in enumerate(zip(anchors, accel_mps2)):
        row = {f.name: None if f.nullable else _zero(f.type) for f in schemas.SCHEMAS["rollout_steps"]}
        state = [0.0] * len(StateIndex)
        state[StateIndex.VELOCITY], state[StateIndex.ACCELERATION] = 5.0, acc
        row.update(scenario_id=scenario_id, scenario_type="merge", step=step, time_s=0.1 * step,
                   ego_state=state, anchor_index=a,
                   anchor_probability=None if a is None else probability)
        rows.append(row)
    return rows


def test_the_pick_consistency_view_gives_switches_confidence_and_jerk_per_rollout(tmp_path) -> None:
    store = store_lib.Store(tmp_path)
    cat = catalog_lib.Catalog(tmp_path)
    cat.init()
    # round 2's rollout (pi_1): scenario a switches once in 3 step pairs, its acceleration steps
    # 0 -> 0.1 -> 0.3 -> 0.3 m/s^2 (jerk 1, 2, 0 m/s^3); scenario b keeps its pick and accelerates
    # evenly (jerk 1, 1); a step with no anchor (another planner) is left out, and no pair spans
    # two scenarios
    rows = (_rollout_rows("a", [1, 1, 2, 2], [0.0, 0.1, 0.3, 0.3], 0.5)
            + _rollout_rows("b", [7, 7, 7, None], [0.2, 0.3, 0.4, 9.0], 0.25))
    table = schemas.conform("rollout_steps", pa.Table.from_pylist(rows, schema=schemas.SCHEMAS["rollout_steps"]))
    f = store.write_parquet(store.artifact_path("demo", 2, "rollout", "rollout_steps", "0"), table)
    cat.register_artifact("demo", 2, "rollout", "0", "rollout_steps", f, "parquet", "k1", "v0")
    (r,) = cat.query("SELECT * FROM pick_consistency").to_pylist()
    assert (r["run"], r["round"], r["policy_round"], r["step_pairs"]) == ("demo", 2, 1, 5)
    assert r["pick_switch_share"] == pytest.approx(1 / 5)
    assert r["mean_pick_probability"] == pytest.approx((3 * 0.5 + 2 * 0.25) / 5)  # at the later step of each pair
    assert r["mean_abs_jerk_mps3"] == pytest.approx((1 + 2 + 0 + 1 + 1) / 5)
    assert r["p95_abs_jerk_mps3"] == pytest.approx(1.8)  # linear between 1 and 2 at 0.95 of 4 intervals
