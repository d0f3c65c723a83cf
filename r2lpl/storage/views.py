"""The catalog's views, made afresh by every `catalog.Catalog` session: one per Parquet table
over the store's files (`view_sql`: a run / round / shard column from each file's path; a
damaged file left out with a warning, `damage`), and views derived from those in SQL
(`DERIVED_VIEWS`, made in every session whose views include all the ones they read; a query
naming one gets them).

Views are session views, made each time a query session opens from the store root of that
moment, so a store that was moved or copied whole answers at its new place, and a glob
is re-expanded by every query, so a new round's file shows up with no re-registration.
(A view persisted in the file would freeze an absolute path, or a path relative to the
reader's working directory, and could not be created before the first file exists.)

``round_diagnostics`` (issue 19): per run and round, what shows a round collapsing before its
scores do — teacher concentration of the kept targets (the most frequent teacher's share and
the ten most frequent's), frames per class, primary reason and discard reason, joined with the
train stage's ``train_diagnostics`` row (entropy of q^Y and of the DER targets, top-1 and pick
distance before and after training, held-out top-1).

``pick_consistency`` (issue 19): per run and round, over the round's rollout (which drives
π_{r−1}, ``policy_round``): the share of consecutive planned steps whose executed anchor
changes, the mean probability of the executed anchor, and the mean and 95th percentile of
|Δ acceleration| / Δt between consecutive steps [m/s³].
"""

from __future__ import annotations

import glob
import logging
import pathlib
import re
from typing import Iterable, Sequence

import duckdb

from r2lpl.storage import catalog_file as file_lib
from r2lpl.storage import schemas

log = logging.getLogger("r2lpl.storage.catalog")  # one log for all the catalog's warnings
_WARNED: set[tuple[pathlib.Path, str]] = set()  # (store, damaged-file warning) given by this process

_COUNTS = ", ".join(
    [f"count(*) FILTER (NOT discarded AND state_class = '{c}') AS kept_{c}" for c in schemas.STATE_CLASSES]
    + [f"count(*) FILTER (NOT discarded AND primary_reason = '{g}') AS kept_{g}" for g in schemas.REASONS]
    + [f"count(*) FILTER (discarded AND discard_reason = '{r}') AS discarded_{r}"
       for r in schemas.DISCARD_REASONS])
ROUND_DIAGNOSTICS_SQL = f"""
WITH kept AS (SELECT run, round, target_ids[1] AS teacher FROM targets WHERE NOT discarded AND len(target_ids) > 0),
     per_teacher AS (SELECT run, round, teacher, count(*) AS n FROM kept GROUP BY ALL),
     ranked AS (SELECT *, row_number() OVER (PARTITION BY run, round ORDER BY n DESC, teacher) AS rank
                FROM per_teacher),
     concentration AS (SELECT run, round, CAST(sum(n) AS BIGINT) AS kept_targets, count(*) AS distinct_teachers,
                              CAST(max(n) / sum(n) AS DOUBLE) AS teacher_top1_share,
                              CAST(sum(n) FILTER (rank <= 10) / sum(n) AS DOUBLE) AS teacher_top10_share
                       FROM ranked GROUP BY ALL),
     counts AS (SELECT run, round, count(*) AS mined_frames, {_COUNTS} FROM targets GROUP BY ALL)
SELECT coalesce(c.run, d.run) AS run, coalesce(c.round, d.round) AS round, c.mined_frames,
       coalesce(k.kept_targets, 0) AS kept_targets, k.distinct_teachers, k.teacher_top1_share,
       k.teacher_top10_share, c.* EXCLUDE (run, round, mined_frames), d.* EXCLUDE (run, round, shard, path)
FROM counts c LEFT JOIN concentration k ON k.run = c.run AND k.round = c.round
FULL JOIN train_diagnostics d ON d.run = c.run AND d.round = c.round
"""
# rollout_steps.ego_state is (x, y, heading, speed, accel, steering, steering rate): SQL's 1-based index
# of the longitudinal acceleration (sim.controller.StateIndex.ACCELERATION + 1; storage imports no sim)
_EGO_ACCEL = 5
PICK_CONSISTENCY_SQL = f"""
WITH steps AS (
    SELECT run, round, anchor_index, anchor_probability, time_s, ego_state[{_EGO_ACCEL}] AS accel,
           lag(anchor_index) OVER w AS prev_anchor, lag(ego_state[{_EGO_ACCEL}]) OVER w AS prev_accel,
           lag(time_s) OVER w AS prev_time
    FROM rollout_steps WHERE anchor_index IS NOT NULL
    WINDOW w AS (PARTITION BY run, round, scenario_id ORDER BY step)),
     pairs AS (SELECT *, abs(accel - prev_accel) / (time_s - prev_time) AS jerk FROM steps
               WHERE prev_anchor IS NOT NULL AND time_s > prev_time)
SELECT run, round, round - 1 AS policy_round, count(*) AS step_pairs,
       avg(CAST(anchor_index <> prev_anchor AS DOUBLE)) AS pick_switch_share,
       CAST(avg(anchor_probability) AS DOUBLE) AS mean_pick_probability,
       avg(jerk) AS mean_abs_jerk_mps3, quantile_cont(jerk, 0.95) AS p95_abs_jerk_mps3
FROM pairs GROUP BY run, round
"""
DERIVED_VIEWS: dict[str, tuple[str, tuple[str, ...]]] = {
    # per round: teacher concentration (top-1 / top-10 share of the kept targets' teachers),
    # frames per class, reason and discard reason, and the train stage's diagnostics
    "round_diagnostics": (ROUND_DIAGNOSTICS_SQL, ("targets", "train_diagnostics")),
    # per round's rollout (it drives pi_{r-1}): how often and how far the executed pick jumps
    # between consecutive steps, and how sure it is: a comfort loss shows here first
    "pick_consistency": (PICK_CONSISTENCY_SQL, ("rollout_steps",)),
}


