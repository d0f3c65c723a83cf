"""Stage `scenarios`: the scenario set of a run, generated (seeded) or copied into the store.

The set lives at ``<run>/round=0/scenarios/<set name>/`` as the FORMAT.md Parquet files,
each registered in the catalog; later stages read it from there (for several machines the
store must be a shared path) and key on `ScenarioSetRef.sha256`.
"""

from __future__ import annotations

import functools
import os
import posixpath

import pydantic
from prefect import task
from prefect.cache_policies import NO_CACHE

from r2lpl import configs
from r2lpl.sim import format as fmt
from r2lpl.sim import types
from r2lpl.sim.synthetic import splits
from r2lpl.tasks import common
from r2lpl.tasks import scenarios as scenarios_lib

STAGE = "scenarios"
SCENARIOS_ROUND = 0  # sets belong to the run, not to a round


class ScenarioSetRef(pydantic.BaseModel):
    """A scenario set in the store: its folder, files, and one hash over them."""

    model_config = pydantic.ConfigDict(frozen=True)

    name: str
    folder: str  # relative to the store root
    files: tuple[common.ArtifactRef, ...]
    num_scenarios: int

    @property
    def sha256(self) -> str:
        return common.digest(f"{posixpath.basename(f.rel_path)}:{f.sha256}" for f in self.files)


def build_set(cfg: scenarios_lib.ScenariosConfig) -> types.ScenarioSet:
    """The set the section asks for: a folder read (and validated), or a synthetic split."""
    if cfg.path:
        return fmt.read_scenario_set(cfg.path)[0]
    return splits.generate_split(cfg.split, num=cfg.num, seed=cfg.seed, workers=cfg.workers,
                                 scenario_types=tuple(cfg.scenario_types) if cfg.scenario_types else None,
                                 catalog_seeds=tuple(cfg.catalog_seeds))


def _source_hashes(cfg: scenarios_lib.ScenariosConfig) -> list[str]:
    """A copied-in folder is an input: its files' hashes go into the key."""
    if not cfg.path:
        return []
    import hashlib

    out = []
    for name in sorted(fmt.FILES):
        p = os.path.join(cfg.path, name)
        if os.path.exists(p):
            with open(p, "rb") as f:
                out.append(f"{name}:{hashlib.file_digest(f, 'sha256').hexdigest()}")
    return out


def make_scenarios(root: str, run: str, cfg: scenarios_lib.ScenariosConfig) -> ScenarioSetRef:
    """Resume-or-build the set, write it into the store and register every file."""
    st, cat = common.open_store(root)
    # the stage folder of the store layout, then one folder per set (FORMAT.md files inside)
    folder = posixpath.join(posixpath.dirname(st.artifact_path(run, SCENARIOS_ROUND, STAGE, "set")), cfg.set_name)

    def compute(key: str) -> list[common.ArtifactRef]:
        scenario_set = build_set(cfg)
        fmt.write_scenario_set(scenario_set, st.abspath(folder))  # atomic per file (tmp, fsync, rename)
        refs = []
        for name in sorted(os.listdir(st.abspath(folder))):
            if name in fmt.FILES:
                rel = posixpath.join(folder, name)
                rows = _rows(st.abspath(rel))
                refs.append(common.register(cat, run=run, round_=SCENARIOS_ROUND, stage=STAGE, shard=cfg.set_name,
                                            name=name.removesuffix(".parquet"),
                                            file=common.file_of(st, rel, rows), key=key))
        return refs

    res = common.run_stage(root, run=run, round_=SCENARIOS_ROUND, stage=STAGE, section=configs.key_section(cfg),
                           inputs=_source_hashes(cfg), compute=compute, shard=cfg.set_name,
                           label=f"scenarios {cfg.set_name}")
    files = tuple(sorted(res.files, key=lambda f: f.rel_path))
    scen = next(f for f in files if f.rel_path.endswith("/scenarios.parquet"))
    return ScenarioSetRef(name=cfg.set_name, folder=posixpath.dirname(scen.rel_path), files=files,
                          num_scenarios=int(scen.rows or 0))


def _rows(path: str) -> int:
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).metadata.num_rows


@functools.lru_cache(maxsize=2)
def _read(abs_folder: str, sha256: str) -> types.ScenarioSet:
    return fmt.read_scenario_set(abs_folder)[0]


def load_set(root: str, ref: ScenarioSetRef, scenario_ids: list[str] | None = None) -> types.ScenarioSet:
    """The set (or the listed scenarios of it, with only the maps they use), read once per process."""
    st, _ = common.open_store(root)
    full = _read(st.abspath(ref.folder), ref.sha256)
    if scenario_ids is None:
        return full
    wanted = set(scenario_ids)
    chosen = [s for s in full.scenarios if s.scenario_id in wanted]
    missing = wanted - {s.scenario_id for s in chosen}
    assert not missing, f"{ref.folder}: scenarios {sorted(missing)[:3]} are not in the set"
    return types.ScenarioSet(chosen, {m: full.maps[m] for m in sorted({s.map_id for s in chosen})})


def scenario_index(root: str, ref: ScenarioSetRef) -> list[tuple[str, str]]:
    """(map_id, scenario_id) of every scenario, read from scenarios.parquet alone."""
    import pyarrow.parquet as pq

    st, _ = common.open_store(root)
    t = pq.read_table(st.abspath(posixpath.join(ref.folder, "scenarios.parquet")), columns=["map_id", "scenario_id"])
    return list(zip(t.column("map_id").to_pylist(), t.column("scenario_id").to_pylist()))


@task(name="scenarios", cache_policy=NO_CACHE, task_run_name="scenarios-{cfg.set_name}")
def scenarios_task(root: str, run: str, cfg: scenarios_lib.ScenariosConfig) -> ScenarioSetRef:
    """Make (or find) the run's scenario set."""
    return make_scenarios(root, run, cfg)


@task(name="plan-shards", cache_policy=NO_CACHE)
def plan_shards_task(root: str, scen: ScenarioSetRef, count: int) -> list[common.Shard]:
    """Cut the set into deterministic shards."""
    return common.plan_shards(scenario_index(root, scen), count)
