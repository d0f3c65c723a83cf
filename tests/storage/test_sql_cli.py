"""`r2lpl sql`: table, CSV and JSON output; read-only; one-line errors."""

from __future__ import annotations

import csv
import io
import json

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from r2lpl.pipeline import cli
from r2lpl.storage import catalog as catalog_lib, schemas, store as store_lib

runner = CliRunner()


@pytest.fixture()
def store_dir(tmp_path):
    store, cat = store_lib.Store(tmp_path), catalog_lib.Catalog(tmp_path)
    cat.register_run("demo", {"preset": "tiny"})
    for round_, score in ((0, 61.5), (1, 72.25)):
        t = schemas.conform("scores", pa.table(
            {"split": ["synth-hard"], "protocol": ["NR"], "planner": [f"checkpoint:r{round_}.pt"], "role": ["policy"],
             "num_scenarios": [14], "score": [score]} | {f"mean_{m}": [0.9] for m in schemas.METRIC_NAMES}))
        rel = store.artifact_path("demo", round_, "evaluate", "scores", "synth-hard.NR")
        cat.register_artifact("demo", round_, "evaluate", "synth-hard.NR", "scores", store.write_parquet(rel, t),
                              "parquet", f"k{round_}", "v1")
    return tmp_path


QUERY = "SELECT round, planner, score FROM scores ORDER BY round"


def test_prints_a_table(store_dir) -> None:
    res = runner.invoke(cli.app, ["sql", QUERY, "--store", str(store_dir)])
    assert res.exit_code == 0, res.output
    for text in ("round", "planner", "score", "checkpoint:r1.pt", "72.25", "2 rows"):
        assert text in res.output


def test_csv_and_json_print_every_row(store_dir) -> None:
    res = runner.invoke(cli.app, ["sql", QUERY, "--store", str(store_dir), "--csv"])
    assert res.exit_code == 0, res.output
    assert list(csv.DictReader(io.StringIO(res.output))) == [
        {"round": "0", "planner": "checkpoint:r0.pt", "score": "61.5"},
        {"round": "1", "planner": "checkpoint:r1.pt", "score": "72.25"}]
    res = runner.invoke(cli.app, ["sql", "SELECT run, round, shard, path FROM scores ORDER BY round",
                                  "--json"], env={"R2LPL_STORE": str(store_dir)})
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)
    assert rows[1] == {"run": "demo", "round": 1, "shard": "synth-hard.NR",
                       "path": "demo/round=1/evaluate/scores-synth-hard.NR.parquet"}


@pytest.mark.parametrize("sql", ["DELETE FROM artifacts", "CREATE TABLE x (i INT)", "COPY runs TO 'out.csv'"])
def test_refuses_writes_with_a_clear_message(store_dir, sql) -> None:
    res = runner.invoke(cli.app, ["sql", sql, "--store", str(store_dir)])
    assert res.exit_code == 2
    assert "read-only" in res.output and "refused" in res.output
    assert catalog_lib.Catalog(store_dir).query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py() == 2


@pytest.mark.parametrize("sql", ["SELEC round FROM scores", "SELECT nope FROM scores"])
def test_bad_sql_is_one_clear_line(store_dir, sql) -> None:
    res = runner.invoke(cli.app, ["sql", sql, "--store", str(store_dir)])
    assert res.exit_code == 2
    assert len(res.output.strip().splitlines()) == 1 and res.output.startswith("error: SQL:"), res.output


def test_a_store_without_catalog_and_conflicting_flags_are_named(tmp_path) -> None:
    res = runner.invoke(cli.app, ["sql", "SELECT 1", "--store", str(tmp_path / "none")])
    assert res.exit_code == 2 and "no catalog" in res.output
    res = runner.invoke(cli.app, ["sql", "SELECT 1", "--store", str(tmp_path), "--csv", "--json"])
    assert res.exit_code == 2 and "one of --csv and --json" in res.output
