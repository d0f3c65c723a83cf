"""From a seed to a scenario: traffic, the privileged expert's drive, re-simulation, checks.

`generate(requests, catalog)` makes one scenario per request, in batches (every stage is
array code over the batch):

1. plan     — the type's generator draws a map, the ego's start and the traffic (`Plan`);
2. traffic  — the traffic is simulated for all steps without the ego (a ghost times the
              events that involve it) (`traffic.simulate`);
3. expert   — the privileged expert (`expert`: PDM-Closed seeing the objects' logged
              futures) drives from step 0 of a draft scenario with the LQR controller,
              objects replaying that traffic (`runner.simulate`, agents ``log``);
4. react    — the traffic again with the expert's drive visible: vehicles that the ego
              would lead or meet at a conflict (and whoever follows them) are re-simulated,
              so no log ignores the ego (`traffic.simulate` second pass);
5. check    — the scenario (current step 20: the first 2 s of the drive are history) must
              show its type, computed from the tracks (`situations.check`), and the expert's
              log, replayed by the LQR controller (`CHECK_REPLAY`), must drive without an
              at-fault collision, off the road, against traffic or without progress.
A failed check draws again with the request's next seed (counted: ``rejected`` for the
situation, ``discarded`` for the expert); no scenario is ever emitted unchecked.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import numpy as np

from r2lpl.sim import maps as maps_lib
from r2lpl.sim import planners as planners_lib
from r2lpl.sim import runner, types
from r2lpl.sim.synthetic import catalog as catalog_lib
from r2lpl.sim.synthetic import expert, scenario_types, situations
from r2lpl.sim.synthetic import junction_types, lane_change_types, road_types  # noqa: F401  (they register their scenario types)
from r2lpl.sim.synthetic import traffic as traffic_lib

CURRENT_STEP = 20  # 2 s of history at 0.1 s (METRICS.md)
EXPERT_PLANNER = expert.EXPERT_PLANNER
BENCHMARK_PLANNER = "pdm"
MAX_ATTEMPTS = 60
SPECULATIVE_DRAWS = 4  # at most this many draws at once for a request that failed before
# Step 5's replay of the expert's log: log replay as it was when the splits were made, its plan
# starting at +0.1 s so that the tracker's reference now is the simulated ego's own pose. The
# benchmark's ``log-replay`` now starts at the logged pose (the devkit's LogFuturePlanner), which
# tracks the log more closely; checking with it would keep some draws this check discards and
# change every split. `expert_score_nr` in the metadata is this replay's score.
CHECK_REPLAY: Callable[[], planners_lib.Planner] = functools.partial(planners_lib.LogReplayPlanner,
                                                                     logged_pose_now=False)
KEEP_RADIUS_M = 100.0  # [m] objects never this close to the ego are left out of the scenario
LIGHT_RADIUS_M = 150.0  # [m] lights of junctions this close to the ego's drive are written
GENERATOR = "r2lpl.synthetic/1"


# ------------------------------------------------------------------------------ maps


_ENTRIES: dict[tuple[int, str], scenario_types.MapEntry] = {}


def map_id_for(catalog_seed: int, name: str) -> str:
    return f"c{catalog_seed}-{name}"


def map_entry(catalog_seed: int, name: str) -> scenario_types.MapEntry:
    """A catalog map renamed ``c{seed}-{name}`` with its RoadMap, built once per process."""
    key = (int(catalog_seed), name)
    if key not in _ENTRIES:
        layout = catalog_lib.layout_catalog(int(catalog_seed), names=[name])[name]
        map_id = map_id_for(catalog_seed, name)
        data = types.MapData(map_id, layout.map.lanes, layout.map.areas)
        layout = dataclasses.replace(layout, map=data)
        _ENTRIES[key] = scenario_types.MapEntry(map_id, name, layout, maps_lib.RoadMap(data))
    return _ENTRIES[key]


class Catalog:
    """The maps one split draws from: the layout catalogs of a few seeds ("cities")."""

    def __init__(self, catalog_seeds: tuple[int, ...]):
        self.seeds = tuple(int(s) for s in catalog_seeds)

    def pick(self, rng: np.random.Generator, names: tuple[str, ...]) -> scenario_types.MapEntry:
        seed = self.seeds[int(rng.integers(len(self.seeds)))]
        return map_entry(seed, names[int(rng.integers(len(names)))])

    def build_all(self, names: tuple[str, ...]) -> None:
        for seed in self.seeds:
            for name in names:
                map_entry(seed, name)


# ------------------------------------------------------------------------------ requests


@dataclasses.dataclass(frozen=True)
class Request:
    """One scenario to make: its id, type, split and seed for each attempt."""

    scenario_id: str
    scenario_type: str
    split: str
    seed_of_attempt: Callable[[int], int]


@dataclasses.dataclass
class Outcome:
    scenario: types.Scenario | None
    attempts: int
    rejected: int  # draws whose tracks did not show the type
    discarded: int  # draws the expert could not drive
    redrawn: int  # draws the generator itself refused
    reasons: list[str] = dataclasses.field(default_factory=list)


def generate(requests: list[Request], catalog: Catalog, max_attempts: int = MAX_ATTEMPTS) -> list[Outcome]:
    """One checked scenario per request (batched); raises if a request runs out of attempts.

    A request keeps its first draw, in attempt order, that passes every check. After a failure
    it tries several draws at once (up to SPECULATIVE_DRAWS: fewer, fuller batches); draws
    beyond the kept one are not counted, so outcomes are those of drawing one at a time.
    """
    build = scenario_types.builders()
    events: list[dict[int, tuple[str, str]]] = [{} for _ in requests]  # attempt -> (kind, reason)
    kept: dict[int, tuple[int, types.Scenario]] = {}
    next_attempt = [0] * len(requests)
    todo, rounds = list(range(len(requests))), 0
    while todo:
        tries = 1 if rounds == 0 else min(SPECULATIVE_DRAWS, 2 ** rounds)
        plans, seeds, idx, attempt = [], [], [], []
        for i in todo:
            for _ in range(tries):
                while True:
                    r, a = requests[i], next_attempt[i]
                    if a >= max_attempts:
                        raise RuntimeError(f"{r.scenario_id}: no valid {r.scenario_type} scenario in {max_attempts} "
                                           f"draws (reasons: {[v[1] for v in events[i].values()][-5:]})")
                    next_attempt[i] += 1
                    try:
                        plan = build[r.scenario_type](np.random.default_rng(r.seed_of_attempt(a)), catalog)
                    except scenario_types.Redraw as e:
                        events[i][a] = ("redrawn", str(e))
                        continue
                    plans.append(plan), seeds.append(r.seed_of_attempt(a)), idx.append(i), attempt.append(a)
                    break
        scenarios, verdicts = make_scenarios(plans, [requests[i] for i in idx], seeds)
        for k, i in enumerate(idx):
            events[i][attempt[k]] = verdicts[k]
            if verdicts[k][0] == "ok" and (i not in kept or attempt[k] < kept[i][0]):
                kept[i] = (attempt[k], scenarios[k])
        # a request is done once some draw passed and every earlier one failed (all are drawn)
        todo = [i for i in todo if i not in kept]
        rounds += 1
    out = []
    for i in range(len(requests)):
        a_kept, scen = kept[i]
        before = [events[i][a] for a in range(a_kept)]
        count = lambda kind: sum(1 for k, _ in before if k == kind)  # noqa: E731
        out.append(Outcome(scen, a_kept + 1, count("rejected"), count("discarded"), count("redrawn"),
                           [f"{k}: {w}" for k, w in before]))
    return out


def make_scenarios(plans: list[scenario_types.Plan], requests: list[Request], seeds: list[int]
                   ) -> tuple[list[types.Scenario | None], list[tuple[str, str]]]:
    """Steps 2-5 for a batch of plans: the scenarios (None where the ghost already failed the
    type) and each one's verdict (kind, reason)."""
    first = traffic_lib.simulate([p.world for p in plans])
    # the ghost's drive predicts the expert's: draws whose ghost does not show the type are
    # redrawn before the (costly) expert drives
    verdicts: list[tuple[str, str]] = [("ok", "")] * len(plans)
    for i, (p, r, s, log) in enumerate(zip(plans, requests, seeds, first)):
        ok, why = situations.check(_scenario(p, r, s, log, log.ghost, CURRENT_STEP), p.entry.road)
        if not ok:
            verdicts[i] = ("rejected", f"ghost: {why}")
    go = [i for i, v in enumerate(verdicts) if v[0] == "ok"]
    finals: list[types.Scenario | None] = [None] * len(plans)
    if not go:
        return finals, verdicts
    plans_go = [plans[i] for i in go]
    drafts = [_scenario(plans[i], requests[i], seeds[i], first[i], first[i].ghost, current_step=0) for i in go]
    drives = drive_expert(plans_go, drafts)
    second = traffic_lib.simulate([p.world for p in plans_go], ego_drives=drives, records=[first[i].record for i in go])
    for k, i in enumerate(go):
        finals[i] = _scenario(plans[i], requests[i], seeds[i], second[k], drives[k], CURRENT_STEP)
        ok, why = situations.check(finals[i], plans[i].entry.road)
        verdicts[i] = ("ok", "") if ok else ("rejected", why)
    check = [i for i, v in enumerate(verdicts) if v[0] == "ok"]
    if check:
        res = simulate_planner([finals[i] for i in check], [plans[i].entry.road for i in check], CHECK_REPLAY)
        for k, i in enumerate(check):
            values = {n: float(res.metrics.values[n][k]) for n in ("no_ego_at_fault_collisions",
                      "drivable_area_compliance", "driving_direction_compliance", "ego_is_making_progress")}
            failed = [n for n, v in values.items() if v < 1.0]
            finals[i].metadata["expert_score_nr"] = round(float(res.metrics.score[k]), 6)
            if failed:
                verdicts[i] = ("discarded", ",".join(failed))
    return finals, verdicts


