"""Atomic file writes, for every layer: a reader never sees half a file, a crash leaves the old
file (or none), and a failed write leaves nothing behind.

Each function writes a temporary file beside the target (a unique ``<name>.<pid>-<random>.tmp``
with the umask's permissions: two writers of one target never share a temporary file, and no
``*.<ext>`` glob matches it), fsyncs it, renames it over the target and fsyncs the folder, so
the rename itself is durable.
"""

from __future__ import annotations

import os
import pathlib
import secrets
from typing import BinaryIO, Callable, TypeVar

T = TypeVar("T")
TMP_SUFFIX = ".tmp"


def _fsync_dir(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_via(path: str | os.PathLike, write: Callable[[pathlib.Path], T]) -> T:
    """Call ``write(tmp_path)`` (it creates the file), fsync, rename over ``path``; returns what
    ``write`` returned. On any exception the temporary file is removed and ``path`` is untouched."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}")
    try:
        out = write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return out


def write_stream(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> pathlib.Path:
    """Call ``write(fh)`` on a binary file handle, atomically (`write_via`); returns ``path``."""

    def to_file(tmp: pathlib.Path) -> None:
        with open(tmp, "wb") as fh:
            write(fh)

    write_via(path, to_file)
    return pathlib.Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> pathlib.Path:
    """``data`` as the whole file, atomically; returns ``path``."""
    write_via(path, lambda tmp: tmp.write_bytes(data))
    return pathlib.Path(path)


def write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """``text`` (UTF-8) as the whole file, atomically; returns ``path``."""
    return write_bytes(path, text.encode("utf-8"))
