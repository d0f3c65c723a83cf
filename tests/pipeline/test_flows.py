"""The flows end to end on tiny inputs: config, shards, every artifact registered, the CLI."""

from __future__ import annotations

import json
import pathlib

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from r2lpl.pipeline import cli, flows
from r2lpl.pipeline import config as config_lib
from r2lpl.storage import catalog as catalog_lib
from r2lpl.tasks import common

from conftest import tiny_overrides


def files_under(root: pathlib.Path, run: str) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted((root / run).rglob("*")) if p.is_file()}


def stage_counts(root: pathlib.Path, stage: str = "evaluate-shard") -> dict[str, int]:
    t = catalog_lib.Catalog(root).query(
        f"SELECT status, count(*) AS n FROM stage_runs WHERE stage = '{stage}' GROUP BY status")
    return dict(zip(t.column("status").to_pylist(), t.column("n").to_pylist()))


# ----------------------------------------------------------------------------- config


def test_presets_resolve_and_overrides_win(tmp_path) -> None:
    for name in config_lib.PRESETS:
        assert config_lib.load_config(preset=name).preset == name
    f = tmp_path / "run.yaml"
    f.write_text("preset: tiny\nevaluate:\n  shards: 5\n")
    cfg = config_lib.load_config(f, overrides=["evaluate.planners=[pdm]"])
    assert (cfg.preset, cfg.evaluate.shards, cfg.evaluate.planners) == ("tiny", 5, ["pdm"])
    j = tmp_path / "run.json"
    j.write_text(json.dumps({"runner": {"task_runner": "dask", "dask_address": "tcp://127.0.0.1:8786"}}))
    assert config_lib.load_config(j).runner.dask_address == "tcp://127.0.0.1:8786"


def test_pipeline_pretraining_follows_the_planner_presets_schedule_unless_told() -> None:
    # one recipe: `r2lpl pretrain --preset cpu` and the pipeline's pretrain stage share the lr and
    # warm-up of model.train.PRESET_OVERRIDES; the section's own fields still win where given
    from r2lpl.model import train
    from r2lpl.tasks import pretrain

    cpu = config_lib.load_config(preset="cpu").pretrain
    assert pretrain.train_config(cpu) == train.preset_train_config("cpu", epochs=10, batch_size=64, seed=0)
    told = config_lib.load_config(preset="cpu", overrides=["pretrain.learning_rate=0.001",
                                                           "pretrain.train={warmup_steps: 5}"]).pretrain
    got = pretrain.train_config(told)
    assert (got.lr, got.warmup_steps, got.epochs) == (0.001, 5, 10)


def test_run_config_sections_are_the_library_configs_so_defaults_cannot_drift() -> None:
    # each section is its stage's own config type (defined once, beside the rule): a section left
    # as it is is the library's default, and there is no second list of fields to keep in step
    from r2lpl.model import lpl
    from r2lpl.tasks import memory, mine, retrieve, rollout

    cfg = config_lib.RunConfig()
    cases = {"memory": (cfg.memory, memory.MemoryConfig()), "lpl": (cfg.lpl, lpl.LPLConfig()),
             "mine": (cfg.mine, mine.MiningConfig()), "retrieve": (cfg.retrieve, retrieve.RetrievalConfig()),
             "rollout": (cfg.rollout, rollout.RolloutConfig())}
    for name, (section, default) in cases.items():
        assert type(section) is type(default) and config_lib.SECTIONS[name] is type(default), name
        assert section == default, name


@pytest.mark.parametrize("text, field", [("evaluate:\n  shards: 0\n", "evaluate.shards"),
                                         ("evaluate:\n  shardz: 2\n", "evaluate.shardz"),
                                         ("runner:\n  task_runner: gpu\n", "runner.task_runner"),
                                         ("preset: huge\n", "preset")])
def test_a_bad_config_is_one_line_naming_file_and_field(tmp_path, text, field) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(config_lib.ConfigError) as e:
        config_lib.load_config(f)
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and repr(field) in msg


