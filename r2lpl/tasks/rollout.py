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

`observation_at` rebuilds the exact Observation the policy saw at a step from the batch's log
and the rollout's ego states (NR objects are the log, so nothing else is needed).
The Prefect task `rollout_shard_task` (and `mine.mine_task` over `mine_stage`) wrap this with `common.run_stage`.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import pyarrow as pa
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl.sim import controller as controller_lib
from r2lpl.sim import metrics as metrics_lib
from r2lpl.sim import planners as planners_lib
from r2lpl.sim import runner as runner_lib
from r2lpl.sim import types
from r2lpl.storage import schemas
from r2lpl.tasks import common
from r2lpl.tasks import mine as mine_lib

if TYPE_CHECKING:
    from r2lpl.pipeline import config as config_lib
    from r2lpl.tasks import evaluate as evaluate_tasks
    from r2lpl.tasks import scenarios as scenarios_task

STAGE = "rollout"
MINE_STAGE = "mine"
PROTOCOL = "NR"
SI = controller_lib.StateIndex
WRITE_LOGS = ("none", "mined", "all")


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """How pi_r is rolled out: METHOD.md §4 (0.1 s, NR); the tracker as in evaluation (lqr)."""

    controller: str = "lqr"
    batch_size: int = 64  # scenarios simulated in lockstep (one map per batch)
    write_logs: str = "mined"  # MCAP drive logs: none | mined (scenarios with a mined frame) | all (~0.3 s each)
    mining: mine_lib.MiningConfig = mine_lib.MiningConfig()

    def __post_init__(self) -> None:
        if isinstance(self.write_logs, bool):  # the former switch: true = every scenario
            object.__setattr__(self, "write_logs", "all" if self.write_logs else "none")
        if self.write_logs not in WRITE_LOGS:
            raise ValueError(f"rollout write_logs {self.write_logs!r}: choose one of {WRITE_LOGS}")
        if self.controller not in runner_lib.CONTROLLERS:
            raise ValueError(f"rollout controller {self.controller!r}: choose one of {runner_lib.CONTROLLERS}")
        if self.batch_size < 1:
            raise ValueError(f"rollout batch_size must be at least 1, got {self.batch_size}")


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


# ----------------------------------------------------------------------------- batches, observations


def ego_track_from_states(batch: runner_lib.SimBatch, ego_states: np.ndarray, known: np.ndarray) -> types.Trajectory:
    """(B, 1, T) ego box track as the runner builds it: the log up to ``start``, then boxes from
    the rollout's rear-axle states (B, T, 7) on the simulated steps ``known`` (B, T) holds."""
    ego = batch.log.map(lambda a: a[:, :1].copy())
    steps = np.arange(batch.num_steps)
    after = steps[None, :] > batch.start
    box = runner_lib.ego_box_from_state(np.nan_to_num(ego_states))
    for name, value in box.items():
        getattr(ego, name)[:, 0] = np.where(after, value, getattr(ego, name)[:, 0])
    ego.valid[:, 0] = np.where(after, known & (steps[None, :] < batch.end[:, None]), ego.valid[:, 0])
    return ego


def observation_at(batch: runner_lib.SimBatch, t: int, ego_states: np.ndarray, ego_track: types.Trajectory,
                   rows: np.ndarray | None = None, history_steps: int = runner_lib.HISTORY_STEPS
                   ) -> planners_lib.Observation:
    """The Observation the (non-privileged) policy saw at aligned step ``t`` of an NR rollout:
    ego state (B, 7) and box history from the rollout, objects' history from the log (ego slot
    invalid), lights, map and route of the batch; ``rows`` keeps a subset of the batch."""
    objects = dataclasses.replace(batch.log, valid=batch.log.valid.copy())
    objects.valid[:, 0] = False
    ego_hist = runner_lib._history(ego_track, t, history_steps)
    agents = runner_lib._history(objects, t, history_steps)
    active = t < batch.end - 1
    state = np.asarray(ego_states[:, t], np.float64)
    idx = np.arange(batch.size) if rows is None else np.asarray(rows, np.int64)
    pick = lambda a: a[idx]  # noqa: E731
    return planners_lib.Observation(
        step=t, active=active[idx], ego_state=state[idx], ego_history=ego_hist.map(pick), agents=agents.map(pick),
        categories=batch.categories[idx], maps=[batch.maps[i] for i in idx], routes=[batch.routes[i] for i in idx],
        route_lane_ids=[batch.scenarios[i].route_lane_ids for i in idx],
        traffic_lights=batch.light_states[idx][:, :, t], light_lanes=batch.light_lanes[idx], dt=batch.dt,
        scenario_ids=[batch.scenario_ids[i] for i in idx])


# ----------------------------------------------------------------------------- the rollout


def load_policy(policy: Any) -> Any:
    """An AnchorPolicy from a checkpoint path, or the given policy object as it is."""
    if isinstance(policy, (str, os.PathLike)):
        from r2lpl.model import policy as policy_lib

        return policy_lib.AnchorPolicy(str(policy))
    return policy


