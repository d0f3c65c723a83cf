"""Stage `rollout` as a resumable task: one shard of pi_r's NR rollout (`rollout.rollout_policy`)
written to ``rollout/rollout_steps-<tag>.parquet``, ``rollout/rollout_events-<tag>.parquet`` and
the MCAP drive logs under ``rollout/logs/`` (`common.run_stage`)."""

from __future__ import annotations

from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.sim import evaluation
from r2lpl.tasks import common
from r2lpl.tasks import rollout
from r2lpl.tasks import scenarios_stage as scenarios_task


def rollout_shard(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef,
                  shard: common.Shard, checkpoint: common.ArtifactRef, cfg: rollout.RolloutConfig
                  ) -> common.StageResult:
    """Resume-or-compute one shard: rollout_steps-<tag>, rollout_events-<tag>, logs/<id>.mcap."""
    st, cat = common.open_store(root)
    tag = common.shard_tag(scen.name, shard)
    section = {**configs.key_section(cfg), "shard": shard.index, "shards": shard.count}

    def compute(key: str) -> list[common.ArtifactRef]:
        subset = scenarios_task.load_set(root, scen, list(shard.scenario_ids))
        logs_rel = f"{run}/round={round_}/{rollout.STAGE}/logs"
        out = rollout.rollout_policy(subset.scenarios, evaluation.road_maps_for(subset),
                                     st.abspath(checkpoint.rel_path),
                                     cfg, logs_dir=st.abspath(logs_rel), planner_name=f"checkpoint:{checkpoint.rel_path}",
                                     on_batch=common.progress(len(subset.scenarios), "scenarios"))
        refs = []
        for table, name in ((out.steps, "rollout_steps"), (out.events, "rollout_events")):
            rel = st.artifact_path(run, round_, rollout.STAGE, name, shard=tag)
            refs.append(common.register(cat, run=run, round_=round_, stage=rollout.STAGE, shard=tag, name=name,
                                        file=st.write_parquet(rel, table), key=key))
        for p in out.log_paths:
            rel = f"{logs_rel}/{p.name}"
            refs.append(common.register(cat, run=run, round_=round_, stage=rollout.STAGE, shard=tag, name=p.stem,
                                        file=common.file_of(st, rel), key=key, fmt="mcap"))
        return refs

    return common.run_stage(root, run=run, round_=round_, stage=rollout.STAGE, section=section,
                            inputs=[scen.sha256, shard.sha256, checkpoint.sha256], compute=compute, shard=tag,
                            label=f"rollout shard {shard.index + 1} of {shard.count}")


@task(name="rollout-shard", cache_policy=NO_CACHE, task_run_name="rollout-shard-{shard.index}")
def rollout_shard_task(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef,
                       shard: common.Shard, checkpoint: common.ArtifactRef,
                       cfg: rollout.RolloutConfig) -> common.StageResult:
    """pi_r's NR rollout of one shard (reused when its artifacts are complete)."""
    return rollout_shard(root, run, round_, scen, shard, checkpoint, cfg)
