"""The artifact store: one folder, files addressed by paths relative to it, written atomically.

Layout (DESIGN.md): ``<store>/<run>/round=<r>/<stage>/<name>[-<shard>].<ext>``. Every write goes
to a temporary file beside the target, is fsynced, then renamed over the target (`r2lpl.atomic`), so a reader
(or a glob in a catalog view) sees either no file or the whole file, never a part of one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
import re
import time
from typing import Callable

import pyarrow as pa
import pyarrow.parquet as pq

from r2lpl import atomic

TMP_SUFFIX = atomic.TMP_SUFFIX
# A part of a relative path: no separators, no leading dot (keeps '..' and hidden tmp names out).
_PART = re.compile(r"^[A-Za-z0-9_=+][A-Za-z0-9_.=+\-]*$")


@dataclasses.dataclass(frozen=True)
class ArtifactFile:
    """A complete file in the store: what the catalog registers and resume checks."""

    rel_path: str  # relative to the store root, '/'-separated
    sha256: str  # hex digest of the file's bytes
    rows: int | None  # table rows for Parquet, None for other formats
    bytes: int  # file size


class StoreError(ValueError):
    """A bad path or a missing file (one line naming it)."""


def sha256_file(path: str | os.PathLike) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


class Store:
    """Files under ``root``; every public method takes and returns paths relative to it."""

    def __init__(self, root: str | os.PathLike):
        self.root = pathlib.Path(root).resolve()

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    @staticmethod
    def artifact_path(run: str, round_: int, stage: str, name: str, shard: str | int | None = None,
                      ext: str = "parquet") -> str:
        """``"<run>/round=<r>/<stage>/<name>[-<shard>].<ext>"`` (relative)."""
        if not isinstance(round_, int) or round_ < 0:
            raise StoreError(f"artifact {run}/{stage}/{name}: round must be an int >= 0, got {round_!r}")
        for what, value in (("run", run), ("stage", stage), ("name", name), ("ext", ext)):
            if not _PART.match(str(value)) or "=" in str(value):
                raise StoreError(f"artifact path: {what} {value!r} must be letters, digits, '_', '-', '.' "
                                 "(no '/', '=' or leading '.')")
        if "-" in name:
            # The view derives the shard from the first '-' after the table name.
            raise StoreError(f"artifact path: name {name!r} must not contain '-' (it separates the shard)")
        suffix = "" if shard is None else f"-{shard}"
        if shard is not None and not _PART.match(str(shard)):
            raise StoreError(f"artifact path: shard {shard!r} must be letters, digits, '_', '-', '.'")
        return f"{run}/round={round_}/{stage}/{name}{suffix}.{ext}"

    def _check_rel(self, rel: str) -> str:
        rel = str(rel)
        parts = rel.split("/")
        if rel.startswith("/") or not all(_PART.match(p) for p in parts):
            raise StoreError(f"{rel!r}: not a path relative to the store root {self.root} "
                             "(no leading '/', no '..', no hidden parts)")
        return rel

    def abspath(self, rel: str) -> pathlib.Path:
        return self.root / self._check_rel(rel)

    def relpath(self, path: str | os.PathLike) -> str:
        """The store-relative form of an absolute path inside the store."""
        try:
            return pathlib.Path(path).resolve().relative_to(self.root).as_posix()
        except ValueError:
            raise StoreError(f"{path}: not inside the store {self.root}") from None

    def exists(self, rel: str) -> bool:
        return self.abspath(rel).is_file()

    def sha256(self, rel: str) -> str:
        path = self.abspath(rel)
        if not path.is_file():
            raise StoreError(f"{path}: no such artifact in the store")
        return sha256_file(path)

    def write_with(self, rel: str, write: Callable[[pathlib.Path], object]) -> ArtifactFile:
        """Atomically create ``rel`` by calling ``write(tmp_path)`` then fsync + rename.

        If ``write`` raises (or the process is interrupted), the temporary file is removed
        and an existing target is left as it was. A hard kill can leave a ``*.tmp`` file,
        which no ``*.<ext>`` glob matches; ``sweep_tmp`` removes old ones.
        """
        target = self.abspath(rel)

        def write_and_describe(tmp: pathlib.Path) -> ArtifactFile:
            write(tmp)
            rows = pq.read_metadata(tmp).num_rows if target.suffix == ".parquet" else None
            return ArtifactFile(rel_path=self._check_rel(rel), sha256=sha256_file(tmp), rows=rows,
                                bytes=tmp.stat().st_size)

        return atomic.write_via(target, write_and_describe)

    def write_parquet(self, rel: str, table: pa.Table, compression: str = "zstd") -> ArtifactFile:
        if not rel.endswith(".parquet"):
            raise StoreError(f"{rel}: a Parquet artifact's name must end in .parquet")
        return self.write_with(rel, lambda tmp: pq.write_table(table, tmp, compression=compression))

    def write_bytes(self, rel: str, data: bytes) -> ArtifactFile:
        return self.write_with(rel, lambda tmp: tmp.write_bytes(data))

    def read_parquet(self, rel: str) -> pa.Table:
        path = self.abspath(rel)
        if not path.is_file():
            raise StoreError(f"{path}: no such artifact in the store")
        return pq.read_table(path)

    def sweep_tmp(self, older_than_s: float = 3600.0) -> list[str]:
        """Remove temporary files left by killed writers; returns their relative paths.

        Only old ones: a young tmp file may belong to a writer that is still running.
        """
        now = time.time()
        removed = []
        for path in self.root.rglob(f"*{TMP_SUFFIX}"):
            if path.is_file() and now - path.stat().st_mtime >= older_than_s:
                path.unlink(missing_ok=True)
                removed.append(path.relative_to(self.root).as_posix())
        return sorted(removed)
