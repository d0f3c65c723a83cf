"""The `train` and `memory` stages of a ROCL round on tiny inputs built in code: they write and
register their artifacts, a second call is `cached`, and a lost checkpoint is recomputed while
the memory stays byte for byte."""

from __future__ import annotations

import pathlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from r2lpl.model import checkpoint, lpl, samples
from r2lpl.pipeline import config as config_lib
from r2lpl.storage import schemas
from r2lpl.tasks import common
from r2lpl.tasks import memory as memory_task
from r2lpl.tasks import memory_stage
from r2lpl.tasks import train_stage as train_task

import lpl_fixtures as fx

RUN = "lpl-test"
LPL = lpl.LPLConfig(epochs=2, batch_size=4, lr=1e-3)
MEMORY = memory_task.MemoryConfig(capacity=6)


def _ref(root, rel: str, rows=None) -> common.ArtifactRef:
    st, _ = common.open_store(str(root))
    return common.ArtifactRef.of(common.file_of(st, rel, rows))


def _default(field: pa.Field):
    """A filler value for a targets column the memory stage does not read."""
    if field.nullable:
        return None
    t = field.type
    return ([] if pa.types.is_list(t) else "" if pa.types.is_string(t) else False if pa.types.is_boolean(t)
            else 0)


def _retrieve(root, round_: int, s: samples.SampleSet) -> common.StageResult:
    """What a retrieve stage leaves: the samples .npz and the targets table (one discarded row)."""
    st, _ = common.open_store(str(root))
    rel_npz = st.artifact_path(RUN, round_, "retrieve", "samples", ext="npz")
    s.save(st.abspath(rel_npz))
    rows = []
    reasons = [["failure"], ["risk", "conflict"], ["conflict"]]
    for i in range(s.size + 1):
        if not s.size:  # only a discarded frame
            rows.append({"sample_id": f"{RUN}/{round_}/gone/0", "scenario_id": "gone", "scenario_type": "a",
                         "step": 0, "reasons": ["risk"], "primary_reason": "risk", "state_class": "far",
                         "discarded": True})
            break
        discarded = i == s.size
        j = min(i, s.size - 1)
        ids, sc = s.target_ids[j], s.target_scores[j]
        rows.append({
            "sample_id": memory_task.sample_id(RUN, round_, str(s.scenario_id[j]), int(s.step[j])) if not discarded
            else f"{RUN}/{round_}/gone/0", "sample_path": None if discarded else rel_npz,
            "sample_index": None if discarded else i, "scenario_id": "gone" if discarded else str(s.scenario_id[j]),
            "scenario_type": str(s.scenario_type[j]), "step": 0 if discarded else int(s.step[j]),
            "reasons": reasons[i % 3], "primary_reason": memory_task.primary_reason(reasons[i % 3]),
            "min_ttc_s": 0.5 if i % 2 else None, "state_class": ("near", "recoverable", "far")[i % 3],
            "deviation_position_m": 0.5, "deviation_heading_rad": 0.1, "deviation_speed_mps": 0.2,
            "deviation_progress_m": -1.0, "num_candidates": 20, "num_valid": 0 if discarded else 10,
            "discarded": discarded, "target_ids": [] if discarded else ids[ids >= 0].tolist(),
            "target_scores": [] if discarded else sc[ids >= 0].tolist(),
            "best_score": None if discarded else float(sc.max()),
            "ego_x_m": 0.0, "ego_y_m": 0.0, "ego_heading_rad": 0.0, "ego_speed_mps": 5.0})
    schema = schemas.SCHEMAS["targets"]
    rows = [{**{f.name: _default(f) for f in schema}, **r} for r in rows]  # columns this test does not need
    table = schemas.conform("targets", pa.Table.from_pylist(rows, schema=schema))
    rel_t = st.artifact_path(RUN, round_, "retrieve", "targets")
    f = st.write_parquet(rel_t, table)
    return common.StageResult(stage="retrieve", key=f"fake-{round_}", status="completed",
                              files=(common.ArtifactRef.of(f), _ref(root, rel_npz, s.size)))


@pytest.fixture()
def inputs(tmp_path):
    root = tmp_path / "store"
    root.mkdir()
    st, _ = common.open_store(str(root))
    lib = fx.tiny_library()
    rel_ck = st.artifact_path(RUN, 0, "train", "checkpoint", ext="pt")
    checkpoint.save_checkpoint(st.abspath(rel_ck), fx.tiny_model(lib), lib, {"stage": "pretrain"})
    rel_e = st.artifact_path(RUN, 0, "pretrain", "samples", shard="train", ext="npz")
    fx.random_samples(16, lib, 9, prefix="e").save(st.abspath(rel_e))
    return dict(root=str(root), st=st, base=_ref(root, rel_ck), expert=_ref(root, rel_e),
                ret1=_retrieve(root, 1, fx.random_samples(9, lib, 1, prefix="r1s")),
                ret2=_retrieve(root, 2, fx.random_samples(6, lib, 2, prefix="r2s")))


