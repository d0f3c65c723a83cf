"""Mining detectors (METHOD.md §4) on hand-built rollouts, and on one simulated drive."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import scenes
from r2lpl.sim import maps, runner, types
from r2lpl.sim import registry
from r2lpl.tasks import mine

R = mine.Reason
T = 100  # steps per hand-built rollout


def signals(num_rows: int = 1, num_steps: int = T, **fields) -> mine.RolloutSignals:
    """A quiet rollout (no failure, no risk, policy = expert at 5 m/s); ``fields`` override (B, T) arrays."""
    shape = (num_rows, num_steps)
    base = dict(valid=np.ones(shape, bool), at_fault_collision=np.zeros(shape, bool),
                off_road_m=np.full(shape, -1.0), min_ttc_s=np.full(shape, np.inf),
                policy_speed_mps=np.full(shape, 5.0), expert_speed_mps=np.full(shape, 5.0),
                policy_progress_m=np.cumsum(np.full(shape, 0.5), 1), expert_progress_m=np.cumsum(np.full(shape, 0.5), 1),
                expert_valid=np.ones(shape, bool))
    for k, v in fields.items():
        base[k] = np.broadcast_to(np.asarray(v, dtype=base[k].dtype), shape).copy()
    return mine.RolloutSignals(**base)


def steps_where(mask: np.ndarray) -> list[int]:
    return np.flatnonzero(mask).tolist()


# ----------------------------------------------------------------------------- failure


def test_failure_is_an_at_fault_collision_or_a_corner_beyond_half_a_metre_off_road() -> None:
    col = np.zeros(T, bool)
    col[[5, 9]] = True
    off = np.full(T, -1.0)
    off[3] = 0.5  # exactly 0.5 m out: not a failure (> 0.5 m fails)
    off[7] = 0.5001
    valid = np.ones(T, bool)
    valid[9] = False  # a collision on a step that does not count
    f = mine.failure_events(signals(at_fault_collision=col, off_road_m=off, valid=valid))
    assert steps_where(f[0]) == [5, 7]
    assert mine.first_failure_step(f).tolist() == [5]


def test_first_failure_is_the_step_count_when_a_rollout_never_fails() -> None:
    f = np.zeros((2, T), bool)
    f[1, [40, 60]] = True
    assert mine.first_failure_step(f).tolist() == [T, 40]


def test_truncation_keeps_the_failure_step_and_drops_everything_after() -> None:
    v = mine.truncate_at_failure(np.ones((2, 10), bool), np.array([4, 10]))
    assert steps_where(v[0]) == [0, 1, 2, 3, 4]
    assert v[1].all()


# ----------------------------------------------------------------------------- risk and conflict


def test_risk_is_min_ttc_strictly_below_one_second() -> None:
    ttc = np.full(T, np.inf)
    ttc[[10, 11, 12]] = [0.99, 1.0, 0.0]
    ttc[13] = np.nan  # outside the drive
    assert steps_where(mine.risk_events(signals(min_ttc_s=ttc))[0]) == [10, 12]


def test_conflict_expert_waits_while_the_policy_moves_at_the_thresholds() -> None:
    # steps 0..3: (expert, policy) speeds; only step 0 and 3 are conflicts (<= 0.5 and >= 1.0)
    v_exp = np.full(T, 5.0)
    v_pol = np.full(T, 5.0)
    v_exp[:4] = [0.5, 0.5001, 0.5, 0.0]
    v_pol[:4] = [1.0, 3.0, 0.999, 2.0]
    c = mine.conflict_events(signals(expert_speed_mps=v_exp, policy_speed_mps=v_pol))
    assert steps_where(c[0]) == [0, 3]


def test_conflict_policy_lags_the_expert_by_three_metres_while_the_expert_moves() -> None:
    pol = np.zeros(T)
    exp = np.zeros(T)
    v_exp = np.full(T, 2.0)
    exp[10], exp[11], exp[12] = 3.0, 2.999, 3.0  # gaps 3.0 (lag), 2.999 (not), 3.0 with a slow expert
    v_exp[12] = 0.999
    sig = signals(policy_progress_m=pol, expert_progress_m=exp, expert_speed_mps=v_exp, policy_speed_mps=0.0)
    assert steps_where(mine.conflict_events(sig)[0]) == [10]


def test_being_ahead_of_the_expert_is_a_conflict_only_with_the_code_option() -> None:
    pol = np.zeros(T)
    pol[20], pol[21] = 2.0, 1.999  # ahead by 2.0 m and by 1.999 m
    sig = signals(policy_progress_m=pol, expert_progress_m=np.zeros(T))
    assert not mine.conflict_events(sig).any()
    assert steps_where(mine.conflict_events(sig, mine.MiningConfig(flag_ahead=True))[0]) == [20]


def test_conflict_needs_the_logged_expert() -> None:
    v_exp = np.zeros(T)  # the expert "waits" everywhere while the policy moves
    ok = np.ones(T, bool)
    ok[50:] = False
    c = mine.conflict_events(signals(expert_speed_mps=v_exp, expert_valid=ok))
    assert steps_where(c[0]) == list(range(50))


# ----------------------------------------------------------------------------- credit window


def test_credit_window_covers_w_steps_before_an_event_and_the_event_itself() -> None:
    ev = np.zeros((1, T), bool)
    ev[0, 50] = True
    m = mine.credit_window(ev, 40, np.array([T]))
    assert steps_where(m[0]) == list(range(10, 51))  # 9 is 41 steps before: outside; 51 is after


def test_credit_window_gives_no_credit_for_events_after_the_first_failure() -> None:
    ev = np.zeros((3, T), bool)
    ev[0, 50] = True  # after t_F = 45: nothing
    ev[1, 30] = True  # before t_F: its window
    ev[2, [45, 70]] = True  # at t_F: credit up to t_F, the event at 70 gives none
    m = mine.credit_window(ev, 10, np.array([45, 45, 45]))
    assert not m[0].any()
    assert steps_where(m[1]) == list(range(20, 31))
    assert steps_where(m[2]) == list(range(35, 46))


def test_credit_window_of_zero_steps_is_the_event_step() -> None:
    ev = np.zeros((1, T), bool)
    ev[0, [3, 4, 80]] = True
    assert steps_where(mine.credit_window(ev, 0, np.array([T]))[0]) == [3, 4, 80]


def test_credit_window_matches_a_plain_loop_on_random_rollouts() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        ev = rng.random((4, 60)) < 0.05
        t_fail = rng.integers(0, 61, 4)
        w = int(rng.integers(0, 15))
        got = mine.credit_window(ev, w, t_fail)
        want = np.zeros_like(ev)
        for b in range(4):
            for t in range(60):
                hi = min(t + w, t_fail[b])
                want[b, t] = t <= t_fail[b] and ev[b, t:hi + 1].any()
        np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------- mined frames


def test_mined_frames_of_a_rollout_that_crashes() -> None:
    # conflict at 10; risk from 55 on (TTC 0.5) and at 70 after the crash; crash at 60
    col = np.zeros(T, bool)
    col[60] = True
    ttc = np.full(T, np.inf)
    ttc[55:61] = 0.5
    ttc[60] = 0.0
    ttc[70] = 0.5
    v_exp = np.full(T, 5.0)
    v_exp[10] = 0.0
    sig = signals(at_fault_collision=col, min_ttc_s=ttc, expert_speed_mps=v_exp)
    fr = mine.mine_frames(sig)
    # F credits [20, 60]; R credits [45, 60]; C credits 10; nothing after t_F = 60
    assert fr.step.tolist() == [10] + list(range(20, 61))
    assert (fr.row == 0).all() and fr.first_failure.tolist() == [60]
    labels = dict(zip(fr.step.tolist(), fr.reason_labels()))
    assert labels[10] == "C" and labels[20] == "F" and labels[44] == "F"
    assert all(labels[t] == "FR" for t in range(45, 61))
    np.testing.assert_array_equal(fr.steps_to_failure, 60 - fr.step)
    ttc_at = dict(zip(fr.step.tolist(), fr.min_ttc_s.tolist()))
    assert ttc_at[55] == 0.5 and ttc_at[60] == 0.0 and ttc_at[20] == np.inf
    assert fr.has(R.RISK).sum() == 16


def test_mined_frames_of_a_batch_with_a_clean_and_a_risky_rollout() -> None:
    ttc = np.full((2, T), np.inf)
    ttc[1, 95] = 0.9  # risk near the end of a rollout that never fails: window [85, 95]
    fr = mine.mine_frames(signals(2, min_ttc_s=ttc))
    assert fr.row.tolist() == [1] * 11 and fr.step.tolist() == list(range(85, 96))
    assert fr.first_failure.tolist() == [T, T]
    assert (fr.steps_to_failure == -1).all() and (fr.reasons == int(R.RISK)).all()


def test_no_frame_is_mined_after_the_first_failure_on_random_rollouts() -> None:
    rng = np.random.default_rng(1)
    shape = (6, 80)
    sig = signals(6, 80, at_fault_collision=rng.random(shape) < 0.02, min_ttc_s=rng.uniform(0.5, 5.0, shape),
                  off_road_m=rng.uniform(-1.0, 0.52, shape), expert_speed_mps=rng.uniform(0.0, 3.0, shape))
    fr = mine.mine_frames(sig)
    assert len(fr) > 0
    assert (fr.step <= fr.first_failure[fr.row]).all()
    steps = np.arange(80)
    f = mine.failure_events(sig)
    np.testing.assert_array_equal(fr.first_failure, np.where(f.any(1), f.argmax(1), 80))
    # invalid steps are never mined
    valid = sig.valid.copy()
    valid[:, ::3] = False
    fr2 = mine.mine_frames(dataclasses.replace(sig, valid=valid))
    assert valid[fr2.row, fr2.step].all() and (steps[fr2.step] <= fr2.first_failure[fr2.row]).all()


# ----------------------------------------------------------------------------- from a simulation


@pytest.fixture(scope="module")
def crash_result() -> runner.SimulationResult:
    """Constant velocity (10 m/s) into a car stopped on the ego's lane: an at-fault collision."""
    scen = scenes.straight_scenario("crash", speed_mps=10.0, others=[dict(x=100.0, y=0.0, speed=0.0)])
    batch = runner.make_batch([scen], {"straight": maps.RoadMap(scenes.straight_map())})
    return runner.simulate(batch, registry.make_planner("constant-velocity"), runner.SimConfig(controller="lqr"))


