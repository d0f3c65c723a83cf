"""Mining the states of closed-loop rollouts that led to mistakes (METHOD.md §4, R² part 1).

A rollout of the current policy (NR, 0.1 s) gives per-step signals (`RolloutSignals`, from a
simulated batch by `rollout_signals`). Pure functions over (B, T) arrays, each one rule:

  failure_events      Failure: at-fault collision or a corner > 0.5 m off the drivable area
  first_failure_step  t_F, the first failure (the rollout stops there)
  truncate_at_failure steps after t_F do not exist for mining
  risk_events         Risk: min TTC < 1.0 s
  conflict_events     Conflict: expert waits while the policy moves; policy lags the expert
                      (optionally: runs ahead of it)
  credit_window       step t is mined for g if an event of g lies in [t, min(t + W_g, t_F)]
  mine_frames         the union over g, with each mined step's reasons, min TTC, steps to failure

The simulator does not stop a drive at its first failure (the metrics need whole drives), so
the stop is applied here: every step after t_F is invalid for mining.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Annotated, ClassVar

import numpy as np
import pyarrow as pa

from r2lpl import configs

from r2lpl.sim import controller as controller_lib
from r2lpl.sim import runner as runner_lib
from r2lpl.storage import schemas

STAGE = "mine"


@configs.stage_config
class MiningConfig:
    """METHOD.md §4 numbers; every field's default is the paper's (or its code's, marked)."""
    label: ClassVar[str] = "mining"

    failure_window_steps: Annotated[int, configs.field("W_F [steps of 0.1 s]", ge=0)] = 40
    risk_window_steps: Annotated[int, configs.field("W_R [steps]", ge=0)] = 10
    conflict_window_steps: Annotated[int, configs.field("W_C [steps]; 0: the conflict event step itself", ge=0)] = 0
    off_road_failure_m: Annotated[float, configs.field(
        "[m] (code) a corner further outside the drivable area fails")] = 0.5
    risk_ttc_s: Annotated[float, configs.field("[s] min TTC below this is a risk event")] = 1.0
    expert_wait_speed_mps: Annotated[float, configs.field("[m/s] the expert at or below this waits ...")] = 0.5
    policy_moving_speed_mps: Annotated[float, configs.field(
        "[m/s] ... while the policy moves at or above this (a conflict)")] = 1.0
    lag_progress_m: Annotated[float, configs.field(
        "[m] policy behind the expert's route progress by at least this ...")] = 3.0
    lag_expert_moving_mps: Annotated[float, configs.field(
        "[m/s] ... while the expert moves at or above this (a conflict)")] = 1.0
    # off by default because the paper's rule is only "lags"
    flag_ahead: Annotated[bool, configs.field(
        "(code) also flag the policy ahead of the expert by >= ahead_progress_m")] = False
    ahead_progress_m: Annotated[float, configs.field("[m] see flag_ahead")] = 2.0


class Reason(enum.IntFlag):
    """Why a step was mined (METHOD.md §4: F / R / C); a mined step may carry several."""

    FAILURE = 1
    RISK = 2
    CONFLICT = 4


@dataclasses.dataclass(frozen=True)
class RolloutSignals:
    """Per-step signals of B rollouts, every array (B, T); only ``valid`` steps count.

    ``valid``: a simulated step at or before the first failure; ``expert_valid``: the logged
    ego exists at that step (the conflict tests need it). ``min_ttc_s`` is inf where nothing
    is in reach; progress is along the route since the first simulated step [m].
    """

    valid: np.ndarray  # bool
    at_fault_collision: np.ndarray  # bool: a new at-fault collision at this step
    off_road_m: np.ndarray  # [m] worst corner outside the drivable area (<= 0 inside)
    min_ttc_s: np.ndarray  # [s]
    policy_speed_mps: np.ndarray
    expert_speed_mps: np.ndarray
    policy_progress_m: np.ndarray
    expert_progress_m: np.ndarray
    expert_valid: np.ndarray  # bool

    @property
    def shape(self) -> tuple[int, int]:
        return self.valid.shape


@dataclasses.dataclass(frozen=True)
class MinedFrames:
    """The mined steps of B rollouts, flat (M,) arrays in (row, step) order.

    ``row`` indexes the rollout batch, ``step`` its (aligned) time index; ``reasons`` is a
    `Reason` bit mask; ``steps_to_failure`` is t_F - t, -1 when the rollout never fails.
    ``first_failure`` (B,) is each rollout's t_F (T where it never fails).
    """

    row: np.ndarray  # (M,) int64
    step: np.ndarray  # (M,) int64
    reasons: np.ndarray  # (M,) int8 Reason bits
    min_ttc_s: np.ndarray  # (M,) float64, inf where nothing is in reach
    steps_to_failure: np.ndarray  # (M,) int64
    first_failure: np.ndarray  # (B,) int64

    def __len__(self) -> int:
        return len(self.row)

    def has(self, reason: Reason) -> np.ndarray:
        """(M,) bool: the frame carries ``reason``."""
        return (self.reasons & int(reason)) != 0

    def reason_labels(self) -> list[str]:
        """Each frame's reasons as letters in F, R, C order, e.g. "FR"."""
        letters = ((Reason.FAILURE, "F"), (Reason.RISK, "R"), (Reason.CONFLICT, "C"))
        return ["".join(c for r, c in letters if int(bits) & int(r)) for bits in self.reasons]


# ----------------------------------------------------------------------------- the detectors


def _fill_nan(x: np.ndarray, value: float) -> np.ndarray:
    """x as float64 with NaN (outside a drive) replaced; unlike np.nan_to_num, inf stays inf."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(np.isnan(x), value, x)


def failure_events(sig: RolloutSignals, cfg: MiningConfig = MiningConfig()) -> np.ndarray:
    """(B, T) METHOD.md §4 Failure: an at-fault collision, or off-road (code: a corner of the
    ego box more than 0.5 m outside the drivable area), on valid steps."""
    off_road = _fill_nan(sig.off_road_m, -np.inf) > cfg.off_road_failure_m
    return sig.valid & (sig.at_fault_collision.astype(bool) | off_road)


def first_failure_step(failures: np.ndarray) -> np.ndarray:
    """(B,) int64 METHOD.md §4 t_F: the first step with a failure event, T (the number of
    steps) where a rollout never fails (as `collisions.Collisions.first_contact`)."""
    failures = np.asarray(failures, dtype=bool)
    num_steps = failures.shape[-1]
    return np.where(failures.any(-1), np.argmax(failures, axis=-1), num_steps).astype(np.int64)


def truncate_at_failure(valid: np.ndarray, t_fail: np.ndarray) -> np.ndarray:
    """(B, T) METHOD.md §4 "stop a rollout at its first failure": steps after t_F are not part
    of the rollout (t_F itself is: the failure happens there)."""
    steps = np.arange(valid.shape[-1])
    return np.asarray(valid, dtype=bool) & (steps[None, :] <= np.asarray(t_fail)[:, None])


def risk_events(sig: RolloutSignals, cfg: MiningConfig = MiningConfig()) -> np.ndarray:
    """(B, T) METHOD.md §4 Risk: min TTC < 1.0 s on valid steps (an at-fault collision has TTC 0)."""
    return sig.valid & (_fill_nan(sig.min_ttc_s, np.inf) < cfg.risk_ttc_s)


def conflict_events(sig: RolloutSignals, cfg: MiningConfig = MiningConfig()) -> np.ndarray:
    """(B, T) METHOD.md §4 Conflict, a decision inconsistent with the expert's at the same step:
    the expert waits (speed <= 0.5 m/s) while the policy moves (>= 1.0 m/s); or the policy lags
    the expert by >= 3.0 m of route progress while the expert moves (>= 1.0 m/s); with
    ``flag_ahead`` (code) also the policy ahead of the expert by >= 2.0 m."""
    ok = sig.valid & sig.expert_valid
    v_pol = np.nan_to_num(sig.policy_speed_mps)
    v_exp = np.nan_to_num(sig.expert_speed_mps)
    gap = np.nan_to_num(sig.expert_progress_m - sig.policy_progress_m)  # > 0: the policy lags
    waits = (v_exp <= cfg.expert_wait_speed_mps) & (np.abs(v_pol) >= cfg.policy_moving_speed_mps)
    lags = (gap >= cfg.lag_progress_m) & (v_exp >= cfg.lag_expert_moving_mps)
    out = waits | lags
    if cfg.flag_ahead:
        out = out | (-gap >= cfg.ahead_progress_m)
    return ok & out


def credit_window(events: np.ndarray, window: int, t_fail: np.ndarray) -> np.ndarray:
    """(B, T) METHOD.md §4 credit window: step t is mined for event type g iff an event of g
    occurs at some step in [t, min(t + W_g, t_F)]; never after t_F (steps t > t_F are False,
    and events after t_F give no credit). ``window`` = W_g [steps], t_fail (B,) = t_F (T: none).
    """
    events = np.asarray(events, dtype=bool)
    num_rows, num_steps = events.shape
    steps = np.arange(num_steps)
    t_fail = np.asarray(t_fail, dtype=np.int64)
    events = events & (steps[None, :] <= t_fail[:, None])
    # next event at or after t: reverse running minimum of the event steps; the "none"
    # sentinel lies beyond every window's upper end
    at = np.where(events, steps[None, :], num_steps + window + 1)
    next_event = np.minimum.accumulate(at[:, ::-1], axis=1)[:, ::-1]
    upper = np.minimum(steps[None, :] + window, t_fail[:, None])
    return (next_event <= upper) & (steps[None, :] <= t_fail[:, None])


def steps_to_failure(t_fail: np.ndarray, num_steps: int) -> np.ndarray:
    """(B, T) int64 t_F - t (METHOD.md §4 "steps to failure"), -1 where the rollout never fails."""
    t_fail = np.asarray(t_fail, dtype=np.int64)[:, None]
    return np.where(t_fail < num_steps, t_fail - np.arange(num_steps)[None, :], -1)


def mine_frames(sig: RolloutSignals, cfg: MiningConfig = MiningConfig()) -> MinedFrames:
    """METHOD.md §4 I_r: the union over g in {F, R, C} of the credit windows, each mined step
    with its reasons (the types whose window credits it), min TTC and steps to failure.

    t_F is recomputed from the signals, so signals that were not truncated give the same frames.
    """
    failures = failure_events(sig, cfg)
    t_fail = first_failure_step(failures)
    valid = truncate_at_failure(sig.valid, t_fail)
    sig = dataclasses.replace(sig, valid=valid)
    per_type = (
        (Reason.FAILURE, failures & valid, cfg.failure_window_steps),
        (Reason.RISK, risk_events(sig, cfg), cfg.risk_window_steps),
        (Reason.CONFLICT, conflict_events(sig, cfg), cfg.conflict_window_steps),
    )
    bits = np.zeros(sig.shape, dtype=np.int8)
    for reason, events, window in per_type:
        bits |= np.where(credit_window(events, window, t_fail) & valid, np.int8(reason), np.int8(0))
    row, step = np.nonzero(bits)
    to_fail = steps_to_failure(t_fail, sig.shape[1])
    ttc = _fill_nan(sig.min_ttc_s, np.inf)
    return MinedFrames(row.astype(np.int64), step.astype(np.int64), bits[row, step], ttc[row, step],
                       to_fail[row, step], t_fail)


# ----------------------------------------------------------------------------- from a simulation


def rollout_signals(result: runner_lib.SimulationResult, cfg: MiningConfig = MiningConfig()) -> RolloutSignals:
    """The per-step signals the detectors need, from a simulated batch, truncated at t_F.

    At-fault collisions, off-road distance, min TTC and route progress (ego and logged expert)
    are the metrics' own per-step signals (`metrics.EpisodeMetrics.signals`); the policy's speed
    is the simulated rear-axle speed, the expert's the logged ego's (box-centre velocity).
    """
    sig = result.metrics.signals
    log_ego = result.batch.log.map(lambda a: a[:, 0])  # (B, T)
    valid = np.asarray(result.simulated, dtype=bool)
    out = RolloutSignals(
        valid=valid,
        at_fault_collision=np.asarray(sig["at_fault_collision"], dtype=bool) & valid,
        off_road_m=np.asarray(sig["off_road_m"], dtype=np.float64),
        min_ttc_s=_fill_nan(sig["min_ttc_s"], np.inf),
        policy_speed_mps=result.ego_states[..., controller_lib.StateIndex.VELOCITY],
        expert_speed_mps=np.hypot(log_ego.vx, log_ego.vy),
        policy_progress_m=np.asarray(sig["progress_m"], dtype=np.float64),
        expert_progress_m=np.asarray(sig["expert_progress_m"], dtype=np.float64),
        expert_valid=np.asarray(log_ego.valid, dtype=bool) & np.isfinite(sig["expert_progress_m"]),
    )
    t_fail = first_failure_step(failure_events(out, cfg))
    return dataclasses.replace(out, valid=truncate_at_failure(valid, t_fail))


def mine_rollouts(result: runner_lib.SimulationResult, cfg: MiningConfig = MiningConfig()
                  ) -> tuple[RolloutSignals, MinedFrames]:
    """`rollout_signals` then `mine_frames`: the mining stage of one simulated batch."""
    sig = rollout_signals(result, cfg)
    return sig, mine_frames(sig, cfg)


# ----------------------------------------------------------------------------- mining from the tables


REASON_NAMES = ((Reason.FAILURE, "failure"), (Reason.RISK, "risk"),
                (Reason.CONFLICT, "conflict"))


def reason_names(bits: int) -> list[str]:
    return [name for r, name in REASON_NAMES if int(bits) & int(r)]


def signals_from_steps(steps: pa.Table) -> tuple[list[str], np.ndarray, RolloutSignals]:
    """(scenario ids, first step (S,), RolloutSignals (S, T)) from ``rollout_steps`` rows: each
    scenario's rows are consecutive simulated steps up to t_F, padded invalid to the longest."""
    d = {c: steps.column(c).to_numpy(zero_copy_only=False) for c in (
        "scenario_id", "step", "at_fault_collision", "off_road_m", "ego_speed_mps", "expert_speed_mps",
        "progress_m", "expert_progress_m", "expert_valid")}
    ttc = steps.column("min_ttc_s").fill_null(np.inf).to_numpy()
    ids, inverse = np.unique(d["scenario_id"].astype(str), return_inverse=True)
    first = np.full(len(ids), np.iinfo(np.int64).max)
    np.minimum.at(first, inverse, d["step"].astype(np.int64))
    pos = d["step"].astype(np.int64) - first[inverse]
    shape = (len(ids), int(pos.max()) + 1 if len(pos) else 1)

    def grid(values, fill, dtype):
        out = np.full(shape, fill, dtype)
        out[inverse, pos] = values
        return out
    valid = grid(True, False, bool)
    sig = RolloutSignals(
        valid=valid, at_fault_collision=grid(d["at_fault_collision"], False, bool),
        off_road_m=grid(d["off_road_m"], np.nan, np.float64), min_ttc_s=grid(ttc, np.inf, np.float64),
        policy_speed_mps=grid(d["ego_speed_mps"], np.nan, np.float64),
        expert_speed_mps=grid(d["expert_speed_mps"], np.nan, np.float64),
        policy_progress_m=grid(d["progress_m"], np.nan, np.float64),
        expert_progress_m=grid(d["expert_progress_m"], np.nan, np.float64),
        expert_valid=grid(d["expert_valid"], False, bool))
    return list(ids), first, sig


def mined_table(steps: pa.Table, cfg: MiningConfig = MiningConfig()) -> pa.Table:
    """``mined_frames`` (METHOD.md §4 I_r) from ``rollout_steps`` rows of any number of scenarios."""
    if steps.num_rows == 0:
        return schemas.empty("mined_frames")
    ids, first, sig = signals_from_steps(steps)
    frames = mine_frames(sig, cfg)
    scen_step = first[frames.row] + frames.step
    key = {(s, int(t)): i for i, (s, t) in enumerate(zip(steps.column("scenario_id").to_pylist(),
                                                         steps.column("step").to_pylist()))}
    src = [key[(ids[r], int(t))] for r, t in zip(frames.row.tolist(), scen_step.tolist())]
    base = steps.take(pa.array(src, pa.int64()))
    failed = frames.steps_to_failure >= 0
    t_f = first[frames.row] + frames.first_failure[frames.row]
    names = [reason_names(b) for b in frames.reasons.tolist()]
    cols = {
        "scenario_id": base.column("scenario_id"), "scenario_type": base.column("scenario_type"),
        "step": scen_step.astype(np.int32), "reasons": pa.array(names, pa.list_(pa.string())),
        "primary_reason": pa.array([n[0] for n in names], pa.string()),
        "min_ttc_s": schemas.nullable(frames.min_ttc_s, ~np.isfinite(frames.min_ttc_s), pa.float64()),
        "failure_step": schemas.nullable(t_f, ~failed, pa.int32()),
        "steps_to_failure": schemas.nullable(frames.steps_to_failure, ~failed, pa.int32()),
        **{c: base.column(c) for c in ("ego_x_m", "ego_y_m", "ego_heading_rad", "ego_speed_mps")},
    }
    return schemas.conform("mined_frames", pa.table(cols))
