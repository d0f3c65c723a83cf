"""Pictures of R²: a mined state with its candidates (the paper's Fig. 5) and a rollout strip (Fig. 6).

Both draw in `sim.render`'s style (map, lanes, object boxes) from the stage tables:

- `mined_state_figure`: one ``targets`` row — the rollout's ego at the mined step, the logged
  objects then, every preselected candidate anchor (map frame) shaded by its score y_i (grey:
  Q = 0, invalid), the retrieved target's teacher anchor, the policy's own choice, and the
  logged expert future;
- `rollout_strip_figure`: one scenario's ``rollout_steps`` path with its mined failure-window
  states as ego boxes, green where retrieval found a target (recoverable) and red where it
  discarded the frame (unrecoverable), and the first failure marked.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np
import pyarrow as pa

from r2lpl.model import anchors as anchors_lib
from r2lpl.sim import geometry, maps as maps_lib, render, types
from r2lpl.tasks import retrieve as retrieve_lib
from r2lpl.tasks import retrieve_rollout

plt = render.plt
mpatches = render.mpatches


def candidate_scores(row: dict, scenario: types.Scenario, road_map: maps_lib.RoadMap,
                     library: anchors_lib.AnchorLibrary, cfg: retrieve_lib.RetrievalConfig = retrieve_lib.RetrievalConfig()
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, retrieve_lib.SceneState]:
    """METHOD.md §5 steps 2-5 again at a ``targets`` row's state: (preselected ids (C,), Q (C,),
    y (C,), the scene) — the numbers the stored top-256 target was cut from (mode r2)."""
    state = np.asarray(row["ego_state"], np.float64)
    own = row.get("policy_anchor_index")
    scene = retrieve_rollout.restore_scene(scenario, int(row["step"]), state, road_map=road_map,
                                           policy_anchor=-1 if own is None else int(own))
    _, cls, _ = retrieve_lib.classify_scene(scene, cfg)  # step 1 (a kept row's class was retrieved)
    anchors_map = anchors_lib.to_map_frame(library.poses, state[:3])
    ids = retrieve_lib.preselect_anchors(anchors_map, scene.route, scene.road_map, library.stop_index, cfg)
    cand = anchors_map[ids]
    q = retrieve_lib.rule_scores(scene, cand, cfg).q
    y, _ = retrieve_lib.candidate_target_scores(scene, library, ids, cand, q, cls, cfg)
    return ids, q, y, scene


def _ego_box(ax, x: float, y: float, heading: float, rear_axle: bool, **style) -> None:
    if rear_axle:
        r = types.EGO.rear_axle_to_center_m
        x, y = x + r * np.cos(heading), y + r * np.sin(heading)
    c = geometry.box_corners(x, y, heading, types.EGO.length_m, types.EGO.width_m)
    ax.add_patch(mpatches.Polygon(c, closed=True, **style))


def mined_state_figure(row: dict, scenario: types.Scenario, road_map: maps_lib.RoadMap,
                       library: anchors_lib.AnchorLibrary, out: str | os.PathLike,
                       cfg: retrieve_lib.RetrievalConfig = retrieve_lib.RetrievalConfig(),
                       radius_m: float = 35.0) -> pathlib.Path:
    """Fig. 5: a ``targets`` row (dict, e.g. ``table.slice(n, 1).to_pylist()[0]``) drawn over its
    scenario and map; candidates shaded by y_i, the target (teacher) in green, the policy's own
    choice in red, the expert's logged future dotted. Returns the PNG path."""
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    state = np.asarray(row["ego_state"], np.float64)
    step = int(row["step"])
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    lights = {k: int(v[step]) for k, v in scenario.traffic_lights.items()}
    render.draw_map(ax, road_map, scenario.route_lane_ids, lights)
    render.draw_boxes(ax, scenario.tracks, scenario.categories, step)
    cmap = plt.get_cmap("viridis")
    anchors_map = anchors_lib.to_map_frame(library.poses, state[:3])
    if row.get("mode", "r2") == "r2":
        ids, q, y, _ = candidate_scores(row, scenario, road_map, library, cfg)
        top = y.max() if (y > 0).any() else 1.0
        for i in np.argsort(y, kind="stable"):  # best drawn last, on top
            p = anchors_map[ids[i]]
            if y[i] > 0:
                ax.plot(p[:, 0], p[:, 1], color=cmap(y[i] / top), lw=0.8, alpha=0.9, zorder=11)
            else:
                ax.plot(p[:, 0], p[:, 1], color="#adb5bd", lw=0.4, alpha=0.5, zorder=10)
    else:  # road: the stored nearest anchors and their kernel scores
        tid, ts = np.asarray(row["target_ids"], np.int64), np.asarray(row["target_scores"], np.float64)
        top = ts.max() if len(ts) else 1.0
        for i in np.argsort(ts, kind="stable"):
            p = anchors_map[tid[i]]
            ax.plot(p[:, 0], p[:, 1], color=cmap(ts[i] / top), lw=0.8, alpha=0.9, zorder=11)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, float(top)))
    fig.colorbar(sm, ax=ax, shrink=0.6, label="target score y_i (grey: Q = 0)")
    tr = scenario.tracks
    fut = slice(step, min(step + 41, scenario.num_steps))
    v = tr.valid[0, fut]
    ax.plot(tr.x[0, fut][v], tr.y[0, fut][v], color="#1c7ed6", lw=1.6, ls=":", zorder=12, label="expert (log), 4 s")
    hx, hy = np.asarray(row.get("history_x_m") or [], float), np.asarray(row.get("history_y_m") or [], float)
    if len(hx):
        ax.plot(hx, hy, color="#e03131", lw=1.2, alpha=0.6, zorder=12, label="rollout, last 2 s")
    if row["target_ids"]:
        p = anchors_map[int(row["target_ids"][0])]
        ax.plot(p[:, 0], p[:, 1], color="#2b8a3e", lw=3.0, zorder=13,
                label=f"retrieved target (y* {row['best_score']:.2f})")
    if row.get("policy_anchor_index") is not None:
        p = anchors_map[int(row["policy_anchor_index"])]
        ax.plot(p[:, 0], p[:, 1], color="#c92a2a", lw=2.4, ls="--", zorder=13, label="policy's own choice")
    _ego_box(ax, state[0], state[1], state[2], True, fc="#e03131", ec="black", lw=0.6, zorder=14, label="ego (rollout)")
    cx, cy = float(state[0]), float(state[1])
    ax.set_xlim(cx - radius_m, cx + radius_m)
    ax.set_ylim(cy - radius_m, cy + radius_m)
    what = "discarded: " + str(row["discard_reason"]) if row["discarded"] else f"{row['num_valid']} valid"
    render.save_figure(fig, ax, f"{row['scenario_id']} ({row['scenario_type']}) · step {step} · "
                       f"{'+'.join(row['reasons'])} · {row['state_class']} · {row['num_candidates']} candidates, "
                       f"{what}", out, title_size=8)
    return out


