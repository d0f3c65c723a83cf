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
import time
from typing import Callable, Iterable, Sequence

import numpy as np
import pydantic

from r2lpl.storage import catalog as catalog_lib
from r2lpl.storage import resume
from r2lpl.storage import store as store_lib

LOG = logging.getLogger("r2lpl.tasks")
# The registrations of the stage attempt computing now (run_stage), flushed with its completion.
_Pending = tuple[pathlib.Path, str, list[catalog_lib.ArtifactRecord]]  # catalog file, key, records
_PENDING: contextvars.ContextVar[_Pending | None] = contextvars.ContextVar("r2lpl_pending_artifacts", default=None)
DEFAULT_STORE = "runs"
# The label of the stage attempt computing now (run_stage), for its progress lines.
_LABEL: contextvars.ContextVar[str | None] = contextvars.ContextVar("r2lpl_stage_label", default=None)
PROGRESS_EVERY_S = float(os.environ.get("R2LPL_PROGRESS_EVERY_S", "5"))  # one progress line per this many s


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
    label_token = _LABEL.set(what)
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
        _LABEL.reset(label_token)
    cat.stage_finished(run, round_, stage, key, "completed", flow_run_id=frid, shard=shard, artifacts=pending)
    log.info("%s: computed %d artifact(s) (key %s)", what, len(files), key[:12])
    return StageResult(stage=stage, key=key, status="completed", files=files)


def _duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


class Progress:
    """A long stage's progress while it runs: ``label: done/total unit (pct), rate unit/s, ~time
    left``, one line at most every ``every_s`` (and a last one when a line was printed before),
    through the run logger: the console, and inside a Prefect task its task run logs (the UI).
    A call costs a counter update and a clock read (about a microsecond); the throttle keeps the
    logging out of the loop."""

    def __init__(self, label: str, total: int, unit: str = "items", every_s: float | None = None,
                 log: logging.Logger | logging.LoggerAdapter | None = None, clock: Callable[[], float] = time.monotonic):
        self.label, self.total, self.unit = label, max(int(total), 0), unit
        self.every_s = PROGRESS_EVERY_S if every_s is None else every_s
        self.log = log or logger()
        self.clock = clock
        self.start = self.last = clock()
        self.done = 0
        self.lines = 0
        self.extra = ""

    def __call__(self, n: int = 1) -> None:
        self.advance(n)

    def advance(self, n: int = 1) -> None:
        self.update(self.done + n)

    def update(self, done: int, extra: str = "") -> None:
        """Set the count (e.g. the optimiser step); ``extra`` is appended to the line (a loss)."""
        self.done = done
        if extra:
            self.extra = extra
        now = self.clock()
        finished = self.total and done >= self.total
        if now - self.last >= self.every_s or (finished and self.lines):
            self.last = now
            self.lines += 1
            self.log.info("%s", self.line(now))
            if finished:
                self.lines = 0  # one last line only

    def line(self, now: float | None = None) -> str:
        elapsed = (self.clock() if now is None else now) - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        pct = f" ({100 * self.done / self.total:.0f} %)" if self.total else ""
        if self.total and self.done >= self.total:
            left = f"done in {_duration(elapsed)}"
        elif rate > 0 and self.total:
            left = f"~{_duration((self.total - self.done) / rate)} left"
        else:
            left = "time left unknown"
        extra = f", {self.extra}" if self.extra else ""
        return f"{self.label}: {self.done}/{self.total or '?'} {self.unit}{pct}, {rate:.3g} {self.unit}/s, {left}{extra}"


def progress(total: int, unit: str = "items", label: str | None = None) -> Progress:
    """A `Progress` for the stage computing now (named by its run_stage label)."""
    return Progress(label or _LABEL.get() or "stage", total, unit)


def resolve_all(futures: Sequence, labels: Sequence[str], what: str) -> list:
    """Every future's result, in order; if any failed, one error naming each failed one.

    Only failures of the work (an ``Exception``) are collected: an interrupt of the waiting
    process itself (Ctrl-C, SIGTERM as SystemExit or Prefect's TerminationSignal) propagates
    at once, so a plain ``kill`` stops the run instead of reading as a failed shard after
    the others finish."""
    results, failed, stages = [], [], []
    for fut, label in zip(futures, labels, strict=True):
        try:
            results.append(fut.result())
        except Exception as e:  # noqa: BLE001 — collected, re-raised below as one error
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


# ----------------------------------------------------------------------------- shards (rollout, retrieve, evaluate)


class Shard(pydantic.BaseModel):
    """A fixed slice of the set: shard ``index`` of ``count``, its scenario ids in order."""

    model_config = pydantic.ConfigDict(frozen=True)

    index: int
    count: int
    scenario_ids: tuple[str, ...]

    @property
    def sha256(self) -> str:
        return digest(self.scenario_ids)


def plan_shards(index: Sequence[tuple[str, str]], count: int) -> list[Shard]:
    """Scenarios sorted by (map_id, scenario_id), cut into ``count`` contiguous near-equal shards
    (fewer if the set is smaller); depends on the set and ``count`` only."""
    ids = [sid for _, sid in sorted(index)]
    parts = [p for p in np.array_split(np.arange(len(ids)), max(1, min(count, len(ids)))) if len(p)]
    return [Shard(index=i, count=len(parts), scenario_ids=tuple(ids[j] for j in p)) for i, p in enumerate(parts)]


def shard_tag(set_name: str, shard: Shard) -> str:
    """``<set>.<index>``: the file-name tag of a rollout or retrieve shard."""
    return f"{set_name}.{shard.index:03d}"