def _bytes(st, res: common.StageResult, suffix: str) -> bytes:
    return pathlib.Path(st.abspath(res.file(suffix).rel_path)).read_bytes()


def test_two_rounds_write_register_and_resume(inputs) -> None:
    root, st = inputs["root"], inputs["st"]
    _, cat = common.open_store(root)
    samples1 = [inputs["ret1"].file("/samples.npz")]

    # round 1: train (no memory yet) and the memory update
    t1 = train_task.train_task.fn(root, RUN, 1, inputs["base"], samples1, None, inputs["expert"], LPL)
    assert t1.status == "completed" and t1.stage == "train"
    assert {posixpath_name(f.rel_path) for f in t1.files} == {"checkpoint.pt", "sample_losses.parquet",
                                                               "responses.parquet", "train_diagnostics.parquet"}
    assert t1.file("/checkpoint.pt").rel_path == f"{RUN}/round=1/train/checkpoint.pt"
    assert len(cat.find_artifacts(t1.key)) == 4
    model, _, meta = checkpoint.load_checkpoint(st.abspath(t1.file("/checkpoint.pt").rel_path))
    assert meta["stage"] == "lpl" and meta["round"] == 1 and meta["lpl_config"]["seed"] == 1
    losses = pq.read_table(st.abspath(t1.file("/sample_losses.parquet").rel_path))
    assert losses.schema == schemas.SCHEMAS["sample_losses"]
    src = losses.column("source").to_pylist()
    assert set(src) == {"new", "expert"}  # 9 x 0.25 -> 2 expert samples mixed in
    assert len({i for i, s in zip(losses.column("sample_id").to_pylist(), src) if s == "expert"}) == 2
    assert sum(s == "new" for s in src) == 9 * 2  # every new sample, each epoch
    again = train_task.train_task.fn(root, RUN, 1, inputs["base"], samples1, None, inputs["expert"], LPL)
    assert again.status == "cached" and again.files == t1.files

    m1 = memory_stage.memory_update_task.fn(root, RUN, 1, None, [inputs["ret1"]], t1, MEMORY)
    assert m1.status == "completed" and len(cat.find_artifacts(m1.key)) == 2
    table1, mem1 = memory_stage.load_memory(root, m1)
    assert table1.num_rows == mem1.size == 6 and table1.schema == schemas.SCHEMAS["memory"]
    assert all(table1.column("revisited").to_pylist())
    assert set(table1.column("sample_path").to_pylist()) == {m1.file("/samples.npz").rel_path}
    assert memory_stage.memory_update_task.fn(root, RUN, 1, None, [inputs["ret1"]], t1, MEMORY).status == "cached"

    # round 2: replay the memory; the update pools it with the new targets
    samples2 = [inputs["ret2"].file("/samples.npz")]
    t2 = train_task.train_task.fn(root, RUN, 2, t1.file("/checkpoint.pt"), samples2, m1, inputs["expert"], LPL)
    losses2 = pq.read_table(st.abspath(t2.file("/sample_losses.parquet").rel_path)).to_pylist()
    mem_ids = {r["sample_id"] for r in losses2 if r["source"] == "memory"}
    assert mem_ids and mem_ids <= set(table1.column("sample_id").to_pylist())
    assert all(r["loss_der"] is not None for r in losses2 if r["source"] == "memory")
    m2 = memory_stage.memory_update_task.fn(root, RUN, 2, m1, [inputs["ret2"]], t2, MEMORY)
    table2 = memory_stage.load_memory(root, m2)[0].to_pylist()
    assert len(table2) == 6 and {r["source_round"] for r in table2} <= {1, 2}
    assert len({r["sample_id"] for r in table2}) == 6
    memory_before = {name: _bytes(st, m, name) for name, m in (("/memory.parquet", m1), ("/samples.npz", m1))}
    m2_bytes = _bytes(st, m2, "/memory.parquet")

    # resume: a lost checkpoint is recomputed (the same bytes: training is deterministic and the
    # file holds no clock values); the memory built on it is found as it was, byte for byte
    ck_bytes = _bytes(st, t1, "/checkpoint.pt")
    pathlib.Path(st.abspath(t1.file("/checkpoint.pt").rel_path)).unlink()
    redo = train_task.train_task.fn(root, RUN, 1, inputs["base"], samples1, None, inputs["expert"], LPL)
    assert redo.status == "completed" and _bytes(st, redo, "/checkpoint.pt") == ck_bytes
    assert redo.files == t1.files
    m1_again = memory_stage.memory_update_task.fn(root, RUN, 1, None, [inputs["ret1"]], redo, MEMORY)
    assert m1_again.status == "cached"
    assert {name: _bytes(st, m1_again, name) for name in memory_before} == memory_before
    # a lost memory table is rebuilt identically
    pathlib.Path(st.abspath(m2.file("/memory.parquet").rel_path)).unlink()
    m2_again = memory_stage.memory_update_task.fn(root, RUN, 2, m1, [inputs["ret2"]], t2, MEMORY)
    assert m2_again.status == "completed" and _bytes(st, m2_again, "/memory.parquet") == m2_bytes


