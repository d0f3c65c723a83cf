"""Byte-deterministic .npz files (anchor libraries, samples), written atomically (`r2lpl.atomic`).

`save_npz` is numpy's .npz layout (a zip of .npy members, readable with
``np.load(allow_pickle=False)``) with fixed member timestamps: ``np.savez`` stamps every member
with the wall clock, so the same arrays gave different bytes.
"""

from __future__ import annotations

import os
import pathlib
import zipfile
from typing import BinaryIO

import numpy as np

from r2lpl import atomic

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest time a zip member can carry


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> pathlib.Path:
    """Write arrays as an uncompressed .npz, atomically; same arrays → same bytes."""

    def write(fh: BinaryIO) -> None:
        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED) as zf:
            for name in arrays:
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
                with zf.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(arrays[name]), allow_pickle=False)

    return atomic.write_stream(path, write)
