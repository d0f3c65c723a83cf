"""Stage `rollout`: pi_r closed loop (NR) on the round's set, recorded step by step (METHOD.md §4).

1. `runner.batches_by_map`: the scenarios cut into lockstep batches, one map per batch (deterministic:
   the retrieve stage rebuilds the very same batches from ``rollout_events``' batch columns);
2. `rollout_policy`: each batch simulated with the policy (LQR, log agents = NR) through a
   `RecordingPolicy`, which keeps per planned step the ego state (7,), the chosen anchor and its
   probability, the top-32 anchors and logits; then `mine.rollout_signals` (failure, risk,
   conflict inputs, truncated at t_F) and `mine.mine_frames`;
3. tables: ``rollout_steps`` (a row per scenario step up to its first failure t_F: the rollout
   "stops" there) and ``rollout_events`` (a row per scenario: t_F and its kind, and the
   full-length closed-loop NR score and metrics — the round's NR evaluation of pi_r; the
   simulator always drives whole scenarios, only the recorded rows stop at t_F);
4. MCAP drive logs (``rollout/logs/<scenario_id>.mcap``, open in Foxglove): by default of the
   mined scenarios (``write_logs = "mined"``: the drives a user wants to look at), or of every
   scenario (``"all"``), or none (``"none"``).

`sim.observe.observation_at` rebuilds the exact Observation the policy saw at a step. Pure
functions, no Prefect: the resumable task is `rollout_stage.rollout_shard_task`.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Annotated, Any, Callable, ClassVar, Literal, Sequence

import numpy as np
import pyarrow as pa
import pydantic

from r2lpl import configs
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import evaluation
from r2lpl.sim import metrics as metrics_lib
from r2lpl.sim import planners as planners_lib
from r2lpl.sim import runner as runner_lib
from r2lpl.sim import types
from r2lpl.storage import schemas
from r2lpl.tasks import mine as mine_lib

STAGE = "rollout"
PROTOCOL = "NR"
SI = controller_lib.StateIndex


def _write_logs_switch(v: Any) -> Any:
    """The former switch: true = every scenario, false = none."""
    return ("all" if v else "none") if isinstance(v, bool) else v


@configs.stage_config
class RolloutConfig:
    """How pi_r is rolled out: METHOD.md §4 (0.1 s, NR); the tracker as in evaluation (lqr)."""
    label: ClassVar[str] = "rollout"

    controller: Annotated[runner_lib.Controller, configs.field("the ego tracker, as in evaluation")] = "lqr"
    batch_size: Annotated[int, configs.field("scenarios in lockstep, one map per batch", ge=1)] = 64
    write_logs: Annotated[Literal["none", "mined", "all"], pydantic.BeforeValidator(_write_logs_switch), configs.field(
        "MCAP drive logs under rollout/logs/ (~0.3 s each): none | mined (the scenarios with a mined frame: "
        "the drives worth opening in Foxglove) | all; true/false mean all/none")] = "mined"
    shards: Annotated[int, configs.field("rollout and retrieval fan out over the same shards", ge=1)] = 4

    def __post_init__(self) -> None:
        object.__setattr__(self, "write_logs", _write_logs_switch(self.write_logs))


@dataclasses.dataclass
class PolicyRecord:
    """What the policy decided at every planned step of a batch, arrays (B, T, ...) on aligned
    steps; ``planned`` (B, T) marks the steps the policy planned for an active scenario."""

    planned: np.ndarray  # bool
    ego_state: np.ndarray  # (B, T, 7) float64, NaN where not planned
    anchor_index: np.ndarray  # int64, -1 where not planned
    probability: np.ndarray  # float32, NaN
    top_index: np.ndarray  # (B, T, N) int64, -1
    top_logits: np.ndarray  # (B, T, N) float32, NaN

    @classmethod
    def empty(cls, b: int, t: int, n: int) -> "PolicyRecord":
        return cls(np.zeros((b, t), bool), np.full((b, t, controller_lib.NUM_STATES), np.nan),
                   np.full((b, t), -1, np.int64), np.full((b, t), np.nan, np.float32),
                   np.full((b, t, n), -1, np.int64), np.full((b, t, n), np.nan, np.float32))


class RecordingPolicy:
    """A sim planner around an AnchorPolicy (anything with ``plan`` and ``last_output``) that
    records each step's decision into a `PolicyRecord`; plans are passed through unchanged."""

    def __init__(self, policy: Any):
        self.policy = policy
        self.name = policy.name
        self.privileged = False
        self.record: PolicyRecord | None = None
        self._shape: tuple[int, int] = (0, 0)

    def reset(self, batch_info: Any = None) -> None:
        self.policy.reset(batch_info)
        self._shape = (batch_info.size, batch_info.num_steps)
        self.record = None

    def plan(self, obs: planners_lib.Observation) -> planners_lib.PlannedTrajectory:
        plan = self.policy.plan(obs)
        out = self.policy.last_output
        if self.record is None:
            self.record = PolicyRecord.empty(*self._shape, out.top_index.shape[1])
        rows, t, rec = np.flatnonzero(obs.active), obs.step, self.record
        rec.planned[rows, t] = True
        rec.ego_state[rows, t] = np.asarray(obs.ego_state, np.float64)[rows]
        rec.anchor_index[rows, t] = out.anchor_index[rows]
        rec.probability[rows, t] = out.probability[rows]
        rec.top_index[rows, t] = out.top_index[rows]
        rec.top_logits[rows, t] = out.top_logits[rows]
        return plan