def test_the_sections_default_to_method_6_and_are_the_library_configs() -> None:
    cfg = config_lib.RunConfig()
    assert cfg.lpl.for_round(0) == lpl.LPLConfig()
    assert lpl.LPLConfig(seed=5).for_round(2).seed == 7
    assert cfg.memory == memory_task.MemoryConfig()
    assert type(cfg.lpl) is lpl.LPLConfig and type(cfg.memory) is memory_task.MemoryConfig
    tiny = config_lib.load_config(preset="tiny")
    assert tiny.lpl.max_steps is not None and tiny.memory.capacity < 4096


def test_samples_of_another_library_are_refused(inputs) -> None:
    root, st = inputs["root"], inputs["st"]
    other = fx.tiny_library(seed=1)
    rel = st.artifact_path(RUN, 3, "retrieve", "samples", ext="npz")
    fx.random_samples(4, other, 3).save(st.abspath(rel))
    with pytest.raises(ValueError, match="anchor library"):
        train_task.train_task.fn(root, RUN, 3, inputs["base"], [_ref(root, rel)], None, None, LPL)


def posixpath_name(rel: str) -> str:
    return rel.rsplit("/", 1)[-1]



def test_a_round_without_targets_keeps_the_policy_and_carries_the_memory_over(inputs) -> None:
    root, st = inputs["root"], inputs["st"]
    t1 = train_task.train_task.fn(root, RUN, 1, inputs["base"], [inputs["ret1"].file("/samples.npz")], None, None, LPL)
    m1 = memory_stage.memory_update_task.fn(root, RUN, 1, None, [inputs["ret1"]], t1, MEMORY)
    empty = _retrieve(root, 2, fx.random_samples(3, fx.tiny_library(), 4).take(slice(0, 0)))
    t2 = train_task.train_task.fn(root, RUN, 2, t1.file("/checkpoint.pt"), train_task.samples_of([empty]), m1,
                                  inputs["expert"], LPL)
    assert t2.status == "completed"
    before = checkpoint.load_checkpoint(st.abspath(t1.file("/checkpoint.pt").rel_path))[0].state_dict()
    after, _, meta = checkpoint.load_checkpoint(st.abspath(t2.file("/checkpoint.pt").rel_path))
    assert meta["skipped"] and all(np.array_equal(v, after.state_dict()[k]) for k, v in before.items())
    m2 = memory_stage.memory_update_task.fn(root, RUN, 2, m1, [empty], t2, MEMORY)
    old = {r["sample_id"]: r for r in memory_stage.load_memory(root, m1)[0].to_pylist()}
    new = memory_stage.load_memory(root, m2)[0].to_pylist()
    assert {r["sample_id"] for r in new} == set(old)
    assert all(not r["revisited"] and r["difficulty"] == old[r["sample_id"]]["priority"] for r in new)


