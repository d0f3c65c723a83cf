"""Resume: deterministic keys, code version, and cached() refusing damaged or partial outputs."""

from __future__ import annotations

import enum
import logging
import pathlib

import pyarrow as pa
import pytest

from r2lpl.storage import catalog as catalog_lib, resume, schemas, store as store_lib


class Mode(enum.Enum):
    NR = "log"


def test_stage_key_is_deterministic_and_sensitive_to_every_input() -> None:
    base = resume.stage_key("rollout", {"b": 1, "a": [1.5, "x"], "mode": Mode.NR}, ["h2", "h1"], "v1")
    assert base == resume.stage_key("rollout", {"mode": Mode.NR, "a": [1.5, "x"], "b": 1}, ["h1", "h2"], "v1")
    assert len(base) == resume.KEY_HEX_CHARS and int(base, 16) >= 0
    others = {resume.stage_key("mine", {"b": 1, "a": [1.5, "x"], "mode": Mode.NR}, ["h1", "h2"], "v1"),
              resume.stage_key("rollout", {"b": 2, "a": [1.5, "x"], "mode": Mode.NR}, ["h1", "h2"], "v1"),
              resume.stage_key("rollout", {"b": 1, "a": [1.5, "x"], "mode": Mode.NR}, ["h1", "h3"], "v1"),
              resume.stage_key("rollout", {"b": 1, "a": [1.5, "x"], "mode": Mode.NR}, ["h1", "h2"], "v2")}
    assert base not in others and len(others) == 4
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        resume.stage_key("rollout", {"x": object()}, [], "v1")
    with pytest.raises(TypeError, match="list of sha256"):
        resume.stage_key("rollout", {}, "h1", "v1")


def test_code_version_hashes_the_sources(tmp_path) -> None:
    v = resume.code_version()
    assert v.split("+")[0] and len(v.split("+")[1]) == 12 and v == resume.code_version()
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    h = resume.source_hash(pkg)
    (pkg / "notes.md").write_text("not code")
    assert resume.source_hash(pkg) == h
    (pkg / "sub" / "b.py").write_text("y = 3\n")
    assert resume.source_hash(pkg) != h


def _table(n: int) -> pa.Table:
    return schemas.conform("scores", pa.table(
        {"split": ["synth-val"] * n, "protocol": ["NR"] * n, "planner": ["idm"] * n, "role": ["reference"] * n, "num_scenarios": [10] * n,
         "score": [50.0] * n} | {f"mean_{m}": [1.0] * n for m in schemas.METRIC_NAMES}))


def _complete_stage(store, cat, key: str, shards=(0, 1), round_: int = 1) -> list[store_lib.ArtifactFile]:
    cat.stage_started("demo", round_, "evaluate", key, flow_run_id="fr")
    files = []
    for shard in shards:
        f = store.write_parquet(store.artifact_path("demo", round_, "evaluate", "scores", shard), _table(2 + shard))
        cat.register_artifact("demo", round_, "evaluate", shard, "scores", f, "parquet", key, "v1")
        files.append(f)
    cat.stage_finished("demo", round_, "evaluate", key, "completed")
    return files


@pytest.fixture()
def env(tmp_path):
    return store_lib.Store(tmp_path), catalog_lib.Catalog(tmp_path)


def test_cached_returns_the_completed_attempts_files(env) -> None:
    store, cat = env
    assert resume.cached(cat, store, "k") is None  # no catalog yet
    files = _complete_stage(store, cat, "k")
    assert resume.cached(cat, store, "k") == files
    cat.stage_started("demo", 1, "mine", "empty")
    cat.stage_finished("demo", 1, "mine", "empty", "completed")
    assert resume.cached(cat, store, "empty") == []  # a stage with no output is still a hit


@pytest.mark.parametrize("damage, reason", [
    (lambda p: p.unlink(), "missing"),
    (lambda p: p.write_bytes(p.read_bytes()[:-100]), "truncated"),
    (lambda p: p.write_bytes(bytes([p.read_bytes()[0] ^ 1]) + p.read_bytes()[1:]), "altered \\(sha256"),
])
def test_a_damaged_file_means_recompute_with_the_reason_logged(env, caplog, damage, reason) -> None:
    store, cat = env
    files = _complete_stage(store, cat, "k")
    damage(store.abspath(files[1].rel_path))
    with caplog.at_level(logging.INFO, logger="r2lpl.storage.resume"):
        assert resume.cached(cat, store, "k") is None
    assert any(r.levelno == logging.WARNING and files[1].rel_path in r.getMessage() for r in caplog.records)
    assert caplog.records[-1].getMessage().split(": recompute: ")[1].split(": ", 1)[1].startswith(
        reason.replace("\\", ""))


def test_a_crashed_or_unfinished_attempt_is_never_a_hit(env) -> None:
    store, cat = env
    cat.stage_started("demo", 1, "evaluate", "k")
    f = store.write_parquet(store.artifact_path("demo", 1, "evaluate", "scores", 0), _table(1))
    cat.register_artifact("demo", 1, "evaluate", 0, "scores", f, "parquet", "k", "v1")
    assert resume.check(cat, store, "k").reason.startswith("no completed attempt")  # still running / crashed
    cat.stage_finished("demo", 1, "evaluate", "k", "failed", error="boom")
    assert resume.cached(cat, store, "k") is None
    # A later completed attempt counts only its own registrations, not the failed one's.
    cat.stage_started("demo", 1, "evaluate", "k")
    g = store.write_parquet(store.artifact_path("demo", 1, "evaluate", "scores", 1), _table(2))
    cat.register_artifact("demo", 1, "evaluate", 1, "scores", g, "parquet", "k", "v1")
    cat.stage_finished("demo", 1, "evaluate", "k", "completed")
    assert resume.cached(cat, store, "k") == [g]


def test_a_path_rewritten_under_another_key_invalidates_the_old_key(env) -> None:
    store, cat = env
    _complete_stage(store, cat, "old", shards=(0,))
    _complete_stage(store, cat, "new", shards=(0,))  # same path, new config
    check = resume.check(cat, store, "old")
    assert not check.hit and "superseded" in check.reason
    assert resume.cached(cat, store, "new") is not None


def test_a_moved_store_still_resumes(env, tmp_path: pathlib.Path) -> None:
    import shutil

    store, cat = env
    files = _complete_stage(store, cat, "k")
    shutil.copytree(tmp_path, tmp_path.parent / (tmp_path.name + "-moved"))
    moved = tmp_path.parent / (tmp_path.name + "-moved")
    assert resume.cached(catalog_lib.Catalog(moved), store_lib.Store(moved), "k") == files
