"""The R² check: do retrieved targets fix the mined mistakes? (METHOD.md §4-5, the point of R²)

Without the pipeline: pi_r's NR rollout → mining → retrieval (`rollout`, `retrieve_stage`: the
stages' own functions, on their own tables), then from every kept mined state the ego is
re-simulated for 4 s (40 steps, LQR tracker, logged objects = NR) twice: holding the retrieved
target's teacher anchor as the plan, and holding the anchor the policy itself chose at that
state. Collision (at fault) and off-road (> 0.5 m) rates of the two are the check; the same run
in mode "road" shows what the recoverability filter (Q > 0) adds over RoaD-style targets.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Any, Callable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from r2lpl import parallel
from r2lpl.model import anchors as anchors_lib
from r2lpl.model import samples as samples_lib
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import metrics as metrics_lib
from r2lpl.sim import runner as runner_lib
from r2lpl.sim import types
from r2lpl.tasks import mine as mine_lib
from r2lpl.tasks import retrieve as retrieve_lib
from r2lpl.tasks import retrieve_rollout
from r2lpl.tasks import rollout as rollout_lib

RESIM_SCHEMA = pa.schema([
    ("scenario_id", pa.string()), ("scenario_type", pa.string()), ("step", pa.int32()),
    ("primary_reason", pa.string()), ("state_class", pa.string()),
    ("target_anchor", pa.int32()), ("own_anchor", pa.int32()),
    ("target_collision", pa.bool_()), ("target_off_road", pa.bool_()),
    ("own_collision", pa.bool_()), ("own_off_road", pa.bool_()),
])


@dataclasses.dataclass(frozen=True)
class R2CheckConfig:
    rollout: rollout_lib.RolloutConfig = rollout_lib.RolloutConfig()
    mining: mine_lib.MiningConfig = mine_lib.MiningConfig()
    retrieval: retrieve_lib.RetrievalConfig = retrieve_lib.RetrievalConfig()
    horizon_steps: int = 40  # 4 s at 0.1 s
    off_road_m: float = 0.5  # [m] as the failure detector (METHOD.md §4)


@dataclasses.dataclass(frozen=True)
class R2CheckResult:
    steps: pa.Table  # rollout_steps
    events: pa.Table  # rollout_events
    mined: pa.Table  # mined_frames
    targets: pa.Table  # targets (discarded rows included)
    resim: pa.Table  # RESIM_SCHEMA, one row per kept frame with a policy choice
    samples: samples_lib.SampleSet
    summary: dict


# ----------------------------------------------------------------------------- re-simulation


def resimulate(ctx: retrieve_rollout.BatchContext, rows: np.ndarray, steps: np.ndarray, anchor_ids: np.ndarray,
               library: anchors_lib.AnchorLibrary, horizon_steps: int = 40, off_road_m: float = 0.5
               ) -> tuple[np.ndarray, np.ndarray]:
    """From the rollout's ego state at (row, aligned step) pairs (M,), hold anchor ``anchor_ids``
    (M,) as a fixed map-frame plan, track it with the LQR for ``horizon_steps`` among the logged
    objects (NR) and return (at-fault collision (M,), off-road (M,)) over the steps after now,
    judged by the simulator's own metrics (sim.metrics.evaluate_episodes)."""
    batch, dt, h = ctx.batch, ctx.batch.dt, horizon_steps
    rows, steps = np.asarray(rows, np.int64), np.asarray(steps, np.int64)
    m = len(rows)
    if m == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    states = np.zeros((m, h + 1, controller_lib.NUM_STATES))
    states[:, 0] = ctx.ego_states[rows, steps]
    plans = anchors_lib.to_map_frame(library.poses[np.asarray(anchor_ids, np.int64)][:, None], states[:, 0, :3])[:, 0]
    times = anchors_lib.ANCHOR_TIMES_S.astype(np.float64)
    for k in range(h):
        states[:, k + 1] = controller_lib.track(states[:, k], plans, times - k * dt, dt)
    wins = [retrieve_rollout.log_window(batch.log.map(lambda a, r=r: a[r]), int(t), h + 1) for r, t in zip(rows, steps)]
    window = types.Trajectory(*(np.stack([getattr(w, f.name) for w in wins])
                                for f in dataclasses.fields(types.Trajectory)))  # (M, N, H+1) logged, from now
    valid = (steps[:, None] + np.arange(h + 1)[None]) < batch.end[rows][:, None]
    box = runner_lib.ego_box_from_state(states)
    ego = types.Trajectory(box["x"][:, None], box["y"][:, None], box["heading"][:, None], box["vx"][:, None],
                           box["vy"][:, None], np.full((m, 1, h + 1), types.EGO.length_m),
                           np.full((m, 1, h + 1), types.EGO.width_m), valid[:, None])
    agents = dataclasses.replace(window, valid=window.valid.copy())
    agents.valid[:, 0] = False
    si = controller_lib.StateIndex
    res = metrics_lib.evaluate_episodes(metrics_lib.EpisodeInputs(
        ego=ego, ego_speed=states[..., si.VELOCITY], ego_accel=states[..., si.ACCELERATION], agents=agents,
        categories=batch.categories[rows], expert=window.map(lambda a: a[:, :1]),
        maps=[batch.maps[r] for r in rows], routes=[batch.routes[r] for r in rows], dt=dt))
    later = valid[:, 1:]
    collided = (np.asarray(res.signals["at_fault_collision"], bool)[:, 1:] & later).any(1)
    off = (np.nan_to_num(res.signals["off_road_m"][:, 1:], nan=-np.inf) > off_road_m) & later
    return collided, off.any(1)


