"""Stages rollout → mine → retrieve through the store and catalog: tables, samples, counts, resume."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

import r2_fixtures as fx
from r2lpl.model import samples
from r2lpl.pipeline import config as config_lib
from r2lpl.sim import format as fmt
from r2lpl.storage import schemas
from r2lpl.tasks import common, mine, mine_stage, retrieve, retrieve_rollout, retrieve_stage, rollout, rollout_stage
from r2lpl.tasks import scenarios, scenarios_stage as scenarios_task


@pytest.fixture(scope="module")
def stages(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("r2stage")
    root = str(common.resolve_store(tmp / "store"))
    st, _ = common.open_store(root)
    fmt.write_scenario_set(fx.blocked_set(3), tmp / "set")
    scen = scenarios_task.make_scenarios(root, "t", scenarios.ScenariosConfig(path=str(tmp / "set")))
    path, model, lib = fx.tiny_checkpoint(tmp / "tiny.pt")
    shutil.copy(path, st.abspath("tiny.pt"))
    ck = common.ArtifactRef.of(common.file_of(st, "tiny.pt"))
    shards = common.plan_shards(scenarios_task.scenario_index(root, scen), 2)
    cfg = config_lib.load_config(preset="tiny", overrides=["rollout.write_logs=true"])

    def run_all():
        rolls = [rollout_stage.rollout_shard_task.fn(root, "t", 1, scen, s, ck, cfg.rollout) for s in shards]
        mined = mine_stage.mine_task.fn(root, "t", 1, rolls, cfg.mine)
        rets = [retrieve_stage.retrieve_shard_task.fn(root, "t", 1, scen, mined, rolls, s, ck, cfg.retrieve)
                for s in shards]
        return rolls, mined, rets
    first = run_all()
    second = run_all()
    return root, st, shards, model, first, second


def test_stages_write_their_tables_and_logs(stages) -> None:
    root, st, shards, _, (rolls, mined, rets), _ = stages
    assert [r.status for r in rolls + [mined] + rets] == ["completed"] * (2 * len(shards) + 1)
    assert len(shards) == 2
    for r in rolls:
        steps = st.read_parquet(next(f.rel_path for f in r.files if "rollout_steps-" in f.rel_path))
        assert steps.schema.equals(schemas.SCHEMAS["rollout_steps"], check_metadata=False)
        assert any(f.rel_path.endswith(".mcap") and "/rollout/logs/" in f.rel_path for f in r.files)
    table = st.read_parquet(mined.file("mined_frames.parquet").rel_path)
    assert table.num_rows > 0 and table.schema.equals(schemas.SCHEMAS["mined_frames"], check_metadata=False)


def test_retrieve_counts_unrecoverable_frames_and_writes_samples_of_the_kept_ones(stages) -> None:
    root, st, shards, model, (rolls, mined, rets), _ = stages
    mined_rows = st.read_parquet(mined.file("mined_frames.parquet").rel_path).num_rows
    total, discarded = 0, 0
    for res in rets:
        t = st.read_parquet(next(f.rel_path for f in res.files if "/targets-" in f.rel_path))
        s = samples.SampleSet.load(st.abspath(res.file(".npz").rel_path))
        kept = [r for r in t.to_pylist() if not r["discarded"]]
        lost = [r for r in t.to_pylist() if r["discarded"]]
        assert all(r["discard_reason"] in retrieve.UNRECOVERABLE_REASONS and r["target_ids"] == [] for r in lost)
        assert all(r["discard_reason"] is None and r["target_ids"] and r["sample_path"] == res.file(".npz").rel_path
                   for r in kept)
        assert [r["sample_index"] for r in kept] == list(range(s.size)) and s.size == len(kept)
        np.testing.assert_array_equal(s.step, [r["step"] for r in kept])
        np.testing.assert_array_equal(s.teacher, [r["target_ids"][0] for r in kept])
        assert s.library_id and s.features.batch_size == s.size
        counts = retrieve_rollout.counts_from_targets(t)
        assert counts.mined == t.num_rows and counts.retrieved == len(kept)
        assert sum(counts.unrecoverable.values()) == len(lost)
        total += t.num_rows
        discarded += len(lost)
    assert total == mined_rows  # every mined frame has a row: none silently lost
    assert discarded > 0  # the tiny random policy drives into unrecoverable states


def test_a_second_run_of_every_stage_is_cached(stages) -> None:
    *_, (rolls, mined, rets), (rolls2, mined2, rets2) = stages
    assert [r.status for r in rolls2 + [mined2] + rets2] == ["cached"] * (len(rolls) + 1 + len(rets))
    assert [sorted(r.files, key=str) for r in rolls2 + [mined2] + rets2] == \
        [sorted(r.files, key=str) for r in rolls + [mined] + rets]


def test_road_mode_is_a_config_switch(stages) -> None:
    cfg = config_lib.load_config(preset="tiny", overrides=["retrieve.mode=road"])
    assert cfg.retrieve.mode == "road"
    assert config_lib.RunConfig().retrieve == retrieve.RetrievalConfig()
    assert config_lib.RunConfig().mine == mine.MiningConfig()
    r = config_lib.RunConfig().rollout
    assert (r.controller, r.batch_size, r.write_logs) == (rollout.RolloutConfig().controller,
                                                          rollout.RolloutConfig().batch_size, "mined")


def test_a_retrieved_sample_holds_the_state_the_policy_was_in_at_that_step(stages) -> None:
    # the features of a sample are what the policy saw in the rollout: fed to the same model they
    # give the anchor it executed there, and its ego state is the rollout's at that step
    import torch

    root, st, shards, model, (rolls, mined, rets), _ = stages
    steps = {}
    for r in rolls:
        t = st.read_parquet(next(f.rel_path for f in r.files if "rollout_steps-" in f.rel_path))
        for row in t.select(["scenario_id", "step", "ego_state", "anchor_index"]).to_pylist():
            steps[(row["scenario_id"], row["step"])] = row
    checked = 0
    for res in rets:
        s = samples.SampleSet.load(st.abspath(res.file(".npz").rel_path))
        if not s.size:
            continue
        with torch.no_grad():
            picked = model(s.features.to_torch()).argmax(1).numpy()
        for i in range(s.size):
            row = steps[(str(s.scenario_id[i]), int(s.step[i]))]
            np.testing.assert_allclose(s.ego_state[i], row["ego_state"], rtol=0, atol=1e-9)
            assert picked[i] == row["anchor_index"]
            checked += 1
        np.testing.assert_allclose(s.features.ego_dynamics[:, 0], s.ego_state[:, 3], atol=1e-5)  # speed [m/s]
    assert checked > 0