def test_shards_are_cut_by_map_then_id_whatever_the_input_order() -> None:
    index = [("m2", "a"), ("m1", "z"), ("m1", "b"), ("m2", "c"), ("m1", "k")]
    shards = common.plan_shards(index, 2)
    assert [s.scenario_ids for s in shards] == [("b", "k", "z"), ("a", "c")]
    assert [s.sha256 for s in common.plan_shards(index[::-1], 2)] == [s.sha256 for s in shards]
    assert len(common.plan_shards(index, 9)) == 5  # never an empty shard


# ----------------------------------------------------------------------------- flows


def test_evaluate_registers_every_artifact_and_a_rerun_reuses_them(prefect_api, tiny_set_dir, tmp_path) -> None:
    root = tmp_path / "store"
    out = flows.evaluate(run="r1", store=str(root), preset="tiny", overrides=tiny_overrides(tiny_set_dir))
    assert out["status"] == "completed" and set(out["summary"]) == {"log-replay/NR", "idm/NR"}
    cat = catalog_lib.Catalog(root)
    registered = set(cat.query("SELECT path FROM artifacts WHERE run = 'r1'").column("path").to_pylist())
    on_disk = {p for p in files_under(root, "r1")}
    assert registered == on_disk  # every file registered, nothing registered that is not there
    assert len([p for p in on_disk if "/evaluate-shard/" in p]) == 6  # 2 planners x 3 shards
    metrics = cat.query("SELECT planner_shard, count(*) AS n FROM (SELECT shard AS planner_shard FROM metrics) "
                        "GROUP BY ALL ORDER BY ALL")
    assert metrics.column("planner_shard").to_pylist() == ["tiny.NR.idm", "tiny.NR.log-replay"]
    assert metrics.column("n").to_pylist() == [6, 6]
    scores = cat.query("SELECT planner, protocol, num_scenarios FROM scores ORDER BY planner")
    assert scores.to_pylist() == [{"planner": "idm", "protocol": "NR", "num_scenarios": 6},
                                  {"planner": "log-replay", "protocol": "NR", "num_scenarios": 6}]
    stored = json.loads(cat.query("SELECT config FROM runs WHERE run = 'r1'").column("config")[0].as_py())
    assert stored["evaluate"]["shards"] == 3 and stored["scenarios"]["path"] == str(tiny_set_dir)
    before = files_under(root, "r1")

    again = flows.evaluate(run="r1", store=str(root), preset="tiny", overrides=tiny_overrides(tiny_set_dir))
    assert again["status"] == "cached"
    assert stage_counts(root) == {"completed": 6, "cached": 6}
    assert files_under(root, "r1") == before


@pytest.mark.slow
def test_process_task_runner_gives_the_same_bytes_as_threads(prefect_api, tiny_set_dir, tmp_path) -> None:
    over = tiny_overrides(tiny_set_dir, "evaluate.planners=[idm]", "evaluate.agents=[log, idm]")
    flows.evaluate(run="p", store=str(tmp_path / "threads"), preset="tiny", overrides=over)
    flows.evaluate(run="p", store=str(tmp_path / "procs"), preset="tiny",
                   overrides=over + ["runner.task_runner=processes", "runner.workers=2"])
    a, b = files_under(tmp_path / "threads", "p"), files_under(tmp_path / "procs", "p")
    assert a == b and any("metrics-tiny.R.idm" in k for k in a)


@pytest.mark.slow
def test_scenarios_flow_generates_a_seeded_split_into_the_store(prefect_api, tmp_path) -> None:
    over = ["scenarios.scenario_types=[following_lane_with_lead]", "scenarios.num=1"]
    ref = flows.scenarios(run="s", store=str(tmp_path / "a"), preset="tiny", overrides=over)
    assert ref["num_scenarios"] == 1 and ref["folder"] == "s/round=0/scenarios/synth-random"
    rows = catalog_lib.Catalog(tmp_path / "a").query(
        "SELECT name FROM artifacts WHERE stage = 'scenarios' ORDER BY name").column("name").to_pylist()
    assert rows == ["lanes", "map_areas", "scenarios", "tracks", "traffic_lights"]
    flows.scenarios(run="s", store=str(tmp_path / "b"), preset="tiny", overrides=over)
    assert files_under(tmp_path / "a", "s") == files_under(tmp_path / "b", "s")


