"""ROCL rounds end to end on tiny inputs through the `rocl` flow (the session's Prefect test server):
every stage's artifacts in the catalog, round 2 built on round 1's outputs, resume, variants."""

from __future__ import annotations

import re

import pytest

from r2lpl.pipeline import config as config_lib
from r2lpl.pipeline import flows, report
from r2lpl.storage import catalog as catalog_lib

import test_report

RUN = "rocl"
SET = "synth-random"  # the tiny preset's rounds' set
ROUND_STAGES = ("rollout", "mine", "retrieve", "train", "memory", "evaluate")


def overrides(*more: str) -> list[str]:
    """The tiny preset as it is (two generated scenarios for the rounds, one for pretraining; NR
    only), two shards, threads. (On the hand-built straight-road set no mined state has a
    recoverable target, and a round with nothing to learn fails its train stage.)"""
    return ["rollout.shards=2", "evaluate.shards=2", "runner.task_runner=threads", "runner.workers=2", *more]


def count(cat: catalog_lib.Catalog, sql: str) -> int:
    return cat.query(sql).column(0)[0].as_py()


@pytest.fixture(scope="module")
def two_rounds(prefect_api, tmp_path_factory):
    root = tmp_path_factory.mktemp("rocl-store")
    out = flows.rocl_loop(run=RUN, store=str(root), preset="tiny", rounds=2, overrides=overrides())
    return root, out


def test_two_tiny_rounds_fill_every_view_and_round_2_builds_on_round_1(two_rounds) -> None:
    from r2lpl.model import checkpoint as checkpoint_lib

    root, out = two_rounds
    assert set(out["rounds"]) == {"1", "2"}
    for r in ("1", "2"):
        assert {out["rounds"][r]["statuses"][s] for s in ROUND_STAGES} == {"completed"}, out["rounds"][r]["statuses"]
        assert set(out["rounds"][r]["scores"]) == {f"{SET}/NR"}
    cat = catalog_lib.Catalog(root)
    for view in ("rollout_steps", "rollout_events", "mined_frames", "targets", "memory", "sample_losses"):
        rounds = cat.query(f"SELECT DISTINCT round FROM {view} WHERE run = '{RUN}' ORDER BY round")
        assert rounds.column("round").to_pylist() == [1, 2], view
    scores = cat.query(f"SELECT round, planner LIKE 'checkpoint:%' AS policy, num_scenarios FROM scores "
                       f"WHERE run = '{RUN}' ORDER BY round, policy").to_pylist()
    assert [(s["round"], s["policy"]) for s in scores] == [(0, False), (0, True), (1, True), (2, True)]
    assert {s["num_scenarios"] for s in scores} == {2}
    assert count(cat, f"SELECT count(*) FROM metrics WHERE run = '{RUN}' AND round = 2") == 2
    # round r trains from round r-1's checkpoint (round 1 from the pretrained base)
    for r in (1, 2):
        _, _, meta = checkpoint_lib.load_checkpoint(root / RUN / f"round={r}" / "train" / "checkpoint.pt")
        assert meta["parent"] == f"{RUN}/round={r - 1}/train/checkpoint.pt"
    # every round's inputs name pi_0 (round 0's checkpoint), the reference λ_ED may hold the expert states to
    for r in (1, 2, 3):
        assert flows.round_inputs_task.fn(str(root), RUN, r).base.rel_path == f"{RUN}/round=0/train/checkpoint.pt"
    # M_2 = selection from M_1 and D_2: samples of both rounds (the tiny capacity holds them all)
    src = cat.query(f"SELECT DISTINCT source_round FROM memory WHERE run = '{RUN}' AND round = 2 ORDER BY 1")
    assert src.column(0).to_pylist() == [1, 2]
    # backward transfer: round 2's policy on the scenarios round 1 mined
    bt = cat.query(f"SELECT round, source_round, num_scenarios, score, score_at_source FROM backward_transfer "
                   f"WHERE run = '{RUN}' ORDER BY round").to_pylist()
    mined_1 = count(cat, f"SELECT count(DISTINCT scenario_id) FROM mined_frames WHERE run = '{RUN}' AND round = 1")
    assert [(b["round"], b["source_round"], b["num_scenarios"]) for b in bt] == [(2, 1, mined_1)]
    assert bt[0]["score_at_source"] is not None


