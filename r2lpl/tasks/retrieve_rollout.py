"""Retrieval over a recorded rollout (METHOD.md §5 at every mined state; the per-state rule is
`retrieve.retrieve_target`):

1. the scene of a mined state is restored (`restore_scene`: the rollout's ego state and
   history in the logged scene, objects NR);
2. from the rollout tables, the rollout's lockstep batches are rebuilt exactly
   (`rebuild_batches`: ``rollout_events``' batch columns, `runner.batches_by_map` order; ego
   states from ``rollout_steps``, float64, exact), and `retrieve_frames` retrieves a target
   (mode r2) or `retrieve.road_target` (mode road) at every mined frame — or an
   `retrieve.Unrecoverable` outcome, written as a ``discarded`` row with its
   ``discard_reason`` (counted, never dropped);
3. the sample's features are `features.build_features` of the very Observation the policy saw
   at that step (`sim.observe.observation_at`), so training sees closed-loop features.

Pure functions, no Prefect: the resumable task is `retrieve_stage.retrieve_shard_task`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np
import pyarrow as pa

from r2lpl.model import anchors as anchors_lib
from r2lpl.model import features as features_lib
from r2lpl.model import samples as samples_lib
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import observe
from r2lpl.sim import runner as runner_lib
from r2lpl.sim import types
from r2lpl.storage import schemas
from r2lpl.tasks import retrieve as retrieve_lib


# ----------------------------------------------------------------------------- the scene


def restore_scene(source: runner_lib.SimBatch | types.Scenario, step: int, ego_state: np.ndarray,
                  ego_history: types.Trajectory | None = None, row: int = 0,
                  road_map: maps_lib.RoadMap | None = None, route: maps_lib.ReferencePath | None = None,
                  policy_anchor: int = -1) -> retrieve_lib.SceneState:
    """The logged scene at ``step`` around the rollout's ego (METHOD.md §5: "restore the scene at
    the rollout's ego state and history"): objects' logged futures (NR), map, route and the
    logged expert future. ``source`` is a SimBatch (``row``, aligned ``step``) or a Scenario
    (its own ``step``; give ``road_map``, the route defaults to the scenario's).
    ``policy_anchor``: the anchor the rollout's policy executed there (-1: none recorded)."""
    if isinstance(source, runner_lib.SimBatch):
        log = source.log.map(lambda a: a[row])  # (N, T)
        categories = np.asarray(source.categories[row])
        road_map = source.maps[row]
        route = source.routes[row] if route is None else route
        scenario_id, dt = source.scenario_ids[row], source.dt
        keep = source.light_lanes[row] >= 0
        light_lanes, light_states = source.light_lanes[row][keep], source.light_states[row][keep]
    else:
        if road_map is None:
            raise ValueError(f"restore_scene(scenario {source.scenario_id!r}): pass its road_map")
        log, categories = source.tracks, np.asarray(source.categories)
        route = runner_lib.route_reference_path(source, road_map) if route is None else route
        scenario_id, dt = source.scenario_id, source.dt
        lights = sorted(source.traffic_lights.items())
        light_lanes = np.array([road_map.lane_index[k] for k, _ in lights], np.int64)
        light_states = np.array([v for _, v in lights], np.int8).reshape(len(lights), log.shape[-1])
    window = log_window(log, step, retrieve_lib.SCORE_HORIZON_STEPS + 1)  # (N, 41)
    states_now = np.zeros((len(light_lanes), retrieve_lib.SCORE_HORIZON_STEPS + 1), np.int8)  # UNKNOWN past the log
    part = light_states[:, step:step + retrieve_lib.SCORE_HORIZON_STEPS + 1]
    states_now[:, :part.shape[1]] = part
    agents = window.map(lambda a: a[1:])
    ego = window.map(lambda a: a[0])
    x, y = controller_lib.center_to_rear_axle(ego.x, ego.y, ego.heading)
    expert = np.stack([x, y, ego.heading], -1)
    return retrieve_lib.SceneState(scenario_id, int(step), np.asarray(ego_state, dtype=np.float64), ego_history, agents,
                      categories[1:], road_map, route, expert, np.hypot(ego.vx, ego.vy), ego.valid.copy(), dt,
                      light_lanes, states_now, int(policy_anchor))


def log_window(tr: types.Trajectory, start: int, length: int) -> types.Trajectory:
    """Steps start … start+length-1 of (N, T) tracks, invalid (zeros) past the end."""
    def take(a: np.ndarray) -> np.ndarray:
        out = np.zeros(a.shape[:-1] + (length,), a.dtype)
        part = a[..., start:start + length]
        out[..., :part.shape[-1]] = part
        return out
    return tr.map(take)


def ego_history_at(ego: types.Trajectory, row: int, step: int, history_steps: int = runner_lib.HISTORY_STEPS
                   ) -> types.Trajectory:
    """(1, history_steps + 1) ego box history of a rollout row up to ``step`` (invalid before 0)."""
    lo = step - history_steps
    def take(a: np.ndarray) -> np.ndarray:
        a = a[row]
        out = np.zeros(a.shape[:-1] + (history_steps + 1,), a.dtype)
        part = a[..., max(lo, 0):step + 1]
        out[..., history_steps + 1 - part.shape[-1]:] = part
        return out
    return ego.map(take)


# ----------------------------------------------------------------------------- many mined states


@dataclasses.dataclass(frozen=True)
class RetrievalCounts:
    """Frames in and out of retrieval: every discarded frame is counted with its reason."""

    mined: int
    retrieved: int
    unrecoverable: dict[str, int]  # reason key -> frames (every key of retrieve_lib.UNRECOVERABLE_REASONS)
    by_class: dict[str, int]  # class name -> retrieved frames


def retrieve_mined(result: runner_lib.SimulationResult, rows: np.ndarray, steps: np.ndarray,
                   library: anchors_lib.AnchorLibrary, cfg: retrieve_lib.RetrievalConfig = retrieve_lib.RetrievalConfig(),
                   timings: dict[str, float] | None = None) -> tuple[list[retrieve_lib.Outcome], RetrievalCounts]:
    """`retrieve_target` at mined (row, step) pairs of a simulated batch (e.g. `mine.MinedFrames`'
    ``row`` / ``step``), one outcome per frame in order, and the counts. A SimulationResult does
    not record the policy's anchors, so these scenes have none (``plan_weight`` has no effect;
    the pipeline's `retrieve_frames` reads them from ``rollout_steps``)."""
    outcomes: list[retrieve_lib.Outcome] = []
    for row, step in zip(np.asarray(rows).tolist(), np.asarray(steps).tolist()):
        scene = restore_scene(result.batch, step, result.ego_states[row, step],
                              ego_history_at(result.ego, row, step), row=row)
        outcomes.append(retrieve_lib.retrieve_target(scene, library, cfg, timings))
    return outcomes, count_outcomes(outcomes)


def count_outcomes(outcomes: list[retrieve_lib.Outcome]) -> RetrievalCounts:
    """How many frames were retrieved (per class) and discarded (per reason)."""
    lost = {reason: 0 for reason in retrieve_lib.UNRECOVERABLE_REASONS}
    by_class: dict[str, int] = {c.name.lower(): 0 for c in retrieve_lib.RecoverabilityClass}
    for o in outcomes:
        if isinstance(o, retrieve_lib.Unrecoverable):
            lost[o.reason] += 1
        else:
            by_class[o.recoverability.name.lower()] += 1
    return RetrievalCounts(len(outcomes), len(outcomes) - sum(lost.values()), lost, by_class)


# ----------------------------------------------------------------------------- from the rollout tables


@dataclasses.dataclass(frozen=True)
class BatchContext:
    """A rollout batch rebuilt from the tables: ego states (B, T, 7) where recorded (``known``),
    the ego box track, and the policy's chosen anchor (B, T) (-1 where not planned)."""

    batch: runner_lib.SimBatch
    ego_states: np.ndarray
    known: np.ndarray
    ego_track: types.Trajectory
    policy_anchor: np.ndarray

    def row_of(self, scenario_id: str) -> int:
        return self.batch.scenario_ids.index(scenario_id)


def rebuild_batches(scenarios: Sequence[types.Scenario], road_maps: dict, steps: pa.Table, events: pa.Table
                    ) -> list[BatchContext]:
    """The rollout's batches (same scenarios, same order) with its ego states from ``steps``."""
    by_id = {s.scenario_id: s for s in scenarios}
    ev = events.select(["scenario_id", "batch_index", "batch_row"]).to_pylist()
    groups: dict[int, list[tuple[int, str]]] = {}
    for r in ev:
        groups.setdefault(int(r["batch_index"]), []).append((int(r["batch_row"]), r["scenario_id"]))
    sid = np.asarray(steps.column("scenario_id").to_pylist(), dtype=object)
    step = steps.column("step").to_numpy()
    state = np.asarray(steps.column("ego_state").to_pylist(), dtype=np.float64).reshape(-1, 7)
    anchor = steps.column("anchor_index").fill_null(-1).to_numpy()
    out = []
    for bi in sorted(groups):
        chunk = [by_id[s] for _, s in sorted(groups[bi])]
        batch = runner_lib.make_batch(chunk, road_maps)
        b, t = batch.size, batch.num_steps
        ego_states, known = np.zeros((b, t, 7)), np.zeros((b, t), bool)
        pol = np.full((b, t), -1, np.int64)
        row = {s: i for i, s in enumerate(batch.scenario_ids)}
        take = np.flatnonzero(np.isin(sid, list(row)))
        rr = np.array([row[s] for s in sid[take]], dtype=np.int64)
        tt = step[take].astype(np.int64) + batch.offset[rr]
        ego_states[rr, tt], known[rr, tt], pol[rr, tt] = state[take], True, anchor[take]
        out.append(BatchContext(batch, ego_states, known, observe.ego_track_from_states(batch, ego_states, known),
                                pol))
    return out


def _expert_future_ego(scene: retrieve_lib.SceneState) -> np.ndarray:
    """(20, 3) float32 the logged ego's future at ANCHOR_TIMES_S in the rollout ego's frame; past
    the log's end the last valid pose is held (zeros without any)."""
    poses, valid = scene.expert_at_anchor_times()
    if not valid.any():
        return np.zeros((anchors_lib.ANCHOR_STEPS, 3), np.float32)
    last = np.maximum.accumulate(np.where(valid, np.arange(len(valid)), -1))
    poses = poses[np.where(last < 0, np.flatnonzero(valid)[0], last)]
    return anchors_lib.to_ego_frame(poses, scene.ego_state[:3]).astype(np.float32)


def retrieve_frames(scenarios: Sequence[types.Scenario], road_maps: dict, steps: pa.Table, events: pa.Table,
                    mined: pa.Table, library: anchors_lib.AnchorLibrary, cfg: retrieve_lib.RetrievalConfig,
                    feature_cfg: features_lib.FeatureConfig, sample_prefix: str = "", sample_path: str | None = None,
                    contexts: list[BatchContext] | None = None, on_frame: Callable[[int], None] | None = None
                    ) -> tuple[pa.Table, samples_lib.SampleSet, RetrievalCounts]:
    """Targets rows (one per mined frame, discarded ones included) and the SampleSet of the kept
    ones, for the mined frames of ``scenarios`` (others in ``mined`` are ignored); ``on_frame(1)``
    after each frame."""
    contexts = contexts if contexts is not None else rebuild_batches(scenarios, road_maps, steps, events)
    wanted = {s.scenario_id for s in scenarios}
    frames = [f for f in mined.to_pylist() if f["scenario_id"] in wanted]
    ctx_of = {sid: c for c in contexts for sid in c.batch.scenario_ids}
    rows: list[dict] = []
    outcomes: list[retrieve_lib.Outcome] = []
    parts: list[samples_lib.SampleSet] = []
    empty_feats = None
    for ctx in contexts:
        batch = ctx.batch
        mine_here = [f for f in frames if ctx_of.get(f["scenario_id"]) is ctx]
        if empty_feats is None:
            empty_feats = features_lib.build_features(observe.observation_at(
                batch, batch.start, ctx.ego_states, ctx.ego_track, rows=[0]), feature_cfg).take(np.zeros(0, np.int64))
        by_t: dict[int, list[tuple[int, dict]]] = {}
        for f in mine_here:
            b = ctx.row_of(f["scenario_id"])
            by_t.setdefault(int(f["step"]) + int(batch.offset[b]), []).append((b, f))
        for t in sorted(by_t):
            items = by_t[t]
            kept, kept_rows = [], []
            for b, f in items:
                scene = restore_scene(batch, t, ctx.ego_states[b, t], ego_history_at(ctx.ego_track, b, t),
                                      row=b, policy_anchor=int(ctx.policy_anchor[b, t]))
                out = retrieve_lib.retrieve_target(scene, library, cfg)
                outcomes.append(out)
                rows.append(_target_row(f, scene, out, cfg, sample_prefix))
                if isinstance(out, retrieve_lib.RetrievedTarget):
                    kept.append((scene, out, f))
                    kept_rows.append(b)
                if on_frame:
                    on_frame(1)
            if kept:
                obs = observe.observation_at(batch, t, ctx.ego_states, ctx.ego_track, rows=kept_rows)
                feats = features_lib.build_features(obs, feature_cfg)
                parts.append(_samples(feats, kept, library, cfg.top_k))
    samples = samples_lib.SampleSet.concat(parts) if parts else _empty_samples(empty_feats, library)
    index = 0
    for r in rows:
        if not r["discarded"]:
            r["sample_index"], r["sample_path"] = index, sample_path
            index += 1
    assert index == samples.size
    table = schemas.conform("targets", pa.Table.from_pylist(rows, schema=schemas.SCHEMAS["targets"])) if rows \
        else schemas.empty("targets")
    return table, samples, count_outcomes(outcomes)


def _samples(feats: features_lib.SceneFeatures, kept: list, library: anchors_lib.AnchorLibrary, width: int
             ) -> samples_lib.SampleSet:
    n = len(kept)
    ids, scores = np.full((n, width), -1, np.int64), np.zeros((n, width), np.float32)
    for i, (_, out, _) in enumerate(kept):
        ids[i, :len(out.anchor_ids)], scores[i, :len(out.scores)] = out.anchor_ids, out.scores
    return samples_lib.SampleSet(
        feats, ids, scores, np.array([f["scenario_id"] for _, _, f in kept], dtype=str),
        np.array([f["scenario_type"] for _, _, f in kept], dtype=str),
        np.array([int(f["step"]) for _, _, f in kept], dtype=np.int64),
        np.stack([s.ego_state for s, _, _ in kept]).astype(np.float64),
        np.stack([_expert_future_ego(s) for s, _, _ in kept]), library_id=library.id)


def _empty_samples(feats: features_lib.SceneFeatures | None, library) -> samples_lib.SampleSet:
    assert feats is not None, "a shard without any rollout batch"
    z = np.zeros(0)
    return samples_lib.SampleSet(feats, np.zeros((0, 1), np.int64), np.zeros((0, 1), np.float32), z.astype(str),
                                 z.astype(str), z.astype(np.int64), np.zeros((0, 7)),
                                 np.zeros((0, anchors_lib.ANCHOR_STEPS, 3), np.float32), library_id=library.id)


def _target_row(f: dict, scene: retrieve_lib.SceneState, out: retrieve_lib.Outcome,
                cfg: retrieve_lib.RetrievalConfig, prefix: str) -> dict:
    dev = out.deviation
    hist = scene.ego_history.map(lambda a: a[0]) if scene.ego_history is not None else None
    nan_where = lambda a: np.where(hist.valid, a, np.nan).tolist() if hist is not None else []  # noqa: E731
    kept = isinstance(out, retrieve_lib.RetrievedTarget)
    nan_none = lambda v: None if v is None or not np.isfinite(v) else float(v)  # noqa: E731
    return {
        "sample_id": f"{prefix}/{f['scenario_id']}/{int(f['step'])}" if prefix else f"{f['scenario_id']}/{int(f['step'])}",
        "sample_path": None, "sample_index": None,
        "scenario_id": f["scenario_id"], "scenario_type": f["scenario_type"], "step": int(f["step"]),
        "reasons": f["reasons"], "primary_reason": f["primary_reason"], "min_ttc_s": f["min_ttc_s"],
        "state_class": out.recoverability.name.lower(),
        "deviation_position_m": float(dev.position_m), "deviation_heading_rad": float(dev.heading_rad),
        "deviation_speed_mps": float(dev.speed_mps), "deviation_progress_m": float(dev.progress_m),
        "num_candidates": int(out.num_preselected), "num_valid": int(out.num_valid) if kept else 0,
        "discarded": not kept, "discard_reason": None if kept else out.reason, "mode": cfg.mode,
        "target_ids": out.anchor_ids.tolist() if kept else [],
        "target_scores": out.scores.tolist() if kept else [],
        "best_score": float(out.best_score) if out.best_score is not None else None,
        "best_q": nan_none(out.best_q) if kept else None,
        "policy_anchor_index": scene.policy_anchor if scene.policy_anchor >= 0 else None,
        "failure_step": f["failure_step"], "steps_to_failure": f["steps_to_failure"],
        "ego_x_m": float(scene.ego_state[0]), "ego_y_m": float(scene.ego_state[1]),
        "ego_heading_rad": float(scene.ego_state[2]), "ego_speed_mps": float(scene.ego_state[3]),
        "ego_state": scene.ego_state.tolist(),
        "history_x_m": nan_where(hist.x) if hist is not None else [],
        "history_y_m": nan_where(hist.y) if hist is not None else [],
        "history_heading_rad": nan_where(hist.heading) if hist is not None else [],
    }


def counts_from_targets(table: pa.Table) -> RetrievalCounts:
    """`RetrievalCounts` of a ``targets`` table (mined, retrieved, discarded per reason, per class)."""
    rows = table.select(["discarded", "discard_reason", "state_class"]).to_pylist()
    lost = {r: 0 for r in retrieve_lib.UNRECOVERABLE_REASONS}
    by_class = {c.name.lower(): 0 for c in retrieve_lib.RecoverabilityClass}
    for r in rows:
        if r["discarded"]:
            lost[r["discard_reason"]] += 1
        else:
            by_class[r["state_class"]] += 1
    return RetrievalCounts(len(rows), len(rows) - sum(lost.values()), lost, by_class)
