"""Run configuration: one pydantic `RunConfig` with a section per stage, presets tiny/cpu/paper.

Resolution order (later wins): the preset (``cpu`` unless the file or the caller names
another), the YAML/JSON file, then ``section.field=value`` overrides (values parsed as YAML).
A bad file or field is refused with one line naming the file and the field
(`ConfigError`). The resolved config (``RunConfig.model_dump(mode="json")``) is what the
catalog's ``runs`` table stores and what stage keys hash (each stage its own section).
"""

from __future__ import annotations

import copy
import json
import os
import pathlib
from typing import Any, ClassVar, Literal, Optional

import pydantic
import yaml

from r2lpl.model import targets as targets_lib
from r2lpl.sim import runner as sim_runner
from r2lpl.sim import types as sim_types
from r2lpl.sim.synthetic import splits

PRESETS = ("tiny", "cpu", "paper", "demo")
# The `cpu` base `make demo` starts from (bases/README.md: the `r2lpl pretrain` command that made it)
DEMO_BASE = pathlib.Path(__file__).resolve().parent / "bases" / "cpu-base.pt"
DEFAULT_PRESET = "cpu"
TaskRunnerName = Literal["threads", "processes", "dask"]


class ConfigError(ValueError):
    """A configuration a user wrote that cannot be used; the message is one line."""