@dataclasses.dataclass(frozen=True)
class RolloutBatch:
    """One simulated batch: the result, the policy's record, the signals (truncated at t_F),
    the mined frames, and per row t_F (aligned; T where it never fails) and its kind."""

    index: int
    result: runner_lib.SimulationResult
    record: PolicyRecord
    signals: mine_lib.RolloutSignals
    mined: mine_lib.MinedFrames
    failure_kind: list[str | None]


@dataclasses.dataclass(frozen=True)
class RolloutOutput:
    batches: list[RolloutBatch]
    steps: pa.Table  # rollout_steps
    events: pa.Table  # rollout_events
    log_paths: list[pathlib.Path]


# ----------------------------------------------------------------------------- the rollout


def load_policy(policy: Any) -> Any:
    """An AnchorPolicy from a checkpoint path, or the given policy object as it is."""
    if isinstance(policy, (str, os.PathLike)):
        from r2lpl.model import policy as policy_lib

        return policy_lib.AnchorPolicy(str(policy))
    return policy


def simulate_batch(index: int, scenarios: Sequence[types.Scenario], road_maps: dict, policy: Any,
                   cfg: RolloutConfig = RolloutConfig(), mining: mine_lib.MiningConfig = mine_lib.MiningConfig()
                   ) -> RolloutBatch:
    """One batch: closed loop with recording, then the mining signals and frames."""
    batch = runner_lib.make_batch(scenarios, road_maps)
    rec = RecordingPolicy(policy)
    result = runner_lib.simulate(batch, rec, runner_lib.SimConfig(controller=cfg.controller, agents="log",
                                                                  record_plans=cfg.write_logs != "none"))
    sig, mined = mine_lib.mine_rollouts(result, mining)
    kinds: list[str | None] = []
    for b, t_f in enumerate(mined.first_failure.tolist()):
        if t_f >= batch.num_steps:
            kinds.append(None)
        else:
            kinds.append("collision" if sig.at_fault_collision[b, t_f] else "off_road")
    record = rec.record or PolicyRecord.empty(batch.size, batch.num_steps, 1)
    return RolloutBatch(index, result, record, sig, mined, kinds)


def rollout_policy(scenarios: Sequence[types.Scenario], road_maps: dict, policy: Any,
                   cfg: RolloutConfig = RolloutConfig(), logs_dir: str | os.PathLike | None = None,
                   on_batch: Callable[[int], None] | None = None, planner_name: str | None = None,
                   mining: mine_lib.MiningConfig = mine_lib.MiningConfig()) -> RolloutOutput:
    """pi_r closed loop, NR, on ``scenarios`` (METHOD.md §4): ``policy`` is a checkpoint path or an
    AnchorPolicy-like object. Drive logs go to ``logs_dir`` as ``cfg.write_logs`` says.
    ``planner_name`` is what the tables and logs call the policy (default: its own name, which
    holds the path it was loaded from)."""
    policy = load_policy(policy)
    name = planner_name or policy.name
    batches, steps, events, paths = [], [], [], []
    for i, chunk in enumerate(runner_lib.batches_by_map(scenarios, cfg.batch_size)):
        rb = simulate_batch(i, chunk, road_maps, policy, cfg, mining)
        batches.append(rb)
        steps.append(steps_table(rb, mining))
        events.append(events_table(rb, name))
        if cfg.write_logs != "none" and logs_dir is not None:
            from r2lpl.sim import mcap_export

            rows = None if cfg.write_logs == "all" else sorted(set(rb.mined.row.tolist()))
            if rows is None or rows:
                paths += mcap_export.write_drive_logs(rb.result, logs_dir, {"planner": name, "controller":
                                                                            cfg.controller, "protocol": PROTOCOL},
                                                      rows=rows)
        if on_batch:
            on_batch(len(chunk))
    steps_t = pa.concat_tables(steps) if steps else schemas.empty("rollout_steps")
    events_t = pa.concat_tables(events) if events else schemas.empty("rollout_events")
    return RolloutOutput(batches, steps_t, events_t, paths)


# ----------------------------------------------------------------------------- tables


def _lists(values: np.ndarray, null: np.ndarray, type_: pa.DataType) -> pa.Array:
    """(M, N) -> list<type_> column, null where ``null`` (M,)."""
    m, n = values.shape
    offsets = pa.array(np.arange(m + 1, dtype=np.int32) * n)
    flat = pa.array(np.where(null[:, None], 0, values).reshape(-1)).cast(type_)
    return pa.ListArray.from_arrays(offsets, flat, type=pa.list_(type_), mask=pa.array(np.asarray(null, bool)))