# ----------------------------------------------------------------------------- one chunk


def check_chunk(scenarios: Sequence[types.Scenario], road_maps: dict, policy: Any, cfg: R2CheckConfig
                ) -> tuple[pa.Table, pa.Table, pa.Table, pa.Table, pa.Table, samples_lib.SampleSet]:
    """Rollout, mining, retrieval and the re-simulations of some scenarios (one or more batches)."""
    policy = rollout_lib.load_policy(policy)
    library = policy.library
    out = rollout_lib.rollout_policy(scenarios, road_maps, policy, cfg.rollout, mining=cfg.mining)
    mined = mine_lib.mined_table(out.steps, cfg.mining)
    feature_cfg = policy.model.cfg.features if hasattr(policy, "model") else None
    contexts = retrieve_rollout.rebuild_batches(scenarios, road_maps, out.steps, out.events)
    targets, samples, _ = retrieve_rollout.retrieve_frames(
        scenarios, road_maps, out.steps, out.events, mined, library, cfg.retrieval, feature_cfg, contexts=contexts) \
        if feature_cfg is not None else _targets_only(scenarios, road_maps, out, mined, library, cfg, contexts)
    rows = []
    kept = targets.filter(pc.invert(targets.column("discarded")))
    recs = kept.to_pylist()
    for ctx in contexts:
        mine_here = [r for r in recs if r["scenario_id"] in ctx.batch.scenario_ids
                     and r["policy_anchor_index"] is not None]
        if not mine_here:
            continue
        b = np.array([ctx.row_of(r["scenario_id"]) for r in mine_here])
        t = np.array([r["step"] for r in mine_here]) + ctx.batch.offset[b]
        teacher = np.array([r["target_ids"][0] for r in mine_here])
        own = np.array([r["policy_anchor_index"] for r in mine_here])
        col, off = resimulate(ctx, np.r_[b, b], np.r_[t, t], np.r_[teacher, own], library, cfg.horizon_steps,
                              cfg.off_road_m)
        n = len(mine_here)
        for i, r in enumerate(mine_here):
            rows.append({"scenario_id": r["scenario_id"], "scenario_type": r["scenario_type"], "step": r["step"],
                         "primary_reason": r["primary_reason"], "state_class": r["state_class"],
                         "target_anchor": int(teacher[i]), "own_anchor": int(own[i]),
                         "target_collision": bool(col[i]), "target_off_road": bool(off[i]),
                         "own_collision": bool(col[n + i]), "own_off_road": bool(off[n + i])})
    resim = pa.Table.from_pylist(rows, schema=RESIM_SCHEMA)
    return out.steps, out.events, mined, targets, resim, samples


def _targets_only(scenarios, road_maps, out, mined, library, cfg, contexts):
    """Retrieval for a policy without a feature config (scripted test policies): features are
    those of the tiny preset, only the targets table matters then."""
    from r2lpl.model import planner as planner_lib

    feats = planner_lib.PlannerConfig.preset("tiny").features
    return retrieve_rollout.retrieve_frames(scenarios, road_maps, out.steps, out.events, mined, library,
                                          cfg.retrieval, feats, contexts=contexts)


def _chunk_worker(scenarios, maps_data, policy_path, cfg):
    import torch

    from r2lpl.sim import maps as maps_lib

    torch.set_num_threads(1)
    road_maps = {k: maps_lib.RoadMap(v) for k, v in maps_data.items()}
    return check_chunk(scenarios, road_maps, policy_path, cfg)