@pytest.mark.slow
def test_pretrain_flow_writes_and_registers_a_checkpoint_and_a_run_can_start_from_it(prefect_api, tiny_set_dir, tmp_path) -> None:
    pytest.importorskip("r2lpl.model.train")
    root = tmp_path / "store"
    # the tiny preset's training set: one generated scenario (hand-built ones have too few distinct futures)
    out = flows.pretrain(run="pt", store=str(root), preset="tiny", overrides=["pretrain.train={max_steps: 2}"])
    assert out["checkpoint"]["rel_path"] == "pt/round=0/train/checkpoint.pt"
    assert (root / out["checkpoint"]["rel_path"]).is_file()
    stages = catalog_lib.Catalog(root).query(
        "SELECT DISTINCT stage FROM artifacts WHERE run = 'pt' ORDER BY stage").column("stage").to_pylist()
    assert stages == ["anchors", "samples", "scenarios", "train"]

    # a second run starts from that checkpoint: the same bytes, its library, expert samples made
    base = root / out["checkpoint"]["rel_path"]
    again = flows.pretrain(run="from-base", store=str(root), preset="tiny",
                           overrides=[f"pretrain.base_checkpoint={base}"])
    assert (root / again["checkpoint"]["rel_path"]).read_bytes() == base.read_bytes()
    from r2lpl.model import anchors, checkpoint

    assert anchors.load_library(root / again["anchors"]["rel_path"]).id == checkpoint.load_checkpoint(base)[1].id
    assert (root / again["samples_train"]["rel_path"]).is_file()
    with pytest.raises(ValueError, match="pretrain.base_checkpoint: .*no such file"):
        flows.pretrain(run="no-base", store=str(root), preset="tiny",
                       overrides=[f"pretrain.base_checkpoint={tmp_path / 'missing.pt'}"])


# ----------------------------------------------------------------------------- CLI


def test_cli_flow_evaluate_and_a_bad_override(prefect_api, tiny_set_dir, tmp_path) -> None:
    args = ["flow", "evaluate", "--store", str(tmp_path / "s"), "--preset", "tiny", "--run", "cli"]
    for o in tiny_overrides(tiny_set_dir, "evaluate.planners=[log-replay]"):
        args += ["--set", o]
    res = CliRunner().invoke(cli.app, args)
    assert res.exit_code == 0, res.output
    assert pq.read_table(tmp_path / "s" / "cli/round=0/evaluate/metrics-tiny.NR.log-replay.parquet").num_rows == 6
    bad = CliRunner().invoke(cli.app, ["flow", "evaluate", "--store", str(tmp_path / "s"), "--set", "evaluate.shards=-1"])
    assert bad.exit_code == 2 and "evaluate.shards" in bad.output and "Traceback" not in bad.output


def test_docs_config_md_is_what_the_config_types_say() -> None:
    # the one description of every field is the config type's own: the docs are generated from it
    # (`r2lpl config --markdown > docs/config.md`), so they cannot tell another story
    docs = pathlib.Path(__file__).resolve().parents[2] / "docs" / "config.md"
    assert docs.read_text() == config_lib.markdown()
    assert "| `max_candidates` | int, >= 1 | `1024` |" in docs.read_text()


def test_every_config_field_has_a_description_and_the_cli_lists_it() -> None:
    for name, cls in config_lib.SECTIONS.items():
        missing = [f for f, _, _, text in config_lib.fields_of(cls) if not text.strip()]
        assert not missing, f"{name}: fields without a description: {missing}"
    out = CliRunner().invoke(cli.app, ["config", "memory"])
    assert out.exit_code == 0 and "capacity" in out.output and "4096" in out.output and "carry_over" in out.output
    assert "LPLConfig" not in out.output  # one section asked, one shown
    bad = CliRunner().invoke(cli.app, ["config", "nope"])
    assert bad.exit_code == 2 and "choose one of" in bad.output
