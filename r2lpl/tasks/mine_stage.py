"""Stage `mine` as a resumable task: the round's ``mine/mined_frames.parquet`` (I_r, METHOD.md §4)
from every rollout shard's ``rollout_steps`` (`mine.mined_table`, `common.run_stage`)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import pyarrow as pa
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl.storage import schemas
from r2lpl.tasks import common
from r2lpl.tasks import mine


def mine_stage(root: str, run: str, round_: int, rollouts: Sequence[common.StageResult], cfg: mine.MiningConfig
               ) -> common.StageResult:
    """Resume-or-compute the round's ``mine/mined_frames.parquet`` from every rollout shard."""
    st, cat = common.open_store(root)
    files = sorted((f for r in rollouts for f in r.files if "/rollout_steps-" in f.rel_path), key=lambda f: f.rel_path)

    def compute(key: str) -> list[common.ArtifactRef]:
        tables = [st.read_parquet(f.rel_path) for f in files]
        steps = pa.concat_tables(tables) if tables else schemas.empty("rollout_steps")
        rel = st.artifact_path(run, round_, mine.STAGE, "mined_frames")
        return [common.register(cat, run=run, round_=round_, stage=mine.STAGE, shard=None, name="mined_frames",
                                file=st.write_parquet(rel, mine.mined_table(steps, cfg)), key=key)]

    return common.run_stage(root, run=run, round_=round_, stage=mine.STAGE, section=dataclasses.asdict(cfg),
                            inputs=[f.sha256 for f in files], compute=compute, label="mine")


@task(name="mine", cache_policy=NO_CACHE)
def mine_task(root: str, run: str, round_: int, rollouts: Sequence[common.StageResult], cfg: mine.MiningConfig
              ) -> common.StageResult:
    """The round's ``mine/mined_frames.parquet`` (I_r) from every rollout shard's
    ``rollout_steps`` (a `common.StageResult` list); returns the stage's StageResult."""
    return mine_stage(root, run, round_, rollouts, cfg)
