"""Prefect flows: `scenarios`, `pretrain`, `evaluate`, and `rocl` (deployments `round` and `loop`).

Each deployable flow resolves the run's config (preset → file → overrides), stores it with
the run in the catalog, and runs its stages as a subflow on the task runner the config
chooses (threads, worker processes, or Dask): a flow's task runner is fixed when it starts,
and the config is only known once the flow has its parameters. The stage flows read as the
list of stages. Every future is resolved; a failed shard fails the flow, naming the shard, and
the flow run's state message is one line: the failing stage and its error (`common.StageFailed`).
Task runs in other processes (worker processes, Dask workers) report to the flow's own API
(`remote_api`), never to a temporary server of their own.
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Iterator, Optional

import pydantic
from prefect import flow, task, unmapped
from prefect.cache_policies import NO_CACHE
from prefect.task_runners import ProcessPoolTaskRunner, TaskRunner, ThreadPoolTaskRunner

from r2lpl.pipeline import config as config_lib
from r2lpl.pipeline import servers
from r2lpl.storage import resume
from r2lpl.tasks import common
from r2lpl.tasks import evaluate_stage as evaluate_tasks
from r2lpl.tasks import memory_stage as memory_tasks
from r2lpl.tasks import mine_stage as mine_tasks
from r2lpl.tasks import pretrain_stage as pretrain_tasks
from r2lpl.tasks import retrieve_stage as retrieve_tasks
from r2lpl.tasks import rollout_stage as rollout_tasks
from r2lpl.tasks import scenarios_stage as scenarios_tasks
from r2lpl.tasks import train_stage as train_tasks


# Flows called from Python with no PREFECT_API_URL run on Prefect's own temporary server, which
# (like the Dask workers of a local cluster) inherits this environment: analytics off unless the
# user said otherwise, so that it sends no telemetry heartbeat.
servers.ensure_offline(override=False)


def task_runner_for(cfg: config_lib.RunnerConfig) -> TaskRunner:
    """The configured task runner (a Dask LocalCluster on 127.0.0.1 unless an address is given)."""
    if cfg.task_runner == "threads":
        return ThreadPoolTaskRunner(max_workers=cfg.workers)
    if cfg.task_runner == "processes":
        return ProcessPoolTaskRunner(max_workers=cfg.workers)
    from prefect_dask import DaskTaskRunner

    if cfg.dask_address:
        return DaskTaskRunner(address=cfg.dask_address)
    return DaskTaskRunner(cluster_kwargs={"n_workers": cfg.workers, "threads_per_worker": 1, "processes": True,
                                          "host": "127.0.0.1", "dashboard_address": None})


def setup_run(run: str, store: Optional[str], config: Optional[str], preset: Optional[str],
              overrides: Optional[list[str]], dask_address: Optional[str]) -> tuple[str, config_lib.RunConfig]:
    """Resolve the store and the config; record the run (and its resolved config) in the catalog."""
    over = list(overrides or [])
    if dask_address:
        over += ["runner.task_runner=dask", f"runner.dask_address={dask_address}"]
    cfg = config_lib.load_config(config, preset=preset, overrides=over)
    config_lib.check_inputs(cfg)  # before the store or the catalog is written
    root = str(common.resolve_store(store))
    _, cat = common.open_store(root)
    cat.register_run(run, config_lib.config_json(cfg))
    cat.abandon_dead(run)  # attempts a killed run left 'running' are not live
    return root, cfg


@contextlib.contextmanager
def remote_api() -> Iterator[None]:
    """Task runs in other processes get this flow's settings (Prefect serialises them with each
    task); with no PREFECT_API_URL in them (the flow runs on Prefect's temporary server) every
    worker process or Dask worker would start a temporary server of its own, one that outlives a
    Dask worker's SIGTERM. So the flow's API URL goes into the settings they receive."""
    from prefect.context import FlowRunContext
    from prefect.settings import PREFECT_API_URL, temporary_settings

    ctx = FlowRunContext.get()
    url = getattr(getattr(ctx, "client", None), "api_url", None)
    if PREFECT_API_URL.value() or not url:
        yield
        return
    with temporary_settings({PREFECT_API_URL: str(url).rstrip("/")}):
        yield


def run_stages(stages, cfg: config_lib.RunConfig, *args, flow_run_name: Optional[str] = None):
    """Run a stage flow on the configured task runner; a failure becomes one `StageFailed` line."""
    options = {"task_runner": task_runner_for(cfg.runner)}
    if flow_run_name:
        options["flow_run_name"] = flow_run_name
    with remote_api():
        try:
            return stages.with_options(**options)(*args)
        except Exception as e:
            raise common.StageFailed.of(e, stages.name) from e


# ----------------------------------------------------------------------------- stage flows


@flow(name="scenarios-stages")
def scenarios_stages(root: str, run: str, cfg: config_lib.RunConfig) -> scenarios_tasks.ScenarioSetRef:
    return scenarios_tasks.scenarios_task(root, run, cfg.scenarios)


@flow(name="evaluate-stages")
def evaluate_stages(root: str, run: str, round_: int, cfg: config_lib.RunConfig) -> evaluate_tasks.EvaluationRef:
    scen = scenarios_tasks.scenarios_task(root, run, cfg.scenarios)
    shards = scenarios_tasks.plan_shards_task(root, scen, cfg.evaluate.shards)
    work = [(case, shard) for case in evaluate_tasks.cases(cfg.evaluate) for shard in shards]
    futures = evaluate_tasks.evaluate_shard_task.map(
        unmapped(root), unmapped(run), unmapped(round_), unmapped(scen),
        shard=[s for _, s in work], case=[c for c, _ in work])
    done = common.resolve_all(futures, [f"{c.label} shard {s.index + 1} of {s.count}" for c, s in work],
                              "evaluate shards")
    return evaluate_tasks.merge_metrics_task(root, run, round_, cfg.evaluate, scen, done)


@flow(name="pretrain-stages")
def pretrain_stages(root: str, run: str, cfg: config_lib.RunConfig) -> pretrain_tasks.PretrainRef:
    scen = scenarios_tasks.scenarios_task(root, run, cfg.pretrain.scenarios)
    anchors = pretrain_tasks.anchors_task(root, run, scen, cfg.pretrain)
    samples_train, samples_val = pretrain_tasks.samples_task(root, run, scen, anchors, cfg.pretrain)
    checkpoint = pretrain_tasks.train_task(root, run, anchors, samples_train, samples_val, cfg.pretrain)
    return pretrain_tasks.PretrainRef(anchors=anchors, samples_train=samples_train, samples_val=samples_val,
                                      checkpoint=checkpoint)


# ----------------------------------------------------------------------------- deployable flows
# Parameters are the same for every flow: `prefect deployment run evaluate/tiny -p run=demo`.


@flow(name="scenarios")
def scenarios(run: str = "default", store: Optional[str] = None, config: Optional[str] = None,
              preset: Optional[str] = None, overrides: Optional[list[str]] = None,
              dask_address: Optional[str] = None) -> dict:
    """Generate (or copy in) the run's scenario set and register it."""
    root, cfg = setup_run(run, store, config, preset, overrides, dask_address)
    ref = run_stages(scenarios_stages, cfg, root, run, cfg)
    return ref.model_dump(mode="json")


@flow(name="evaluate")
def evaluate(run: str = "default", store: Optional[str] = None, config: Optional[str] = None,
             preset: Optional[str] = None, round: int = 0, overrides: Optional[list[str]] = None,
             dask_address: Optional[str] = None) -> dict:
    """Closed-loop evaluation of the configured planners on the run's scenario set, sharded."""
    root, cfg = setup_run(run, store, config, preset, overrides, dask_address)
    ref = run_stages(evaluate_stages, cfg, root, run, round, cfg)
    return ref.model_dump(mode="json")


@flow(name="pretrain")
def pretrain(run: str = "default", store: Optional[str] = None, config: Optional[str] = None,
             preset: Optional[str] = None, overrides: Optional[list[str]] = None,
             dask_address: Optional[str] = None) -> dict:
    """Anchors, expert samples and imitation pretraining of the base planner."""
    root, cfg = setup_run(run, store, config, preset, overrides, dask_address)
    ref = run_stages(pretrain_stages, cfg, root, run, cfg)
    return ref.model_dump(mode="json")


# ----------------------------------------------------------------------------- ROCL rounds
# One round r (METHOD.md §4-6): rollout pi_r -> mine -> retrieve -> train -> memory update ->
# evaluate the new policy. Round r's inputs are round r-1's outputs, found in the catalog (the
# latest completed or reused attempt of that stage): the checkpoint of round r-1's `train` (for
# round 1 the pretrained base, round 0's `train`, pretrained here first if the run has none) and
# the memory of round r-1 (none before round 1). Every stage is a run_stage, so re-running a
# round redoes only what is missing; rounds already complete are all `cached`.

BASE_ROUND = 0  # pi_0: the pretrained base and the expert are evaluated as round 0
BASE_STAGE = "evaluate-base"  # its evaluation's folder, apart from the `evaluate` flow's round 0


class RoundInputs(pydantic.BaseModel):
    """What round r starts from: pi_r, the memory M_r and the expert samples D_E."""

    model_config = pydantic.ConfigDict(frozen=True)

    round: int
    checkpoint: common.ArtifactRef
    memory: Optional[common.StageResult]
    expert: Optional[common.ArtifactRef]  # the pretraining samples (the expert mix's D_E)
    anchors: Optional[common.ArtifactRef] = None  # the run's anchor library
    base: Optional[common.ArtifactRef] = None  # pi_0's checkpoint (round 0's train)


class RoundRef(pydantic.BaseModel):
    """What one round produced (the deployment's return value, as JSON)."""

    model_config = pydantic.ConfigDict(frozen=True)

    round: int
    checkpoint: common.ArtifactRef
    memory: Optional[common.StageResult]  # None: expert-log SFT keeps no memory
    evaluations: tuple[evaluate_tasks.EvaluationRef, ...]
    backward_transfer: common.ArtifactRef
    statuses: dict[str, str]  # stage -> completed | cached | skipped (several shards: completed if any was)


def find_stage(root: str, run: str, round_: int, stage: str, shard: Optional[str] = None) -> Optional[common.StageResult]:
    """The latest completed (or reused) attempt of a stage in the catalog, if its files are intact."""
    st, cat = common.open_store(root)
    cat.init()  # a fresh store has no catalog file yet
    t = cat.query("SELECT key FROM stage_runs WHERE run = $run AND round = $round AND stage = $stage "
                  "AND status IN ('completed', 'cached') AND shard IS NOT DISTINCT FROM $shard "
                  "ORDER BY id DESC LIMIT 1", params={"run": run, "round": round_, "stage": stage, "shard": shard})
    if not t.num_rows:
        return None
    key = t.column("key")[0].as_py()
    check = resume.check(cat, st, key)
    if not check.hit:
        raise RuntimeError(f"run {run!r} round {round_} stage {stage!r}: its artifacts are damaged ({check.reason}); "
                           f"re-run round {round_} first")
    return common.StageResult(stage=stage, key=key, status="cached",
                              files=tuple(common.ArtifactRef.of(f) for f in check.files))


@task(name="round-inputs", cache_policy=NO_CACHE)
def round_inputs_task(root: str, run: str, round_: int) -> Optional[RoundInputs]:
    """Round r's inputs from round r-1's outputs in the catalog (None: round 1 with no base yet)."""
    prev = round_ - 1
    trained = find_stage(root, run, prev, "train")
    if trained is None:
        if prev == BASE_ROUND:
            return None
        raise RuntimeError(f"run {run!r}: round {prev} has no trained checkpoint in the catalog; run round {prev} "
                           f"first (prefect deployment run rocl/round -p run={run} -p round={prev})")
    memory = find_stage(root, run, prev, "memory") if prev > BASE_ROUND else None
    if memory is None and find_stage(root, run, prev, "mine") is not None:  # expert-log SFT rounds mine nothing
        raise RuntimeError(f"run {run!r}: round {prev} has no memory in the catalog; re-run round {prev}")
    samples = find_stage(root, run, BASE_ROUND, "samples")
    expert = next((f for f in (samples.files if samples else ()) if f.rel_path.endswith("samples-train.npz")), None)
    anchors = find_stage(root, run, BASE_ROUND, "anchors")
    base = trained if prev == BASE_ROUND else find_stage(root, run, BASE_ROUND, "train")
    return RoundInputs(round=round_, checkpoint=trained.file("/checkpoint.pt"), memory=memory, expert=expert,
                       anchors=anchors.file("/anchors.npz") if anchors else None,
                       base=base.file("/checkpoint.pt") if base else None)


def _policy(root: str, checkpoint: common.ArtifactRef) -> str:
    """The planner name of a checkpoint in the store: its store-relative path, so names, keys and
    artifacts do not depend on where the store lies (evaluate_tasks.sim_planner resolves it)."""
    return f"checkpoint:{checkpoint.rel_path}"


def _status(results) -> str:
    return "completed" if any(getattr(r, "status", "cached") == "completed" for r in results) else "cached"


def submit_evaluation(root: str, run: str, round_: int, cfg: config_lib.RunConfig, checkpoint: common.ArtifactRef,
                      extra_planners: tuple[str, ...] = ()) -> list[tuple]:
    """Submit the closed-loop evaluation of a checkpoint (and other planners) on the rounds' set and
    every `rocl.splits` set: every evaluate shard future, with what merging them needs."""
    policy = _policy(root, checkpoint)
    ev_cfg = dataclasses.replace(cfg.evaluate, planners=[policy, *extra_planners])
    submitted = []
    for split_cfg in [cfg.scenarios, *cfg.rocl.splits]:
        scen = scenarios_tasks.scenarios_task(root, run, split_cfg)
        shards = scenarios_tasks.plan_shards_task(root, scen, ev_cfg.shards)
        work = [(case, shard) for case in evaluate_tasks.cases(ev_cfg) for shard in shards]
        futures = evaluate_tasks.evaluate_shard_task.map(
            unmapped(root), unmapped(run), unmapped(round_), unmapped(scen),
            shard=[s for _, s in work], case=[c for c, _ in work],
            extra_inputs=[[checkpoint.sha256] if c.planner == policy else [] for c, _ in work])
        submitted.append((scen, ev_cfg, work, futures))
    return submitted


def merge_evaluation(root: str, run: str, round_: int, submitted: list[tuple],
                     stage: str = evaluate_tasks.STAGE) -> list[evaluate_tasks.EvaluationRef]:
    """Resolve the submitted evaluation shards and merge each set's metrics and scores."""
    out = []
    for scen, ev_cfg, work, futures in submitted:
        done = common.resolve_all(futures, [f"{scen.name} {c.label} shard {s.index + 1} of {s.count}" for c, s in work],
                                  f"round {round_} evaluate shards")
        out.append(evaluate_tasks.merge_metrics_task(root, run, round_, ev_cfg, scen, done, stage=stage))
    return out


@flow(name="rocl-round-stages")
def rocl_round_stages(root: str, run: str, round_: int, cfg: config_lib.RunConfig) -> RoundRef:
    """One ROCL round, stage by stage (METHOD.md §4-6)."""
    scen = scenarios_tasks.scenarios_task(root, run, cfg.scenarios)
    inputs = round_inputs_task(root, run, round_)
    if inputs is None:  # round 1 of a run with no base: pretrain pi_0 (resumable like any stage)
        pretrain_stages(root, run, cfg)
        inputs = round_inputs_task(root, run, round_)
    base_eval = []
    if round_ == 1 and cfg.rocl.evaluate_base:  # the curve's round 0: pi_0 and the expert, beside the rollout
        base_eval = submit_evaluation(root, run, BASE_ROUND, cfg, inputs.checkpoint, (cfg.rocl.expert_planner, *cfg.rocl.reference_planners))

    rollouts, mined, targets, memory = [], None, [], None
    if not cfg.lpl.expert_only:  # expert-log SFT (METHOD.md §7) learns from the logs alone: no stages 1-3, 5
        # 1. rollout pi_r closed loop (NR) on the set, sharded
        shards = scenarios_tasks.plan_shards_task(root, scen, cfg.rollout.shards)
        rollouts = common.resolve_all(
            rollout_tasks.rollout_shard_task.map(unmapped(root), unmapped(run), unmapped(round_), unmapped(scen),
                                                 shard=shards, checkpoint=unmapped(inputs.checkpoint),
                                                 cfg=unmapped(cfg.rollout)),
            [f"rollout shard {s.index + 1} of {s.count}" for s in shards], f"round {round_} rollout shards")
        # 2. mine the states that led to mistakes
        mined = mine_tasks.mine_task(root, run, round_, rollouts, cfg.mine)
        # 3. retrieve a corrective target at each recoverable mined state, sharded like the rollout
        targets = common.resolve_all(
            retrieve_tasks.retrieve_shard_task.map(unmapped(root), unmapped(run), unmapped(round_), unmapped(scen),
                                                   mined=unmapped(mined), rollouts=unmapped(rollouts), shard=shards,
                                                   checkpoint=unmapped(inputs.checkpoint),
                                                   cfg=unmapped(cfg.retrieve)),
            [f"retrieve shard {s.index + 1} of {s.count}" for s in shards], f"round {round_} retrieve shards")
    # 4. train pi_{r+1} on D_r, replaying M_r (and mixing in expert samples); expert-log SFT
    #    trains on the expert states of the rounds' own set instead
    samples = [f for t in targets for f in t.files if f.rel_path.endswith(".npz")]
    expert = (pretrain_tasks.set_samples_task(root, run, round_, scen, inputs.anchors, cfg.pretrain)
              if cfg.lpl.expert_only else inputs.expert)
    trained = train_tasks.train_task(root, run, round_, inputs.checkpoint, samples, inputs.memory, expert, cfg.lpl,
                                     base=inputs.base)
    # 5. memory update: M_{r+1} from M_r and D_r by priority, bucket-balanced
    if not cfg.lpl.expert_only:
        memory = memory_tasks.memory_update_task(root, run, round_, inputs.memory, targets, trained, cfg.memory)
    # 6. evaluate pi_{r+1} (NR and R, every set) and its backward transfer on earlier rounds' mined scenarios
    checkpoint = train_tasks.checkpoint_of(trained)
    evaluations = merge_evaluation(root, run, round_, submit_evaluation(root, run, round_, cfg, checkpoint))
    backward = evaluate_tasks.backward_transfer_task(root, run, round_, evaluations[0], scen)
    base = merge_evaluation(root, run, BASE_ROUND, base_eval, stage=BASE_STAGE)
    statuses = {"rollout": _status(rollouts), "mine": _status([mined]), "retrieve": _status(targets),
                "train": trained.status, "memory": _status([memory]), "evaluate": _status(evaluations),
                **({"evaluate-base": _status(base)} if base else {})}
    if cfg.lpl.expert_only:
        statuses.update(dict.fromkeys(("rollout", "mine", "retrieve", "memory"), "skipped"))
    return RoundRef(round=round_, checkpoint=checkpoint, memory=memory, evaluations=tuple(evaluations),
                    backward_transfer=backward, statuses=statuses)


def _round_summary(ref: RoundRef) -> dict:
    """The round as JSON, with ``scores``: {"<split>/<protocol>": the new policy's score}."""
    out = ref.model_dump(mode="json")
    out["scores"] = {}
    for e in ref.evaluations:
        split = e.scores.rel_path.rsplit("/", 1)[-1].removeprefix("scores-").removesuffix(".parquet")
        for name, score in e.summary.items():
            planner, _, protocol = name.rpartition("/")
            out["scores"][f"{split}/{protocol}" if planner.startswith("checkpoint:") else f"{split}/{name}"] = score
    return out


@flow(name="rocl")
def rocl_round(run: str = "default", store: Optional[str] = None, config: Optional[str] = None,
               preset: Optional[str] = None, round: int = 1, overrides: Optional[list[str]] = None,
               dask_address: Optional[str] = None) -> dict:
    """One ROCL round r of the run (deployment `rocl/round`): its inputs are round r-1's outputs."""
    if round < 1:
        raise ValueError(f"round {round}: ROCL rounds count from 1 (round 0 is the pretrained base)")
    root, cfg = setup_run(run, store, config, preset, overrides, dask_address)
    return _round_summary(run_stages(rocl_round_stages, cfg, root, run, round, cfg,
                                     flow_run_name=f"{run}-round-{round}"))


@flow(name="rocl")
def rocl_loop(run: str = "default", store: Optional[str] = None, config: Optional[str] = None,
              preset: Optional[str] = None, rounds: Optional[int] = None, start: int = 1,
              overrides: Optional[list[str]] = None, dask_address: Optional[str] = None) -> dict:
    """Rounds ``start`` .. R of the run (deployment `rocl/loop`; R = ``rounds`` or `rocl.rounds`).
    Complete rounds are reused from the catalog, so a re-run goes on where the last one stopped."""
    root, cfg = setup_run(run, store, config, preset, overrides, dask_address)
    last = rounds or cfg.rocl.rounds
    if start < 1 or last < start:
        raise ValueError(f"rounds {start}..{last}: give 1 <= start <= rounds")
    out = {}
    for r in range(start, last + 1):
        out[str(r)] = _round_summary(run_stages(rocl_round_stages, cfg, root, run, r, cfg,
                                                flow_run_name=f"{run}-round-{r}"))
    return {"run": run, "rounds": out}
