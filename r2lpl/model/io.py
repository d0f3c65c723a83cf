"""Atomic, byte-deterministic writes of the model's files (anchor libraries, samples, checkpoints).

`atomic_write` writes beside the target, fsyncs and renames, so a reader never sees half a file
and a crash leaves the old file (or none). `save_npz` is numpy's .npz layout (a zip of .npy
members, readable with ``np.load(allow_pickle=False)``) with fixed member timestamps:
``np.savez`` stamps every member with the wall clock, so the same arrays gave different bytes.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
import zipfile
from typing import BinaryIO, Callable

import numpy as np

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest time a zip member can carry


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> pathlib.Path:
    """Call write(fh) on a temporary file beside ``path``, fsync, rename over ``path``."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> pathlib.Path:
    """Write arrays as an uncompressed .npz, atomically; same arrays → same bytes."""

    def write(fh: BinaryIO) -> None:
        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED) as zf:
            for name in arrays:
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
                with zf.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(arrays[name]), allow_pickle=False)

    return atomic_write(path, write)
