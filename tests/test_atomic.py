"""Atomic writes (r2lpl/atomic.py): whole files or none, nothing left behind by a failure."""

from __future__ import annotations

import os
import stat

import pytest

from r2lpl import atomic


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path) -> None:
    target = tmp_path / "m.bin"
    atomic.write_stream(target, lambda fh: fh.write(b"old"))

    def crash(fh) -> None:
        fh.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic.write_stream(target, crash)
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["m.bin"]


def test_write_via_hands_a_temporary_beside_the_target_and_returns_what_the_writer_returns(tmp_path) -> None:
    seen = []

    def write(tmp) -> int:
        seen.append(tmp)
        tmp.write_text("rows")
        return 4

    target = tmp_path / "sub" / "t.parquet"
    assert atomic.write_via(target, write) == 4
    tmp = seen[0]
    assert tmp.parent == target.parent and tmp.name.startswith("t.parquet.") and tmp.name.endswith(".tmp")
    assert not tmp.exists() and target.read_text() == "rows"


def test_written_files_get_the_umask_permissions(tmp_path) -> None:
    old = os.umask(0o022)
    try:
        path = atomic.write_text(tmp_path / "r.html", "<p>é</p>")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644 and path.read_text(encoding="utf-8") == "<p>é</p>"
