"""The `r2lpl` commands end to end on tiny inputs (CleanRL-style smoke tests)."""

from __future__ import annotations

import json
import pathlib

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from r2lpl.pipeline import cli
from r2lpl.sim import format as fmt
from r2lpl.sim import metrics

from real_data import REAL_DATA
from scenes import straight_set

runner = CliRunner()


@pytest.fixture()
def scenario_dir(tmp_path: pathlib.Path) -> pathlib.Path:
    return fmt.write_scenario_set(straight_set(), tmp_path / "set")


def test_evaluate_writes_metrics_and_summary_with_the_metric_names(scenario_dir, tmp_path) -> None:
    out = tmp_path / "eval"
    res = runner.invoke(cli.app, ["evaluate", "--scenarios", str(scenario_dir), "--planner", "log-replay",
                                  "--controller", "perfect", "--agents", "log", "--out", str(out)])
    assert res.exit_code == 0, res.output
    table = pq.read_table(out / "metrics.parquet")
    assert table.column_names == ["scenario_id", "scenario_type", "score", *metrics.METRIC_NAMES,
                                  "at_fault_collision_step", "at_fault_collision_type", "at_fault_collision_object"]
    assert table.column("at_fault_collision_object").to_pylist() == [None, None]  # the expert hits nothing
    assert table.column("scenario_id").to_pylist() == ["s0", "s1"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenarios"] == 2
    assert summary["score"] == pytest.approx(100 * sum(table.column("score").to_pylist()) / 2)
    assert set(summary["metrics"]) == set(metrics.METRIC_NAMES)
    assert summary["at_fault_collision_objects"] == {}
    assert "no_ego_at_fault_collisions" in res.output  # the printed table


def test_evaluate_with_two_workers_gives_the_same_rows(scenario_dir, tmp_path) -> None:
    args = ["evaluate", "--scenarios", str(scenario_dir), "--planner", "idm", "--agents", "idm",
            "--batch-size", "1"]
    one = runner.invoke(cli.app, args + ["--out", str(tmp_path / "a")])
    two = runner.invoke(cli.app, args + ["--out", str(tmp_path / "b"), "--workers", "2"])
    assert one.exit_code == 0 and two.exit_code == 0, one.output + two.output
    assert pq.read_table(tmp_path / "a" / "metrics.parquet").equals(pq.read_table(tmp_path / "b" / "metrics.parquet"))


def test_evaluate_refuses_a_bad_set_with_one_line_naming_file_and_field(scenario_dir, tmp_path) -> None:
    (scenario_dir / "lanes.parquet").unlink()
    res = runner.invoke(cli.app, ["evaluate", "--scenarios", str(scenario_dir), "--planner", "idm",
                                  "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "lanes.parquet" in res.output and "missing file" in res.output
    assert "Traceback" not in res.output


def test_evaluate_refuses_an_unknown_planner(scenario_dir, tmp_path) -> None:
    res = runner.invoke(cli.app, ["evaluate", "--scenarios", str(scenario_dir), "--planner", "magic",
                                  "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "unknown planner 'magic'" in res.output


def test_pretrain_options_are_the_pretrain_sections_fields_with_their_defaults() -> None:
    from r2lpl import configs
    from r2lpl.tasks import pretrain

    res = runner.invoke(cli.app, ["pretrain", "--help"], env={"COLUMNS": "400"})
    assert res.exit_code == 0, res.output
    for name, _, default, text in configs.describe(pretrain.PretrainConfig):
        if name not in ("scenarios", "train", "base_checkpoint"):
            assert f"--{name.replace('_', '-')}" in res.output and f"default {default!r}" in res.output, name
            assert text[1:] in res.output, name
    assert "--set" in res.output


@pytest.mark.parametrize("args, says", [
    (["--epochs", "0"], "field 'pretrain.epochs': Input should be greater than or equal to 1, got 0"),
    (["--target-strategy", "nearest"], "field 'pretrain.target_strategy'"),
    (["--set", "train.no_such_field=1"], "pretrain.train: unknown field 'no_such_field'"),
    (["--set", "batch_sise=8"], "field 'pretrain.batch_sise': unknown field"),
    (["--set", "base_checkpoint=x.pt"], "base_checkpoint starts a run from a trained base"),
])
def test_pretrain_refuses_a_bad_field_in_one_line_naming_it(scenario_dir, tmp_path, args, says) -> None:
    res = runner.invoke(cli.app, ["pretrain", "--scenarios", str(scenario_dir), "--out", str(tmp_path / "o"),
                                  "--preset", "tiny", *args], terminal_width=400)
    assert res.exit_code == 2, res.output
    assert says in res.output and "Traceback" not in res.output
    assert not (tmp_path / "o").exists()


def test_render_draws_a_scenario_with_a_rollout(scenario_dir, tmp_path) -> None:
    png = tmp_path / "s0.png"
    res = runner.invoke(cli.app, ["render", "--scenarios", str(scenario_dir), "--scenario-id", "s0",
                                  "--out", str(png), "--rollout", "idm"])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_import_then_evaluate_real_av2_logs(tmp_path) -> None:
    src = REAL_DATA / "av2"
    if not src.is_dir():
        pytest.skip(f"real sample logs not found at {src} (../shared/data/real beside the repo)")
    res = runner.invoke(cli.app, ["import", "av2", str(src), "--out", str(tmp_path / "av2")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(cli.app, ["evaluate", "--scenarios", str(tmp_path / "av2"), "--planner", "log-replay",
                                  "--controller", "perfect", "--out", str(tmp_path / "eval")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert summary["num_scenarios"] == 3
    # the expert never collides, leaves the road or stalls when it replays its own log exactly
    for name in ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress"):
        assert summary["metrics"][name] == 1.0, name