class _Section(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    # Fields that change how fast a stage runs, never what it writes: left out of stage keys.
    _not_keyed: ClassVar[tuple[str, ...]] = ()

    def key_section(self) -> dict[str, Any]:
        """This section as the JSON-able dict a stage key hashes."""
        return self.model_dump(mode="json", exclude=set(self._not_keyed))


class ScenariosConfig(_Section):
    """Which scenario set: a synthetic split (generated, seeded), or a FORMAT.md folder."""

    split: Literal["synth-val", "synth-random", "synth-hard", "synth-train"] = "synth-random"
    num: Optional[int] = pydantic.Field(1, ge=1, description="scenarios per type; None: the split's")
    seed: int = pydantic.Field(0, ge=0)
    scenario_types: Optional[list[str]] = None  # a subset of the 14 (small sets)
    catalog_seeds: list[int] = list(splits.CATALOG_SEEDS)  # the "cities" maps come from
    path: Optional[str] = None  # an existing scenario set folder instead of generating
    workers: int = pydantic.Field(1, ge=1)
    _not_keyed: ClassVar[tuple[str, ...]] = ("workers",)

    @pydantic.field_validator("scenario_types")
    @classmethod
    def _known_types(cls, v: Optional[list[str]]) -> Optional[list[str]]:
        unknown = sorted(set(v or ()) - set(sim_types.SCENARIO_TYPES))
        if unknown:
            raise ValueError(f"unknown scenario types {unknown}")
        return v

    @property
    def set_name(self) -> str:
        """Folder name of the set in the store: the split (and seed), or the source folder's name."""
        if self.path:
            return pathlib.Path(self.path).name or "scenarios"
        return self.split if not self.seed else f"{self.split}-s{self.seed}"


class EvaluateConfig(_Section):
    """Closed-loop evaluation: every planner x agents mode, the set cut into shards."""

    planners: list[str] = ["pdm", "idm"]
    controller: Literal["lqr", "perfect"] = "lqr"
    agents: list[Literal["log", "idm"]] = ["log", "idm"]  # log = non-reactive (NR), idm = reactive (R)
    batch_size: int = pydantic.Field(64, ge=1)  # scenarios simulated in lockstep
    shards: int = pydantic.Field(4, ge=1)  # units of parallel (and resumable) work per planner x agents

    @pydantic.field_validator("planners", "agents")
    @classmethod
    def _non_empty(cls, v: list) -> list:
        if not v:
            raise ValueError("must name at least one")
        return v

    @pydantic.field_validator("controller")
    @classmethod
    def _known_controller(cls, v: str) -> str:
        if v not in sim_runner.CONTROLLERS:
            raise ValueError(f"choose one of {sim_runner.CONTROLLERS}")
        return v


class PretrainConfig(_Section):
    """Imitation pretraining of the anchor planner on expert samples (model.train.pretrain)."""

    preset: Literal["tiny", "cpu", "paper"] = "cpu"  # PlannerConfig.preset / PRESET_K
    scenarios: ScenariosConfig = ScenariosConfig(split="synth-train", num=4)
    val_fraction: float = pydantic.Field(0.1, ge=0.0, lt=1.0)
    stride_steps: int = pydantic.Field(5, ge=1)  # expert samples every this many steps
    # None: the planner preset's schedule (model.train.PRESET_OVERRIDES, as `r2lpl pretrain`)
    epochs: Optional[int] = pydantic.Field(None, ge=1)
    batch_size: int = pydantic.Field(64, ge=1)
    learning_rate: Optional[float] = pydantic.Field(None, gt=0.0)
    # expert-state targets (METHOD.md §3, model.targets.TargetConfig.strategy); the default and
    # the measurement behind it: model.targets.PRETRAIN_STRATEGY
    target_strategy: Literal["scorer", "distance"] = targets_lib.PRETRAIN_STRATEGY
    seed: int = pydantic.Field(0, ge=0)
    train: dict[str, Any] = {}  # further model.train.TrainConfig fields, passed through
    # a trained checkpoint to start from instead of pretraining (its anchor library becomes the
    # run's; expert samples for the expert mix are still made from `scenarios`): the variants
    # of one experiment share one base
    base_checkpoint: Optional[str] = None


class LPLConfig(_Section):
    """Round training by lifelong policy learning (METHOD.md §6; model.lpl.LPLConfig, same names,
    same defaults). Baselines (METHOD.md §7): R²-style SFT = use_memory, use_der, use_expert_mix
    all false; expert-log SFT = expert_only; R²LPL without expert mix = use_expert_mix false."""

    lambda_rep: float = pydantic.Field(1.0, ge=0.0)  # λ_rep on E_M L_AS
    lambda_der: float = pydantic.Field(0.25, ge=0.0)  # λ_DER on E_M L_DER
    eps_d: float = pydantic.Field(1.0, gt=0.0)  # ε_d of L_DER
    expert_mix_ratio: float = pydantic.Field(0.25, ge=0.0)  # |D_E^r| / |D_r|
    lambda_e: float = pydantic.Field(0.25, ge=0.0)  # λ_E on E_DE L_AS
    expert_cap: int = pydantic.Field(20_000, ge=1)  # at most this many expert samples
    epochs: int = pydantic.Field(20, ge=1)  # per round
    batch_size: int = pydantic.Field(24, ge=1)
    memory_batch_size: Optional[int] = pydantic.Field(None, ge=1)  # None: batch_size (code)
    lr: float = pydantic.Field(8e-5, gt=0.0)  # AdamW, cosine to min_lr (code)
    min_lr: float = pydantic.Field(1e-5, ge=0.0)
    warmup_steps: int = pydantic.Field(0, ge=0)
    weight_decay: float = pydantic.Field(0.01, ge=0.0)
    num_candidates: int = pydantic.Field(256, ge=1)
    num_negatives: int = pydantic.Field(128, ge=0)  # random anchors reserved in C(s)
    eps: float = pydantic.Field(1.0, gt=0.0)
    lambda_kl: float = pydantic.Field(0.1, ge=0.0)
    positive_margin: Optional[float] = pydantic.Field(0.05, ge=0.0)  # positives: y >= y* - margin; None: y > 0
    teacher_target: Literal["soft", "argmax"] = "soft"  # soft CE over the positives | -log q_{i*} (METHOD.md)
    label_smoothing: float = pydantic.Field(0.1, ge=0.0, lt=1.0)  # of the soft target, over the positives
    der_target: Literal["logits", "scores"] = "logits"  # DER's u_x: the policy's logits | retrieved scores (code)
    holdout_fraction: float = pydantic.Field(0.1, ge=0.0, lt=1.0)  # scenarios kept out of D_r (diagnostics)
    diagnostics_samples: int = pydantic.Field(256, ge=1)  # samples per round-diagnostics set
    use_memory: bool = True
    use_der: bool = True
    use_expert_mix: bool = True
    expert_only: bool = False
    seed: int = pydantic.Field(0, ge=0)  # round r trains with seed + r
    max_steps: Optional[int] = pydantic.Field(None, ge=1)  # step budget per round (demos)
    time_budget_s: Optional[float] = pydantic.Field(None, gt=0.0)  # wall-clock budget per round [s]
    grad_clip_norm: Optional[float] = pydantic.Field(1.0, gt=0.0)
    torch_threads: int = pydantic.Field(1, ge=1)


class MemoryConfig(_Section):
    """The replay memory update after each round (METHOD.md §6; tasks.memory.MemoryConfig)."""

    capacity: int = pydantic.Field(4096, ge=1)  # C
    w_failure: float = 1.0  # w_F
    w_risk: float = 0.8  # w_R
    w_conflict: float = 0.6  # w_C
    w_near: float = 0.0  # w_s(near)
    w_recoverable: float = 0.2  # w_s(recoverable)
    w_far: float = 0.3  # w_s(far)
    w_ttc: float = 0.4
    tau_ttc_s: float = pydantic.Field(1.0, gt=0.0)
    w_q: float = 0.3
    tau_q: float = pydantic.Field(0.15, gt=0.0)
    alpha: float = 1.0  # on N(h)
    beta: float = 1.0  # on N(u)
    carry_over: Literal["priority", "difficulty"] = "priority"  # h of an old sample not revisited


class RunnerConfig(_Section):
    """Where tasks run: threads, worker processes, or a Dask cluster (local, or an address)."""

    task_runner: TaskRunnerName = "processes"
    workers: int = pydantic.Field(2, ge=1)
    dask_address: Optional[str] = None  # tcp://host:port of an existing scheduler
    _not_keyed: ClassVar[tuple[str, ...]] = ("task_runner", "workers", "dask_address")

    @pydantic.field_validator("dask_address")
    @classmethod
    def _address(cls, v: Optional[str]) -> Optional[str]:
        if v is not None and "://" not in v:
            raise ValueError(f"{v!r} is not a scheduler address: use tcp://HOST:PORT")
        return v


class RolloutConfig(_Section):
    """pi_r's closed-loop NR rollout (METHOD.md §4; tasks.rollout.RolloutConfig)."""

    controller: Literal["lqr", "perfect"] = "lqr"
    batch_size: int = pydantic.Field(64, ge=1)  # scenarios in lockstep, one map per batch
    # MCAP drive logs under rollout/logs/ (~0.3 s each): none | mined (the scenarios with a mined
    # frame: the drives worth opening in Foxglove) | all; true/false mean all/none
    write_logs: Literal["none", "mined", "all"] = "mined"
    shards: int = pydantic.Field(4, ge=1)  # rollout and retrieval fan out over the same shards

    @pydantic.field_validator("write_logs", mode="before")
    @classmethod
    def _switch(cls, v: Any) -> Any:
        return ("all" if v else "none") if isinstance(v, bool) else v


class MineConfig(_Section):
    """Mistake mining, METHOD.md §4 defaults (tasks.mine.MiningConfig, same fields)."""

    failure_window_steps: int = pydantic.Field(40, ge=0)  # W_F [steps of 0.1 s]
    risk_window_steps: int = pydantic.Field(10, ge=0)  # W_R
    conflict_window_steps: int = pydantic.Field(0, ge=0)  # conflict: the event step
    off_road_failure_m: float = 0.5  # [m] (code)
    risk_ttc_s: float = 1.0  # [s]
    expert_wait_speed_mps: float = 0.5
    policy_moving_speed_mps: float = 1.0
    lag_progress_m: float = 3.0
    lag_expert_moving_mps: float = 1.0
    flag_ahead: bool = False  # (code) also flag being ahead of the expert
    ahead_progress_m: float = 2.0


class RetrieveConfig(_Section):
    """Corrective-target retrieval, METHOD.md §5 defaults (tasks.retrieve.RetrievalConfig, same
    fields; ``scorer`` passes sim.scorer.ScorerConfig fields through)."""

    mode: Literal["r2", "road"] = "r2"  # road: RoaD-style targets (the log re-anchored), the ablation
    near_position_m: float = 1.0
    near_heading_deg: float = 15.0
    near_speed_mps: float = 2.0
    recoverable_position_m: float = 5.0
    recoverable_heading_deg: float = 45.0
    max_candidates: int = pydantic.Field(1024, ge=1)
    route_distance_m: float = 6.0
    route_heading_deg: float = 60.0
    drivable_margin_m: float = 0.0
    controller: Literal["lqr-batch", "lqr", "none"] = "lqr-batch"
    scorer: dict[str, Any] = {}
    ref_distance_scale_m: float = 1.75
    ref_heading_scale_rad: float = 0.25
    alpha_shape: float = 0.2
    alpha_progress: float = 1.0
    alpha_heading: float = 1.0
    alpha_speed: float = 0.2
    progress_floor_m: float = 2.0
    weights_near: tuple[float, float, float] = (0.10, 0.10, 0.80)
    weights_recoverable: tuple[float, float, float] = (0.65, 0.30, 0.05)
    weights_far: tuple[float, float, float] = (0.80, 0.20, 0.00)
    near_gate_margin: float = 0.05
    near_gate_min: float = 0.75
    top_k: int = pydantic.Field(256, ge=1)
    min_best_score: Optional[float] = 0.15  # drop frames with y* <= this (code); None: keep all
    road_num_nearest: int = pydantic.Field(128, ge=1)
    road_temperature_m: float = 1.0


VARIANTS = ("r2lpl", "r2lpl-no-expert", "r2-sft", "road-sft", "expert-sft")


class RoclConfig(_Section):
    """ROCL rounds (METHOD.md §6-7): how many, which variant of the method, what is evaluated.

    The rounds roll out on the run's scenario set (section ``scenarios``); after each round the
    new policy is evaluated (closed loop, ``evaluate.agents`` protocols) on that set and on every
    set of ``splits``. ``variant`` picks METHOD.md §7's baselines and ablations: it sets fields
    of the rollout/mine/retrieve/lpl/memory sections (VARIANT_VALUES), which a file or an
    override may still change.
    """

    rounds: int = pydantic.Field(5, ge=1)  # R of the `loop` deployment (the paper: 5)
    variant: Literal["r2lpl", "r2lpl-no-expert", "r2-sft", "road-sft", "expert-sft"] = "r2lpl"
    splits: list[ScenariosConfig] = []  # evaluated every round besides the rounds' own set
    expert_planner: str = "log-replay"  # the logged expert: the round curve's dashed line
    evaluate_base: bool = True  # round 1 also evaluates pi_0 and the expert (stored as round 0)


class RunConfig(_Section):
    """Everything one run needs, by stage."""

    preset: Literal["tiny", "cpu", "paper", "demo"] = DEFAULT_PRESET
    scenarios: ScenariosConfig = ScenariosConfig()
    evaluate: EvaluateConfig = EvaluateConfig()
    pretrain: PretrainConfig = PretrainConfig()
    lpl: LPLConfig = LPLConfig()
    memory: MemoryConfig = MemoryConfig()
    runner: RunnerConfig = RunnerConfig()
    rocl: RoclConfig = RoclConfig()
    rollout: RolloutConfig = RolloutConfig()
    mine: MineConfig = MineConfig()
    retrieve: RetrieveConfig = RetrieveConfig()


_PRESET_VALUES: dict[str, dict[str, Any]] = {
    # seconds on a laptop: tests, smoke runs
    "tiny": {
        "scenarios": {"split": "synth-random", "num": 1, "catalog_seeds": [0],
                      "scenario_types": ["following_lane_with_lead", "stopping_with_lead"]},
        "evaluate": {"planners": ["idm"], "agents": ["log"], "batch_size": 16, "shards": 2},
        "pretrain": {"preset": "tiny", "epochs": 1, "batch_size": 32, "train": {"max_steps": 20},
                     "scenarios": {"split": "synth-train", "num": 1, "catalog_seeds": [0],
                                   "scenario_types": ["following_lane_with_lead"]}},
        "lpl": {"epochs": 1, "batch_size": 8, "max_steps": 4},
        "memory": {"capacity": 64},
        "runner": {"task_runner": "threads", "workers": 2},
        "rocl": {"rounds": 2},
    },
    # minutes on 2 cores: the default, `make demo` scale
    "cpu": {
        "scenarios": {"split": "synth-random", "num": 2, "workers": 2},
        "evaluate": {"planners": ["pdm", "idm"], "agents": ["log", "idm"], "batch_size": 64, "shards": 4},
        "pretrain": {"preset": "cpu", "epochs": 10,
                     "scenarios": {"split": "synth-train", "num": 8, "workers": 2}},
        # 6-13 steps/s (batch 24 + memory batch 24, cpu planner) measured on a loaded 2-core machine:
        # the step cap bounds a round at ~1.5-3 min (20 epochs of a few hundred targets fit under it)
        "lpl": {"epochs": 20, "max_steps": 1000},
        "memory": {"capacity": 4096},
        "runner": {"task_runner": "processes", "workers": 2},
        "rocl": {"rounds": 3},
    },
    # `make demo`: the cpu model on a small synthetic benchmark, 3 rounds in <= 15 min on 2 cores
    # (measured on 2 busy cores: synth-hard's pdm selection costs ~4 s per candidate, retrieval
    # ~0.3 s per mined frame at 1024 candidates, and a weak base mines ~100 frames per scenario)
    "demo": {
        "scenarios": {"split": "synth-hard", "num": 1, "workers": 2,
                      "scenario_types": ["starting_left_turn", "starting_straight_traffic_light_intersection_traversal",
                                         "stopping_with_lead", "high_lateral_acceleration",
                                         "waiting_for_pedestrian_to_cross", "near_multiple_vehicles", "changing_lane"]},
        "evaluate": {"planners": ["log-replay", "constant-velocity"], "agents": ["log", "idm"], "batch_size": 64,
                     "shards": 2},
        # the kept cpu base (issue 19: a base competent on the demo's set); pretraining it here
        # would take the hour the demo does not have. The small synth-train set feeds the expert mix.
        "pretrain": {"preset": "cpu", "stride_steps": 10, "base_checkpoint": str(DEMO_BASE),
                     "scenarios": {"split": "synth-train", "num": 2, "workers": 2}},
        "rollout": {"shards": 2},
        "retrieve": {"max_candidates": 256},
        "lpl": {"epochs": 20, "max_steps": 300},
        "runner": {"task_runner": "processes", "workers": 2},
        "rocl": {"rounds": 3},
    },
    # the papers' budgets: hours on a workstation, a cluster with Dask
    "paper": {
        "scenarios": {"split": "synth-val", "num": None, "workers": 8},
        "evaluate": {"planners": ["pdm", "idm"], "agents": ["log", "idm"], "batch_size": 64, "shards": 32},
        "pretrain": {"preset": "paper", "epochs": 30, "batch_size": 256,
                     "scenarios": {"split": "synth-train", "num": 100, "workers": 8}},
        "runner": {"task_runner": "processes", "workers": 8},
        "rocl": {"rounds": 5},
    },
}

# METHOD.md §7: the baselines and ablations as values of the stage sections (applied after the
# preset, before the file and the overrides, so either can still change a field).
_NO_LPL = {"use_memory": False, "use_der": False, "use_expert_mix": False}
VARIANT_VALUES: dict[str, dict[str, Any]] = {
    "r2lpl": {"retrieve": {"mode": "r2"}},  # R²LPL full: R² targets, memory + DER, expert mix
    "r2lpl-no-expert": {"retrieve": {"mode": "r2"}, "lpl": {"use_expert_mix": False}},
    "r2-sft": {"retrieve": {"mode": "r2"}, "lpl": _NO_LPL},  # R² targets only: no memory, no DER, no expert mix
    "road-sft": {"retrieve": {"mode": "road"}, "lpl": _NO_LPL},  # the log re-anchored at rollout states
    # expert-log SFT: one round of fine-tuning on the expert states of the rounds' own scenario
    # set only (stage `expert-samples`); the round skips rollout, mining, retrieval and memory
    "expert-sft": {"lpl": {"expert_only": True}, "rocl": {"rounds": 1}},
}


def variant_values(name: str) -> dict[str, Any]:
    """The section values of a METHOD.md §7 variant."""
    if name not in VARIANT_VALUES:
        raise ConfigError(f"field 'rocl.variant': choose one of {', '.join(VARIANTS)}, got {name!r}")
    return copy.deepcopy(VARIANT_VALUES[name])


def preset_values(name: str) -> dict[str, Any]:
    if name not in PRESETS:
        raise ConfigError(f"preset {name!r}: choose one of {', '.join(PRESETS)}")
    return {"preset": name, **copy.deepcopy(_PRESET_VALUES[name])}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_file(path: pathlib.Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the config file ({e.strerror or e})") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'} ({first})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the config must be a mapping of sections, got {type(data).__name__}")
    return data


def parse_overrides(overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["evaluate.shards=8", "evaluate.planners=[idm]"]`` → nested dict (values as YAML)."""
    out: dict[str, Any] = {}
    for item in overrides:
        dotted, sep, raw = item.partition("=")
        if not sep or not dotted.strip():
            raise ConfigError(f"override {item!r}: write section.field=value")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            value = raw
        node = out
        parts = dotted.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p!r} is set twice")
        node[parts[-1]] = value
    return out


def _one_line(err: pydantic.ValidationError, source: str) -> str:
    e = err.errors()[0]
    field = ".".join(str(p) for p in e["loc"]) or "(top level)"
    msg = e["msg"]
    if e["type"] == "extra_forbidden":
        msg = "unknown field (check the spelling; see r2lpl.pipeline.config)"
    more = f" (and {len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    got = f", got {e['input']!r}" if e["type"] not in ("extra_forbidden", "missing") and not isinstance(
        e.get("input"), dict) else ""
    return f"{source}: field {field!r}: {msg}{got}{more}"


def load_config(path: str | os.PathLike | None = None, preset: str | None = None,
                overrides: list[str] | tuple[str, ...] = (), values: dict[str, Any] | None = None) -> RunConfig:
    """The resolved RunConfig: preset, then the file (and/or ``values``), then overrides.

    ``preset`` given here wins over a ``preset:`` key in the file, which wins over ``cpu``.
    """
    file_values: dict[str, Any] = {}
    source = "config"
    if path is not None:
        p = pathlib.Path(path)
        file_values = _read_file(p)
        source = str(p)
    if values:
        file_values = _merge(file_values, values)
    over = parse_overrides(list(overrides))
    name = preset or over.get("preset") or file_values.get("preset") or DEFAULT_PRESET
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"{source}: field 'preset': choose one of {', '.join(PRESETS)}, got {name!r}")
    base = preset_values(name)
    variant = (_dig_value(over, ("rocl", "variant")) or _dig_value(file_values, ("rocl", "variant"))
               or _dig_value(base, ("rocl", "variant")) or RoclConfig().variant)
    if isinstance(variant, str):  # not a string: validation names the field below
        base = _merge(base, variant_values(variant))
    merged = _merge(_merge(base, file_values), over)
    merged["preset"] = name
    try:
        return RunConfig.model_validate(merged)
    except pydantic.ValidationError as e:
        loc = e.errors()[0]["loc"]
        in_overrides = _dig(over, loc)
        raise ConfigError(_one_line(e, "--set override" if in_overrides else source)) from None


def _dig_value(d: dict, loc: tuple) -> Any:
    node: Any = d
    for p in loc:
        if not isinstance(node, dict) or p not in node:
            return None
        node = node[p]
    return node


def _dig(d: dict, loc: tuple) -> bool:
    node: Any = d
    for p in loc:
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return True


def check_inputs(cfg: RunConfig) -> None:
    """Refuse, in one line, a config whose input files are not there: before a run starts a
    server or writes anything (a missing set would otherwise fail only inside its stage)."""
    sets = [("scenarios.path", cfg.scenarios.path), ("pretrain.scenarios.path", cfg.pretrain.scenarios.path)]
    sets += [(f"rocl.splits.{i}.path", s.path) for i, s in enumerate(cfg.rocl.splits)]
    for field, path in sets:
        if path and not pathlib.Path(path).expanduser().is_dir():
            raise ConfigError(f"{field}: {path}: no such scenario set folder; give an existing "
                              f"FORMAT.md folder, or leave it unset to generate the split")
    ckpt = cfg.pretrain.base_checkpoint
    if ckpt and not pathlib.Path(ckpt).expanduser().is_file():
        raise ConfigError(f"pretrain.base_checkpoint: {ckpt}: no such file; give a checkpoint .pt "
                          f"(e.g. <store>/<run>/round=0/train/checkpoint.pt), or leave it unset to pretrain")


def config_json(cfg: RunConfig) -> dict[str, Any]:
    """The resolved config as stored with the run (catalog ``runs`` table)."""
    return cfg.model_dump(mode="json")