def test_a_rerun_round_reuses_every_stage_and_a_lost_file_is_recomputed(two_rounds) -> None:
    root, _ = two_rounds
    cat = catalog_lib.Catalog(root)
    cached = count(cat, f"SELECT count(*) FROM stage_runs WHERE run = '{RUN}' AND round = 2 AND status = 'cached'")
    again = flows.rocl_round(run=RUN, store=str(root), preset="tiny", round=2, overrides=overrides())
    assert set(again["statuses"].values()) == {"cached"}
    computed = count(cat, f"SELECT count(*) FROM stage_runs WHERE run = '{RUN}' AND round = 2 AND status = 'completed'")
    assert count(cat, f"SELECT count(*) FROM stage_runs WHERE run = '{RUN}' AND round = 2 "
                      f"AND status = 'cached'") == cached + computed  # one reuse per computed stage or shard

    memory_file = root / RUN / "round=2" / "memory" / "memory.parquet"
    before = memory_file.read_bytes()
    memory_file.unlink()
    resumed = flows.rocl_round(run=RUN, store=str(root), preset="tiny", round=2, overrides=overrides())
    assert resumed["statuses"]["memory"] == "completed"
    assert {v for k, v in resumed["statuses"].items() if k != "memory"} == {"cached"}
    assert memory_file.read_bytes() == before  # the same inputs give the same bytes


def test_cli_rocl_round_and_report(two_rounds, tmp_path) -> None:
    from typer.testing import CliRunner

    from r2lpl.pipeline import cli

    root, _ = two_rounds
    args = ["flow", "rocl", "--store", str(root), "--preset", "tiny", "--run", RUN, "--round", "1"]
    res = CliRunner().invoke(cli.app, args + [a for o in overrides() for a in ("--set", o)])
    assert res.exit_code == 0, res.output
    assert '"train": "cached"' in res.output
    res = CliRunner().invoke(cli.app, ["report", "--run", RUN, "--store", str(root), "--out", str(tmp_path / "r.html")])
    assert res.exit_code == 0 and (tmp_path / "r.html").stat().st_size > 10_000, res.output


def test_report_of_real_rounds(two_rounds, tmp_path) -> None:
    root, _ = two_rounds
    page = report.write_report(root, RUN, tmp_path / "report.html").read_text()
    images = page.count('<img src="data:image/png;base64,')
    figures = page.count("<figure>")
    assert images == 2 + figures and (figures > 0 or "was ever mined" in page)  # Fig. 5/6 when drawable
    assert f"{SET} · NR" in page and "<td>2</td>" in page
    # the rollouts wrote MCAP drives of the mined scenarios (rollout.write_logs = mined, the
    # default), and the page links each of them, relative to its own folder
    cat = catalog_lib.Catalog(root)
    mined = cat.query(f"SELECT DISTINCT round, scenario_id FROM mined_frames WHERE run = '{RUN}' ORDER BY ALL").to_pylist()
    drives = report.mcap_drives(cat, RUN)
    assert mined and [(d["round"], d["scenario_id"]) for d in drives] == [(m["round"], m["scenario_id"]) for m in mined]
    hrefs = re.findall(r'href="([^"]+\.mcap)"', page)
    assert len(hrefs) == len(drives) and all((tmp_path / h).resolve().is_file() for h in hrefs), hrefs
    if test_report.browser() is not None:
        assert test_report.images_in_browser(page, tmp_path) == (images, images)


def test_round_2_before_round_1_is_one_clear_error(prefect_api, tiny_set_dir, tmp_path) -> None:
    with pytest.raises(RuntimeError, match=r"round 1 has no trained checkpoint.*run round 1 first"):
        flows.rocl_round(run="early", store=str(tmp_path), preset="tiny", round=2, overrides=overrides())


@pytest.mark.parametrize("variant, lpl, mode", [
    ("r2lpl", (True, True, True, False), "r2"),
    ("r2lpl-no-expert", (True, True, False, False), "r2"),
    ("r2-sft", (False, False, False, False), "r2"),
    ("road-sft", (False, False, False, False), "road"),
    ("expert-sft", (True, True, True, True), "r2"),
])
def test_variants_are_configs_of_the_same_flow(variant, lpl, mode) -> None:
    cfg = config_lib.load_config(preset="tiny", overrides=[f"rocl.variant={variant}"])
    assert (cfg.lpl.use_memory, cfg.lpl.use_der, cfg.lpl.use_expert_mix, cfg.lpl.expert_only) == lpl
    assert cfg.retrieve.mode == mode and cfg.rocl.variant == variant
    assert cfg.rocl.rounds == (1 if variant == "expert-sft" else 2)
    # a file or an override still wins over the variant
    assert config_lib.load_config(preset="tiny", overrides=[f"rocl.variant={variant}", "lpl.use_der=true",
                                                            "rocl.rounds=3"]).lpl.use_der
    with pytest.raises(config_lib.ConfigError, match="rocl.variant"):
        config_lib.load_config(preset="tiny", overrides=["rocl.variant=r3"])


