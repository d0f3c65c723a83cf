"""Resume and idempotence: deterministic stage keys and the check that a key's outputs are intact.

A stage (or shard) key hashes what determines its outputs: the stage name, its config
section, the sha256 of its inputs and the code version (DESIGN.md "Resume"). The catalog is
the source of truth: ``cached`` returns a key's files only if the key's latest completed
attempt registered them, they are still the current registration of their paths, and every
file's bytes hash to the recorded sha256. Otherwise it returns None and logs why.

Usage by a stage::

    key = resume.stage_key("rollout", cfg.sim.model_dump(), [policy_sha, scenarios_sha], resume.code_version())
    if (files := resume.cached(catalog, store, key)) is not None:
        catalog.stage_finished(run, r, "rollout", key, "cached", flow_run_id=...)
        return files
    catalog.stage_started(run, r, "rollout", key, flow_run_id=...)
    ... store.write_parquet(...); catalog.register_artifact(..., key=key, ...)
    catalog.stage_finished(run, r, "rollout", key, "completed")   # or "failed", error=...
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import json
import logging
import os
import pathlib
from typing import Sequence

from r2lpl.storage import catalog as catalog_lib, store as store_lib

log = logging.getLogger(__name__)

KEY_HEX_CHARS = 32  # 128 bits: collisions are not a concern, and a key stays readable
PACKAGE_DIR = pathlib.Path(__file__).resolve().parents[1]  # r2lpl/


def _json_default(value: object) -> object:
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (pathlib.PurePath,)):
        return str(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    raise TypeError(f"stage config value {value!r} ({type(value).__name__}) is not JSON-serialisable; "
                    "pass plain data (e.g. a pydantic model's model_dump(mode='json'))")


def canonical_json(value: object) -> str:
    """JSON with sorted keys and no whitespace: equal data, equal bytes."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True,
                      default=_json_default)


def stage_key(stage: str, config_section: dict, input_hashes: Sequence[str], code_version: str) -> str:
    """Deterministic key of a stage (or shard: put the shard in ``stage`` or the config).

    ``input_hashes`` are sorted first: a stage's inputs are a set of files, and gathering
    shard outputs must not change the key by their arrival order.
    """
    if isinstance(input_hashes, str):
        raise TypeError("input_hashes must be a list of sha256 strings, not one string")
    payload = canonical_json({"stage": stage, "config": config_section, "inputs": sorted(input_hashes),
                              "code": code_version})
    return hashlib.sha256(payload.encode()).hexdigest()[:KEY_HEX_CHARS]


def source_hash(package_dir: str | os.PathLike) -> str:
    """sha256 over the relative paths and bytes of every ``*.py`` file under ``package_dir``."""
    root = pathlib.Path(package_dir)
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``<package version>+<12 hex of the r2lpl sources' hash>``: editing any source file changes it,
    which invalidates every cached stage (computed once per process)."""
    try:
        version = importlib.metadata.version("r2lpl")
    except importlib.metadata.PackageNotFoundError:
        version = "0+unknown"
    return f"{version}+{source_hash(PACKAGE_DIR)[:12]}"


@dataclasses.dataclass(frozen=True)
class CacheCheck:
    """Outcome of checking a key: ``files`` when the cache can be used, else ``reason``."""

    key: str
    files: list[store_lib.ArtifactFile] | None
    reason: str | None  # None on a hit
    damaged: bool = False  # a completed attempt's file is missing, truncated, altered or overwritten

    @property
    def hit(self) -> bool:
        return self.files is not None


def check(catalog: catalog_lib.Catalog, store: store_lib.Store, key: str) -> CacheCheck:
    """Whether ``key``'s outputs can be reused, and if not, why (see module docstring)."""
    attempt, rows, latest = catalog.attempt_artifacts(key)
    if attempt is None:
        return CacheCheck(key, None, "no completed attempt recorded (stage_started / stage_finished)")
    files = []
    for row in rows:
        if latest.get(row.path) != row.id:
            return CacheCheck(key, None, f"{row.path}: superseded by a later registration of that path", damaged=True)
        path = store.abspath(row.path)
        if not path.is_file():
            return CacheCheck(key, None, f"{row.path}: missing", damaged=True)
        size = path.stat().st_size
        if size != row.num_bytes:
            what = "truncated" if size < row.num_bytes else "altered"
            return CacheCheck(key, None, f"{row.path}: {what} ({size} bytes, registered {row.num_bytes})", damaged=True)
        digest = store_lib.sha256_file(path)
        if digest != row.sha256:
            return CacheCheck(key, None, f"{row.path}: altered (sha256 {digest[:12]}…, registered "
                                         f"{row.sha256[:12]}…)", damaged=True)
        files.append(row.file)
    return CacheCheck(key, files, None)


def cached(catalog: catalog_lib.Catalog, store: store_lib.Store, key: str) -> list[store_lib.ArtifactFile] | None:
    """The complete, intact artifacts of ``key`` (possibly ``[]`` for a stage with no output), or
    None, with the reason logged, when the stage must be recomputed."""
    result = check(catalog, store, key)
    if result.hit:
        log.info("key %s: cache hit, %d artifact(s)", key, len(result.files))
    else:
        log.log(logging.WARNING if result.damaged else logging.INFO, "key %s: recompute: %s", key, result.reason)
    return result.files