def simulate_planner(scenarios: list[types.Scenario], roads: list[maps_lib.RoadMap],
                     planner: str | Callable[[], planners_lib.Planner],
                     agents: str = "log") -> runner.SimulationResult:
    """Closed loop (LQR) of one planner (a registered name, or a factory) over scenarios whose
    RoadMaps are given."""
    road_maps = {r.map_id: r for r in roads}
    built = expert.make_planner(planner) if isinstance(planner, str) else planner()
    return runner.simulate(runner.make_batch(scenarios, road_maps), built,
                           runner.SimConfig(controller="lqr", agents=agents))


def drive_expert(plans: list[scenario_types.Plan], drafts: list[types.Scenario]) -> list[types.Trajectory]:
    """The expert's closed-loop drive (1, T) of each draft, from step 0, along its path."""
    road_maps = {p.entry.map_id: p.entry.road for p in plans}
    batch = runner.make_batch(drafts, road_maps)
    routes = [p.expert_reference if p.expert_reference is not None else r for p, r in zip(plans, batch.routes)]
    batch = dataclasses.replace(batch, routes=routes)
    res = runner.simulate(batch, expert.expert_planner(), runner.SimConfig(controller="lqr", agents="log"))
    out = []
    for b, d in enumerate(drafts):
        t = d.num_steps
        ego = res.ego.map(lambda a: a[b, :, :t].copy())
        ego.valid[:] = True
        ego.length[:], ego.width[:] = types.EGO.length_m, types.EGO.width_m
        out.append(ego)
    return out