def test_rollout_signals_of_a_crash_stop_at_the_collision(crash_result) -> None:
    sig = mine.rollout_signals(crash_result)
    col = np.flatnonzero(crash_result.metrics.signals["at_fault_collision"][0])
    assert len(col) == 1
    t_f = int(col[0])
    start = crash_result.batch.start
    assert steps_where(sig.valid[0]) == list(range(start, t_f + 1))
    assert sig.min_ttc_s[0, t_f] == 0.0
    np.testing.assert_allclose(sig.policy_speed_mps[0, start], 10.0, atol=1e-6)
    np.testing.assert_allclose(sig.expert_speed_mps[0, start:t_f], 10.0)
    fr = mine.mine_frames(sig)
    assert fr.first_failure.tolist() == [t_f]
    failure_steps = fr.step[fr.has(R.FAILURE)].tolist()
    assert t_f - 40 > start and failure_steps == list(range(t_f - 40, t_f + 1))
    assert fr.step.max() == t_f
    # the expert (the log) drives through the car at 10 m/s as the policy does: no conflict
    assert not fr.has(R.CONFLICT).any()
    # risk is mined within 10 steps before each TTC < 1 s step
    risk = mine.risk_events(sig)
    assert set(fr.step[fr.has(R.RISK)].tolist()) == set(
        np.flatnonzero(mine.credit_window(risk, 10, fr.first_failure)[0]).tolist())
    assert types.ObjectCategory.VEHICLE in crash_result.batch.categories[0]
