"""Stage `retrieve` as a resumable task: R² targets D_r at the mined frames of one rollout shard
(METHOD.md §5; `retrieve_rollout.retrieve_frames` over the shard's rollout tables).

Writes ``retrieve/targets-<tag>.parquet`` (storage.schemas ``targets``) and the SampleSet
``retrieve/samples-<tag>.npz`` of the kept rows (``sample_index`` = the row in the npz).
"""

from __future__ import annotations

from typing import Sequence

from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.tasks import common
from r2lpl.tasks import retrieve as retrieve_lib
from r2lpl.tasks import retrieve_rollout
from r2lpl.tasks import scenarios_stage as scenarios_task

STAGE = "retrieve"


def retrieve_shard(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef,
                   mined: common.StageResult, rollouts: Sequence[common.StageResult], shard: common.Shard,
                   checkpoint: common.ArtifactRef, cfg: retrieve_lib.RetrievalConfig) -> common.StageResult:
    """Resume-or-compute one shard's targets-<tag>.parquet and samples-<tag>.npz."""
    from r2lpl.model import checkpoint as checkpoint_lib
    from r2lpl.sim import evaluation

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
        table, samples, _ = retrieve_rollout.retrieve_frames(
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
def retrieve_shard_task(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef,
                        mined: common.StageResult, rollouts: list[common.StageResult], shard: common.Shard,
                        checkpoint: common.ArtifactRef, cfg: retrieve_lib.RetrievalConfig) -> common.StageResult:
    """R² (or RoaD-style) targets and samples of one shard's mined frames."""
    return retrieve_shard(root, run, round_, scen, mined, rollouts, shard, checkpoint, cfg)
