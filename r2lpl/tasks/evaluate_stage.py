"""Stage `evaluate`: closed-loop metrics of planners on the run's set, fanned out over shards.

1. `common.plan_shards` (task: `scenarios.plan_shards_task`): the set cut into deterministic
   shards (by map, then scenario id);
2. `evaluate_shard` (one per planner x protocol x shard, `.map`-ed by the flow): the shard's
   metric rows, written atomically to
   ``<run>/round=<r>/evaluate-shard/rows-<split>.<NR|R>.<planner>.<i>.parquet`` and registered
   under the shard's key, or reused when that artifact is complete (outside the `metrics` view);
3. `merge_metrics`: per planner x protocol the round's
   ``evaluate/metrics-<split>.<NR|R>.<planner>.parquet`` (scenarios in shard order) and one
   ``evaluate/scores-<split>.parquet`` (a row per planner x protocol), as storage.schemas says;
4. `backward_transfer` (ROCL rounds): the round's policy re-scored on the scenarios mined in
   earlier rounds, against the score it had right after learning them (forgetting as a number),
   ``evaluate/backward_transfer-<split>.parquet``.

A trained policy is the planner ``checkpoint:<path relative to the store>`` (names, keys and files
then do not depend on where the store lies; `sim_planner` resolves it for the simulator); its
file's sha256 goes into the keys through ``extra_inputs`` (the path alone stays the same when a
round is retrained). In `scores`, a checkpoint planner's row has role ``policy``, a named
planner's (the expert, idm, ...) ``reference``.
"""

from __future__ import annotations

import posixpath
import re
from typing import Sequence

import numpy as np
import pyarrow as pa
import pydantic
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.sim import evaluation
from r2lpl.sim import runner as sim_runner
from r2lpl.storage import schemas
from r2lpl.tasks import common
from r2lpl.tasks import evaluate as evaluate_lib
from r2lpl.tasks import scenarios_stage as scenarios_task

STAGE = "evaluate"
SHARD_STAGE = "evaluate-shard"
SHARD_NAME = "rows"  # not a view's table name: shard files never show in the `metrics` view
PROTOCOLS = {"log": "NR", "idm": "R"}  # agents mode -> the papers' protocol name
CHECKPOINT_PREFIX = "checkpoint:"
_SAFE = re.compile(r"^[A-Za-z0-9_-]+$")


class EvalCase(pydantic.BaseModel):
    """One planner under one controller and agents mode (NR = log, R = idm)."""

    model_config = pydantic.ConfigDict(frozen=True)

    planner: str
    controller: str
    agents: str
    batch_size: int

    @property
    def protocol(self) -> str:
        return PROTOCOLS[self.agents]

    @property
    def tag(self) -> str:
        """``<NR|R>.<planner>``, file-name safe (a ``prefix:ARG`` planner keeps a hash of its name)."""
        name = self.planner if _SAFE.match(self.planner) else (
            re.sub(r"[^A-Za-z0-9_-]", "_", self.planner.partition(":")[0]) + "_" + common.digest([self.planner])[:10])
        return f"{self.protocol}.{name}"

    @property
    def label(self) -> str:
        return f"{self.planner}/{self.controller}/{self.protocol}"


