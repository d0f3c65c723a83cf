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

Readers never take the writer's lock: every write session, before it lets go of the file,
copies the three tables into ``catalog.snapshot.duckdb`` (a new file, renamed over the old
one), and every read-only session attaches that snapshot. A reader therefore sees the catalog
as of the last commit before its session opened, and a session held open for an hour keeps
the file it opened (the rename leaves it in place) while the pipeline goes on writing.

A damaged Parquet file (truncated, extended, no footer) is kept out of the views with a
warning naming it, so queries that do not need it keep working; the next run of its stage
finds the same damage by sha256 (storage.resume) and recomputes it.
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
import secrets
import socket
import threading
import time
from typing import Iterator, Sequence

import duckdb
import pyarrow as pa

from r2lpl import jsonable
from r2lpl.storage import schemas, store as store_lib, views as views_lib

log = logging.getLogger(__name__)

CATALOG_FILE = "catalog.duckdb"
SNAPSHOT_FILE = "catalog.snapshot.duckdb"  # what readers open: the tables as of the last commit
ALIAS = "catalog"  # the attached file's name inside a session: `catalog.artifacts`
VIEWS = tuple(schemas.SCHEMAS)
CATALOG_TABLES = ("runs", "artifacts", "stage_runs")
STAGE_STATUSES = ("running", "completed", "failed", "cached", "abandoned")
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
    status VARCHAR NOT NULL,            -- running | completed | failed | cached | abandoned
    started TIMESTAMPTZ NOT NULL DEFAULT current_timestamp,
    ended TIMESTAMPTZ,
    error VARCHAR,                      -- one line, for failed attempts
    flow_run_id VARCHAR                 -- Prefect flow-run id
);
-- Who runs an attempt, so a later run can tell a live one from one whose process is gone
-- (kill -9, a crash, a shard that could not record its end): see Catalog.stage_started.
ALTER TABLE {ALIAS}.stage_runs ADD COLUMN IF NOT EXISTS host VARCHAR;
ALTER TABLE {ALIAS}.stage_runs ADD COLUMN IF NOT EXISTS pid INTEGER;
ALTER TABLE {ALIAS}.stage_runs ADD COLUMN IF NOT EXISTS pid_start BIGINT;  -- the process's start (/proc ticks)
ALTER TABLE {ALIAS}.stage_runs ADD COLUMN IF NOT EXISTS abandoned TIMESTAMPTZ;  -- when found dead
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


_WARNED: set[tuple[pathlib.Path, str]] = set()  # (store, damaged-file warning) given by this process
# Attempts this process started and has not finished: (catalog file, stage_runs id) -> key.
_OPEN_ATTEMPTS: dict[tuple[str, int], str] = {}
_OPEN_LOCK = threading.Lock()


