"""Stage rollout (METHOD.md §4): pi_r's recorded NR rollout, its tables, mining from them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import r2_fixtures as fx
from r2lpl.model import features
from r2lpl.sim import observe, runner
from r2lpl.tasks import mine, retrieve_rollout, rollout


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return fx.tiny_checkpoint(tmp_path_factory.mktemp("rollout") / "tiny.pt")


@pytest.fixture(scope="module")
def rolled(ckpt, tmp_path_factory):
    path, model, lib = ckpt
    sset = fx.blocked_set(3)
    rm = fx.road_maps(sset)
    seen: dict[int, features.SceneFeatures] = {}

    class Spy(rollout.RecordingPolicy):  # the features the policy saw in closed loop, per step
        def plan(self, obs):
            seen[obs.step] = features.build_features(obs, model.cfg.features)
            return super().plan(obs)

    logs = tmp_path_factory.mktemp("logs")
    orig = rollout.RecordingPolicy
    rollout.RecordingPolicy = Spy
    try:
        out = rollout.rollout_policy(sset.scenarios, rm, str(path), rollout.RolloutConfig(write_logs=True),
                                     logs_dir=logs)
    finally:
        rollout.RecordingPolicy = orig
    return sset, rm, out, seen, model


def test_rows_stop_at_the_first_failure_and_events_carry_the_full_nr_score(rolled) -> None:
    sset, _, out, _, _ = rolled
    ev = {r["scenario_id"]: r for r in out.events.to_pylist()}
    assert set(ev) == {s.scenario_id for s in sset.scenarios}
    assert any(r["failure_step"] is not None for r in ev.values())
    rb = out.batches[0]
    for r in out.steps.select(["scenario_id", "step"]).to_pylist():
        f = ev[r["scenario_id"]]["failure_step"]
        assert f is None or r["step"] <= f
    for sid, e in ev.items():
        steps = [r["step"] for r in out.steps.to_pylist() if r["scenario_id"] == sid]
        assert len(steps) == e["num_steps"] and steps == list(range(steps[0], steps[0] + len(steps)))
        if e["failure_step"] is not None:
            assert steps[-1] == e["failure_step"] and e["failure_kind"] in ("collision", "off_road")
        if e["failure_kind"] == "collision":  # t_F is the first at-fault collision: the same record
            assert e["at_fault_collision_step"] == e["failure_step"]
        hit = e["no_ego_at_fault_collisions"] < 1.0
        assert (e["at_fault_collision_step"] is not None) == hit == (e["at_fault_collision_type"] is not None)
        b = rb.result.batch.scenario_ids.index(sid)
        assert e["score"] == pytest.approx(float(rb.result.metrics.score[b]))  # the whole drive's score
        assert e["protocol"] == "NR"
    assert len(out.log_paths) == 3 and all(p.stat().st_size > 0 for p in out.log_paths)


def test_recorded_anchor_is_the_argmax_of_the_recorded_logits(rolled) -> None:
    _, _, out, seen, model = rolled
    rows = [r for r in out.steps.to_pylist() if r["anchor_index"] is not None]
    assert rows
    for r in rows:
        assert r["top_index"][0] == r["anchor_index"] and len(r["top_index"]) == 32
        assert r["top_logits"][0] == max(r["top_logits"]) and 0.0 < r["anchor_probability"] <= 1.0
    rb = out.batches[0]
    t = int(np.flatnonzero(rb.record.planned[0])[3])
    with torch.no_grad():
        logits = model(seen[t].to_torch())
    np.testing.assert_array_equal(rb.record.anchor_index[:, t][rb.record.planned[:, t]],
                                  logits.argmax(1).numpy()[rb.record.planned[:, t]])


def test_mined_frames_from_the_table_equal_the_in_memory_ones_and_never_follow_t_f(rolled) -> None:
    _, _, out, _, _ = rolled
    table = mine.mined_table(out.steps)
    rb = out.batches[0]
    batch = rb.result.batch
    expect = sorted((batch.scenario_ids[r], int(t - batch.offset[r]), mine.MinedFrames.reason_labels(rb.mined)[i])
                    for i, (r, t) in enumerate(zip(rb.mined.row, rb.mined.step)))
    got = sorted((r["scenario_id"], r["step"], "".join(x[0].upper() for x in r["reasons"]))
                 for r in table.to_pylist())
    assert got == expect and len(got) > 0
    for r in table.to_pylist():
        assert r["failure_step"] is None or r["step"] <= r["failure_step"]
        assert r["steps_to_failure"] is None or r["steps_to_failure"] == r["failure_step"] - r["step"]


def test_observation_at_rebuilds_the_features_the_policy_saw(rolled) -> None:
    sset, rm, out, seen, model = rolled
    rb = out.batches[0]
    res = rb.result
    (ctx,) = retrieve_rollout.rebuild_batches(sset.scenarios, rm, out.steps, out.events)
    np.testing.assert_array_equal(ctx.ego_states[ctx.known], res.ego_states[ctx.known])
    steps = sorted(seen)
    for t in (steps[0], steps[1], steps[len(steps) // 2]):
        rows = np.flatnonzero(rb.signals.valid[:, t])
        if not len(rows):
            continue
        want = seen[t].take(rows).to_numpy_dict()
        for ego_states, ego in ((res.ego_states, res.ego), (ctx.ego_states, ctx.ego_track)):
            got = features.build_features(observe.observation_at(res.batch, t, ego_states, ego, rows=rows),
                                          model.cfg.features).to_numpy_dict()
            assert got.keys() == want.keys()
            for k in want:
                np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert runner.HISTORY_STEPS == 20