class ShardMetrics(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(frozen=True)

    case: EvalCase
    shard: common.Shard
    file: common.ArtifactRef
    status: str


class EvaluationRef(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(frozen=True)

    metrics: tuple[common.ArtifactRef, ...]  # one file per planner x protocol
    scores: common.ArtifactRef
    status: str
    summary: dict


def cases(cfg: evaluate_lib.EvaluateConfig) -> list[EvalCase]:
    """Every planner x agents mode of the section, in config order."""
    return [EvalCase(planner=p, controller=cfg.controller, agents=a, batch_size=cfg.batch_size)
            for p in cfg.planners for a in cfg.agents]


def planner_role(planner: str) -> str:
    """``policy`` for a checkpoint (the policy a round trains), ``reference`` for a named planner."""
    return "policy" if planner.startswith(CHECKPOINT_PREFIX) else "reference"


def sim_planner(st, planner: str) -> str:
    """The planner name the simulator loads: ``checkpoint:<rel>`` of a file in the store becomes
    its absolute path there; any other name is returned as it is."""
    if planner.startswith(CHECKPOINT_PREFIX):
        path = planner[len(CHECKPOINT_PREFIX):]
        if not posixpath.isabs(path):
            try:
                if st.exists(path):
                    return f"{CHECKPOINT_PREFIX}{st.abspath(path)}"
            except ValueError:  # not a store path (e.g. '../x.pt'): relative to the working folder
                pass
    return planner


def shard_rows(scenario_set, case: EvalCase) -> pa.Table:
    """The `metrics` table rows (storage.schemas) of one shard, in the shard's order."""
    from r2lpl.model import policy

    policy.register()  # the round's policy is the planner checkpoint:PATH
    cfg = sim_runner.SimConfig(controller=case.controller, agents=case.agents)
    table = evaluation.evaluate_set(scenario_set, case.planner, cfg, batch_size=case.batch_size,
                                    on_batch=common.progress(len(scenario_set), "scenarios")).table
    return schemas.conform("metrics", table)


def evaluate_shard(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef, shard: common.Shard,
                   case: EvalCase, extra_inputs: Sequence[str] = ()) -> ShardMetrics:
    """Resume-or-compute one shard's metric rows."""
    st, cat = common.open_store(root)

    tag = f"{scen.name}.{case.tag}.{shard.index:03d}"

    def compute(key: str) -> list[common.ArtifactRef]:
        subset = scenarios_task.load_set(root, scen, list(shard.scenario_ids))
        rel = st.artifact_path(run, round_, SHARD_STAGE, SHARD_NAME, shard=tag)
        rows = shard_rows(subset, case.model_copy(update={"planner": sim_planner(st, case.planner)}))
        return [common.register(cat, run=run, round_=round_, stage=SHARD_STAGE, shard=tag, name=SHARD_NAME,
                                file=st.write_parquet(rel, rows), key=key)]

    section = {**case.model_dump(), "shard": shard.index, "shards": shard.count}
    res = common.run_stage(root, run=run, round_=round_, stage=SHARD_STAGE, section=section,
                           inputs=[scen.sha256, shard.sha256, *extra_inputs], compute=compute, shard=tag,
                           label=f"{case.label} shard {shard.index + 1} of {shard.count}")
    return ShardMetrics(case=case, shard=shard, file=res.files[0], status=res.status)


def scores_row(table: pa.Table, split: str, case: EvalCase) -> dict:
    """One `scores` row: the benchmark summary of a planner x protocol (sim.evaluation.summarise)."""
    s = evaluation.summarise(table)
    return {"split": split, "protocol": case.protocol, "planner": case.planner, "role": planner_role(case.planner),
            "num_scenarios": s["num_scenarios"],
            "score": s["score"], **{f"mean_{k}": v for k, v in s["metrics"].items()}}


def merge_metrics(root: str, run: str, round_: int, cfg: evaluate_lib.EvaluateConfig,
                  scen: scenarios_task.ScenarioSetRef, shards: Sequence[ShardMetrics],
                  stage: str = STAGE) -> EvaluationRef:
    """Resume-or-write the round's metrics tables and scores rows from every shard (under the
    ``stage`` folder: ROCL's round-0 evaluation of the base uses its own, ``evaluate-base``)."""
    st, cat = common.open_store(root)
    order = cases(cfg)
    by_case = {c: sorted((s for s in shards if s.case == c), key=lambda s: s.shard.index) for c in order}
    inputs = [scen.sha256] + [s.file.sha256 for c in order for s in by_case[c]]

    def compute(key: str) -> list[common.ArtifactRef]:
        out, rows = [], []
        for case in order:
            table = pa.concat_tables([st.read_parquet(s.file.rel_path) for s in by_case[case]])
            tag = f"{scen.name}.{case.tag}"
            rel = st.artifact_path(run, round_, stage, "metrics", shard=tag)
            out.append(common.register(cat, run=run, round_=round_, stage=stage, shard=tag, name="metrics",
                                       file=st.write_parquet(rel, schemas.conform("metrics", table)), key=key))
            rows.append(scores_row(table, scen.name, case))
        scores = schemas.conform("scores", pa.Table.from_pylist(rows))
        rel = st.artifact_path(run, round_, stage, "scores", shard=scen.name)
        out.append(common.register(cat, run=run, round_=round_, stage=stage, shard=scen.name, name="scores",
                                   file=st.write_parquet(rel, scores), key=key))
        return out

    res = common.run_stage(root, run=run, round_=round_, stage=stage, section=configs.key_section(cfg), inputs=inputs,
                           compute=compute, shard=scen.name, label=f"evaluate merge ({len(shards)} shards)")
    scores_ref = next(f for f in res.files if posixpath.basename(f.rel_path).startswith("scores"))
    metrics_refs = tuple(sorted((f for f in res.files if f != scores_ref), key=lambda f: f.rel_path))
    summary = {f"{r['planner']}/{r['protocol']}": round(r["score"], 3)
               for r in st.read_parquet(scores_ref.rel_path).to_pylist()}
    return EvaluationRef(metrics=metrics_refs, scores=scores_ref, status=res.status, summary=summary)


# ----------------------------------------------------------------------------- backward transfer

BT_STAGE = "backward-transfer"
BT_TABLE = "backward_transfer"


def _latest_policy_metrics(cat, run: str, round_: int, split: str, protocol: str) -> tuple[str, str] | None:
    """(path, sha256) of the current metrics file of round ``round_``'s policy on split x protocol."""
    t = cat.query(
        "SELECT path, sha256 FROM artifacts a WHERE run = $run AND round = $round AND name = 'metrics' "
        "AND shard LIKE $pattern ESCAPE '!' AND id = (SELECT max(id) FROM artifacts b WHERE b.path = a.path) "
        "ORDER BY id DESC LIMIT 1",
        params={"run": run, "round": round_, "pattern": f"{split}.{protocol}.checkpoint!_%"})
    return (t.column("path")[0].as_py(), t.column("sha256")[0].as_py()) if t.num_rows else None


def _mean_score(table: pa.Table, scenario_ids: set[str]) -> tuple[float, int]:
    keep = [i for i, sid in enumerate(table.column("scenario_id").to_pylist()) if sid in scenario_ids]
    scores = table.column("score").to_numpy()[keep] if keep else np.zeros(0)
    return (float(scores.mean() * 100) if len(scores) else float("nan")), len(scores)


def backward_transfer(root: str, run: str, round_: int, evaluation: EvaluationRef,
                      scen: scenarios_task.ScenarioSetRef) -> common.ArtifactRef:
    """METHOD.md §6, forgetting as a number: for each earlier round s < r and each protocol, the
    round-r policy's score on the scenarios round s mined (catalog: mined_frames) and the score of
    round s's own policy on them (its evaluation, metrics of round s): ``backward_transfer`` =
    now - then. The rounds' set is always evaluated, so both are rows of `metrics`; nothing is
    simulated again. Round 1 has no earlier round: an empty table."""
    st, cat = common.open_store(root)
    mined = cat.query("SELECT DISTINCT round AS source_round, scenario_id FROM mined_frames "
                      "WHERE run = $run AND round < $round ORDER BY ALL", params={"run": run, "round": round_})
    by_round: dict[int, set[str]] = {}
    for s, sid in zip(mined.column("source_round").to_pylist(), mined.column("scenario_id").to_pylist()):
        by_round.setdefault(int(s), set()).add(sid)
    current = {}  # protocol -> (planner, metrics ref)
    scores = st.read_parquet(evaluation.scores.rel_path).to_pylist()
    for ref in evaluation.metrics:
        for row in scores:
            case = EvalCase(planner=row["planner"], controller="lqr", agents=next(
                a for a, p in PROTOCOLS.items() if p == row["protocol"]), batch_size=1)
            if row["planner"].startswith("checkpoint:") and ref.rel_path.endswith(f"metrics-{scen.name}.{case.tag}.parquet"):
                current[row["protocol"]] = (row["planner"], ref)
    at_source = {(s, p): _latest_policy_metrics(cat, run, s, scen.name, p) for s in by_round for p in current}
    inputs = [common.digest(f"{s}:{sid}" for s in sorted(by_round) for sid in sorted(by_round[s]))]
    inputs += [f"{p}:{ref.sha256}" for p, (_, ref) in sorted(current.items())]
    inputs += [f"{s}.{p}:{v[1] if v else '-'}" for (s, p), v in sorted(at_source.items())]

    def compute(key: str) -> list[common.ArtifactRef]:
        rows = []
        for protocol, (planner, ref) in sorted(current.items()):
            now_table = st.read_parquet(ref.rel_path)
            for s in sorted(by_round):
                score, n = _mean_score(now_table, by_round[s])
                then = at_source[(s, protocol)]
                then_score = _mean_score(st.read_parquet(then[0]), by_round[s])[0] if then else float("nan")
                then_score = None if np.isnan(then_score) else then_score
                rows.append({"split": scen.name, "protocol": protocol, "planner": planner, "source_round": s,
                             "num_scenarios": n, "score": score, "score_at_source": then_score,
                             "backward_transfer": None if then_score is None else score - then_score})
        table = (schemas.conform(BT_TABLE, pa.Table.from_pylist(rows, schema=schemas.SCHEMAS[BT_TABLE])) if rows
                 else schemas.empty(BT_TABLE))
        rel = st.artifact_path(run, round_, STAGE, BT_TABLE, shard=scen.name)
        return [common.register(cat, run=run, round_=round_, stage=BT_STAGE, shard=scen.name, name=BT_TABLE,
                                file=st.write_parquet(rel, table), key=key)]

    res = common.run_stage(root, run=run, round_=round_, stage=BT_STAGE, section={"split": scen.name},
                           inputs=inputs, compute=compute, shard=scen.name,
                           label=f"backward transfer ({len(by_round)} earlier rounds)")
    return res.files[0]


# ----------------------------------------------------------------------------- Prefect tasks


@task(name="evaluate-shard", cache_policy=NO_CACHE,
      task_run_name="evaluate-{case.planner}-{case.agents}-shard-{shard.index}")
def evaluate_shard_task(root: str, run: str, round_: int, scen: scenarios_task.ScenarioSetRef, shard: common.Shard,
                        case: EvalCase, extra_inputs: Sequence[str] = ()) -> ShardMetrics:
    """Metrics of one shard (reused when its artifact is complete)."""
    return evaluate_shard(root, run, round_, scen, shard, case, extra_inputs)


@task(name="merge-metrics", cache_policy=NO_CACHE)
def merge_metrics_task(root: str, run: str, round_: int, cfg: evaluate_lib.EvaluateConfig,
                       scen: scenarios_task.ScenarioSetRef, shards: list[ShardMetrics],
                       stage: str = STAGE) -> EvaluationRef:
    """The round's metrics table and scores rows."""
    return merge_metrics(root, run, round_, cfg, scen, shards, stage)


@task(name="backward-transfer", cache_policy=NO_CACHE)
def backward_transfer_task(root: str, run: str, round_: int, evaluation: EvaluationRef,
                           scen: scenarios_task.ScenarioSetRef) -> common.ArtifactRef:
    """The round's policy on the scenarios mined in earlier rounds (forgetting)."""
    return backward_transfer(root, run, round_, evaluation, scen)
