"""Artifact store: atomic writes, hashes, path rules; the table schemas."""

from __future__ import annotations

import glob
import hashlib
import multiprocessing
import os
import pathlib

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from r2lpl.sim import evaluation
from r2lpl.storage import schemas, store as store_lib


def _events(n: int = 3) -> pa.Table:
    return schemas.placeholder_rows("rollout_events", n)


def test_artifact_path_follows_the_layout_and_refuses_bad_parts() -> None:
    assert store_lib.Store.artifact_path("demo", 2, "rollout", "rollout_steps", 7) == \
        "demo/round=2/rollout/rollout_steps-7.parquet"
    assert store_lib.Store.artifact_path("demo", 0, "train", "policy", ext="pt") == "demo/round=0/train/policy.pt"
    for bad in (dict(run="a/b"), dict(run=".."), dict(name="x-y"), dict(round_=-1), dict(stage="round=1")):
        args = dict(run="demo", round_=1, stage="rollout", name="steps") | bad
        with pytest.raises(store_lib.StoreError):
            store_lib.Store.artifact_path(**args)


def test_write_parquet_records_the_files_sha256_rows_and_bytes(tmp_path) -> None:
    store = store_lib.Store(tmp_path)
    rel = store.artifact_path("demo", 1, "rollout", "rollout_events", 0)
    f = store.write_parquet(rel, _events(3))
    path = tmp_path / rel
    assert f == store_lib.ArtifactFile(rel, hashlib.sha256(path.read_bytes()).hexdigest(), 3, path.stat().st_size)
    assert store.sha256(rel) == f.sha256 and store.abspath(rel) == path
    assert pq.read_table(path).equals(_events(3))
    assert not list(tmp_path.rglob("*.tmp"))
    g = store.write_bytes("demo/round=1/rollout/logs/s0.mcap", b"abc")
    assert (g.rows, g.bytes, g.sha256) == (None, 3, hashlib.sha256(b"abc").hexdigest())


def test_sha256_file_reads_a_file_of_several_buffers_whole(tmp_path) -> None:
    data = os.urandom(3 << 20) + b"tail"  # past any read buffer
    for name, content in (("big.bin", data), ("empty.bin", b"")):
        (tmp_path / name).write_bytes(content)
        assert store_lib.sha256_file(tmp_path / name) == hashlib.sha256(content).hexdigest()


def test_a_crash_mid_write_leaves_no_tmp_and_no_target(tmp_path) -> None:
    store = store_lib.Store(tmp_path)

    def half_then_crash(tmp: pathlib.Path) -> None:
        tmp.write_bytes(b"PAR1 half a file")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        store.write_with("demo/round=1/mine/mined_frames.parquet", half_then_crash)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
    # An existing target survives a failed rewrite untouched.
    rel = "demo/round=1/mine/mined_frames.parquet"
    before = store.write_parquet(rel, _events(2))
    with pytest.raises(RuntimeError):
        store.write_with(rel, half_then_crash)
    assert store.sha256(rel) == before.sha256
    assert [p.name for p in (tmp_path / "demo/round=1/mine").iterdir()] == ["mined_frames.parquet"]


def _write_then_die(root: str) -> None:
    store = store_lib.Store(root)

    def die(tmp: pathlib.Path) -> None:
        with open(tmp, "wb") as f:
            f.write(b"PAR1" + b"\0" * 1000)
            f.flush()
        os._exit(9)  # a kill: no exception handler, no cleanup

    store.write_with("demo/round=3/rollout/rollout_steps-0.parquet", die)


def test_a_killed_writer_is_never_seen_by_a_glob(tmp_path) -> None:
    proc = multiprocessing.get_context("spawn").Process(target=_write_then_die, args=(str(tmp_path),))
    proc.start()
    proc.join(60)
    assert proc.exitcode == 9
    assert glob.glob(str(tmp_path / "*/round=*/*/*.parquet")) == []
    leftovers = list(tmp_path.rglob("*.tmp"))
    assert len(leftovers) == 1  # only a sweep removes it, and only once it is old
    store = store_lib.Store(tmp_path)
    assert store.sweep_tmp(older_than_s=3600) == []
    assert store.sweep_tmp(older_than_s=0) == [leftovers[0].relative_to(tmp_path).as_posix()]


def test_paths_outside_the_store_are_refused(tmp_path) -> None:
    store = store_lib.Store(tmp_path)
    for bad in ("/etc/passwd", "../x.parquet", "a/../../x", "a//b", ".hidden/x"):
        with pytest.raises(store_lib.StoreError):
            store.abspath(bad)
    with pytest.raises(store_lib.StoreError, match="no such artifact"):
        store.sha256("demo/round=1/x.parquet")


def test_metrics_schema_agrees_with_the_simulators() -> None:
    ours = schemas.SCHEMAS["metrics"]
    assert ours.names == evaluation.METRICS_SCHEMA.names
    assert ours.types == evaluation.METRICS_SCHEMA.types
    assert evaluation.METRICS_SCHEMA.names[3:3 + len(schemas.METRIC_NAMES)] == list(schemas.METRIC_NAMES)
    assert schemas.SCORES.names[-len(schemas.METRIC_NAMES):] == [f"mean_{n}" for n in schemas.METRIC_NAMES]


def test_every_column_is_documented_and_none_shadows_a_path_column() -> None:
    reserved = set(schemas.PATH_COLUMNS.names) | {schemas.PATH_COLUMN.name, "filename"}
    assert set(schemas.SCHEMAS) >= {"metrics", "scores", "rollout_steps", "rollout_events", "mined_frames",
                                    "targets", "memory"}
    for table, schema in schemas.SCHEMAS.items():
        assert not reserved & set(schema.names), table
        assert len(set(schema.names)) == len(schema.names), table
        for name in schema.names:
            assert schemas.doc(table, name), (table, name)
        assert schemas.view_schema(table).names[:3] == ["run", "round", "shard"]


def test_conform_orders_and_casts_and_names_a_bad_column() -> None:
    t = pa.table({"sample_id": ["a"], "source": ["new"], "epoch": [1], "loss_as": [0.5], "loss_der": [None]})
    out = schemas.conform("sample_losses", t.select(["epoch", "loss_der", "loss_as", "sample_id", "source"]))
    assert out.schema == schemas.SAMPLE_LOSSES and out.column("epoch").type == pa.int32()
    with pytest.raises(schemas.SchemaError, match="sample_losses: missing columns \\['source'\\]"):
        schemas.conform("sample_losses", t.drop_columns(["source"]))
    with pytest.raises(schemas.SchemaError, match="column epoch"):
        schemas.conform("sample_losses", t.set_column(2, "epoch", pa.array(["x"])))
