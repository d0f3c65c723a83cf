"""The DuckDB catalog of a store: runs, artifacts, stage runs, and views over the Parquet tables.

``<store>/catalog.duckdb`` holds three tables (runs, artifacts, stage_runs); every path in them
is relative to the store root. DuckDB lets one process write a database file at a time (and
no process read it meanwhile), so nothing here keeps the file open: each call attaches it,
does its work and detaches it, retrying while another process holds the lock.

How: one in-memory DuckDB instance per process (creating an instance costs ~12 ms, attaching
a file to a live one well under 1 ms) and a process-wide lock around every attach/detach.
Views are session views, made each time a query session opens from the store root of that
moment, so a store that was moved or copied whole answers at its new place, and a glob
is re-expanded by every query, so a new round's file shows up with no re-registration.
(A view persisted in the file would freeze an absolute path, or a path relative to the
reader's working directory, and could not be created before the first file exists.)
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import functools
import glob
import io
import json
import logging
import os
import pathlib
import random
import re
import threading
import time
from typing import Iterator, Sequence

import duckdb
import pyarrow as pa

from r2lpl import jsonable
from r2lpl.storage import schemas, store as store_lib

log = logging.getLogger(__name__)

CATALOG_FILE = "catalog.duckdb"
ALIAS = "catalog"  # the attached file's name inside a session: `catalog.artifacts`
VIEWS = tuple(schemas.SCHEMAS)
CATALOG_TABLES = ("runs", "artifacts", "stage_runs")
STAGE_STATUSES = ("running", "completed", "failed", "cached")
DEFAULT_LOCK_TIMEOUT_S = 60.0
_DUCKDB_CONFIG = {
    # Only the extensions compiled into the wheel (parquet, json, icu): never download at run time.
    "autoinstall_known_extensions": False, "autoload_known_extensions": False,
    # No checkpoint per detach: the WAL (fsynced per commit) is folded into the file once it
    # passes ~32 KB. A checkpoint per short session doubled the cost of a registration, and a
    # longer WAL makes every attach replay more (measured: 16-32 KB is the sweet spot).
    # Copy catalog.duckdb.wal along with catalog.duckdb (copying the store folder whole does).
    "checkpoint_on_detach": "DISABLED", "checkpoint_threshold": "32KB",
}
_READ_STATEMENTS = ("SELECT", "EXPLAIN")  # DESCRIBE, SHOW, SUMMARIZE, FROM, VALUES parse as SELECT
_BACKOFF_S = (0.002, 0.05)  # first and largest sleep between lock retries [s]
# A writer that finds the file locked touches <catalog>.writer-waiting; readers hold off while
# it is this fresh. Without it, two readers querying in a loop keep a shared lock on the file
# almost all the time and starve the pipeline's writes (seen: 40 registrations took 38 s).
_WRITER_WAITING_FRESH_S = 0.5

_DDL = f"""
CREATE SEQUENCE IF NOT EXISTS {ALIAS}.catalog_ids;
CREATE TABLE IF NOT EXISTS {ALIAS}.runs (
    run VARCHAR PRIMARY KEY,            -- run id: the store's top-level folder
    config JSON NOT NULL,               -- the whole resolved RunConfig
    created TIMESTAMPTZ NOT NULL DEFAULT current_timestamp,
    updated TIMESTAMPTZ NOT NULL DEFAULT current_timestamp
);
CREATE TABLE IF NOT EXISTS {ALIAS}.artifacts (
    -- Append-only: re-registering a path adds a row; the row with the largest id is current.
    -- (DuckDB deletes and primary-key upserts cost 3-10x an append per short session.)
    -- ids come from one sequence shared with stage_runs and writers take turns on the file, so
    -- ids order all registrations and attempts: an attempt's artifacts are those of its key
    -- between its id and the key's next attempt (resume.cached relies on this).
    id BIGINT NOT NULL DEFAULT nextval('{ALIAS}.catalog_ids'),
    run VARCHAR NOT NULL,
    round INTEGER NOT NULL,
    stage VARCHAR NOT NULL,
    shard VARCHAR,                      -- NULL for an unsharded artifact
    name VARCHAR NOT NULL,              -- table or file name without shard and extension
    path VARCHAR NOT NULL,              -- relative to the store root
    format VARCHAR NOT NULL,            -- parquet | mcap | npz | pt | json | ...
    sha256 VARCHAR NOT NULL,
    num_rows BIGINT,                    -- NULL for non-tabular formats
    num_bytes BIGINT NOT NULL,
    key VARCHAR NOT NULL,               -- resume.stage_key of the stage (shard) that wrote it
    code_version VARCHAR NOT NULL,
    created TIMESTAMPTZ NOT NULL DEFAULT current_timestamp
);
CREATE TABLE IF NOT EXISTS {ALIAS}.stage_runs (
    id BIGINT NOT NULL DEFAULT nextval('{ALIAS}.catalog_ids'),
    run VARCHAR NOT NULL,
    round INTEGER NOT NULL,
    stage VARCHAR NOT NULL,
    shard VARCHAR,
    key VARCHAR NOT NULL,
    status VARCHAR NOT NULL,            -- running | completed | failed | cached
    started TIMESTAMPTZ NOT NULL DEFAULT current_timestamp,
    ended TIMESTAMPTZ,
    error VARCHAR,                      -- one line, for failed attempts
    flow_run_id VARCHAR                 -- Prefect flow-run id
);
"""


class CatalogError(Exception):
    """Anything a user can cause: the message is one line naming the thing and the fix."""


class CatalogMissingError(CatalogError):
    pass


class CatalogLockedError(CatalogError):
    pass


class CatalogQueryError(CatalogError):
    pass


class ReadOnlyQueryError(CatalogQueryError):
    pass


@dataclasses.dataclass(frozen=True)
class ArtifactRow:
    """One row of the artifacts table."""

    id: int
    run: str
    round: int
    stage: str
    shard: str | None
    name: str
    path: str
    format: str
    sha256: str
    num_rows: int | None
    num_bytes: int
    key: str
    code_version: str
    created: datetime.datetime

    @property
    def file(self) -> store_lib.ArtifactFile:
        return store_lib.ArtifactFile(rel_path=self.path, sha256=self.sha256, rows=self.num_rows, bytes=self.num_bytes)


@dataclasses.dataclass(frozen=True)
class ArtifactRecord:
    """A registration to make: a complete file of a stage attempt (``key``)."""

    run: str
    round: int
    stage: str
    shard: str | int | None
    name: str
    file: store_lib.ArtifactFile
    format: str
    key: str
    code_version: str

    def params(self) -> list:
        f = self.file
        return [self.run, self.round, self.stage, None if self.shard is None else str(self.shard), self.name,
                f.rel_path, self.format, f.sha256, f.rows, f.bytes, self.key, self.code_version]


_ARTIFACT_COLUMNS = ", ".join(f.name for f in dataclasses.fields(ArtifactRow))


# --- the process-wide engine ---------------------------------------------------------------

class _Engine:
    """One in-memory DuckDB instance and the lock that serialises its attach/detach."""

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.lock = threading.RLock()
        self.db = duckdb.connect(":memory:", config=_DUCKDB_CONFIG)


_engine: _Engine | None = None
_engine_init_lock = threading.Lock()


def _get_engine() -> _Engine:
    global _engine, _engine_init_lock
    if _engine is not None and _engine.pid != os.getpid():
        # Forked child: the parent's instance and locks are not ours to touch; start afresh.
        _engine, _engine_init_lock = None, threading.Lock()
    if _engine is None:
        with _engine_init_lock:
            if _engine is None:
                _engine = _Engine()
    return _engine


def _fresh(path: pathlib.Path) -> bool:
    try:
        return time.time() - path.stat().st_mtime < _WRITER_WAITING_FRESH_S
    except FileNotFoundError:
        return False


def _is_lock_error(e: duckdb.Error) -> bool:
    return "Could not set lock" in str(e) or "Conflicting lock" in str(e)


def one_line(e: BaseException) -> str:
    """A DuckDB error as one line: the message without the LINE/caret diagram."""
    lines = [ln.strip() for ln in str(e).splitlines()]
    out, skip = [], False
    for ln in lines:
        if ln.startswith("LINE "):
            skip = True  # the next line is the caret
            continue
        if skip or not ln:
            skip = False
            continue
        out.append(ln)
    return " ".join(out)


def _sql_str(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


class Catalog:
    """The catalog of the store at ``store_root`` (the file is created by the first write)."""

    def __init__(self, store_root: str | os.PathLike, lock_timeout_s: float = DEFAULT_LOCK_TIMEOUT_S):
        self.root = pathlib.Path(store_root).resolve()
        self.path = self.root / CATALOG_FILE
        self.lock_timeout_s = lock_timeout_s
        self._ready = False

    def __repr__(self) -> str:
        return f"Catalog({str(self.root)!r})"

    # --- sessions ----------------------------------------------------------------------------

    def _attach(self, cur: duckdb.DuckDBPyConnection, read_only: bool) -> None:
        if read_only and not self.path.is_file():
            raise CatalogMissingError(f"{self.path}: no catalog here; run a pipeline stage first, or point "
                                      "--store / R2LPL_STORE at a store folder")
        if not read_only:
            self.root.mkdir(parents=True, exist_ok=True)
        stmt = f"ATTACH {_sql_str(str(self.path))} AS {ALIAS}" + (" (READ_ONLY)" if read_only else "")
        waiting = self.path.with_name(self.path.name + ".writer-waiting")
        deadline = time.monotonic() + self.lock_timeout_s
        sleep_s = _BACKOFF_S[0]
        while True:
            if read_only and _fresh(waiting) and time.monotonic() < deadline:
                time.sleep(_BACKOFF_S[0] * random.uniform(1.0, 3.0))  # a writer goes first
                continue
            try:
                cur.execute(stmt)
                if not read_only:
                    waiting.unlink(missing_ok=True)
                return
            except duckdb.Error as e:
                if not _is_lock_error(e):
                    raise CatalogError(f"{self.path}: cannot open the catalog: {one_line(e)}") from e
                if time.monotonic() >= deadline:
                    raise CatalogLockedError(
                        f"{self.path}: locked by another process for over {self.lock_timeout_s:.0f} s "
                        "(a long query or a stuck writer?); retry later") from e
                if not read_only:
                    waiting.touch()
            # Jitter keeps two waiting processes from retrying in lockstep.
            time.sleep(sleep_s * random.uniform(0.5, 1.5))
            sleep_s = min(2 * sleep_s, _BACKOFF_S[1])

    @contextlib.contextmanager
    def _session(self, read_only: bool, attach: bool = True,
                 views: Sequence[str] = ()) -> Iterator[duckdb.DuckDBPyConnection]:
        engine = _get_engine()
        with engine.lock:
            cur = engine.db.cursor()  # own connection: temp views and USE stay in this session
            attached = False
            try:
                # Views first: binding them reads Parquet footers, which needs no lock on the file.
                self._create_views(cur, views)
                if attach:
                    self._attach(cur, read_only)
                    attached = True
                    if not read_only and not self._ready:
                        cur.execute(_DDL)
                        self._ready = True
                yield cur
            finally:
                try:
                    if attached:
                        cur.execute("USE memory")
                        cur.execute(f"DETACH {ALIAS}")
                finally:
                    cur.close()

    def init(self) -> None:
        """Create the catalog file and its tables if missing (every write does this too)."""
        with self._session(read_only=False):
            pass

    @contextlib.contextmanager
    def connect(self, read_only: bool = True, views: Sequence[str] = VIEWS) -> Iterator[duckdb.DuckDBPyConnection]:
        """A DuckDB connection for analysis (notebooks): the catalog tables plus the Parquet views.

        Keep it short: while it is open, writers of this store wait (DuckDB's file lock).
        """
        with self._session(read_only=read_only, views=views) as cur:
            cur.execute(f"USE {ALIAS}")
            yield cur

    # --- views -------------------------------------------------------------------------------

    def _table_globs(self, table: str) -> list[str]:
        base = glob.escape(str(self.root))
        return [f"{base}/*/round=*/*/{table}.parquet", f"{base}/*/round=*/*/{table}-*.parquet"]

    def view_sql(self, table: str) -> str | None:
        """The SELECT behind view ``table`` for the store as it is now; None if it has no file yet.

        Two globs, not ``<table>*``: ``memory_stats.parquet`` must not join the memory view.
        """
        globs = [g for g in self._table_globs(table) if next(glob.iglob(g), None) is not None]
        if not globs:
            return None
        prefix_len = len(str(self.root)) + 2  # 1-based substr past "<root>/"
        t = re.escape(table)
        return (
            f"SELECT regexp_extract(filename, '([^/]+)/round=[^/]+/[^/]+/[^/]+$', 1) AS run, "
            f"CAST(round AS INTEGER) AS round, "
            f"NULLIF(regexp_extract(filename, '/{t}-([^/]*)\\.parquet$', 1), '') AS shard, "
            f"* EXCLUDE (filename, round), substr(filename, {prefix_len}) AS path "
            f"FROM read_parquet([{', '.join(_sql_str(g) for g in globs)}], hive_partitioning = true, "
            f"union_by_name = true, filename = true)"
        )

    def _create_views(self, cur: duckdb.DuckDBPyConnection, tables: Sequence[str]) -> None:
        for table in tables:
            sql = self.view_sql(table)
            if sql is None:
                # No file yet: an empty temp table with the view's columns, so queries still bind.
                cur.register("_r2lpl_empty", schemas.view_schema(table).empty_table())
                cur.execute(f"CREATE OR REPLACE TEMP TABLE {table} AS SELECT * FROM _r2lpl_empty")
                cur.unregister("_r2lpl_empty")
            else:
                cur.execute(f"CREATE OR REPLACE TEMP VIEW {table} AS {sql}")

    # --- queries -----------------------------------------------------------------------------

    def query(self, sql: str, read_only: bool = True, params: Sequence | None = None) -> pa.Table:
        """Run ``sql`` (one or more statements) and return the last one's result.

        Unqualified names resolve to the catalog tables and the views. ``read_only`` refuses any
        statement other than a query (COPY TO, ATTACH, INSERT ... would write somewhere) on top
        of attaching the file read-only.
        """
        probe = _get_engine().db.cursor()
        try:
            statements = probe.extract_statements(sql)
        except duckdb.Error as e:
            raise CatalogQueryError(f"SQL: {one_line(e)}") from None
        finally:
            probe.close()
        if not statements:
            raise CatalogQueryError("SQL: no statement given")
        if read_only:
            for st in statements:
                kind = st.type.name
                if kind not in _READ_STATEMENTS:
                    raise ReadOnlyQueryError(
                        f"read-only: {kind} statements are refused; only queries run here "
                        "(SELECT, WITH, FROM, DESCRIBE, SHOW, SUMMARIZE, EXPLAIN)")
        names = table_names(statements)
        # Attach only what the query reads: a long query over Parquet views then does not hold
        # the catalog file's lock (writers would wait). No view read = SHOW TABLES and the like.
        views = [v for v in VIEWS if names is not None and v in names] or list(VIEWS)
        attach = names is None or len(views) == len(VIEWS) or any(t in names for t in CATALOG_TABLES)
        try:
            with self._session(read_only=read_only, attach=attach, views=views) as cur:
                if attach:
                    cur.execute(f"USE {ALIAS}")
                for st in statements[:-1]:
                    cur.execute(st).fetchall()  # drain: DuckDB refuses new work over a pending result
                rel = cur.sql(statements[-1].query, params=params)
                table = pa.table({}) if rel is None else rel.to_arrow_table()
        except duckdb.Error as e:  # bad SQL, or a view over a corrupt file
            raise CatalogQueryError(f"SQL: {one_line(e)}") from None
        return table

    # --- writes ------------------------------------------------------------------------------

    def _write(self, sql: str, params: Sequence) -> list[tuple]:
        with self._session(read_only=False) as cur:
            return cur.execute(sql, params).fetchall()

    def register_run(self, run: str, config: dict) -> None:
        """Record a run and its resolved config; a re-run updates the config and keeps ``created``."""
        self._write(
            f"INSERT INTO {ALIAS}.runs (run, config) VALUES (?, ?) "
            "ON CONFLICT (run) DO UPDATE SET config = excluded.config, updated = now()",
            [run, json.dumps(config, sort_keys=True, default=str)])

    def register_artifact(self, run: str, round_: int, stage: str, shard: str | int | None, name: str,
                          file: store_lib.ArtifactFile, format: str, key: str, code_version: str) -> int:
        """Record a complete file (after its atomic write); returns the artifact id.

        Call it between stage_started and stage_finished of ``key``: that is what lets
        resume.cached tell a finished attempt's outputs from a crashed one's. A stage's own
        files are better passed to stage_finished(..., artifacts=...): one commit for all.
        """
        return self.register_artifacts([ArtifactRecord(run, round_, stage, shard, name, file, format, key,
                                                       code_version)])[0]

    def register_artifacts(self, records: Sequence["ArtifactRecord"]) -> list[int]:
        """Record several complete files in one transaction; returns their ids in order."""
        if not records:
            return []
        with self._session(read_only=False) as cur:
            cur.execute("BEGIN")
            ids = self._insert_artifacts(cur, records)
            cur.execute("COMMIT")
        return ids

    @staticmethod
    def _insert_artifacts(cur: duckdb.DuckDBPyConnection, records: Sequence["ArtifactRecord"]) -> list[int]:
        # One multi-row INSERT: a commit costs ~7 ms here (the durable commit), a row inside it ~0.1 ms.
        values = ", ".join(["(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"] * len(records))
        params = [v for r in records for v in r.params()]
        rows = cur.execute(
            f"INSERT INTO {ALIAS}.artifacts (run, round, stage, shard, name, path, format, sha256, num_rows, "
            f"num_bytes, key, code_version) VALUES {values} RETURNING id", params).fetchall()
        return sorted(int(r[0]) for r in rows)  # ids follow the VALUES order (one sequence)

    def stage_started(self, run: str, round_: int, stage: str, key: str, flow_run_id: str | None = None,
                      shard: str | int | None = None) -> int:
        """Record a new attempt of a stage (status running); returns its stage_runs id."""
        rows = self._write(
            f"INSERT INTO {ALIAS}.stage_runs (run, round, stage, shard, key, status, flow_run_id) "
            "VALUES (?, ?, ?, ?, ?, 'running', ?) RETURNING id",
            [run, round_, stage, None if shard is None else str(shard), key,
             None if flow_run_id is None else str(flow_run_id)])
        return int(rows[0][0])

    def stage_finished(self, run: str, round_: int, stage: str, key: str, status: str, error: str | None = None,
                       flow_run_id: str | None = None, shard: str | int | None = None,
                       artifacts: Sequence["ArtifactRecord"] = ()) -> int:
        """Close the latest running attempt of ``key`` with ``status`` (completed | failed | cached).

        With no running attempt (a cache hit is recorded without one) a finished row is
        inserted; but ``completed`` needs a started attempt, else its artifacts could not be
        told apart. ``artifacts`` (completed only) are registered in the same transaction, so
        a stage's files and its completion land together, in one commit. Returns the
        stage_runs id.
        """
        if status not in STAGE_STATUSES or status == "running":
            raise ValueError(f"stage status {status!r}: use one of completed, failed, cached")
        if artifacts and status != "completed":
            raise ValueError(f"stage_finished({stage!r}, status={status!r}) with artifacts: only a completed "
                             "attempt registers files")
        error = None if error is None else " ".join(str(error).split())
        flow_run_id = None if flow_run_id is None else str(flow_run_id)
        with self._session(read_only=False) as cur:
            cur.execute("BEGIN")
            running = cur.execute(f"SELECT max(id) FROM {ALIAS}.stage_runs WHERE key = ? AND status = 'running'",
                                  [key]).fetchone()[0]
            if running is not None:
                if artifacts:
                    self._insert_artifacts(cur, artifacts)
                cur.execute(f"UPDATE {ALIAS}.stage_runs SET status = ?, ended = current_timestamp, error = ?, "
                            "flow_run_id = coalesce(?, flow_run_id) WHERE id = ?",
                            [status, error, flow_run_id, running])
                run_id = int(running)
            elif status == "completed":
                cur.execute("ROLLBACK")
                raise ValueError(f"stage_finished({stage!r}, status='completed') for key {key} with no running "
                                 "attempt: call Catalog.stage_started first")
            else:
                run_id = int(cur.execute(
                    f"INSERT INTO {ALIAS}.stage_runs (run, round, stage, shard, key, status, ended, error, "
                    "flow_run_id) VALUES (?, ?, ?, ?, ?, ?, current_timestamp, ?, ?) RETURNING id",
                    [run, round_, stage, None if shard is None else str(shard), key, status, error,
                     flow_run_id]).fetchone()[0])
            cur.execute("COMMIT")
        return run_id

    # --- reads used by resume ----------------------------------------------------------------

    def _read(self, sql: str, params: Sequence) -> list[tuple]:
        if not self.path.is_file():
            return []
        with self._session(read_only=True) as cur:
            return cur.execute(sql, params).fetchall()

    def find_artifacts(self, key: str) -> list[ArtifactRow]:
        """The current registrations (latest per path) made under ``key``, ordered by path."""
        rows = self._read(
            f"SELECT {_ARTIFACT_COLUMNS} FROM {ALIAS}.artifacts a WHERE key = ? AND id = "
            f"(SELECT max(id) FROM {ALIAS}.artifacts b WHERE b.path = a.path) ORDER BY path", [key])
        return [ArtifactRow(*r) for r in rows]

    def attempt_artifacts(self, key: str) -> tuple[int | None, list[ArtifactRow], dict[str, int]]:
        """For resume: the latest completed attempt of ``key``, the rows it registered, and for
        each of their paths the id of that path's current (latest) registration."""
        if not self.path.is_file():
            return None, [], {}
        with self._session(read_only=True) as cur:
            attempt = cur.execute(f"SELECT max(id) FROM {ALIAS}.stage_runs WHERE key = ? AND status = 'completed'",
                                  [key]).fetchone()[0]
            if attempt is None:
                return None, [], {}
            # The attempt's registrations: its key's, after its start, before the key's next attempt.
            window = (f"key = ? AND id > ? AND id < coalesce((SELECT min(id) FROM {ALIAS}.stage_runs "
                      "WHERE key = ? AND id > ?), 9223372036854775807)")
            window_params = [key, attempt, key, attempt]
            rows = [ArtifactRow(*r) for r in cur.execute(
                f"SELECT {_ARTIFACT_COLUMNS} FROM {ALIAS}.artifacts WHERE {window} ORDER BY path, id",
                window_params).fetchall()]
            latest = dict(cur.execute(
                f"SELECT path, max(id) FROM {ALIAS}.artifacts WHERE path IN "
                f"(SELECT path FROM {ALIAS}.artifacts WHERE {window}) GROUP BY path", window_params).fetchall())
        # One attempt may write a path twice; its last write is the one that counts.
        by_path = {r.path: r for r in rows}
        return int(attempt), list(by_path.values()), latest


def table_names(statements: Sequence[duckdb.Statement]) -> set[str] | None:
    """The lower-case names of the tables and views ``statements`` read, without catalog or schema
    (names in string literals or comments, and CTE names, are not among them); None where DuckDB
    cannot tell, or for a statement that is not a query (the caller then attaches everything)."""
    names: set[str] = set()
    for st in statements:
        found = _statement_table_names(st.query) if st.type.name in _READ_STATEMENTS else None
        if found is None:  # USE, SET, ...: their effect on name resolution is not in the names
            return None
        names |= found
    return names


@functools.lru_cache(maxsize=1024)  # a reader repeats its queries (the report, a notebook's loop)
def _statement_table_names(sql: str) -> frozenset[str] | None:
    with contextlib.closing(_get_engine().db.cursor()) as cur:
        try:
            found = duckdb.get_table_names(sql, connection=cur)
        except duckdb.Error:
            # get_table_names binds the statement over placeholder tables, which DuckDB cannot do
            # for a prepared parameter ($run) or a USING join (2.0: "Unexpected prepared
            # parameter", "Column ... does not exist on left side of join"): read the parse tree.
            found = _parsed_table_names(cur, sql)
    return None if found is None else frozenset(n.lower() for n in found)


def _parsed_table_names(cur: duckdb.DuckDBPyConnection, sql: str) -> set[str] | None:
    """The tables one SELECT statement reads, from its parse tree (``json_serialize_sql``: parsed,
    never bound); a name that a CTE in scope defines is the CTE. None for other statements."""
    try:
        tree = json.loads(cur.execute("SELECT json_serialize_sql($sql)", {"sql": sql}).fetchall()[0][0])
    except duckdb.Error:
        return None
    if tree.get("error"):
        return None  # "Only SELECT statements can be serialized" (EXPLAIN, PIVOT, ...)
    found: set[str] = set()

    def walk(node: object, ctes: frozenset[str]) -> None:
        if isinstance(node, list):
            for v in node:
                walk(v, ctes)
            return
        if not isinstance(node, dict):
            return
        if node.get("cte_map"):
            ctes = ctes | {e["key"].lower() for e in node["cte_map"].get("map", [])}
        if node.get("type") in ("BASE_TABLE", "SHOW_REF") and node.get("table_name"):
            name = node["table_name"].strip('"')
            if node.get("schema_name") or node.get("catalog_name") or name.lower() not in ctes:
                found.add(name)
        for v in node.values():
            walk(v, ctes)

    walk(tree.get("statements", []), frozenset())
    return found


# --- output formats for `r2lpl sql` ---------------------------------------------------------

def _plain(value: object) -> object:
    """A JSON-ready value: NaN/inf become null (JSON has no NaN), times ISO 8601, others their str.
    (Dict keys stay as they are: Arrow's rows and structs have str keys.)"""
    return jsonable.nan_to_null(value, _plain_leaf)


def _plain_leaf(value: object) -> object:
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, (datetime.datetime, datetime.date, datetime.time)):
        return value.isoformat()
    return str(value)


def _rows(table: pa.Table) -> Iterator[tuple]:
    # Column-wise: a join can return two columns of one name, which row dicts would merge.
    return zip(*(col.to_pylist() for col in table.columns))


def to_json(table: pa.Table) -> str:
    """A JSON array of row objects."""
    names = table.column_names
    return json.dumps([{k: _plain(v) for k, v in zip(names, row)} for row in _rows(table)])


def to_csv(table: pa.Table) -> str:
    """RFC 4180 CSV with a header; lists and structs as JSON, NULL as the empty field."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(table.column_names)
    for row in _rows(table):
        writer.writerow(["" if v is None else json.dumps(_plain(v)) if isinstance(v, (list, dict)) else _plain(v)
                         for v in row])
    return buf.getvalue()
