"""The catalog file and how a session reaches it (storage.catalog's sessions stand on this).

DuckDB lets one process write a database file at a time (and no process read it meanwhile),
so nothing keeps the file open: each session attaches it, does its work and detaches it,
retrying while another process holds the lock (`attach`). One in-memory DuckDB instance per
process (`get_engine`: creating an instance costs ~12 ms, attaching a file to a live one well
under 1 ms) with a process-wide lock around every attach/detach.

Readers never take the writer's lock: every write session, before it lets go of the file,
copies the three tables into ``catalog.snapshot.duckdb`` (`publish`: a new file, renamed over
the old one), and every read-only session attaches that snapshot.
"""

from __future__ import annotations

import logging
import os
import pathlib
import random
import secrets
import threading
import time

import duckdb

log = logging.getLogger("r2lpl.storage.catalog")  # one log for all the catalog's warnings

CATALOG_FILE = "catalog.duckdb"
SNAPSHOT_FILE = "catalog.snapshot.duckdb"  # what readers open: the tables as of the last commit
ALIAS = "catalog"  # the attached file's name inside a session: `catalog.artifacts`
CATALOG_TABLES = ("runs", "artifacts", "stage_runs")
DUCKDB_CONFIG = {
    # Only the extensions compiled into the wheel (parquet, json, icu): never download at run time.
    "autoinstall_known_extensions": False, "autoload_known_extensions": False,
    # No checkpoint per detach: the WAL (fsynced per commit) is folded into the file once it
    # passes ~32 KB. A checkpoint per short session doubled the cost of a registration, and a
    # longer WAL makes every attach replay more (measured: 16-32 KB is the sweet spot).
    # Copy catalog.duckdb.wal along with catalog.duckdb (copying the store folder whole does).
    "checkpoint_on_detach": "DISABLED", "checkpoint_threshold": "32KB",
}
_BACKOFF_S = (0.002, 0.05)  # first and largest sleep between lock retries [s]
# A writer that finds the file locked touches <catalog>.writer-waiting; readers hold off while
# it is this fresh. Without it, two readers querying in a loop keep a shared lock on the file
# almost all the time and starve the pipeline's writes (seen: 40 registrations took 38 s).
_WRITER_WAITING_FRESH_S = 0.5


class CatalogError(Exception):
    """Anything a user can cause: the message is one line naming the thing and the fix."""


class CatalogMissingError(CatalogError):
    pass


class CatalogLockedError(CatalogError):
    pass


# --- the process-wide engine ---------------------------------------------------------------

class _Engine:
    """One in-memory DuckDB instance and the lock that serialises its attach/detach."""

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.lock = threading.RLock()
        self.db = duckdb.connect(":memory:", config=DUCKDB_CONFIG)


_engine: _Engine | None = None
_engine_init_lock = threading.Lock()


def get_engine() -> _Engine:
    """This process's DuckDB instance (a forked child makes its own)."""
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


def sql_str(s: str) -> str:
    """``s`` as an SQL string literal."""
    return "'" + s.replace("'", "''") + "'"


def attach(cur: duckdb.DuckDBPyConnection, catalog_path: pathlib.Path, read_only: bool, lock_timeout_s: float,
           path: pathlib.Path | None = None) -> None:
    """Attach the catalog file ``catalog_path`` as ``catalog`` (``path``: another file under the
    same name), retrying while another process holds the lock, for at most ``lock_timeout_s``."""
    if read_only and not catalog_path.is_file():
        raise CatalogMissingError(f"{catalog_path}: no catalog here; run a pipeline stage first, or point "
                                  "--store / R2LPL_STORE at a store folder")
    if not read_only:
        catalog_path.parent.mkdir(parents=True, exist_ok=True)
    path = path or catalog_path
    stmt = f"ATTACH {sql_str(str(path))} AS {ALIAS}" + (" (READ_ONLY)" if read_only else "")
    waiting = catalog_path.with_name(catalog_path.name + ".writer-waiting")
    deadline = time.monotonic() + lock_timeout_s
    sleep_s = _BACKOFF_S[0]
    while True:
        if read_only and path == catalog_path and _fresh(waiting) and time.monotonic() < deadline:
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
                    f"{catalog_path}: locked by another process for over {lock_timeout_s:.0f} s "
                    "(a long query or a stuck writer?); retry later") from e
            if not read_only:
                waiting.touch()
        # Jitter keeps two waiting processes from retrying in lockstep.
        time.sleep(sleep_s * random.uniform(0.5, 1.5))
        sleep_s = min(2 * sleep_s, _BACKOFF_S[1])


def publish(cur: duckdb.DuckDBPyConnection, snapshot_path: pathlib.Path) -> None:
    """Copy the attached catalog's tables into a new snapshot file ``snapshot_path`` and rename it
    over the old one.

    Called while the catalog is attached (a writer's exclusive lock, or a reader's shared
    one), so no commit can land between the copy and the rename: the snapshot is always a
    state the catalog was in, and never goes back in time. A reader holding the old file
    keeps it (the rename drops the name, not the open file).
    """
    tmp = snapshot_path.with_name(f"{SNAPSHOT_FILE}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    alias = "r2lpl_snapshot"
    try:
        cur.execute(f"ATTACH {sql_str(str(tmp))} AS {alias}")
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
        os.replace(tmp, snapshot_path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        pathlib.Path(f"{tmp}.wal").unlink(missing_ok=True)
        # A stale snapshot would show readers an older catalog than they think: drop it, the
        # next reader makes a fresh one from the catalog file.
        snapshot_path.unlink(missing_ok=True)
        if not isinstance(e, Exception):
            raise
        log.warning("%s: could not publish the readers' snapshot (%s); readers will make one",
                    snapshot_path, one_line(e))