def steps_table(rb: RolloutBatch, mining: mine_lib.MiningConfig = mine_lib.MiningConfig()) -> pa.Table:
    """``rollout_steps`` rows of a batch: every simulated step up to each scenario's t_F."""
    res, sig, rec = rb.result, rb.signals, rb.record
    batch = res.batch
    b, t = np.nonzero(sig.valid)
    log = batch.log.map(lambda a: a[:, 0])
    ex, ey = controller_lib.center_to_rear_axle(log.x, log.y, log.heading)
    ok = np.asarray(log.valid, bool)[b, t]
    nan = lambda a: np.where(ok, a[b, t], np.nan)  # noqa: E731
    ms = res.metrics.signals
    lane = np.asarray(ms["ego_lane"])[b, t]
    lane_ids = [batch.maps[i].lane_ids[int(j)] if j >= 0 else None for i, j in zip(b.tolist(), lane.tolist())]
    ttc = sig.min_ttc_s[b, t]
    st = res.ego_states[b, t]
    planned = rec.planned[b, t]
    ids = np.array(batch.scenario_ids, dtype=object)
    types_ = np.array([s.scenario_type for s in batch.scenarios], dtype=object)
    step = (t - batch.offset[b]).astype(np.int32)
    cols = {
        "scenario_id": pa.array(ids[b], pa.string()), "scenario_type": pa.array(types_[b], pa.string()),
        "step": step, "time_s": step * batch.dt,
        "ego_x_m": st[:, SI.X], "ego_y_m": st[:, SI.Y], "ego_heading_rad": st[:, SI.HEADING],
        "ego_speed_mps": st[:, SI.VELOCITY], "ego_state": _lists(st, np.zeros(len(b), bool), pa.float64()),
        "expert_x_m": nan(ex), "expert_y_m": nan(ey), "expert_heading_rad": nan(log.heading),
        "expert_speed_mps": nan(np.hypot(log.vx, log.vy)), "expert_valid": sig.expert_valid[b, t],
        "progress_m": sig.policy_progress_m[b, t], "expert_progress_m": sig.expert_progress_m[b, t],
        "min_ttc_s": schemas.nullable(ttc, ~np.isfinite(ttc), pa.float64()),
        "at_fault_collision": sig.at_fault_collision[b, t],
        "off_road_m": np.nan_to_num(sig.off_road_m[b, t], nan=-np.inf),
        "off_road": np.nan_to_num(sig.off_road_m[b, t], nan=-np.inf) > mining.off_road_failure_m,
        "failure": mine_lib.failure_events(sig, mining)[b, t], "risk": mine_lib.risk_events(sig, mining)[b, t],
        "conflict": mine_lib.conflict_events(sig, mining)[b, t],
        "ego_lane_id": pa.array(lane_ids, pa.string()),
        "in_multiple_lanes": np.asarray(ms["in_multiple_lanes"], bool)[b, t],
        "in_intersection": np.asarray(ms["in_intersection"], bool)[b, t],
        "anchor_index": schemas.nullable(rec.anchor_index[b, t], ~planned, pa.int32()),
        "anchor_probability": schemas.nullable(rec.probability[b, t], ~planned, pa.float32()),
        "top_index": _lists(rec.top_index[b, t], ~planned, pa.int32()),
        "top_logits": _lists(rec.top_logits[b, t], ~planned, pa.float32()),
    }
    return schemas.conform("rollout_steps", pa.table(cols))


def events_table(rb: RolloutBatch, planner: str) -> pa.Table:
    """``rollout_events`` rows of a batch: one per scenario (t_F, its kind, the NR evaluation)."""
    res, sig = rb.result, rb.signals
    batch = res.batch
    t_f = rb.mined.first_failure
    failed = t_f < batch.num_steps
    first = evaluation.first_collision_columns(res)
    rows = []
    for i, s in enumerate(batch.scenarios):
        rows.append({
            "scenario_id": s.scenario_id, "scenario_type": s.scenario_type, "batch_index": rb.index, "batch_row": i,
            "protocol": PROTOCOL, "planner": planner,
            "num_steps": int(sig.valid[i].sum()),
            "failure_step": int(t_f[i] - batch.offset[i]) if failed[i] else None,
            "failure_kind": rb.failure_kind[i],
            "num_risk_steps": int(rb.mined.has(mine_lib.Reason.RISK)[rb.mined.row == i].sum()),
            "num_mined": int((rb.mined.row == i).sum()),
            "score": float(res.metrics.score[i]),
            **{k: float(res.metrics.values[k][i]) for k in metrics_lib.METRIC_NAMES},
            **{name: values[i] for name, values in first.items()},
        })
    return schemas.conform("rollout_events", pa.Table.from_pylist(rows, schema=schemas.SCHEMAS["rollout_events"]))
