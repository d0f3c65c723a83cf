"""Evaluate a planner on a scenario set: batched closed loop, every metric, one row a scenario."""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import pathlib
from typing import Callable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from r2lpl import atomic, parallel
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import metrics as metrics_lib
from r2lpl.sim import registry
from r2lpl.sim import runner, types

DEFAULT_BATCH_SIZE = 64

# what the drive hit first at fault (metrics.first_at_fault_collision): null where nothing
FIRST_COLLISION_FIELDS = (("at_fault_collision_step", pa.int32()), ("at_fault_collision_type", pa.string()),
                          ("at_fault_collision_object", pa.string()))
METRICS_SCHEMA = pa.schema(
    [("scenario_id", pa.string()), ("scenario_type", pa.string()), ("score", pa.float64())]
    + [(name, pa.float64()) for name in metrics_lib.METRIC_NAMES] + list(FIRST_COLLISION_FIELDS)
)


@dataclasses.dataclass(frozen=True)
class EvaluationResult:
    """Per-scenario metric rows (METRICS_SCHEMA) and the benchmark summary."""

    table: pa.Table
    summary: dict

    def write(self, out_dir: str | os.PathLike) -> pathlib.Path:
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        atomic.write_via(out / "metrics.parquet", lambda tmp: pq.write_table(self.table, tmp))
        atomic.write_text(out / "summary.json", json.dumps(self.summary, indent=2, sort_keys=True) + "\n")
        return out


_ROAD_MAPS: dict[str, maps_lib.RoadMap] = {}  # per process: maps are built once


def road_maps_for(scenario_set: types.ScenarioSet) -> dict[str, maps_lib.RoadMap]:
    """RoadMap per map_id of the set, cached for the life of the process."""
    for map_id, data in scenario_set.maps.items():
        if map_id not in _ROAD_MAPS or _ROAD_MAPS[map_id].data is not data:
            _ROAD_MAPS[map_id] = maps_lib.RoadMap(data)
    return {k: _ROAD_MAPS[k] for k in scenario_set.maps}


def metric_rows(results: Sequence[runner.SimulationResult]) -> pa.Table:
    cols: dict[str, list] = {f.name: [] for f in METRICS_SCHEMA}
    for res in results:
        m = res.metrics
        cols["scenario_id"] += res.batch.scenario_ids
        cols["scenario_type"] += [s.scenario_type for s in res.batch.scenarios]
        cols["score"] += m.score.tolist()
        for name in metrics_lib.METRIC_NAMES:
            cols[name] += m.values[name].tolist()
        for name, values in first_collision_columns(res).items():
            cols[name] += values
    return pa.table(cols, schema=METRICS_SCHEMA)


def first_collision_columns(res: runner.SimulationResult) -> dict[str, list]:
    """FIRST_COLLISION_FIELDS of a simulated batch, a value per row: the step (from the
    scenario's start), the class and the object of its first at-fault collision; None where none."""
    first = metrics_lib.first_at_fault_collision(res.metrics.signals)
    rows = range(res.batch.size)
    step = [int(first.step[b] - res.batch.offset[b]) if first.happened[b] else None for b in rows]
    return dict(zip([name for name, _ in FIRST_COLLISION_FIELDS],
                    (step, [first.kind_name(b) for b in rows], [first.category_name(b) for b in rows])))


def summarise(table: pa.Table) -> dict:
    """Benchmark score = mean per-scenario score × 100; per-metric and per-type means; the drives
    per object first hit at fault."""
    score = table.column("score").to_numpy()
    out = {
        "score": float(score.mean() * 100) if len(score) else float("nan"),
        "num_scenarios": int(table.num_rows),
        "metrics": {n: float(table.column(n).to_numpy().mean()) for n in metrics_lib.METRIC_NAMES},
    }
    if "at_fault_collision_object" in table.column_names:  # what the drives hit first at fault: object -> drives
        hit = collections.Counter(o for o in table.column("at_fault_collision_object").to_pylist() if o is not None)
        out["at_fault_collision_objects"] = dict(sorted(hit.items()))
    types_col = np.array(table.column("scenario_type").to_pylist())
    out["by_type"] = {
        t: {"score": float(score[types_col == t].mean() * 100), "num_scenarios": int((types_col == t).sum())}
        for t in sorted(set(types_col.tolist()))
    }
    return out


def _simulate_chunk(scenarios: list[types.Scenario], maps: dict[str, types.MapData],
                    planner_name: str, cfg: runner.SimConfig, mcap_dir: str | None = None) -> pa.Table:
    road_maps = road_maps_for(types.ScenarioSet(scenarios, maps))
    planner = registry.make_planner(planner_name)
    res = runner.simulate(runner.make_batch(scenarios, road_maps), planner, cfg)
    if mcap_dir is not None:  # written here, inside the worker: results never cross processes
        from r2lpl.sim import mcap_export

        mcap_export.write_drive_logs(res, mcap_dir, metadata={
            "planner": planner_name, "controller": cfg.controller, "agents": cfg.agents})
    return metric_rows([res])


def evaluate_set(scenario_set: types.ScenarioSet, planner_name: str,
                 cfg: runner.SimConfig = runner.SimConfig(), batch_size: int = DEFAULT_BATCH_SIZE,
                 workers: int = 1, on_batch: Callable[[int], None] | None = None,
                 mcap_dir: str | os.PathLike | None = None) -> EvaluationResult:
    """Simulate every scenario of the set with one planner; rows come back in the set's order.

    Batches are formed per map so that one batch shares one RoadMap. With ``workers > 1``
    batches run in worker processes. With ``mcap_dir`` every scenario's drive (plans
    recorded) is written there as ``<scenario_id>.mcap`` (sim.mcap_export).
    """
    registry.make_planner(planner_name)  # fail fast on a bad name, before any work
    if mcap_dir is not None:
        mcap_dir = str(mcap_dir)
        cfg = dataclasses.replace(cfg, record_plans=True)
    chunks = runner.batches_by_map(scenario_set.scenarios, batch_size)
    jobs = [(c, {c[0].map_id: scenario_set.maps[c[0].map_id]}, planner_name, cfg, mcap_dir) for c in chunks]
    done = (lambda i: on_batch(len(chunks[i]))) if on_batch else None
    tables: list[pa.Table] = parallel.map_ordered(_simulate_chunk, jobs, workers, on_done=done)
    table = pa.concat_tables(tables) if tables else METRICS_SCHEMA.empty_table()
    order = {s.scenario_id: i for i, s in enumerate(scenario_set.scenarios)}
    idx = np.argsort([order[x] for x in table.column("scenario_id").to_pylist()], kind="stable")
    table = table.take(pa.array(idx))
    return EvaluationResult(table, summarise(table))
