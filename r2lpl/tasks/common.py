"""What every stage shares: small pydantic references, the code version, and resume.

A stage (or one shard of it) is `run_stage`: derive its deterministic key (stage name, its
config section, the sha256 of its inputs, the code version: `storage.resume.stage_key`),
return the catalog's complete artifacts for that key when their files still hash right
(status ``cached``), else compute, write atomically through the store, and record ``completed``
(or ``failed`` with the error) in ``stage_runs``: the files `register` collected during the
compute are registered in that same transaction, one commit per stage however many files. The catalog is the source of
truth; Prefect's own result cache is not used (tasks are ``NO_CACHE``).
"""

from __future__ import annotations

import contextvars
import functools
import hashlib
import logging
import os
import pathlib
from typing import Callable, Iterable, Sequence

import pydantic

from r2lpl.storage import catalog as catalog_lib
from r2lpl.storage import resume
from r2lpl.storage import store as store_lib

LOG = logging.getLogger("r2lpl.tasks")
# The registrations of the stage attempt computing now (run_stage), flushed with its completion.
_Pending = tuple[pathlib.Path, str, list[catalog_lib.ArtifactRecord]]  # catalog file, key, records
_PENDING: contextvars.ContextVar[_Pending | None] = contextvars.ContextVar("r2lpl_pending_artifacts", default=None)
DEFAULT_STORE = "runs"


class ArtifactRef(pydantic.BaseModel):
    """One complete artifact file, relative to the store root (what tasks pass around)."""

    model_config = pydantic.ConfigDict(frozen=True)

    rel_path: str
    sha256: str
    rows: int | None = None
    bytes: int | None = None

    @classmethod
    def of(cls, f: store_lib.ArtifactFile) -> "ArtifactRef":
        return cls(rel_path=f.rel_path, sha256=f.sha256, rows=f.rows, bytes=f.bytes)


class StageResult(pydantic.BaseModel):
    """What a stage run produced, and whether it was computed or found (``cached``)."""

    model_config = pydantic.ConfigDict(frozen=True)

    stage: str
    key: str
    status: str  # completed | cached
    files: tuple[ArtifactRef, ...]

    def file(self, suffix: str) -> ArtifactRef:
        (hit,) = [f for f in self.files if f.rel_path.endswith(suffix)]
        return hit


def resolve_store(store: str | os.PathLike | None) -> pathlib.Path:
    """``--store``, else ``$R2LPL_STORE``, else ./runs; absolute, created."""
    root = pathlib.Path(store or os.environ.get("R2LPL_STORE") or DEFAULT_STORE).expanduser().resolve()
    root.mkdir(parents=True, exist_ok=True)
    return root


@functools.lru_cache(maxsize=8)
def open_store(root: str) -> tuple[store_lib.Store, catalog_lib.Catalog]:
    """The store and its catalog (the catalog holds no connection open between calls)."""
    return store_lib.Store(root), catalog_lib.Catalog(root)


def code_version() -> str:
    """The code version keys hash: storage.resume's (package version + sources digest)."""
    return resume.code_version()


def digest(parts: Iterable[str]) -> str:
    """sha256 of a sequence of strings (ids, hashes), order-sensitive."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() + b"\n")
    return h.hexdigest()


def flow_run_id() -> str | None:
    """The Prefect flow run a task belongs to (None outside Prefect)."""
    try:
        from prefect.runtime import flow_run

        return str(flow_run.id) if flow_run.id else None
    except Exception:  # noqa: BLE001 — runtime lookups must never fail a stage
        return None


def logger() -> logging.Logger | logging.LoggerAdapter:
    """Prefect's run logger inside a task or flow (shown in the UI), else a module logger."""
    try:
        from prefect import get_run_logger

        return get_run_logger()
    except Exception:  # noqa: BLE001 — outside a run context
        return LOG


def register(cat: catalog_lib.Catalog, *, run: str, round_: int, stage: str, shard: int | None, name: str,
             file, key: str, fmt: str = "parquet") -> ArtifactRef:
    """Register a complete file under ``key``: inside run_stage's compute, with the stage's
    completion (one commit); outside one, at once."""
    record = catalog_lib.ArtifactRecord(run, round_, stage, shard, name, file, fmt, key, code_version())
    pending = _PENDING.get()
    if pending is not None and pending[0] == cat.path and pending[1] == key:
        pending[2].append(record)
    else:
        cat.register_artifacts([record])
    return ArtifactRef.of(file)


