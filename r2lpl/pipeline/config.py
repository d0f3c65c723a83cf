"""Run configuration: one pydantic `RunConfig` with a section per stage, presets tiny/cpu/paper.

Each section *is* its stage's config type, defined once beside the rule it configures
(`r2lpl.configs`): ``retrieve`` is `tasks.retrieve.RetrievalConfig`, ``memory``
`tasks.memory.MemoryConfig`, ``lpl`` `model.lpl.LPLConfig`, ... Their defaults, bounds and
descriptions are the sections' (`r2lpl config` prints them; docs/config.md lists them).

Resolution order (later wins): the preset (``cpu`` unless the file or the caller names
another), the YAML/JSON file, then ``section.field=value`` overrides (values parsed as YAML).
A bad file or field is refused with one line naming the file and the field
(`ConfigError`). The resolved config (``RunConfig.model_dump(mode="json")``) is what the
catalog's ``runs`` table stores and what stage keys hash (each stage its own section).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import os
import pathlib
from typing import Annotated, Any, ClassVar, Literal, Optional

import pydantic
import yaml

from r2lpl import configs
from r2lpl.model import lpl as lpl_lib
from r2lpl.tasks import evaluate as evaluate_task
from r2lpl.tasks import memory as memory_lib
from r2lpl.tasks import mine as mine_lib
from r2lpl.tasks import pretrain as pretrain_task
from r2lpl.tasks import retrieve as retrieve_lib
from r2lpl.tasks import rollout as rollout_lib
from r2lpl.tasks import scenarios as scenarios_lib

PRESETS = ("tiny", "cpu", "paper", "demo")
# The `cpu` base `make demo` starts from (bases/README.md: the `r2lpl pretrain` command that made it)
DEMO_BASE = pathlib.Path(__file__).resolve().parent / "bases" / "cpu-base.pt"
DEFAULT_PRESET = "cpu"
TaskRunnerName = Literal["threads", "processes", "dask"]


class ConfigError(ValueError):
    """A configuration a user wrote that cannot be used; the message is one line."""


@configs.stage_config
class RunnerConfig:
    """Where tasks run: threads, worker processes, or a Dask cluster (local, or an address)."""
    label: ClassVar[str] = "runner"

    task_runner: Annotated[TaskRunnerName, configs.field("threads | processes | dask")] = "processes"
    workers: Annotated[int, configs.field("worker threads, processes or Dask workers", ge=1)] = 2
    dask_address: Annotated[Optional[str], configs.field("tcp://host:port of an existing Dask scheduler")] = None
    not_keyed: ClassVar[tuple[str, ...]] = ("task_runner", "workers", "dask_address")

    def __post_init__(self) -> None:
        if self.dask_address is not None and "://" not in self.dask_address:
            raise ValueError(f"{self.dask_address!r} is not a scheduler address: use tcp://HOST:PORT")


# METHOD.md §7: the baselines and ablations, each as the values it sets in the stage sections
# (applied after the preset, before the file and the overrides, so either can still change a
# field). The one table of variants: `Variant` (the config's choices, the CLI's) derives from it.
_NO_LPL = {"use_memory": False, "use_der": False, "use_expert_mix": False}
VARIANTS: dict[str, dict[str, Any]] = {
    "r2lpl": {"retrieve": {"mode": "r2"}},  # R²LPL full: R² targets, memory + DER, expert mix
    "r2lpl-no-expert": {"retrieve": {"mode": "r2"}, "lpl": {"use_expert_mix": False}},
    "r2-sft": {"retrieve": {"mode": "r2"}, "lpl": _NO_LPL},  # R² targets only: no memory, no DER, no expert mix
    "road-sft": {"retrieve": {"mode": "road"}, "lpl": _NO_LPL},  # the log re-anchored at rollout states
    # expert-log SFT: one round of fine-tuning on the expert states of the rounds' own scenario
    # set only (stage `expert-samples`); the round skips rollout, mining, retrieval and memory
    "expert-sft": {"lpl": {"expert_only": True}, "rocl": {"rounds": 1}},
}
Variant = Literal[tuple(VARIANTS)]  # type: ignore[valid-type]


@configs.stage_config
class RoclConfig:
    """ROCL rounds (METHOD.md §6-7): how many, which variant of the method, what is evaluated.

    The rounds roll out on the run's scenario set (section ``scenarios``); after each round the
    new policy is evaluated (closed loop, ``evaluate.agents`` protocols) on that set and on every
    set of ``splits``. ``variant`` picks METHOD.md §7's baselines and ablations: it sets fields
    of the rollout/mine/retrieve/lpl/memory sections (VARIANTS), which a file or an override
    may still change.
    """
    label: ClassVar[str] = "rocl"

    rounds: Annotated[int, configs.field("R of the `loop` deployment (the paper: 5)", ge=1)] = 5
    variant: Annotated[Variant, configs.field("METHOD.md §7 variant: the section values of VARIANTS")] = "r2lpl"
    splits: Annotated[list[scenarios_lib.ScenariosConfig], configs.field(
        "sets evaluated every round besides the rounds' own set")] = dataclasses.field(default_factory=list)
    expert_planner: Annotated[str, configs.field("the logged expert: the round curve's dashed line")] = "log-replay"
    reference_planners: Annotated[list[str], configs.field(
        "other named planners scored beside pi_0 in round 0 (e.g. constant-velocity)")] = dataclasses.field(
        default_factory=list)
    evaluate_base: Annotated[bool, configs.field(
        "round 1 also evaluates pi_0 and the expert (stored as round 0)")] = True


class RunConfig(pydantic.BaseModel):
    """Everything one run needs, by stage: each section is the stage's own config type."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    preset: Literal["tiny", "cpu", "paper", "demo"] = DEFAULT_PRESET
    scenarios: scenarios_lib.ScenariosConfig = scenarios_lib.ScenariosConfig()
    evaluate: evaluate_task.EvaluateConfig = evaluate_task.EvaluateConfig()
    pretrain: pretrain_task.PretrainConfig = pretrain_task.PretrainConfig()
    lpl: lpl_lib.LPLConfig = lpl_lib.LPLConfig()
    memory: memory_lib.MemoryConfig = memory_lib.MemoryConfig()
    runner: RunnerConfig = RunnerConfig()
    rocl: RoclConfig = RoclConfig()
    rollout: rollout_lib.RolloutConfig = rollout_lib.RolloutConfig()
    mine: mine_lib.MiningConfig = mine_lib.MiningConfig()
    retrieve: retrieve_lib.RetrievalConfig = retrieve_lib.RetrievalConfig()


