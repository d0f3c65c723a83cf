"""The model's .npz files: the same arrays give the same bytes."""

from __future__ import annotations

import time

import numpy as np

from r2lpl.model import io as io_lib


def test_save_npz_is_byte_identical_across_calls_and_loads_without_pickle(tmp_path) -> None:
    arrays = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "name": np.str_("lib-1"), "k": np.int64(7)}
    io_lib.save_npz(tmp_path / "x.npz", arrays)
    time.sleep(2.1)  # zip timestamps have a 2 s resolution: np.savez would differ now
    io_lib.save_npz(tmp_path / "y.npz", arrays)
    assert (tmp_path / "x.npz").read_bytes() == (tmp_path / "y.npz").read_bytes()
    with np.load(tmp_path / "x.npz", allow_pickle=False) as z:
        assert np.array_equal(z["a"], arrays["a"]) and str(z["name"]) == "lib-1" and int(z["k"]) == 7