def simulate_batch(index: int, scenarios: Sequence[types.Scenario], road_maps: dict, policy: Any,
                   cfg: RolloutConfig = RolloutConfig()) -> RolloutBatch:
    """One batch: closed loop with recording, then the mining signals and frames."""
    batch = runner_lib.make_batch(scenarios, road_maps)
    rec = RecordingPolicy(policy)
    result = runner_lib.simulate(batch, rec, runner_lib.SimConfig(controller=cfg.controller, agents="log",
                                                                  record_plans=cfg.write_logs != "none"))
    sig, mined = mine_lib.mine_rollouts(result, cfg.mining)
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
                   on_batch: Callable[[int], None] | None = None, planner_name: str | None = None) -> RolloutOutput:
    """pi_r closed loop, NR, on ``scenarios`` (METHOD.md §4): ``policy`` is a checkpoint path or an
    AnchorPolicy-like object. Drive logs go to ``logs_dir`` as ``cfg.write_logs`` says.
    ``planner_name`` is what the tables and logs call the policy (default: its own name, which
    holds the path it was loaded from)."""
    policy = load_policy(policy)
    name = planner_name or policy.name
    batches, steps, events, paths = [], [], [], []
    for i, chunk in enumerate(runner_lib.batches_by_map(scenarios, cfg.batch_size)):
        rb = simulate_batch(i, chunk, road_maps, policy, cfg)
        batches.append(rb)
        steps.append(steps_table(rb, cfg.mining))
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


def _nullable(values: np.ndarray, null: np.ndarray, type_: pa.DataType) -> pa.Array:
    return pa.array(np.where(null, 0, values), type=type_, mask=np.asarray(null, bool))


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
        "min_ttc_s": _nullable(ttc, ~np.isfinite(ttc), pa.float64()),
        "at_fault_collision": sig.at_fault_collision[b, t],
        "off_road_m": np.nan_to_num(sig.off_road_m[b, t], nan=-np.inf),
        "off_road": np.nan_to_num(sig.off_road_m[b, t], nan=-np.inf) > mining.off_road_failure_m,
        "failure": mine_lib.failure_events(sig, mining)[b, t], "risk": mine_lib.risk_events(sig, mining)[b, t],
        "conflict": mine_lib.conflict_events(sig, mining)[b, t],
        "ego_lane_id": pa.array(lane_ids, pa.string()),
        "in_multiple_lanes": np.asarray(ms["in_multiple_lanes"], bool)[b, t],
        "in_intersection": np.asarray(ms["in_intersection"], bool)[b, t],
        "anchor_index": _nullable(rec.anchor_index[b, t], ~planned, pa.int32()),
        "anchor_probability": _nullable(rec.probability[b, t], ~planned, pa.float32()),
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
        })
    return schemas.conform("rollout_events", pa.Table.from_pylist(rows, schema=schemas.SCHEMAS["rollout_events"]))


# ----------------------------------------------------------------------------- mining from the tables


REASON_NAMES = ((mine_lib.Reason.FAILURE, "failure"), (mine_lib.Reason.RISK, "risk"),
                (mine_lib.Reason.CONFLICT, "conflict"))


def reason_names(bits: int) -> list[str]:
    return [name for r, name in REASON_NAMES if int(bits) & int(r)]


def signals_from_steps(steps: pa.Table) -> tuple[list[str], np.ndarray, mine_lib.RolloutSignals]:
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
    sig = mine_lib.RolloutSignals(
        valid=valid, at_fault_collision=grid(d["at_fault_collision"], False, bool),
        off_road_m=grid(d["off_road_m"], np.nan, np.float64), min_ttc_s=grid(ttc, np.inf, np.float64),
        policy_speed_mps=grid(d["ego_speed_mps"], np.nan, np.float64),
        expert_speed_mps=grid(d["expert_speed_mps"], np.nan, np.float64),
        policy_progress_m=grid(d["progress_m"], np.nan, np.float64),
        expert_progress_m=grid(d["expert_progress_m"], np.nan, np.float64),
        expert_valid=grid(d["expert_valid"], False, bool))
    return list(ids), first, sig


def mined_table(steps: pa.Table, cfg: mine_lib.MiningConfig = mine_lib.MiningConfig()) -> pa.Table:
    """``mined_frames`` (METHOD.md §4 I_r) from ``rollout_steps`` rows of any number of scenarios."""
    if steps.num_rows == 0:
        return schemas.empty("mined_frames")
    ids, first, sig = signals_from_steps(steps)
    frames = mine_lib.mine_frames(sig, cfg)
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
        "min_ttc_s": _nullable(frames.min_ttc_s, ~np.isfinite(frames.min_ttc_s), pa.float64()),
        "failure_step": _nullable(t_f, ~failed, pa.int32()),
        "steps_to_failure": _nullable(frames.steps_to_failure, ~failed, pa.int32()),
        **{c: base.column(c) for c in ("ego_x_m", "ego_y_m", "ego_heading_rad", "ego_speed_mps")},
    }
    return schemas.conform("mined_frames", pa.table(cols))


