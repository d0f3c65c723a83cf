"""tasks.common.run_stage: a stage's files are registered together with its completion."""

from __future__ import annotations

import pyarrow as pa
import pytest

from r2lpl.storage import schemas
from r2lpl.tasks import common


def _rows(n: int) -> pa.Table:
    return schemas.placeholder_rows("rollout_events", n)


def _compute(root, seen: list, fail: bool = False):
    st, cat = common.open_store(str(root))

    def compute(key: str) -> list[common.ArtifactRef]:
        refs = []
        for shard in range(2):
            rel = st.artifact_path("demo", 1, "rollout", "rollout_events", shard)
            refs.append(common.register(cat, run="demo", round_=1, stage="rollout", shard=shard,
                                        name="rollout_events", file=st.write_parquet(rel, _rows(shard + 1)), key=key))
        seen.append(cat.query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py())
        if fail:
            raise RuntimeError("shard 1 exploded")
        return refs
    return compute


def test_files_registered_in_a_stage_land_with_its_completion(tmp_path) -> None:
    seen: list[int] = []
    res = common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={"x": 1}, inputs=[],
                           compute=_compute(tmp_path, seen))
    _, cat = common.open_store(str(tmp_path))
    rows = cat.query("SELECT a.key, a.num_rows, s.status FROM artifacts a JOIN stage_runs s ON a.key = s.key "
                     "ORDER BY a.id").to_pylist()
    assert seen == [0]  # nothing registered while computing
    assert [(r["key"], r["num_rows"], r["status"]) for r in rows] == [(res.key, 1, "completed"), (res.key, 2, "completed")]
    again = common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={"x": 1}, inputs=[],
                             compute=_compute(tmp_path, seen))
    assert again.status == "cached" and again.files == res.files and seen == [0]


def test_a_failed_stage_registers_nothing_and_a_rerun_computes(tmp_path) -> None:
    seen: list[int] = []
    with pytest.raises(RuntimeError, match="exploded"):
        common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={}, inputs=[],
                         compute=_compute(tmp_path, seen, fail=True))
    _, cat = common.open_store(str(tmp_path))
    assert cat.query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py() == 0
    assert cat.query("SELECT status FROM stage_runs").column("status").to_pylist() == ["failed"]
    res = common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={}, inputs=[],
                           compute=_compute(tmp_path, seen))
    assert res.status == "completed" and len(res.files) == 2


def test_register_outside_a_stage_writes_at_once(tmp_path) -> None:
    st, cat = common.open_store(str(tmp_path))
    rel = st.artifact_path("demo", 0, "import", "rollout_events")
    common.register(cat, run="demo", round_=0, stage="import", shard=None, name="rollout_events",
                    file=st.write_parquet(rel, _rows(3)), key="k")
    assert cat.query("SELECT num_rows FROM artifacts").column("num_rows").to_pylist() == [3]
