"""The synthetic benchmark splits, built by the papers' recipes, and the training pool.

| split | per type | recipe |
|---|---|---|
| synth-val | `VAL_COUNTS` (<= 100, 1118 in all) | Val14-like: every type, imbalanced as Val14 is |
| synth-random | 20 | Test14-random: 20 random scenarios per type |
| synth-hard | 20 of 100 | Test14-hard: per type the 20 of 100 candidates ``pdm`` scores lowest on (NR, LQR) |
| synth-train | ``num`` (default 100) | the pretraining pool |

``num`` overrides the per-type count of any split (for synth-hard: keep ``num`` of 5 x ``num``
candidates). Seeds never collide across splits or split seeds: scenario seed =
S x 10^11 + split code x 10^10 + type index x 10^8 + index x 10^2 + attempt (S the split's
``seed``), and ids say split, type and index (``synth-val-changing_lane-00012``; with S != 0
``synth-val-s3-changing_lane-00012``). Benchmark splits draw their maps from the same three
cities (`layout_catalog` seeds 0, 1, 2) as nuPlan's splits share cities; no scenario seed is
shared with synth-train. Work is cut into fixed chunks (index blocks across the types, one
batch each) that worker processes run in any order: the set is byte-identical for any ``workers``.
"""

from __future__ import annotations

import collections
import dataclasses
import time
import typing
from typing import Callable, Literal

from r2lpl import parallel
from r2lpl.sim import metric_maps
from r2lpl.sim import types
from r2lpl.sim.synthetic import catalog as catalog_lib
from r2lpl.sim.synthetic import world

Split = Literal["synth-val", "synth-random", "synth-hard", "synth-train"]
SPLITS = typing.get_args(Split)
SPLIT_CODES = {"synth-train": 1, "synth-val": 2, "synth-random": 3, "synth-hard": 4}
CATALOG_SEEDS = (0, 1, 2)  # three "cities"
# Val14-like counts: the frequent urban types at 100, the rarer ones fewer (1118 in all)
VAL_COUNTS = {
    "starting_left_turn": 100, "starting_right_turn": 100,
    "starting_straight_traffic_light_intersection_traversal": 100, "stopping_with_lead": 100,
    "high_lateral_acceleration": 100, "high_magnitude_speed": 90, "low_magnitude_speed": 70,
    "traversing_pickup_dropoff": 80, "waiting_for_pedestrian_to_cross": 33, "behind_long_vehicle": 24,
    "stationary_in_traffic": 100, "near_multiple_vehicles": 100, "changing_lane": 61,
    "following_lane_with_lead": 60,
}
RANDOM_PER_TYPE = 20
HARD_KEEP, HARD_CANDIDATES = 20, 100
TRAIN_PER_TYPE = 100
HARD_PLANNER = world.BENCHMARK_PLANNER
CHUNK_SIZE = 28  # scenarios generated in one batch (the unit of parallel work)
MAX_INDEX = 10**6
assert sum(VAL_COUNTS.values()) == 1118 and set(VAL_COUNTS) == set(types.SCENARIO_TYPES)


@dataclasses.dataclass
class SplitReport:
    """What generating a split took: per type counts, attempts, rejections and discards."""

    split: str
    seed: int
    counts: dict[str, int]
    candidates: dict[str, int]
    attempts: dict[str, int]
    rejected: dict[str, int]  # draws whose tracks did not show the type (ghost or expert)
    discarded: dict[str, int]  # draws the expert could not drive (collision, off road, ...)
    redrawn: dict[str, int]  # draws the type's generator refused
    seconds: float = 0.0
    hard_scores: dict[str, list[float]] = dataclasses.field(default_factory=dict)  # kept candidates' pdm scores

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def per_type_counts(name: str, num: int | None = None) -> dict[str, int]:
    """Scenarios kept per type (for synth-hard: after selection)."""
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}: choose one of {', '.join(SPLITS)}")
    if num is not None:
        if num < 1:
            raise ValueError(f"--num must be at least 1, got {num}")
        return {t: int(num) for t in types.SCENARIO_TYPES}
    default = {"synth-val": VAL_COUNTS, "synth-random": RANDOM_PER_TYPE, "synth-hard": HARD_KEEP,
               "synth-train": TRAIN_PER_TYPE}[name]
    return dict(default) if isinstance(default, dict) else {t: default for t in types.SCENARIO_TYPES}