def test_expert_log_sft_fine_tunes_on_the_expert_states_of_the_rounds_own_set(prefect_api, tmp_path) -> None:
    # METHOD.md §7: the benchmark scenarios' expert states, not the pretraining pool's
    from r2lpl.model import samples
    from r2lpl.sim import format as fmt

    out = flows.rocl_loop(run="sft", store=str(tmp_path), preset="tiny", rounds=1,
                          overrides=overrides("rocl.variant=expert-sft", "rocl.evaluate_base=false"))
    statuses = out["rounds"]["1"]["statuses"]
    assert statuses["train"] == statuses["evaluate"] == "completed"
    # nothing of R² runs: no rollout, no mined frames, no targets, no memory
    assert {statuses[s] for s in ("rollout", "mine", "retrieve", "memory")} == {"skipped"}
    cat = catalog_lib.Catalog(tmp_path)
    assert count(cat, "SELECT count(*) FROM stage_runs WHERE run = 'sft' AND round = 1 "
                      "AND stage IN ('rollout', 'mine', 'retrieve', 'memory')") == 0
    rounds_set = {s.scenario_id for s in fmt.read_scenario_set(
        tmp_path / "sft" / "round=0" / "scenarios" / SET)[0].scenarios}
    (path,) = [tmp_path / p for p in cat.query(
        "SELECT path FROM artifacts WHERE run = 'sft' AND stage = 'expert-samples'").column(0).to_pylist()]
    made = samples.SampleSet.load(path)
    assert made.size and set(made.scenario_id.tolist()) == rounds_set
    used = cat.query("SELECT DISTINCT source, split_part(sample_id, '/', 2) AS scenario FROM sample_losses "
                     "WHERE run = 'sft' AND round = 1").to_pylist()
    assert {u["source"] for u in used} == {"expert"} and {u["scenario"] for u in used} <= rounds_set
    # a further round finds no memory of round 1 (it kept none) and trains from round 1's policy
    from r2lpl.model import checkpoint as checkpoint_lib

    again = flows.rocl_round(run="sft", store=str(tmp_path), preset="tiny", round=2,
                             overrides=overrides("rocl.variant=expert-sft"))
    assert again["memory"] is None and again["statuses"]["train"] == "completed"
    _, _, meta = checkpoint_lib.load_checkpoint(tmp_path / "sft" / "round=2" / "train" / "checkpoint.pt")
    assert meta["parent"] == "sft/round=1/train/checkpoint.pt"


def test_round_probe_measure_reproduces_the_train_stage_diagnostics(two_rounds, tmp_path) -> None:
    """`bench/round_probe.py --measure` on round 1 of a finished run gives the figures the train
    stage stored for it (the same learner config, diagnostic samples and policies)."""
    import json
    import pathlib
    import subprocess
    import sys

    import pyarrow.parquet as pq

    root, _ = two_rounds
    repo = pathlib.Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, str(repo / "bench" / "round_probe.py"), "--store", str(root), "--run", RUN,
                           "--round", "1", "--measure", "--out", str(tmp_path / "probe")],
                          capture_output=True, text=True, cwd=repo, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    probe = json.loads(done.stdout.strip().splitlines()[-1])
    stored = pq.read_table(root / RUN / "round=1" / "train" / "train_diagnostics.parquet").to_pylist()[0]
    for name in ("expert", "train", "held_out"):
        for figure, column in (("top1", "top1"), ("in_positives", "pick_in_p"), ("score_ratio", "pick_score")):
            assert probe[f"{name}_{figure}"] == [stored[f"{name}_{column}_before"], stored[f"{name}_{column}_after"]], (
                name, figure)
    assert probe["expert_pick_distance_m"] == [stored["expert_pick_distance_m_before"],
                                               stored["expert_pick_distance_m_after"]]
    assert probe["steps"] == 0 and not (tmp_path / "probe" / "planner.pt").exists()