def _scenario(plan: scenario_types.Plan, request: Request, seed: int, log: traffic_lib.TrafficLog,
              ego: types.Trajectory, current_step: int) -> types.Scenario:
    """A Scenario of the ego track and the traffic; the final one keeps only objects near the ego."""
    tracks = log.tracks
    d = np.hypot(tracks.x - ego.x, tracks.y - ego.y)  # the draft: the ghost stands in for the ego
    keep = (np.where(tracks.valid, d, np.inf) <= KEEP_RADIUS_M).any(1)
    idx = sorted(np.flatnonzero(keep), key=lambda i: log.track_ids[i])  # the order readers give back
    both = types.Trajectory(**{f.name: np.concatenate([getattr(ego, f.name), getattr(tracks, f.name)[idx]])
                               for f in dataclasses.fields(types.Trajectory)})
    both = both.map(lambda a: a if a.dtype == bool else np.where(both.valid, a, 0.0))  # as a reader gives it back
    lights = _nearby_lights(plan, ego) if current_step > 0 else plan.world.lights
    meta = {"generator": GENERATOR, "map": plan.entry.name, "catalog_seed": int(plan.entry.layout.meta["catalog_seed"]),
            "expert": EXPERT_PLANNER, **plan.meta}
    if current_step > 0:
        meta["reactive_vehicles"] = int(log.freed.sum())
    return types.Scenario(
        scenario_id=request.scenario_id, scenario_type=plan.scenario_type, map_id=plan.entry.map_id,
        dt=traffic_lib.DT_S,
        num_steps=tracks.shape[1], current_step=current_step, route_lane_ids=list(plan.route_lane_ids),
        track_ids=["ego"] + [log.track_ids[i] for i in idx],
        categories=np.concatenate([[types.ObjectCategory.EGO], log.categories[idx]]).astype(np.int8),
        tracks=both, traffic_lights=lights, source="synthetic", split=request.split, seed=int(seed), metadata=meta)


def _nearby_lights(plan: scenario_types.Plan, ego: types.Trajectory) -> dict[str, np.ndarray]:
    layout = plan.entry.layout
    junctions = layout.meta.get("junctions", {})
    xy = np.stack([ego.x[0], ego.y[0]], -1)
    near = {j for j, info in junctions.items()
            if np.min(np.linalg.norm(xy - np.asarray(info["center"]), axis=1)) <= LIGHT_RADIUS_M}
    groups = {g for g, j in layout.meta.get("signal_junction", {}).items() if j in near}
    ids = {cid for g in groups for cid in layout.signals[g]}
    return {k: v for k, v in plan.world.lights.items() if k in ids}


def score(scenarios: list[types.Scenario], roads: list[maps_lib.RoadMap], planner: str) -> np.ndarray:
    """(B,) NR closed-loop scores of a planner (METRICS.md per-scenario score)."""
    return simulate_planner(scenarios, roads, planner).metrics.score.copy()

