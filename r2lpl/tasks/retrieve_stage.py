"""Stage `retrieve`: R² targets D_r at the mined frames of one rollout shard (METHOD.md §5).

For a shard: the rollout's lockstep batches are rebuilt exactly (``rollout_events``' batch
columns, `runner.batches_by_map` order), the ego states come from ``rollout_steps`` (float64,
exact), and for every mined frame

1. the scene is restored (`retrieve.restore_scene`: rollout ego state and history, the logged
   objects, NR) and `retrieve.retrieve_target` gives a target (mode r2) or `retrieve.road_target`
   (mode road, the RoaD-style ablation) — or an `Unrecoverable` outcome, which is written as a
   ``discarded`` row with its ``discard_reason`` (counted, never dropped);
2. the sample's features are `features.build_features` of the very Observation the policy saw
   at that step (`sim.observe.observation_at`), so training sees closed-loop features.

Writes ``retrieve/targets-<tag>.parquet`` (storage.schemas ``targets``) and the SampleSet
``retrieve/samples-<tag>.npz`` of the kept rows (``sample_index`` = the row in the npz).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import pyarrow as pa
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.model import anchors as anchors_lib
from r2lpl.model import features as features_lib
from r2lpl.model import samples as samples_lib
from r2lpl.sim import observe
from r2lpl.sim import runner as runner_lib
from r2lpl.sim import types
from r2lpl.storage import schemas
from r2lpl.tasks import common
from r2lpl.tasks import retrieve as retrieve_lib

if TYPE_CHECKING:
    from r2lpl.tasks import scenarios_stage as scenarios_task

STAGE = "retrieve"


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
                    ) -> tuple[pa.Table, samples_lib.SampleSet, retrieve_lib.RetrievalCounts]:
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
                scene = retrieve_lib.restore_scene(batch, t, ctx.ego_states[b, t],
                                                   retrieve_lib.ego_history_at(ctx.ego_track, b, t), row=b)
                out = retrieve_lib.retrieve_target(scene, library, cfg)
                outcomes.append(out)
                rows.append(_target_row(f, scene, out, int(ctx.policy_anchor[b, t]), cfg, sample_prefix))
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
    return table, samples, retrieve_lib.count_outcomes(outcomes)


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


def _target_row(f: dict, scene: retrieve_lib.SceneState, out: retrieve_lib.Outcome, policy_anchor: int,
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
        "best_score": float(out.best_score) if kept else None,
        "best_q": nan_none(out.best_q) if kept else None,
        "policy_anchor_index": policy_anchor if policy_anchor >= 0 else None,
        "failure_step": f["failure_step"], "steps_to_failure": f["steps_to_failure"],
        "ego_x_m": float(scene.ego_state[0]), "ego_y_m": float(scene.ego_state[1]),
        "ego_heading_rad": float(scene.ego_state[2]), "ego_speed_mps": float(scene.ego_state[3]),
        "ego_state": scene.ego_state.tolist(),
        "history_x_m": nan_where(hist.x) if hist is not None else [],
        "history_y_m": nan_where(hist.y) if hist is not None else [],
        "history_heading_rad": nan_where(hist.heading) if hist is not None else [],
    }


def counts_from_targets(table: pa.Table) -> retrieve_lib.RetrievalCounts:
    """`RetrievalCounts` of a ``targets`` table (mined, retrieved, discarded per reason, per class)."""
    rows = table.select(["discarded", "discard_reason", "state_class"]).to_pylist()
    lost = {r: 0 for r in retrieve_lib.UNRECOVERABLE_REASONS}
    by_class = {c.name.lower(): 0 for c in retrieve_lib.RecoverabilityClass}
    for r in rows:
        if r["discarded"]:
            lost[r["discard_reason"]] += 1
        else:
            by_class[r["state_class"]] += 1
    return retrieve_lib.RetrievalCounts(len(rows), len(rows) - sum(lost.values()), lost, by_class)


# ----------------------------------------------------------------------------- the stage


def retrieve_shard(root: str, run: str, round_: int, scen: "scenarios_task.ScenarioSetRef",
                   mined: common.StageResult, rollouts: Sequence[common.StageResult], shard: common.Shard,
                   checkpoint: common.ArtifactRef, cfg: retrieve_lib.RetrievalConfig) -> common.StageResult:
    """Resume-or-compute one shard's targets-<tag>.parquet and samples-<tag>.npz."""
    from r2lpl.model import checkpoint as checkpoint_lib
    from r2lpl.sim import evaluation
    from r2lpl.tasks import scenarios_stage as scenarios_task

    st, cat = common.open_store(root)
    tag = common.shard_tag(scen.name, shard)
    steps_ref = [f for r in rollouts for f in r.files if f.rel_path.endswith(f"/rollout_steps-{tag}.parquet")]
    events_ref = [f for r in rollouts for f in r.files if f.rel_path.endswith(f"/rollout_events-{tag}.parquet")]
    if len(steps_ref) != 1 or len(events_ref) != 1:
        raise ValueError(f"retrieve shard {tag}: expected one rollout_steps and one rollout_events file of this "
                         f"shard among the rollout results, got {len(steps_ref)} and {len(events_ref)}")
    mined_ref = mined.file("mined_frames.parquet")
    section = {**configs.key_section(cfg), "shard": shard.index, "shards": shard.count}

    def compute(key: str) -> list[common.ArtifactRef]:
        model, library, _ = checkpoint_lib.load_checkpoint(st.abspath(checkpoint.rel_path))
        subset = scenarios_task.load_set(root, scen, list(shard.scenario_ids))
        samples_rel = st.artifact_path(run, round_, STAGE, "samples", shard=tag, ext="npz")
        mined_t = st.read_parquet(mined_ref.rel_path)
        ids = set(shard.scenario_ids)
        frames = sum(1 for s in mined_t.column("scenario_id").to_pylist() if s in ids)
        table, samples, _ = retrieve_frames(
            subset.scenarios, evaluation.road_maps_for(subset), st.read_parquet(steps_ref[0].rel_path),
            st.read_parquet(events_ref[0].rel_path), mined_t, library, cfg,
            model.cfg.features, sample_prefix=f"{run}/{round_}", sample_path=samples_rel,
            on_frame=common.progress(frames, "mined frames"))
        rel = st.artifact_path(run, round_, STAGE, "targets", shard=tag)
        refs = [common.register(cat, run=run, round_=round_, stage=STAGE, shard=tag, name="targets",
                                file=st.write_parquet(rel, table), key=key)]
        samples.save(st.abspath(samples_rel))  # atomic
        refs.append(common.register(cat, run=run, round_=round_, stage=STAGE, shard=tag, name="samples",
                                    file=common.file_of(st, samples_rel, samples.size), key=key, fmt="npz"))
        return refs

    return common.run_stage(root, run=run, round_=round_, stage=STAGE, section=section,
                            inputs=[scen.sha256, shard.sha256, mined_ref.sha256, steps_ref[0].sha256,
                                    events_ref[0].sha256, checkpoint.sha256],
                            compute=compute, shard=tag, label=f"retrieve shard {shard.index + 1} of {shard.count}")


@task(name="retrieve-shard", cache_policy=NO_CACHE, task_run_name="retrieve-shard-{shard.index}")
def retrieve_shard_task(root: str, run: str, round_: int, scen: "scenarios_task.ScenarioSetRef",
                        mined: common.StageResult, rollouts: list[common.StageResult], shard: common.Shard,
                        checkpoint: common.ArtifactRef, cfg: retrieve_lib.RetrievalConfig) -> common.StageResult:
    """R² (or RoaD-style) targets and samples of one shard's mined frames."""
    return retrieve_shard(root, run, round_, scen, mined, rollouts, shard, checkpoint, cfg)