def reads_of(names: Iterable[str]) -> set[str]:
    """``names`` plus every view the derived views among them read."""
    names = set(names)
    return names | {t for d, (_, reads) in DERIVED_VIEWS.items() if d in names for t in reads}


# --- the views over the Parquet tables ------------------------------------------------------


def table_globs(root: pathlib.Path, table: str) -> list[str]:
    """The globs of a table's Parquet files under a store root: every run, round and stage."""
    base = glob.escape(str(root))
    return [f"{base}/*/round=*/*/{table}.parquet", f"{base}/*/round=*/*/{table}-*.parquet"]


def registered_sizes(cur: duckdb.DuckDBPyConnection) -> dict[str, int]:
    """Store-relative path -> registered size of every current Parquet registration."""
    try:
        return dict(cur.execute(f"SELECT path, arg_max(num_bytes, id) FROM {file_lib.ALIAS}.artifacts "
                                "WHERE format = 'parquet' GROUP BY path").fetchall())
    except duckdb.Error:  # a snapshot of a catalog that has no artifacts table yet
        return {}


def damage(root: pathlib.Path, rel: str, registered_bytes: int | None = None) -> str | None:
    """Why the Parquet file ``rel`` cannot be read (one line), or None when it looks whole.

    Cheap enough for every file of every view (a stat and 12 bytes): the size against its
    registration, then the magic bytes at both ends and a footer length that fits. A byte
    altered inside a data page passes; resume's sha256 check catches it at the next run.
    """
    path = root / rel
    try:
        size = path.stat().st_size
        if registered_bytes is not None and size != registered_bytes:
            what = "truncated" if size < registered_bytes else "altered"
            return f"{rel}: {what} ({size} bytes, registered {registered_bytes})"
        with open(path, "rb") as f:
            head = f.read(4)
            if size < 12:
                return f"{rel}: not a Parquet file ({size} bytes)"
            f.seek(size - 8)
            tail = f.read(8)
    except OSError as e:
        return f"{rel}: unreadable ({e.strerror})"
    footer = int.from_bytes(tail[:4], "little")
    if head != b"PAR1" or tail[4:] != b"PAR1" or footer + 12 > size:
        return f"{rel}: not a whole Parquet file (no footer: truncated or overwritten)"
    return None


def view_sql(root: pathlib.Path, table: str, sizes: dict[str, int] | None = None,
             skipped: list[str] | None = None) -> str | None:
    """The SELECT behind view ``table`` for the store at ``root`` as it is now; None if it has no file yet.

    Two globs, not ``<table>*``: ``memory_stats.parquet`` must not join the memory view.
    When every file looks whole (`damage`) the view reads the globs, re-expanded by each
    query; otherwise it lists the whole files (fixed for the session) and each damaged one
    is logged and added to ``skipped``.
    """
    sizes = sizes or {}
    prefix_len = len(str(root)) + 1
    files, damaged = [], []
    for g in table_globs(root, table):
        for path in sorted(glob.iglob(g)):
            rel = path[prefix_len:]
            why = damage(root, rel, sizes.get(rel))
            (damaged if why else files).append(why or path)
    for why in damaged:
        line = f"{why}; left out of the view {table} (the next run of its stage recomputes it)"
        # Once per process: the pipeline's own queries make every view, each time.
        log.log(logging.DEBUG if (root, line) in _WARNED else logging.WARNING, "%s", line)
        _WARNED.add((root, line))
        if skipped is not None:
            skipped.append(line)
    if not files:
        return None
    sources = ([g for g in table_globs(root, table) if next(glob.iglob(g), None) is not None] if not damaged
               else files)
    t = re.escape(table)
    return (
        f"SELECT regexp_extract(filename, '([^/]+)/round=[^/]+/[^/]+/[^/]+$', 1) AS run, "
        f"CAST(round AS INTEGER) AS round, "
        f"NULLIF(regexp_extract(filename, '/{t}-([^/]*)\\.parquet$', 1), '') AS shard, "
        f"* EXCLUDE (filename, round), substr(filename, {prefix_len + 1}) AS path "
        f"FROM read_parquet([{', '.join(file_lib.sql_str(g) for g in sources)}], hive_partitioning = true, "
        f"union_by_name = true, filename = true)"
    )


def create_views(cur: duckdb.DuckDBPyConnection, root: pathlib.Path, tables: Sequence[str],
                 sizes: dict[str, int] | None = None) -> list[str]:
    """Make the session views ``tables`` over the store at ``root`` (an empty table where no
    file exists yet), and the derived views whose inputs are among them; returns the damaged
    files left out, one line each."""
    skipped: list[str] = []
    for table in tables:
        sql = view_sql(root, table, sizes, skipped)
        if sql is None:
            # No file yet: an empty temp table with the view's columns, so queries still bind.
            cur.register("_r2lpl_empty", schemas.view_schema(table).empty_table())
            cur.execute(f"CREATE OR REPLACE TEMP TABLE {table} AS SELECT * FROM _r2lpl_empty")
            cur.unregister("_r2lpl_empty")
        else:
            cur.execute(f"CREATE OR REPLACE TEMP VIEW {table} AS {sql}")
    for name, (sql, reads) in DERIVED_VIEWS.items():
        if all(t in tables for t in reads):
            cur.execute(f"CREATE OR REPLACE TEMP VIEW {name} AS {sql}")
    return skipped