SECTIONS: dict[str, type] = {name: f.annotation for name, f in RunConfig.model_fields.items() if name != "preset"}


# The rules of the rounds the cpu and demo presets take (README, "Probe C with plan consistency
# over five rounds"): no targets at far states, the expert mix at full weight, and of near-equal
# corrections the one closest to the policy's own plan. From the row-4 base on the whole
# synth-hard they gave 68.1 -> 76.2 NR and 65.9 -> 70.1 R in five rounds, never below the base
# there, against 70.2 / 66.5 without plan consistency and 69.5 / 62.6 with METHOD.md's; from the
# kept row-5 base 70.6 -> 81.4 NR and 72.0 -> 80.5 R ("Five rounds from the kept base"). lambda_E
# = 2 was measured over five rounds and not taken (77.9 / 73.3 at round 5; "lambda_E = 2 over five
# rounds"). The field defaults (and the tiny and paper presets) stay METHOD.md's.
ROUND_RULES: dict[str, dict[str, Any]] = {
    "retrieve": {"classes": ["near", "recoverable"], "plan_weight": 0.1},
    "lpl": {"expert_mix_ratio": 1.0, "lambda_e": 1.0},
}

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
        "pretrain": {"preset": "cpu", "epochs": 10, "batch_size": 64,
                     "scenarios": {"split": "synth-train", "num": 8, "workers": 2}},
        # 6-13 steps/s (batch 24 + memory batch 24, cpu planner) measured on a loaded 2-core machine:
        # the step cap bounds a round at ~1.5-3 min (20 epochs of a few hundred targets fit under it)
        "retrieve": ROUND_RULES["retrieve"],
        "lpl": {**ROUND_RULES["lpl"], "epochs": 20, "max_steps": 1000},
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
        "evaluate": {"planners": ["log-replay"], "agents": ["log", "idm"], "batch_size": 64, "shards": 2},
        # the kept cpu base (issue 19: a base competent on the demo's set); pretraining it here
        # would take the hour the demo does not have. The small synth-train set feeds the expert mix.
        "pretrain": {"preset": "cpu", "stride_steps": 10, "base_checkpoint": str(DEMO_BASE),
                     "scenarios": {"split": "synth-train", "num": 2, "workers": 2}},
        "rollout": {"shards": 2},
        "retrieve": {**ROUND_RULES["retrieve"], "max_candidates": 256},
        "lpl": {**ROUND_RULES["lpl"], "epochs": 20, "max_steps": 300},
        "runner": {"task_runner": "processes", "workers": 2},
        "rocl": {"rounds": 3, "reference_planners": ["constant-velocity"]},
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

