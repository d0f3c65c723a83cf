"""The memory update rules of METHOD.md §6 on hand-built pools: utility, priority, primary
reason, bucket-balanced selection with quota redistribution, and the whole update."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from r2lpl.storage import schemas
from r2lpl.tasks import memory

import lpl_fixtures as fx

CFG = memory.MemoryConfig()


def test_primary_reason_is_failure_then_risk_then_conflict() -> None:
    assert memory.primary_reason(["conflict", "failure", "risk"]) == "failure"
    assert memory.primary_reason(["conflict", "risk"]) == "risk"
    assert memory.primary_reason(["conflict"]) == "conflict"
    assert memory.primary_reason([]) == "none"
    assert memory.bucket_key("merge", "far", ["risk", "conflict"]) == "merge|far|risk"
    with pytest.raises(ValueError, match="unknown mining reason"):
        memory.primary_reason(["boredom"])


def test_utility_matches_hand_computed_values() -> None:
    u = memory.utility(
        [["failure", "risk"], ["conflict"], [], ["risk", "risk"]],
        ["near", "far", "recoverable", "recoverable"],
        [0.5, None, 2.0, 0.0],
        [0.05, 0.9, 0.15, float("nan")])
    # 1.0 + 0.8 (F, R) + 0 (near) + 0.4 (1 - 0.5/1.0) + 0.3 (1 - 0.05/0.15) = 1.8 + 0.2 + 0.2 = 2.2
    # 0.6 (C) + 0.3 (far) + 0 (no TTC) + 0 (y* above tau_q) = 0.9
    # 0 + 0.2 (recoverable) + 0 (TTC 2 s > 1 s) + 0 (y* = tau_q) = 0.2
    # 0.8 (R once) + 0.2 + 0.4 (TTC 0) + 0 (no y*) = 1.4
    np.testing.assert_allclose(u, [2.2, 0.9, 0.2, 1.4], atol=1e-12)
    with pytest.raises(ValueError, match="state class 'close'"):
        memory.utility([[]], ["close"], [None], [None])


def test_minmax_and_priority_match_hand_computed_values() -> None:
    np.testing.assert_allclose(memory.minmax(np.array([1.0, 3.0, 2.0])), [0.0, 1.0, 0.5])
    np.testing.assert_array_equal(memory.minmax(np.array([4.0, 4.0])), [0.0, 0.0])
    h, u = np.array([0.0, 1.0, 2.0]), np.array([2.0, 2.0, 0.0])
    # N(h) = [0, .5, 1], N(u) = [1, 1, 0]
    np.testing.assert_allclose(memory.priority(h, u, CFG), [1.0, 1.5, 1.0])
    np.testing.assert_allclose(memory.priority(h, u, memory.MemoryConfig(alpha=2.0, beta=1.0)), [1.0, 2.0, 2.0])


def test_pool_difficulty_measures_new_and_revisited_and_carries_the_rest_over() -> None:
    is_new = np.array([False, False, True, True, True])
    measured = np.array([0.9, np.nan, 2.0, np.nan, 4.0])
    prio, stored_h = np.array([1.5, 0.7, np.nan, np.nan, np.nan]), np.array([5.0, 6.0, np.nan, np.nan, np.nan])
    # revisited old: measured; old not revisited: its stored priority (METHOD.md); unseen new: mean of seen new (3)
    h = memory.pool_difficulty(is_new, measured, prio, stored_h, CFG)
    np.testing.assert_allclose(h, [0.9, 0.7, 2.0, 3.0, 4.0])
    h = memory.pool_difficulty(is_new, measured, prio, stored_h, memory.MemoryConfig(carry_over="difficulty"))
    np.testing.assert_allclose(h, [0.9, 6.0, 2.0, 3.0, 4.0])


# ----------------------------------------------------------------------------- selection

# a hand-built pool: bucket A 6 samples, B 3, C 1 (priorities chosen so the order is clear)
BUCKETS = ["A"] * 6 + ["B"] * 3 + ["C"]
PRIO = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.95, 0.3, 0.2, 0.1])


def _by_bucket(kept: np.ndarray) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i in kept.tolist():
        out.setdefault(BUCKETS[i], []).append(i)
    return out


def test_a_pool_within_capacity_is_kept_whole_highest_priority_first() -> None:
    kept = memory.bucket_balanced_selection(BUCKETS, PRIO, 10)
    assert kept.tolist() == [6, 0, 1, 2, 3, 4, 5, 7, 8, 9]
    assert len(memory.bucket_balanced_selection(BUCKETS, PRIO, 4096)) == 10


def test_capacity_splits_evenly_over_the_buckets_highest_priority_first_inside_each() -> None:
    kept = memory.bucket_balanced_selection(BUCKETS, PRIO, 3)  # one each
    assert _by_bucket(kept) == {"B": [6], "A": [0], "C": [9]}
    kept = memory.bucket_balanced_selection(BUCKETS, PRIO, 4)  # 1 each, the extra slot to A (2nd: 0.8 > B's 0.3)
    assert sorted(kept.tolist()) == [0, 1, 6, 9]
    assert np.all(np.diff(PRIO[kept]) <= 0)  # returned highest priority first


def test_unused_quota_is_redistributed_repeatedly_until_capacity() -> None:
    # capacity 6 over 3 buckets: 2 each; C holds 1, so its unused slot goes to A or B: A's next
    # (0.7) beats B's (0.2)
    assert _by_bucket(memory.bucket_balanced_selection(BUCKETS, PRIO, 6)) == {"B": [6, 7], "A": [0, 1, 2], "C": [9]}
    # capacity 8: share 2 each, the 2 extra slots to A (3rd: 0.7) and B (3rd: 0.2), C has no 3rd;
    # C uses 1, B all 3 -> 1 slot left; round 2: only A is left -> A 4
    got = _by_bucket(memory.bucket_balanced_selection(BUCKETS, PRIO, 8))
    assert got == {"B": [6, 7, 8], "A": [0, 1, 2, 3], "C": [9]}
    # capacity 9: every bucket but A runs dry, A takes the rest
    assert _by_bucket(memory.bucket_balanced_selection(BUCKETS, PRIO, 9))["A"] == [0, 1, 2, 3, 4]


# ----------------------------------------------------------------------------- the update


def _target_rows(ids, types_, classes, reasons, ttc, ystar):
    return pa.Table.from_pylist([
        {"sample_id": i, "scenario_id": i.split("/")[2], "scenario_type": t, "step": 10, "reasons": r,
         "state_class": c, "min_ttc_s": tt, "target_ids": [1, 2], "target_scores": [0.5, 0.25], "best_score": y}
        for i, t, c, r, tt, y in zip(ids, types_, classes, reasons, ttc, ystar)])


def test_update_memory_pools_unique_samples_scores_them_and_keeps_the_best_per_bucket() -> None:
    lib = fx.tiny_library()
    # round 1: a memory of 3 from scratch (capacity 3 of 4: types a, a, b, b)
    ids1 = [f"run/1/s{i}/10" for i in range(4)]
    new1 = fx.random_samples(4, lib, 0, prefix="x")
    rows1 = _target_rows(ids1, ["a", "a", "b", "b"], ["near", "far", "recoverable", "near"],
                         [["failure"], ["risk"], ["conflict"], ["failure", "conflict"]], [0.2, None, None, 0.5],
                         [0.9, 0.9, 0.9, 0.9])
    h1 = {ids1[0]: 1.0, ids1[1]: 3.0, ids1[2]: 2.0, ids1[3]: 0.5}
    cfg = memory.MemoryConfig(capacity=3)
    table1, mem1 = memory.update_memory(None, (rows1, new1), h1, 1, cfg, samples_path="run/round=1/memory/samples.npz")
    assert table1.schema == schemas.SCHEMAS["memory"] and table1.num_rows == mem1.size == 3
    # u = [1 + 0 + 0.4*0.8, 0.8 + 0.3, 0.6 + 0.2, 1.6 + 0 + 0.2] = [1.32, 1.1, 0.8, 1.8]
    # N(u) = [0.52, 0.3, 0, 1]; N(h) = [0.2, 1, 0.6, 0]; rho = [0.72, 1.3, 0.6, 1.0]
    # buckets all distinct (4 > capacity 3): even split 1 each over the 4 buckets is 0 r 3 -> the 3
    # buckets with the highest next priority: s1 (1.3), s3 (1.0), s0 (0.72)
    d = table1.to_pydict()
    assert d["sample_id"] == [ids1[1], ids1[3], ids1[0]]
    np.testing.assert_allclose(d["priority"], [1.3, 1.0, 0.72], atol=1e-12)
    np.testing.assert_allclose(d["utility"], [1.1, 1.8, 1.32], atol=1e-12)
    assert d["sample_index"] == [0, 1, 2] and set(d["sample_path"]) == {"run/round=1/memory/samples.npz"}
    assert d["bucket"] == ["a|far|risk", "b|near|failure", "a|near|failure"] and all(d["revisited"])
    assert d["source_round"] == [1, 1, 1]
    np.testing.assert_array_equal(mem1.scenario_id, new1.scenario_id[[1, 3, 0]])  # row i <-> row i

    # round 2: one new sample reuses an old id (the new row wins); s3 revisited, s0 not
    ids2 = [ids1[1], "run/2/t0/10"]
    new2 = fx.random_samples(2, lib, 5, prefix="y")
    rows2 = _target_rows(ids2, ["a", "c"], ["near", "near"], [["conflict"], ["risk"]], [None, None], [0.9, 0.9])
    h2 = {ids2[0]: 2.0, ids2[1]: 4.0, ids1[3]: 1.0}
    table2, mem2 = memory.update_memory((table1, mem1), (rows2, new2), h2, 2, memory.MemoryConfig(capacity=10),
                                        samples_path="p.npz")
    d2 = {r["sample_id"]: r for r in table2.to_pylist()}
    assert set(d2) == {ids1[0], ids1[1], ids1[3], ids2[1]}  # Unique(M ∪ D)
    assert d2[ids1[1]]["source_round"] == 2 and d2[ids1[1]]["bucket"] == "a|near|conflict"
    assert d2[ids1[0]]["revisited"] is False and d2[ids1[0]]["difficulty"] == pytest.approx(0.72)  # stored rho
    assert d2[ids1[3]]["revisited"] is True and d2[ids1[3]]["difficulty"] == 1.0
    order = [r["sample_id"] for r in table2.to_pylist()]
    assert mem2.size == 4 and str(mem2.scenario_id[order.index(ids2[1])]) == str(new2.scenario_id[1])
    assert str(mem2.scenario_id[order.index(ids1[3])]) == str(new1.scenario_id[3])


def test_memory_response_is_the_stored_targets_padded() -> None:
    t = pa.table({"sample_index": [1, 0], "target_ids": [[4, 5, 6], [7]], "target_scores": [[0.3, 0.2, 0.1], [0.9]]})
    ids, val = memory.memory_response(t, "scores")
    assert ids.tolist() == [[7, -1, -1], [4, 5, 6]]
    np.testing.assert_allclose(val, [[0.9, 0, 0], [0.3, 0.2, 0.1]], atol=1e-7)


def test_a_sample_enters_the_memory_with_the_policys_logits_and_keeps_them() -> None:
    lib = fx.tiny_library()
    ids1 = ["run/1/s0/10", "run/1/s1/10"]
    rows1 = _target_rows(ids1, ["a", "b"], ["near", "far"], [["risk"], ["failure"]], [None, None], [0.9, 0.8])
    logits1 = {ids1[0]: [1.5, -0.5], ids1[1]: [0.25, 0.75]}
    table1, mem1 = memory.update_memory(None, (rows1, fx.random_samples(2, lib, 0, prefix="x")), {}, 1, CFG,
                                        responses=logits1)
    assert {r["sample_id"]: r["response_logits"] for r in table1.to_pylist()} == logits1
    ids, val = memory.memory_response(table1)  # der_target "logits": the stored logits, not the scores
    by_row = {r["sample_index"]: r for r in table1.to_pylist()}
    for row in range(2):
        assert ids[row].tolist() == [1, 2]
        np.testing.assert_allclose(val[row], logits1[by_row[row]["sample_id"]])
    # round 2: the old row keeps the logits it entered with; a new row without a response gets no DER dims
    rows2 = _target_rows(["run/2/s2/10"], ["a"], ["far"], [["risk"]], [None], [0.7])
    table2, _ = memory.update_memory((table1, mem1), (rows2, fx.random_samples(1, lib, 1, prefix="y")), {}, 2, CFG,
                                     responses={"run/1/s0/10": [9.0, 9.0]})
    d2 = {r["sample_id"]: r for r in table2.to_pylist()}
    assert d2[ids1[0]]["response_logits"] == logits1[ids1[0]] and d2["run/2/s2/10"]["response_logits"] is None
    ids2, _ = memory.memory_response(table2)
    assert (ids2[d2["run/2/s2/10"]["sample_index"]] == -1).all()
    with pytest.raises(ValueError, match="3 response logits for 1 target"):
        bad = _target_rows(["run/2/s3/10"], ["a"], ["far"], [["risk"]], [None], [0.7])
        bad = bad.set_column(bad.schema.get_field_index("target_ids"), "target_ids", pa.array([[4]]))
        memory.update_memory(None, (bad, fx.random_samples(1, lib, 2, prefix="z")), {}, 2, CFG,
                             responses={"run/2/s3/10": [1.0, 2.0, 3.0]})