def candidate_counts(name: str, num: int | None = None) -> dict[str, int]:
    """Scenarios generated per type (synth-hard: HARD_CANDIDATES / HARD_KEEP times the kept)."""
    keep = per_type_counts(name, num)
    if name != "synth-hard":
        return keep
    return {t: k * HARD_CANDIDATES // HARD_KEEP for t, k in keep.items()}


def scenario_seed(split: str, seed: int, type_index: int, index: int, attempt: int) -> int:
    """The seed of one draw; disjoint across splits, split seeds, types, indices and attempts."""
    assert 0 <= index < MAX_INDEX and 0 <= attempt < 100 and 0 <= type_index < 100 and seed >= 0
    return ((((int(seed) * 10 + SPLIT_CODES[split]) * 100 + type_index) * MAX_INDEX + index) * 100) + attempt


def scenario_id(split: str, seed: int, scenario_type: str, index: int) -> str:
    middle = f"-s{seed}" if seed else ""
    return f"{split}{middle}-{scenario_type}-{index:05d}"


def _requests(split: str, seed: int, work: list[tuple[str, int]]) -> list[world.Request]:
    def seeds(t: int, i: int) -> Callable[[int], int]:
        return lambda a: scenario_seed(split, seed, t, i, a)

    return [world.Request(scenario_id(split, seed, k, i), k, split, seeds(types.SCENARIO_TYPES.index(k), i))
            for k, i in work]


@dataclasses.dataclass
class _ChunkResult:
    work: list[tuple[str, int]]  # (type, index) of each scenario
    scenarios: list[types.Scenario]
    outcomes: list[tuple[int, int, int, int]]  # (attempts, rejected, discarded, redrawn)
    scores: list[float] | None


def _run_chunk(split: str, seed: int, work: list[tuple[str, int]], catalog_seeds: tuple[int, ...],
               score_planner: str | None) -> _ChunkResult:
    """One fixed chunk of work (in a worker process or not), generated as one batch."""
    catalog = world.Catalog(catalog_seeds)
    outcomes = world.generate(_requests(split, seed, work), catalog)
    scenarios = [o.scenario for o in outcomes]
    scores = None
    if score_planner is not None:
        roads = [world.map_entry(*_entry_key(s)).road for s in scenarios]
        scores = [float(x) for x in world.score(scenarios, roads, score_planner)]
        for s, x in zip(scenarios, scores):
            s.metadata[f"{score_planner}_score_nr"] = round(x, 6)
    return _ChunkResult(work, scenarios, [(o.attempts, o.rejected, o.discarded, o.redrawn) for o in outcomes],
                        scores)


def _entry_key(s: types.Scenario) -> tuple[int, str]:
    return int(s.metadata["catalog_seed"]), s.metadata["map"]


def _chunks(counts: dict[str, int], chunk_size: int) -> list[list[tuple[str, int]]]:
    """Fixed batches of (type, index): index blocks across all types, ~chunk_size scenarios each
    (mixed types fill a batch; the cut depends on the counts only, never on the workers)."""
    out, index, top = [], 0, max(counts.values(), default=0)
    while index < top:
        active = [t for t in types.SCENARIO_TYPES if counts.get(t, 0) > index]
        block = max(1, chunk_size // len(active))
        out.append([(t, i) for i in range(index, index + block) for t in active if i < counts[t]])
        index += block
    return out


def build_maps(catalog_seeds: tuple[int, ...], workers: int = 1) -> None:
    """Every catalog map of the split as a RoadMap in this process (in parallel with workers > 1)."""
    keys = [(s, n) for s in catalog_seeds for n in catalog_lib.CATALOG_MAP_IDS if (s, n) not in world._ENTRIES]
    if workers > 1 and len(keys) > 1:
        entries = parallel.map_ordered(_build_entry, [(k,) for k in keys], min(workers, len(keys)))
        world._ENTRIES.update(zip(keys, entries))
    for key in keys:
        entry = world.map_entry(*key)
        metric_maps.metric_lane_grid(entry.road)  # lazily built caches, before workers fork
        metric_maps.metric_speed_limit(entry.road)


def _build_entry(key: tuple[int, str]):
    return world.map_entry(*key)


def generate_split_with_report(name: str, num: int | None = None, seed: int = 0, workers: int = 1,
                               on_progress: Callable[[int], None] | None = None, chunk_size: int = CHUNK_SIZE,
                               scenario_types: tuple[str, ...] | None = None,
                               catalog_seeds: tuple[int, ...] = CATALOG_SEEDS) -> tuple[types.ScenarioSet, SplitReport]:
    """The split as a ScenarioSet (only the maps it uses) and how generating it went.

    on_progress(n) is called as chunks of n candidate scenarios finish. scenario_types (a
    subset of the 14) and catalog_seeds (fewer cities) make small sets for tests.
    """
    t0 = time.perf_counter()
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    wanted = tuple(scenario_types or types.SCENARIO_TYPES)
    unknown = sorted(set(wanted) - set(types.SCENARIO_TYPES))
    if unknown:
        raise ValueError(f"unknown scenario types {unknown}")
    keep = {t: n for t, n in per_type_counts(name, num).items() if t in wanted}
    cand = {t: n for t, n in candidate_counts(name, num).items() if t in wanted}
    score_planner = HARD_PLANNER if name == "synth-hard" else None
    if workers > 1:  # built once before the workers fork; a single process builds what it uses
        build_maps(tuple(catalog_seeds), workers)
    chunks = _chunks(cand, chunk_size)
    args = [(name, seed, work, tuple(catalog_seeds), score_planner) for work in chunks]
    done = (lambda i: on_progress(len(chunks[i]))) if on_progress else None
    results: list[_ChunkResult] = parallel.map_ordered(_run_chunk, args, workers, on_done=done)
    report = SplitReport(name, seed, {}, dict(cand), *({t: 0 for t in wanted} for _ in range(4)))
    by_type: dict[str, list[tuple[int, types.Scenario, float | None]]] = collections.defaultdict(list)
    for r in results:
        for k, ((t, idx), s) in enumerate(zip(r.work, r.scenarios)):
            by_type[t].append((idx, s, None if r.scores is None else r.scores[k]))
            a, rej, dis, red = r.outcomes[k]
            report.attempts[t] += a
            report.rejected[t] += rej
            report.discarded[t] += dis
            report.redrawn[t] += red
    scenarios = []
    for t in wanted:
        rows = sorted(by_type[t], key=lambda x: x[0])
        if score_planner is not None:  # the lowest-scoring for pdm, ties by index
            rows = sorted(rows, key=lambda x: (x[2], x[0]))[:keep[t]]
            report.hard_scores[t] = [round(x[2], 4) for x in rows]
            rows = sorted(rows, key=lambda x: x[0])
        report.counts[t] = len(rows)
        scenarios += [s for _, s, _ in rows]
    used = sorted({s.map_id for s in scenarios})
    entries = {world.map_id_for(*_entry_key(s)): _entry_key(s) for s in scenarios}
    maps = {m: world.map_entry(*entries[m]).road.data for m in used}
    report.seconds = time.perf_counter() - t0
    return types.ScenarioSet(scenarios, maps), report


def generate_split(name: str, num: int | None = None, seed: int = 0, workers: int = 1,
                   **kw) -> types.ScenarioSet:
    """The split ``name`` (SPLITS) as a ScenarioSet; see the module docstring for the recipes
    (keywords as `generate_split_with_report`)."""
    return generate_split_with_report(name, num, seed, workers, **kw)[0]

