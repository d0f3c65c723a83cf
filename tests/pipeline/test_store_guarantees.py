"""What a store guarantees (README, "The pipeline"), on one tiny ROCL round shared by the tests:
the same run in another store and in a moved copy gives the same bytes (the copy reuses every
stage); a truncated file is reported, kept out of the views and recomputed; every documented
SQL example runs, and those that give the score per round agree with the round table."""

from __future__ import annotations

import pathlib
import re
import shutil

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from r2lpl.pipeline import cli, demo, flows
from r2lpl.storage import catalog as catalog_lib

from test_flows import files_under

RUN = "demo"  # the documented examples' run
SET = "synth-random"  # the tiny preset's rounds' set; the examples say synth-hard
REPO = pathlib.Path(__file__).resolve().parents[2]


def overrides() -> list[str]:
    return ["rollout.shards=2", "evaluate.shards=2", "runner.task_runner=threads", "runner.workers=2"]


def one_round(root: pathlib.Path) -> dict:
    return flows.rocl_loop(run=RUN, store=str(root), preset="tiny", rounds=1, overrides=overrides())


@pytest.fixture(scope="module")
def store_a(prefect_api, tmp_path_factory) -> pathlib.Path:
    """One tiny round in a store of its own. Tests that change a store work on a copy."""
    root = tmp_path_factory.mktemp("store-a")
    one_round(root)
    return root


def statuses_since(root: pathlib.Path, after_id: int) -> dict[str, int]:
    t = catalog_lib.Catalog(root).query(
        "SELECT status, count(*) AS n FROM stage_runs WHERE id > $id GROUP BY status", params={"id": after_id})
    return dict(zip(t.column("status").to_pylist(), t.column("n").to_pylist()))


def last_id(root: pathlib.Path) -> int:
    return catalog_lib.Catalog(root).query("SELECT max(id) AS n FROM stage_runs").column("n")[0].as_py()


def test_the_same_run_in_a_fresh_store_and_in_a_moved_copy_gives_the_same_bytes(store_a, tmp_path) -> None:
    reference = files_under(store_a, RUN)
    assert any(p.endswith("round=0/train/checkpoint.pt") for p in reference)
    for rel, data in reference.items():  # nothing in an artifact says where the store lies
        assert str(store_a).encode() not in data, rel

    fresh = tmp_path / "b"
    one_round(fresh)
    got = files_under(fresh, RUN)
    assert sorted(got) == sorted(reference)
    assert [p for p in reference if got[p] != reference[p]] == []

    moved = tmp_path / "elsewhere" / "c"
    shutil.copytree(store_a, tmp_path / "copy")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "copy").rename(moved)
    before = last_id(moved)
    out = one_round(moved)
    assert set(out["rounds"]["1"]["statuses"].values()) == {"cached"}, out["rounds"]["1"]["statuses"]
    assert list(statuses_since(moved, before)) == ["cached"]  # every stage and shard, base and round
    assert files_under(moved, RUN) == reference
    # one metrics file per planner and protocol: the moved copy added no second shard of the policy's
    cat = catalog_lib.Catalog(moved)
    assert cat.query("SELECT count(DISTINCT path) AS n FROM metrics WHERE round = 1").column("n")[0].as_py() == 1