# ----------------------------------------------------------------------------- Prefect tasks


def shard_tag(scen: "scenarios_task.ScenarioSetRef", shard: "evaluate_tasks.Shard") -> str:
    return f"{scen.name}.{shard.index:03d}"


def config_of(section: Any) -> RolloutConfig:
    """RolloutConfig from the ``rollout`` section (and the ``mine`` one when given)."""
    d = section.model_dump() if hasattr(section, "model_dump") else dict(section or {})
    mining = d.pop("mining", None) or {}
    d = {k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(RolloutConfig)}}
    return RolloutConfig(**d, mining=mine_lib.MiningConfig(**mining))


def rollout_shard(root: str, run: str, round_: int, scen: "scenarios_task.ScenarioSetRef",
                  shard: "evaluate_tasks.Shard", checkpoint: common.ArtifactRef, cfg_section: Any
                  ) -> common.StageResult:
    """Resume-or-compute one shard: rollout_steps-<tag>, rollout_events-<tag>, logs/<id>.mcap."""
    from r2lpl.sim import evaluation
    from r2lpl.tasks import scenarios as scenarios_task

    st, cat = common.open_store(root)
    tag = shard_tag(scen, shard)
    cfg = config_of(cfg_section)
    section = {**(cfg_section.key_section() if hasattr(cfg_section, "key_section") else dict(cfg_section or {})),
               "shard": shard.index, "shards": shard.count}

    def compute(key: str) -> list[common.ArtifactRef]:
        subset = scenarios_task.load_set(root, scen, list(shard.scenario_ids))
        logs_rel = f"{run}/round={round_}/{STAGE}/logs"
        out = rollout_policy(subset.scenarios, evaluation.road_maps_for(subset), st.abspath(checkpoint.rel_path),
                             cfg, logs_dir=st.abspath(logs_rel), planner_name=f"checkpoint:{checkpoint.rel_path}",
                             on_batch=common.progress(len(subset.scenarios), "scenarios"))
        refs = []
        for table, name in ((out.steps, "rollout_steps"), (out.events, "rollout_events")):
            rel = st.artifact_path(run, round_, STAGE, name, shard=tag)
            refs.append(common.register(cat, run=run, round_=round_, stage=STAGE, shard=tag, name=name,
                                        file=st.write_parquet(rel, table), key=key))
        for p in out.log_paths:
            rel = f"{logs_rel}/{p.name}"
            refs.append(common.register(cat, run=run, round_=round_, stage=STAGE, shard=tag, name=p.stem,
                                        file=common.file_of(st, rel), key=key, fmt="mcap"))
        return refs

    return common.run_stage(root, run=run, round_=round_, stage=STAGE, section=section,
                            inputs=[scen.sha256, shard.sha256, checkpoint.sha256], compute=compute, shard=tag,
                            label=f"rollout shard {shard.index + 1} of {shard.count}")


def mine_stage(root: str, run: str, round_: int, rollouts: Sequence[common.StageResult], cfg_section: Any
               ) -> common.StageResult:
    """Resume-or-compute the round's ``mine/mined_frames.parquet`` from every rollout shard."""
    st, cat = common.open_store(root)
    files = sorted((f for r in rollouts for f in r.files if "/rollout_steps-" in f.rel_path), key=lambda f: f.rel_path)
    d = cfg_section.model_dump() if hasattr(cfg_section, "model_dump") else dict(cfg_section or {})
    cfg = mine_lib.MiningConfig(**d)

    def compute(key: str) -> list[common.ArtifactRef]:
        tables = [st.read_parquet(f.rel_path) for f in files]
        steps = pa.concat_tables(tables) if tables else schemas.empty("rollout_steps")
        rel = st.artifact_path(run, round_, MINE_STAGE, "mined_frames")
        return [common.register(cat, run=run, round_=round_, stage=MINE_STAGE, shard=None, name="mined_frames",
                                file=st.write_parquet(rel, mined_table(steps, cfg)), key=key)]

    return common.run_stage(root, run=run, round_=round_, stage=MINE_STAGE, section=dataclasses.asdict(cfg),
                            inputs=[f.sha256 for f in files], compute=compute, label="mine")


@task(name="rollout-shard", cache_policy=NO_CACHE, task_run_name="rollout-shard-{shard.index}")
def rollout_shard_task(root: str, run: str, round_: int, scen: "scenarios_task.ScenarioSetRef",
                       shard: "evaluate_tasks.Shard", checkpoint: common.ArtifactRef,
                       cfg_section: "config_lib.RolloutConfig") -> common.StageResult:
    """pi_r's NR rollout of one shard (reused when its artifacts are complete)."""
    return rollout_shard(root, run, round_, scen, shard, checkpoint, cfg_section)