def rollout_strip_figure(steps: pa.Table, targets: pa.Table, scenario: types.Scenario, road_map: maps_lib.RoadMap,
                         out: str | os.PathLike, every: int = 4, radius_m: float = 20.0) -> pathlib.Path:
    """Fig. 6: the scenario's rollout path (``rollout_steps`` rows, other scenarios ignored) with its
    mined failure-window states (``targets`` rows carrying the failure reason; all mined rows when
    none does), every ``every``-th drawn as an ego box: green = recoverable (a target was
    retrieved), red = unrecoverable (discarded). Returns the PNG path."""
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sid = scenario.scenario_id
    st = [r for r in steps.select(["scenario_id", "step", "ego_x_m", "ego_y_m", "ego_heading_rad", "failure"])
          .to_pylist() if r["scenario_id"] == sid]
    st.sort(key=lambda r: r["step"])
    tg = [r for r in targets.select(["scenario_id", "step", "reasons", "discarded", "ego_x_m", "ego_y_m",
                                     "ego_heading_rad"]).to_pylist() if r["scenario_id"] == sid]
    window = [r for r in tg if "failure" in r["reasons"]] or tg
    window.sort(key=lambda r: r["step"])
    fig, ax = plt.subplots(figsize=(10, 6), dpi=110)
    render.draw_map(ax, road_map, scenario.route_lane_ids)
    first = st[0]["step"] if st else scenario.current_step
    render.draw_boxes(ax, scenario.tracks, scenario.categories, first)
    tr = scenario.tracks
    ax.plot(tr.x[0][tr.valid[0]], tr.y[0][tr.valid[0]], color="#1c7ed6", lw=1.4, ls=":", zorder=9, label="expert (log)")
    if st:
        xs, ys = [r["ego_x_m"] for r in st], [r["ego_y_m"] for r in st]
        ax.plot(xs, ys, color="#495057", lw=1.6, zorder=9, label="rollout (rear axle)")
    kept = [r for r in window if not r["discarded"]]
    lost = [r for r in window if r["discarded"]]
    for rows, colour, label in ((kept, "#2f9e44", "recoverable"), (lost, "#e03131", "unrecoverable")):
        for j, r in enumerate(rows[::max(1, every)]):
            _ego_box(ax, r["ego_x_m"], r["ego_y_m"], r["ego_heading_rad"], True, fc=colour, ec="black", lw=0.4,
                     alpha=0.55, zorder=10, label=f"{label} ({len(rows)})" if j == 0 else None)
    fail = [r for r in st if r["failure"]]
    if fail:
        ax.plot(fail[0]["ego_x_m"], fail[0]["ego_y_m"], "kx", ms=12, mew=2.5, zorder=12,
                label=f"first failure (step {fail[0]['step']})")
    pts = [(r["ego_x_m"], r["ego_y_m"]) for r in st] or [(tr.x[0, first], tr.y[0, first])]
    p = np.asarray(pts)
    ax.set_xlim(p[:, 0].min() - radius_m, p[:, 0].max() + radius_m)
    ax.set_ylim(p[:, 1].min() - radius_m, p[:, 1].max() + radius_m)
    render.save_figure(fig, ax, f"{sid} ({scenario.scenario_type}) · {len(window)} failure-window states: "
                       f"{len(kept)} recoverable, {len(lost)} unrecoverable", out)
    return out


def read_tables(path: str | os.PathLike, name: str) -> pa.Table:
    """One table from a .parquet file, or every ``<name>*.parquet`` under a folder (sorted)."""
    import pyarrow.parquet as pq

    p = pathlib.Path(path)
    if p.is_file():
        return pq.read_table(p)
    files = sorted(p.rglob(f"{name}*.parquet"))
    if not files:
        raise ValueError(f"{p}: no {name}*.parquet file here; give the file or the folder that holds it")
    return pa.concat_tables([pq.read_table(f) for f in files])