def variant_values(name: str) -> dict[str, Any]:
    """The section values of a METHOD.md §7 variant."""
    if name not in VARIANTS:
        raise ConfigError(f"field 'rocl.variant': unknown variant {name!r}: choose one of {', '.join(VARIANTS)}")
    return copy.deepcopy(VARIANTS[name])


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


_NO_INPUT = ("extra_forbidden", "unexpected_keyword_argument", "missing")


def _one_line(err: pydantic.ValidationError, source: str) -> str:
    e = err.errors()[0]
    field = ".".join(str(p) for p in e["loc"]) or "(top level)"
    msg = e["msg"]
    if e["type"] in ("extra_forbidden", "unexpected_keyword_argument"):
        msg = "unknown field (check the spelling; see r2lpl.pipeline.config)"
    more = f" (and {len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    got = f", got {e['input']!r}" if e["type"] not in _NO_INPUT and not isinstance(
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


_ABSENT = object()


def _dig_value(d: dict, loc: tuple, absent: Any = None) -> Any:
    """The value at path ``loc`` of nested dicts, ``absent`` where the path is not there."""
    node: Any = d
    for p in loc:
        if not isinstance(node, dict) or p not in node:
            return absent
        node = node[p]
    return node


def _dig(d: dict, loc: tuple) -> bool:
    return _dig_value(d, loc, _ABSENT) is not _ABSENT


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


def section_of(name: str, stored: dict[str, Any] | None) -> Any:
    """Section ``name`` of a stored run config (`config_json`), as its config type; fields the
    stored JSON lacks take their defaults."""
    return pydantic.TypeAdapter(SECTIONS[name]).validate_python(stored or {})


def section_from(name: str, values: dict[str, Any], overrides: list[str] | tuple[str, ...], source: str) -> Any:
    """Section ``name`` (its config type) from ``values``, then ``field=value`` overrides (YAML
    values, as ``--set section.field=value`` without the section); a bad or unknown field is
    refused in one line naming ``source`` and the field (`ConfigError`), as in a run config."""
    over = parse_overrides(list(overrides))
    try:
        return getattr(_section_model(name).model_validate({name: _merge(values, over)}), name)
    except pydantic.ValidationError as e:
        raise ConfigError(_one_line(e, source)) from None


@functools.lru_cache(maxsize=None)
def _section_model(name: str) -> type[pydantic.BaseModel]:
    # a model of the one section, with RunConfig's rules (an unknown field is an error)
    return pydantic.create_model(f"{name}_section", __config__=RunConfig.model_config, **{name: (SECTIONS[name], ...)})


def fields_of(cls: type) -> list[tuple[str, str, Any, str]]:
    """(field, type, default, description) of a section's config type (`configs.describe`)."""
    return configs.describe(cls)


def markdown() -> str:
    """docs/config.md: every section of RunConfig as a table of its fields (`r2lpl config --markdown`)."""
    out = ["# Run config", "",
           "Generated by `r2lpl config --markdown` from the config types themselves (each defined once,",
           "beside its stage's rule); set a field with a YAML/JSON file or `--set section.field=value`.", ""]
    for name, cls in SECTIONS.items():
        doc = (cls.__doc__ or "").strip().splitlines()[0]
        out += [f"## `{name}` — `{cls.__module__}.{cls.__name__}`", "", doc, "",
                "| field | type | default | description |", "|---|---|---|---|"]
        for field, type_, default, text in fields_of(cls):
            cell = lambda v: str(v).replace("|", "\\|")  # noqa: E731
            out.append(f"| `{field}` | {cell(type_)} | `{cell(repr(default))}` | {cell(text)} |")
        out.append("")
    return "\n".join(out)