def r2check(scenarios: Sequence[types.Scenario], road_maps: dict, policy: Any, cfg: R2CheckConfig = R2CheckConfig(),
            workers: int = 1, on_chunk: Callable[[int], None] | None = None) -> R2CheckResult:
    """The R² check on a scenario set; ``policy`` a checkpoint path (needed for workers > 1) or
    an AnchorPolicy-like object. Chunks are the rollout's lockstep batches."""
    chunks = runner_lib.batches_by_map(scenarios, cfg.rollout.batch_size)
    done = (lambda i: on_chunk(len(chunks[i]))) if on_chunk else None
    if workers > 1 and len(chunks) > 1 and isinstance(policy, (str, os.PathLike)):
        jobs = [(c, {c[0].map_id: road_maps[c[0].map_id].data}, str(policy), cfg) for c in chunks]
        parts: list = parallel.map_ordered(_chunk_worker, jobs, workers, start_method="spawn", on_done=done)
    else:
        policy = rollout_lib.load_policy(policy)
        parts = parallel.map_ordered(check_chunk, [(c, road_maps, policy, cfg) for c in chunks], on_done=done)
    for i, p in enumerate(parts):  # batch numbers across chunks
        ev = p[1]
        parts[i] = (p[0], ev.set_column(ev.schema.get_field_index("batch_index"), ev.schema.field("batch_index"),
                                        pa.array([i] * ev.num_rows, pa.int32())), *p[2:])
    tables = [pa.concat_tables([p[k] for p in parts]) for k in range(5)]
    nonempty = [p[5] for p in parts if p[5].size]
    samples = samples_lib.SampleSet.concat(nonempty) if nonempty else parts[0][5]
    return R2CheckResult(*tables, samples, summarise(tables[2], tables[3], tables[4], cfg))


# ----------------------------------------------------------------------------- the summary


def _rate(x: list) -> float | None:
    return float(np.mean(x)) if len(x) else None


def summarise(mined: pa.Table, targets: pa.Table, resim: pa.Table, cfg: R2CheckConfig = R2CheckConfig()) -> dict:
    """Mined frames by reason and class, the discarded (unrecoverable) fraction per reason, and
    the 4 s re-simulation rates with the target vs with the policy's own choice."""
    t = targets.to_pylist()
    r = resim.to_pylist()
    reasons = ("failure", "risk", "conflict")
    by_reason = {}
    for name in reasons:
        has = [x for x in t if name in x["reasons"]]
        primary = [x for x in t if x["primary_reason"] == name]
        by_reason[name] = {"frames": len(has), "primary": len(primary),
                           "discarded": sum(x["discarded"] for x in has),
                           "discarded_fraction": _rate([x["discarded"] for x in has])}
    by_class = {c.name.lower(): {"frames": sum(x["state_class"] == c.name.lower() for x in t),
                                 "kept": sum(x["state_class"] == c.name.lower() and not x["discarded"] for x in t)}
                for c in retrieve_lib.RecoverabilityClass}
    counts = retrieve_rollout.counts_from_targets(targets)

    def rates(rows: list) -> dict:
        return {"frames": len(rows),
                "target": {"collision": _rate([x["target_collision"] for x in rows]),
                           "off_road": _rate([x["target_off_road"] for x in rows]),
                           "failure": _rate([x["target_collision"] or x["target_off_road"] for x in rows])},
                "own": {"collision": _rate([x["own_collision"] for x in rows]),
                        "off_road": _rate([x["own_off_road"] for x in rows]),
                        "failure": _rate([x["own_collision"] or x["own_off_road"] for x in rows])},
                "same_anchor": _rate([x["target_anchor"] == x["own_anchor"] for x in rows])}
    return {
        "mode": cfg.retrieval.mode, "horizon_steps": cfg.horizon_steps,
        "mined": mined.num_rows, "retrieved": counts.retrieved,
        "discarded": sum(counts.unrecoverable.values()),
        "discarded_fraction": _rate([x["discarded"] for x in t]),
        "unrecoverable": counts.unrecoverable, "by_reason": by_reason, "by_class": by_class,
        "resim": rates(r),
        "resim_by_reason": {name: rates([x for x in r if x["primary_reason"] == name]) for name in reasons},
        "resim_by_class": {c: rates([x for x in r if x["state_class"] == c]) for c in by_class},
    }


def write(result: R2CheckResult, out_dir: str | os.PathLike, library: anchors_lib.AnchorLibrary | None = None
          ) -> pathlib.Path:
    """``out_dir``: rollout_steps / rollout_events / mined_frames / targets / resim .parquet,
    samples.npz, anchors.npz (for `r2lpl render --mined`) and summary.json."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, table in (("rollout_steps", result.steps), ("rollout_events", result.events),
                        ("mined_frames", result.mined), ("targets", result.targets), ("resim", result.resim)):
        pq.write_table(table, out / f"{name}.parquet")
    result.samples.save(out / "samples.npz")
    if library is not None:
        anchors_lib.save_library(library, out / "anchors.npz")
    (out / "summary.json").write_text(json.dumps(result.summary, indent=2, sort_keys=True) + "\n")
    return out
