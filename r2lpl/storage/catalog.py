"""The DuckDB catalog of a store: runs, artifacts, stage runs, and views over the Parquet tables.

``<store>/catalog.duckdb`` holds three tables (runs, artifacts, stage_runs); every path in them
is relative to the store root. Here: the tables (DDL), registration of runs, artifacts and
stage attempts, resume's reads, queries, and the sessions that hold them together. Below it:
`catalog_file` (the process-wide DuckDB instance, attaching the file with retry on lock, the
readers' snapshot), `views` (the session views over the Parquet tables) and `sql` (which
tables a user's query reads; its result as JSON or CSV).

Nothing keeps the file open: each call attaches it, does its work and detaches it. Readers
never take the writer's lock: they attach the snapshot every write session publishes. A reader
therefore sees the catalog as of the last commit before its session opened, and a session
held open for an hour keeps the file it opened (the rename leaves it in place) while the
pipeline goes on writing.

A damaged Parquet file (truncated, extended, no footer) is kept out of the views with a
warning naming it, so queries that do not need it keep working; the next run of its stage
finds the same damage by sha256 (storage.resume) and recomputes it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import logging
import os
import pathlib
import threading
from typing import Iterator, Sequence

import duckdb
import pyarrow as pa

from r2lpl.storage import catalog_file as file_lib
from r2lpl.storage import processes
from r2lpl.storage import schemas, store as store_lib
from r2lpl.storage import sql as sql_lib
from r2lpl.storage import views as views_lib

log = logging.getLogger(__name__)

ALIAS = file_lib.ALIAS
VIEWS = tuple(schemas.SCHEMAS)
STAGE_STATUSES = ("running", "completed", "failed", "cached", "abandoned")
DEFAULT_LOCK_TIMEOUT_S = 60.0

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


# the errors callers catch; those of reaching the file are raised by catalog_file
CatalogError, CatalogMissingError, CatalogLockedError = (
    file_lib.CatalogError, file_lib.CatalogMissingError, file_lib.CatalogLockedError)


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


# Attempts this process started and has not finished: (catalog file, stage_runs id) -> key.
_OPEN_ATTEMPTS: dict[tuple[str, int], str] = {}
_OPEN_LOCK = threading.Lock()


class Catalog:
    """The catalog of the store at ``store_root`` (the file is created by the first write)."""

    def __init__(self, store_root: str | os.PathLike, lock_timeout_s: float = DEFAULT_LOCK_TIMEOUT_S):
        self.root = pathlib.Path(store_root).resolve()
        self.path = self.root / file_lib.CATALOG_FILE
        self.snapshot_path = self.root / file_lib.SNAPSHOT_FILE
        self.lock_timeout_s = lock_timeout_s
        self.skipped: list[str] = []  # the damaged files the last session's views left out, one line each
        self._ready = False

    def __repr__(self) -> str:
        return f"Catalog({str(self.root)!r})"

    # --- sessions ----------------------------------------------------------------------------

    def _attach(self, cur: duckdb.DuckDBPyConnection, read_only: bool) -> None:
        file_lib.attach(cur, self.path, read_only, self.lock_timeout_s)

    def _publish(self, cur: duckdb.DuckDBPyConnection) -> None:
        file_lib.publish(cur, self.snapshot_path)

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
                cur.execute(f"ATTACH {file_lib.sql_str(str(self.snapshot_path))} AS {ALIAS} (READ_ONLY)")
                return
            except duckdb.Error as e:
                # Renamed away between the check and the attach, or damaged: make a new one.
                if self.snapshot_path.is_file() and "No such file" not in str(e):
                    log.warning("%s: unreadable (%s); making it again", self.snapshot_path, file_lib.one_line(e))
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
        engine = file_lib.get_engine()
        lock = contextlib.nullcontext() if own_instance else engine.lock
        with lock:
            db = duckdb.connect(":memory:", config=file_lib.DUCKDB_CONFIG) if own_instance else None
            cur = db.cursor() if db is not None else engine.db.cursor()  # own connection: temp views, USE
            attached = False
            try:
                if attach and read_only:
                    self._attach_snapshot(cur)
                    attached = True
                sizes = views_lib.registered_sizes(cur) if attached and views else {}
                # A writer's views are made before it attaches: binding them reads Parquet footers.
                self.skipped = views_lib.create_views(cur, self.root, views, sizes)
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

    # --- queries -----------------------------------------------------------------------------

    def query(self, sql: str, read_only: bool = True, params: Sequence | None = None) -> pa.Table:
        """Run ``sql`` (one or more statements) and return the last one's result.

        Unqualified names resolve to the catalog tables and the views. ``read_only`` refuses any
        statement other than a query (COPY TO, ATTACH, INSERT ... would write somewhere) on top
        of attaching the file read-only.
        """
        probe = file_lib.get_engine().db.cursor()
        try:
            statements = probe.extract_statements(sql)
        except duckdb.Error as e:
            raise CatalogQueryError(f"SQL: {file_lib.one_line(e)}") from None
        finally:
            probe.close()
        if not statements:
            raise CatalogQueryError("SQL: no statement given")
        if read_only:
            for st in statements:
                kind = st.type.name
                if kind not in sql_lib.READ_STATEMENTS:
                    raise ReadOnlyQueryError(
                        f"read-only: {kind} statements are refused; only queries run here "
                        "(SELECT, WITH, FROM, DESCRIBE, SHOW, SUMMARIZE, EXPLAIN)")
        names = sql_lib.table_names(statements)
        # Make only the views the query reads (none read = SHOW TABLES and the like). A reader
        # attaches the snapshot, which holds no lock a writer needs, whenever there is a catalog:
        # its registered sizes tell a truncated file from a whole one.
        wanted = views_lib.reads_of(names or ())
        views = [v for v in VIEWS if names is not None and v in wanted] or list(VIEWS)
        attach = (names is None or len(views) == len(VIEWS) or any(t in names for t in file_lib.CATALOG_TABLES)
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
            raise CatalogQueryError(f"SQL: {file_lib.one_line(e)}") from None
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

    def run_config(self, run: str) -> dict | None:
        """The resolved config ``run`` was registered with (`register_run`); None for a run it lacks."""
        found = self._read(f"SELECT config FROM {ALIAS}.runs WHERE run = ?", [run])
        if not found:
            return None
        config = found[0][0]
        return json.loads(config) if isinstance(config, str) else config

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
        host, pid, pid_start = processes.this_process()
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
        this_host, this_pid, _ = processes.this_process()
        if host is None or pid is None:
            return False  # written before attempts recorded their process: nobody is left to end it
        if host != this_host:
            return True
        if pid == this_pid:  # ours: live only while this process has not ended or given it up
            with _OPEN_LOCK:
                return (str(self.path), attempt) in _OPEN_ATTEMPTS
        return processes.pid_alive(pid, pid_start)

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