def file_of(st: store_lib.Store, rel: str, rows: int | None = None):
    """An ArtifactFile for a file some library wrote atomically into the store itself."""
    return store_lib.ArtifactFile(rel_path=rel, sha256=st.sha256(rel), rows=rows,
                                  bytes=os.path.getsize(st.abspath(rel)))


def run_stage(root: str | os.PathLike, *, run: str, round_: int, stage: str, section: dict,
              inputs: Sequence[str], compute: Callable[[str], Sequence[ArtifactRef]],
              shard: str | None = None, label: str | None = None) -> StageResult:
    """Resume-or-compute one stage (or shard): see the module docstring.

    ``compute(key)`` writes and registers the stage's artifacts under ``key`` and returns them.
    """
    st, cat = open_store(str(root))
    key = resume.stage_key(stage, {"run": run, "round": round_, **section}, list(inputs), code_version())
    log = logger()
    what = label or stage
    frid = flow_run_id()
    cat.stage_started(run, round_, stage, key, frid, shard=shard)
    check = resume.check(cat, st, key)
    if check.hit:
        cat.stage_finished(run, round_, stage, key, "cached", flow_run_id=frid, shard=shard)
        log.info("%s: reusing %d complete artifact(s) (key %s)", what, len(check.files), key[:12])
        return StageResult(stage=stage, key=key, status="cached", files=tuple(ArtifactRef.of(f) for f in check.files))
    if check.damaged:
        log.warning("%s: recomputing: %s (key %s)", what, check.reason, key[:12])
    pending: list[catalog_lib.ArtifactRecord] = []
    token = _PENDING.set((cat.path, key, pending))
    try:
        files = tuple(compute(key))
    except BaseException as e:  # files written so far stay unregistered: nothing will reuse them
        if isinstance(e, Exception) and getattr(e, "stage", None) is None:
            try:  # the innermost stage names the failure (it travels with the pickled exception)
                e.stage = what
            except AttributeError:
                pass
        cat.stage_finished(run, round_, stage, key, "failed", error=f"{type(e).__name__}: {e}",
                           flow_run_id=frid, shard=shard)
        raise
    finally:
        _PENDING.reset(token)
    cat.stage_finished(run, round_, stage, key, "completed", flow_run_id=frid, shard=shard, artifacts=pending)
    log.info("%s: computed %d artifact(s) (key %s)", what, len(files), key[:12])
    return StageResult(stage=stage, key=key, status="completed", files=files)


def resolve_all(futures: Sequence, labels: Sequence[str], what: str) -> list:
    """Every future's result, in order; if any failed, one error naming each failed one."""
    results, failed, stages = [], [], []
    for fut, label in zip(futures, labels, strict=True):
        try:
            results.append(fut.result())
        except BaseException as e:  # noqa: BLE001 — collected, re-raised below as one error
            failed.append(f"{label} ({type(e).__name__}: {e})")
            stages.append(failed_stage(e))
    if failed:
        err = RuntimeError(f"{len(failed)} of {len(labels)} {what} failed: " + "; ".join(failed))
        err.stage = next((s for s in stages if s), what)
        raise err
    return results


MAX_MESSAGE_CHARS = 600


def one_line(e: BaseException) -> str:
    """``Type: message`` on one line (whitespace folded), at most MAX_MESSAGE_CHARS."""
    text = f"{type(e).__name__}: {' '.join(str(e).split())}"
    return text if len(text) <= MAX_MESSAGE_CHARS else text[:MAX_MESSAGE_CHARS - 1] + "…"


def failed_stage(e: BaseException) -> str | None:
    """The stage a failure came from (run_stage's label), along the exception's causes."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if getattr(e, "stage", None):
            return e.stage
        e = e.__cause__ or e.__context__
    return None


class StageFailed(RuntimeError):
    """A flow's stage failed. Its message (the flow run's state message in Prefect's UI and
    `prefect flow-run inspect`) is one line: the stage, then its error."""

    def __init__(self, message: str, stage: str | None = None):
        super().__init__(message)
        self.stage = stage

    @classmethod
    def of(cls, e: BaseException, flow_name: str) -> "StageFailed":
        stage = failed_stage(e)
        where = f"stage {stage!r}" if stage else f"flow {flow_name!r}"
        return cls(f"{where} failed: {one_line(e)}", stage)