def test_a_truncated_file_is_reported_kept_out_of_the_views_and_recomputed(store_a, tmp_path, caplog) -> None:
    root = tmp_path / "store"
    shutil.copytree(store_a, root)
    damaged = root / RUN / "round=1" / "retrieve" / f"targets-{SET}.000.parquet"
    whole = root / RUN / "round=1" / "retrieve" / f"targets-{SET}.001.parquet"
    before = damaged.read_bytes()
    damaged.write_bytes(before[: len(before) // 2])
    rel = damaged.relative_to(root).as_posix()

    cat = catalog_lib.Catalog(root)
    with caplog.at_level("WARNING", logger="r2lpl.storage.catalog"):
        assert cat.query("SELECT count(*) AS n FROM runs").column("n")[0].as_py() == 1
        n = cat.query("SELECT count(*) AS n FROM targets WHERE run = 'demo'").column("n")[0].as_py()
    assert n == pq.read_metadata(whole).num_rows  # the damaged file's rows left out, the others there
    assert any(rel in m and "truncated" in m for m in caplog.messages), caplog.messages
    assert cat.query("SELECT count(*) AS n FROM scores").column("n")[0].as_py() > 0
    res = CliRunner().invoke(cli.app, ["sql", "--store", str(root), "--csv", "SELECT count(*) AS n FROM runs"])
    assert res.exit_code == 0 and res.stdout.strip().endswith("1"), res.output

    before_id = last_id(root)
    out = one_round(root)  # the round resumes: it recomputes the damaged shard, reuses the rest
    assert damaged.read_bytes() == before
    assert out["rounds"]["1"]["statuses"]["retrieve"] == "completed"
    assert statuses_since(root, before_id).get("completed") == 1
    assert cat.query("SELECT count(*) AS n FROM targets").column("n")[0].as_py() == (
        pq.read_metadata(whole).num_rows + pq.read_metadata(damaged).num_rows)
    assert cat.skipped == []


def sql_examples(path: pathlib.Path) -> list[str]:
    return re.findall(r"```sql\n(.*?)```", path.read_text(), re.S)


def test_every_documented_sql_example_runs_and_the_score_examples_match_the_round_table(store_a) -> None:
    examples = sql_examples(REPO / "docs" / "sql_examples.md")
    squash = lambda q: " ".join(q.split())  # noqa: E731
    assert len(examples) == 16
    assert [squash(q) for q in sql_examples(REPO / "README.md")] == [squash(q) for q in examples]  # one set
    cat = catalog_lib.Catalog(store_a)
    results = [cat.query(q.replace("synth-hard", SET)).to_pylist() for q in examples]  # every one runs

    _, table = demo.round_table(store_a, RUN)
    nr = {r["round"]: r["score"] for r in table if (r["split"], r["protocol"]) == (SET, "NR")}
    assert sorted(nr) == [0, 1]
    # 1. the policy's score per round (not the expert's, which also has a round-0 row)
    assert {r["round"]: r["hard_nr"] for r in results[0]} == pytest.approx(nr)
    # 2. the same, with the change from the round before
    assert {r["round"]: r["score"] for r in results[1]} == pytest.approx(nr)
    assert results[1][1]["delta"] == pytest.approx(nr[1] - nr[0])
    # 3. per scenario type: weighted by n, the round's score (each type's rounded to 2 decimals)
    for r, score in nr.items():
        part = [x for x in results[2] if x["round"] == r]
        assert sum(x["score"] * x["n"] for x in part) / sum(x["n"] for x in part) == pytest.approx(score, abs=0.01)
    # 4. the policy's scenarios only: as many per round as the round table's
    assert {x["round"] for x in results[3]} == {0, 1}
    # 16. what the policy hit: the at-fault drives of the policy's NR evaluations, each once
    hits = cat.query("SELECT count(*) AS n FROM metrics WHERE run = 'demo' AND shard LIKE '%.NR.checkpoint%' "
                     "AND no_ego_at_fault_collisions < 1").column("n")[0].as_py()
    assert sum(r["drives"] for r in results[15]) == hits
    # the views and tables the others read are filled on this store
    for i in (4, 5, 6, 8, 9, 13, 14):  # (8, 11 and 13 ask for rounds 2-4, 12 for a failure)
        assert results[i], f"example {i + 1} returned no row"
    # the scores table says which row is the policy and which a reference planner
    roles = cat.query("SELECT round, role, planner FROM scores WHERE run = 'demo' ORDER BY ALL").to_pylist()
    assert [(r["round"], r["role"]) for r in roles] == [(0, "policy"), (0, "reference"), (1, "policy")]
    assert roles[1]["planner"] == "log-replay" and roles[0]["planner"] == f"checkpoint:{RUN}/round=0/train/checkpoint.pt"