def _process_start(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot (/proc), None where unknown:
    with the pid it names one process, though pids are reused."""
    try:
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _this_process() -> tuple[str, int, int | None]:
    return socket.gethostname(), os.getpid(), _process_start(os.getpid())


def _pid_alive(pid: int, pid_start: int | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: alive
    now_start = _process_start(pid)
    if pid_start is not None and now_start is not None and now_start != pid_start:
        return False  # the pid now names another process
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return now_start is None  # no /proc here (alive by os.kill), or it has just exited
    except (OSError, IndexError):
        return True
    return state != "Z"  # a zombie runs nothing


def _sql_str(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


class Catalog:
    """The catalog of the store at ``store_root`` (the file is created by the first write)."""

    def __init__(self, store_root: str | os.PathLike, lock_timeout_s: float = DEFAULT_LOCK_TIMEOUT_S):
        self.root = pathlib.Path(store_root).resolve()
        self.path = self.root / CATALOG_FILE
        self.snapshot_path = self.root / SNAPSHOT_FILE
        self.lock_timeout_s = lock_timeout_s
        self.skipped: list[str] = []  # the damaged files the last session's views left out, one line each
        self._ready = False

    def __repr__(self) -> str:
        return f"Catalog({str(self.root)!r})"

    # --- sessions ----------------------------------------------------------------------------

    def _attach(self, cur: duckdb.DuckDBPyConnection, read_only: bool, path: pathlib.Path | None = None) -> None:
        """Attach the catalog file (``path``: another file under the same name) with retry on lock."""
        if read_only and not self.path.is_file():
            raise CatalogMissingError(f"{self.path}: no catalog here; run a pipeline stage first, or point "
                                      "--store / R2LPL_STORE at a store folder")
        if not read_only:
            self.root.mkdir(parents=True, exist_ok=True)
        path = path or self.path
        stmt = f"ATTACH {_sql_str(str(path))} AS {ALIAS}" + (" (READ_ONLY)" if read_only else "")
        waiting = self.path.with_name(self.path.name + ".writer-waiting")
        deadline = time.monotonic() + self.lock_timeout_s
        sleep_s = _BACKOFF_S[0]
        while True:
            if read_only and path == self.path and _fresh(waiting) and time.monotonic() < deadline:
                time.sleep(_BACKOFF_S[0] * random.uniform(1.0, 3.0))  # a writer goes first
                continue
            try:
                cur.execute(stmt)
                if not read_only:
                    waiting.unlink(missing_ok=True)
                return
            except duckdb.Error as e:
                if not _is_lock_error(e):
                    raise CatalogError(f"{path}: cannot open the catalog: {one_line(e)}") from e
                if time.monotonic() >= deadline:
                    raise CatalogLockedError(
                        f"{self.path}: locked by another process for over {self.lock_timeout_s:.0f} s "
                        "(a long query or a stuck writer?); retry later") from e
                if not read_only:
                    waiting.touch()
            # Jitter keeps two waiting processes from retrying in lockstep.
            time.sleep(sleep_s * random.uniform(0.5, 1.5))
            sleep_s = min(2 * sleep_s, _BACKOFF_S[1])

    def _publish(self, cur: duckdb.DuckDBPyConnection) -> None:
        """Copy the attached catalog's tables into a new snapshot file and rename it over the old one.

        Called while the catalog is attached (a writer's exclusive lock, or a reader's shared
        one), so no commit can land between the copy and the rename: the snapshot is always a
        state the catalog was in, and never goes back in time. A reader holding the old file
        keeps it (the rename drops the name, not the open file).
        """
        tmp = self.snapshot_path.with_name(f"{SNAPSHOT_FILE}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        alias = "r2lpl_snapshot"
        try:
            cur.execute(f"ATTACH {_sql_str(str(tmp))} AS {alias}")
            try:
                tables = {r[0] for r in cur.execute(
                    "SELECT table_name FROM duckdb_tables() WHERE database_name = ?", [ALIAS]).fetchall()}
                for table in CATALOG_TABLES:
                    if table in tables:
                        cur.execute(f"CREATE TABLE {alias}.{table} AS FROM {ALIAS}.{table}")
                cur.execute(f"CHECKPOINT {alias}")  # everything in the file: no WAL beside it
            finally:
                cur.execute(f"DETACH {alias}")
            pathlib.Path(f"{tmp}.wal").unlink(missing_ok=True)
            # No fsync: the snapshot is derived. After a crash a reader finds it unreadable (DuckDB
            # checksums every block) and makes it again; the fsync would double the publish's cost.
            os.replace(tmp, self.snapshot_path)
        except BaseException as e:
            tmp.unlink(missing_ok=True)
            pathlib.Path(f"{tmp}.wal").unlink(missing_ok=True)
            # A stale snapshot would show readers an older catalog than they think: drop it, the
            # next reader makes a fresh one from the catalog file.
            self.snapshot_path.unlink(missing_ok=True)
            if not isinstance(e, Exception):
                raise
            log.warning("%s: could not publish the readers' snapshot (%s); readers will make one",
                        self.snapshot_path, one_line(e))

    def _attach_snapshot(self, cur: duckdb.DuckDBPyConnection) -> None:
        """Attach the readers' snapshot as ``catalog``; make it first if there is none (a store
        written before snapshots, or one whose last publish failed)."""
        if not self.path.is_file():
            self._attach(cur, read_only=True)  # raises CatalogMissingError
        for _ in range(3):
            if not self.snapshot_path.is_file():
                self._attach(cur, read_only=True)  # the catalog itself, briefly: a shared lock
                try:
                    self._publish(cur)
                finally:
                    cur.execute("USE memory")
                    cur.execute(f"DETACH {ALIAS}")
            try:
                cur.execute(f"ATTACH {_sql_str(str(self.snapshot_path))} AS {ALIAS} (READ_ONLY)")
                return
            except duckdb.Error as e:
                # Renamed away between the check and the attach, or damaged: make a new one.
                if self.snapshot_path.is_file() and "No such file" not in str(e):
                    log.warning("%s: unreadable (%s); making it again", self.snapshot_path, one_line(e))
                    self.snapshot_path.unlink(missing_ok=True)
        raise CatalogError(f"{self.snapshot_path}: cannot open the readers' snapshot; delete it and retry")

    @contextlib.contextmanager
    def _session(self, read_only: bool, attach: bool = True, views: Sequence[str] = (),
                 own_instance: bool = False, publish: bool = True) -> Iterator[duckdb.DuckDBPyConnection]:
        """A connection with the catalog attached as ``catalog`` and ``views`` made.

        Read-only sessions attach the readers' snapshot, never the catalog file, so they hold no
        lock a writer waits for. ``own_instance``: a DuckDB instance of its own (a long
        notebook session must not hold the process-wide instance's lock either). A write session
        publishes the snapshot before it detaches (``publish=False``: it wrote nothing).
        """
        engine = _get_engine()
        lock = contextlib.nullcontext() if own_instance else engine.lock
        with lock:
            db = duckdb.connect(":memory:", config=_DUCKDB_CONFIG) if own_instance else None
            cur = db.cursor() if db is not None else engine.db.cursor()  # own connection: temp views, USE
            attached = False
            try:
                if attach and read_only:
                    self._attach_snapshot(cur)
                    attached = True
                sizes = self._registered_sizes(cur) if attached and views else {}
                # A writer's views are made before it attaches: binding them reads Parquet footers.
                self._create_views(cur, views, sizes)
                if attach and not read_only:
                    self._attach(cur, read_only)
                    attached = True
                    if not self._ready:
                        cur.execute(_DDL)
                        self._ready = True
                yield cur
                if attached and not read_only and publish:
                    cur.execute("USE memory")
                    self._publish(cur)
            finally:
                try:
                    if attached:
                        cur.execute("USE memory")
                        cur.execute(f"DETACH {ALIAS}")
                finally:
                    cur.close()
                    if db is not None:
                        db.close()

    def init(self) -> None:
        """Create the catalog file and its tables if missing (every write does this too)."""
        with self._session(read_only=False, publish=not (self._ready and self.snapshot_path.is_file())):
            pass

    @contextlib.contextmanager
    def connect(self, read_only: bool = True, views: Sequence[str] = VIEWS) -> Iterator[duckdb.DuckDBPyConnection]:
        """A DuckDB connection for analysis (notebooks): the catalog tables plus the Parquet views.

        Read-only (the default), it shows the catalog as of the last commit before it opened and
        keeps that view however long it stays open; the pipeline goes on writing meanwhile.
        ``read_only=False`` attaches the catalog file itself: writers wait while it is open.
        """
        with self._session(read_only=read_only, views=views, own_instance=read_only) as cur:
            cur.execute(f"USE {ALIAS}")
            yield cur

    # --- views -------------------------------------------------------------------------------

    def _table_globs(self, table: str) -> list[str]:
        base = glob.escape(str(self.root))
        return [f"{base}/*/round=*/*/{table}.parquet", f"{base}/*/round=*/*/{table}-*.parquet"]

    def _registered_sizes(self, cur: duckdb.DuckDBPyConnection) -> dict[str, int]:
        """Store-relative path -> registered size of every current Parquet registration."""
        try:
            return dict(cur.execute(f"SELECT path, arg_max(num_bytes, id) FROM {ALIAS}.artifacts "
                                    "WHERE format = 'parquet' GROUP BY path").fetchall())
        except duckdb.Error:  # a snapshot of a catalog that has no artifacts table yet
            return {}

    def damage(self, rel: str, registered_bytes: int | None = None) -> str | None:
        """Why the Parquet file ``rel`` cannot be read (one line), or None when it looks whole.

        Cheap enough for every file of every view (a stat and 12 bytes): the size against its
        registration, then the magic bytes at both ends and a footer length that fits. A byte
        altered inside a data page passes; resume's sha256 check catches it at the next run.
        """
        path = self.root / rel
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

    def view_sql(self, table: str, sizes: dict[str, int] | None = None) -> str | None:
        """The SELECT behind view ``table`` for the store as it is now; None if it has no file yet.

        Two globs, not ``<table>*``: ``memory_stats.parquet`` must not join the memory view.
        When every file looks whole (`damage`) the view reads the globs, re-expanded by each
        query; otherwise it lists the whole files (fixed for the session) and each damaged one
        is logged and added to ``self.skipped``.
        """
        sizes = sizes or {}
        prefix_len = len(str(self.root)) + 1
        files, damaged = [], []
        for g in self._table_globs(table):
            for path in sorted(glob.iglob(g)):
                rel = path[prefix_len:]
                why = self.damage(rel, sizes.get(rel))
                (damaged if why else files).append(why or path)
        for why in damaged:
            line = f"{why}; left out of the view {table} (the next run of its stage recomputes it)"
            # Once per process: the pipeline's own queries make every view, each time.
            log.log(logging.DEBUG if (self.root, line) in _WARNED else logging.WARNING, "%s", line)
            _WARNED.add((self.root, line))
            self.skipped.append(line)
        if not files:
            return None
        sources = ([g for g in self._table_globs(table) if next(glob.iglob(g), None) is not None] if not damaged
                   else files)
        t = re.escape(table)
        return (
            f"SELECT regexp_extract(filename, '([^/]+)/round=[^/]+/[^/]+/[^/]+$', 1) AS run, "
            f"CAST(round AS INTEGER) AS round, "
            f"NULLIF(regexp_extract(filename, '/{t}-([^/]*)\\.parquet$', 1), '') AS shard, "
            f"* EXCLUDE (filename, round), substr(filename, {prefix_len + 1}) AS path "
            f"FROM read_parquet([{', '.join(_sql_str(g) for g in sources)}], hive_partitioning = true, "
            f"union_by_name = true, filename = true)"
        )

    def _create_views(self, cur: duckdb.DuckDBPyConnection, tables: Sequence[str],
                      sizes: dict[str, int] | None = None) -> None:
        self.skipped = []
        for table in tables:
            sql = self.view_sql(table, sizes)
            if sql is None:
                # No file yet: an empty temp table with the view's columns, so queries still bind.
                cur.register("_r2lpl_empty", schemas.view_schema(table).empty_table())
                cur.execute(f"CREATE OR REPLACE TEMP TABLE {table} AS SELECT * FROM _r2lpl_empty")
                cur.unregister("_r2lpl_empty")
            else:
                cur.execute(f"CREATE OR REPLACE TEMP VIEW {table} AS {sql}")
        for name, (sql, reads) in views_lib.DERIVED_VIEWS.items():
            if all(t in tables for t in reads):
                cur.execute(f"CREATE OR REPLACE TEMP VIEW {name} AS {sql}")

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
        # Make only the views the query reads (none read = SHOW TABLES and the like). A reader
        # attaches the snapshot, which holds no lock a writer needs, whenever there is a catalog:
        # its registered sizes tell a truncated file from a whole one.
        wanted = views_lib.reads_of(names or ())
        views = [v for v in VIEWS if names is not None and v in wanted] or list(VIEWS)
        attach = (names is None or len(views) == len(VIEWS) or any(t in names for t in CATALOG_TABLES)
                  or (read_only and self.path.is_file()))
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
        """Record a new attempt of a stage (status running, with this process's host and pid);
        returns its stage_runs id.

        Earlier attempts of the same stage and shard still marked running whose process is gone
        (killed, crashed, or failed without recording it) are marked ``abandoned`` first, with
        the time they were found (`abandon_dead`).
        """
        shard = None if shard is None else str(shard)
        host, pid, pid_start = _this_process()
        with self._session(read_only=False) as cur:
            cur.execute("BEGIN")
            self._abandon_dead(cur, "run = ? AND round = ? AND stage = ? AND shard IS NOT DISTINCT FROM ?",
                               [run, round_, stage, shard])
            attempt = int(cur.execute(
                f"INSERT INTO {ALIAS}.stage_runs (run, round, stage, shard, key, status, flow_run_id, host, pid, "
                "pid_start) VALUES (?, ?, ?, ?, ?, 'running', ?, ?, ?, ?) RETURNING id",
                [run, round_, stage, shard, key, None if flow_run_id is None else str(flow_run_id), host, pid,
                 pid_start]).fetchone()[0])
            cur.execute("COMMIT")
        with _OPEN_LOCK:
            _OPEN_ATTEMPTS[(str(self.path), attempt)] = key
        return attempt

    def abandon_dead(self, run: str | None = None) -> list[int]:
        """Mark ``abandoned`` every running attempt (of ``run``, or all) whose process is gone;
        returns their ids. An attempt of another host is left as it is: its liveness cannot be
        judged from here."""
        with self._session(read_only=False) as cur:
            cur.execute("BEGIN")
            ids = self._abandon_dead(cur, "TRUE" if run is None else "run = ?", [] if run is None else [run])
            cur.execute("COMMIT")
        return ids

    def _abandon_dead(self, cur: duckdb.DuckDBPyConnection, where: str, params: list) -> list[int]:
        rows = cur.execute(f"SELECT id, host, pid, pid_start FROM {ALIAS}.stage_runs WHERE status = 'running' "
                           f"AND ({where})", params).fetchall()
        dead = [int(i) for i, host, pid, start in rows if not self._alive(int(i), host, pid, start)]
        if dead:
            marks = ", ".join("?" * len(dead))
            cur.execute(f"UPDATE {ALIAS}.stage_runs SET status = 'abandoned', abandoned = current_timestamp, "
                        "error = coalesce(error, 'abandoned: its process ' || coalesce(pid::VARCHAR, '?') || "
                        "' on ' || coalesce(host, 'an unrecorded host') || ' was gone') "
                        f"WHERE id IN ({marks})", dead)
            log.warning("%s: %d attempt(s) left running by a process that is gone marked abandoned (ids %s)",
                        self.path, len(dead), ", ".join(map(str, dead)))
        return dead

    def _alive(self, attempt: int, host: str | None, pid: int | None, pid_start: int | None) -> bool:
        """Whether the process of a running attempt may still be running it."""
        this_host, this_pid, _ = _this_process()
        if host is None or pid is None:
            return False  # written before attempts recorded their process: nobody is left to end it
        if host != this_host:
            return True
        if pid == this_pid:  # ours: live only while this process has not ended or given it up
            with _OPEN_LOCK:
                return (str(self.path), attempt) in _OPEN_ATTEMPTS
        return _pid_alive(pid, pid_start)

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
        try:
            return self._stage_finished(run, round_, stage, key, status, error, flow_run_id, shard, artifacts)
        finally:
            # Ended, or given up if recording it failed (a lock held too long): either way not
            # live any more, so the next attempt of the stage marks a row left running abandoned.
            with _OPEN_LOCK:
                for k in [k for k, v in _OPEN_ATTEMPTS.items() if k[0] == str(self.path) and v == key]:
                    del _OPEN_ATTEMPTS[k]

    def _stage_finished(self, run, round_, stage, key, status, error, flow_run_id, shard, artifacts) -> int:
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