def test_the_train_stage_holds_out_scenarios_and_writes_the_diagnostics_and_the_responses(inputs) -> None:
    from r2lpl.model import diagnostics

    root, st = inputs["root"], inputs["st"]
    cfg = lpl.LPLConfig(epochs=2, batch_size=4, lr=1e-3, holdout_fraction=0.5)
    samples1 = [inputs["ret1"].file("/samples.npz")]
    t1 = train_task.train_task.fn(root, RUN, 1, inputs["base"], samples1, None, inputs["expert"], cfg)
    new = samples.SampleSet.load(st.abspath(samples1[0].rel_path))
    held = diagnostics.held_out_scenarios(new.scenario_id, 0.5, "round=1")
    assert 0 < held.sum() < new.size  # the fixture's 9 scenarios: some held out, some trained
    diag = pq.read_table(st.abspath(t1.file("/train_diagnostics.parquet").rel_path)).to_pylist()
    assert len(diag) == 1
    d = diag[0]
    assert (d["num_new"], d["num_trained"], d["num_held_out"]) == (9, 9 - held.sum(), held.sum())
    assert d["held_out_scenarios"] == len(set(new.scenario_id[held].tolist())) and d["teacher_target"] == "soft" and d["der_target"] == "logits"
    for name in ("expert", "train", "held_out"):
        for when in ("before", "after"):
            top1, in_p, score = (d[f"{name}_{f}_{when}"] for f in ("top1", "pick_in_p", "pick_score"))
            assert 0.0 <= top1 <= in_p <= 1.0 and 0.0 <= score <= 1.0, (name, when)  # top-1 picks are in P
    assert d["der_target_entropy"] is None and d["stored_response_entropy"] > 0.0  # round 1: no memory yet
    # a held-out sample is never trained on
    losses = pq.read_table(st.abspath(t1.file("/sample_losses.parquet").rel_path)).to_pylist()
    trained_ids = {r["sample_id"] for r in losses if r["source"] == "new"}
    held_ids = {memory_task.sample_id(RUN, 1, s, t) for s, t in zip(new.scenario_id[held], new.step[held])}
    assert trained_ids and not trained_ids & held_ids
    # the responses are the trained policy's logits at each new sample's stored anchors, and the memory keeps them
    model, _, _ = checkpoint.load_checkpoint(st.abspath(t1.file("/checkpoint.pt").rel_path))
    ids, logits = diagnostics.policy_response(model, new)
    resp = {r["sample_id"]: r for r in pq.read_table(st.abspath(t1.file("/responses.parquet").rel_path)).to_pylist()}
    for j in range(new.size):
        r = resp[memory_task.sample_id(RUN, 1, str(new.scenario_id[j]), int(new.step[j]))]
        assert r["target_ids"] == ids[j][ids[j] >= 0].tolist()
        np.testing.assert_allclose(r["response_logits"], logits[j][ids[j] >= 0], rtol=1e-6)
    m1 = memory_stage.memory_update_task.fn(root, RUN, 1, None, [inputs["ret1"]], t1, MEMORY)
    for row in memory_stage.load_memory(root, m1)[0].to_pylist():
        assert row["response_logits"] == pytest.approx(resp[row["sample_id"]]["response_logits"])


def test_expert_der_reference_base_holds_later_rounds_to_pi_0_and_round_1_is_unchanged(inputs) -> None:
    """λ_ED against π_0 (`expert_der_reference = base`): in round 1 π_0 is the starting policy, so
    the weights are those of the default reference; in round 2 the stage reads π_0's checkpoint
    (a key input: a changed base recomputes the round) and trains differently from holding the
    expert states to π_1; without a base it refuses in one line."""
    root, st = inputs["root"], inputs["st"]
    samples1, samples2 = [inputs["ret1"].file("/samples.npz")], [inputs["ret2"].file("/samples.npz")]
    start = lpl.LPLConfig(epochs=2, batch_size=4, lr=3e-3, min_lr=3e-3, lambda_expert_der=20.0)
    to_base = lpl.LPLConfig(epochs=2, batch_size=4, lr=3e-3, min_lr=3e-3, lambda_expert_der=20.0,
                            expert_der_reference="base")

    def weights(res):
        return checkpoint.load_checkpoint(st.abspath(res.file("/checkpoint.pt").rel_path))[0].state_dict()

    w1 = weights(train_task.train_task.fn(root, RUN, 1, inputs["base"], samples1, None, inputs["expert"], start))
    t1_base = train_task.train_task.fn(root, RUN, 1, inputs["base"], samples1, None, inputs["expert"], to_base,
                                       base=inputs["base"])
    assert all(np.array_equal(v, weights(t1_base)[k]) for k, v in w1.items())
    ck1 = t1_base.file("/checkpoint.pt")
    with pytest.raises(ValueError, match="expert_der_reference = base.*no base checkpoint"):
        train_task.train_task.fn(root, RUN, 2, ck1, samples2, None, inputs["expert"], to_base)
    w2_start = weights(train_task.train_task.fn(root, RUN, 2, ck1, samples2, None, inputs["expert"], start))
    t2_base = train_task.train_task.fn(root, RUN, 2, ck1, samples2, None, inputs["expert"], to_base,
                                       base=inputs["base"])  # the same path: read the first before
    assert t2_base.status == "completed"
    assert not all(np.array_equal(v, weights(t2_base)[k]) for k, v in w2_start.items())
    # another base is another input: the round is recomputed, not found cached
    other = st.artifact_path("other", 0, "train", "checkpoint", ext="pt")
    checkpoint.save_checkpoint(st.abspath(other), fx.tiny_model(fx.tiny_library(), seed=3), fx.tiny_library(),
                               {"stage": "pretrain"})
    redo = train_task.train_task.fn(root, RUN, 2, ck1, samples2, None, inputs["expert"], to_base,
                                    base=_ref(root, other))
    assert redo.status == "completed" and redo.key != t2_base.key
