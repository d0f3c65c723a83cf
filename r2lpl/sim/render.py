"""Top-down pictures of a scenario: map, lanes, boxes and the ego's drive (matplotlib)."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.patches as mpatches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402

from r2lpl.sim import geometry, maps as maps_lib, types  # noqa: E402

if TYPE_CHECKING:  # only for annotations: sim does not import storage at run time
    from r2lpl.storage import drive_log

AREA_STYLE = {
    "drivable_area": ("#d9d9d9", 1), "intersection": ("#cfcfcf", 2), "carpark": ("#c9d6e3", 2),
    "walkway": ("#e9e2cf", 1), "crosswalk": ("#ffffff", 3), "stop_line": ("#b22222", 4),
}
CATEGORY_COLOUR = {
    types.ObjectCategory.VEHICLE: "#4a78b5", types.ObjectCategory.PEDESTRIAN: "#d17a22",
    types.ObjectCategory.BICYCLE: "#7b4fa3", types.ObjectCategory.TRAFFIC_CONE: "#e8590c",
    types.ObjectCategory.BARRIER: "#868e96", types.ObjectCategory.CZONE_SIGN: "#f08c00",
    types.ObjectCategory.GENERIC_OBJECT: "#495057",
}
LIGHT_COLOUR = {types.TrafficLight.GREEN: "#2b8a3e", types.TrafficLight.YELLOW: "#f59f00",
                types.TrafficLight.RED: "#c92a2a"}


def _fill(ax, geom, colour: str, z: int, alpha: float = 1.0, edge: str = "none") -> None:
    for poly in shapely.get_parts(geom):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        ax.fill(*poly.exterior.xy, color=colour, zorder=z, alpha=alpha, ec=edge, lw=0.5)
        for hole in poly.interiors:
            ax.fill(*hole.xy, color="white", zorder=z)


def draw_map(ax, road_map: maps_lib.RoadMap, route: list[str] | None = None,
             lights: dict[str, int] | None = None) -> None:
    """Drivable surface, areas, lane centrelines (route highlighted) and light states."""
    _fill(ax, road_map.drivable, "#e6e6e6", 0)
    for area in road_map.data.areas:
        colour, z = AREA_STYLE.get(area.kind, ("#dddddd", 1))
        _fill(ax, area.geometry, colour, z, alpha=0.9, edge="#999999" if area.kind == "crosswalk" else "none")
    route = set(route or [])
    lights = lights or {}
    for lane in road_map.lanes:
        _draw_lane(ax, lane.centerline, lane.left_boundary, lane.right_boundary,
                   lane.kind == "lane_connector", lane.lane_id in route, lights.get(lane.lane_id))


def _draw_lane(ax, c: np.ndarray, left: np.ndarray, right: np.ndarray, connector: bool, on_route: bool,
               light: int | None) -> None:
    style = dict(color="#2f9e44" if on_route else "#adb5bd", lw=1.6 if on_route else 0.6,
                 ls="--" if connector else "-", zorder=5 if on_route else 3)
    ax.plot(c[:, 0], c[:, 1], **style)
    for bound in (left, right):
        if len(bound) >= 2 and not connector:
            ax.plot(bound[:, 0], bound[:, 1], color="#868e96", lw=0.4, zorder=2)
    if light in LIGHT_COLOUR:
        ax.plot(c[:2, 0], c[:2, 1], color=LIGHT_COLOUR[light], lw=4, zorder=6)


def draw_boxes(ax, tr: types.Trajectory, categories: np.ndarray, step: int, skip_ego: bool = True) -> None:
    """Object boxes at one step, coloured by category, with a heading tick."""
    corners = geometry.box_corners(tr.x[:, step], tr.y[:, step], tr.heading[:, step],
                                   tr.length[:, step], tr.width[:, step])
    for i in range(tr.shape[0]):
        if not tr.valid[i, step] or (skip_ego and categories[i] == types.ObjectCategory.EGO):
            continue
        colour = CATEGORY_COLOUR.get(types.ObjectCategory(int(categories[i])), "#495057")
        ax.add_patch(mpatches.Polygon(corners[i], closed=True, fc=colour, ec="black", lw=0.4,
                                      alpha=0.85, zorder=8))


def render_scenario(scenario: types.Scenario, road_map: maps_lib.RoadMap, out: str | os.PathLike,
                    rollout: np.ndarray | None = None, rollout_label: str = "simulated",
                    step: int | None = None, title: str | None = None, radius_m: float = 60.0) -> None:
    """Save a PNG: the map around the ego, objects at ``step`` (default: current step),
    the ego's logged drive and, when given, a simulated drive ``rollout`` (T, 3: x, y, heading
    of the box centre)."""
    step = scenario.current_step if step is None else step
    tr = scenario.tracks
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    lights = {k: int(v[step]) for k, v in scenario.traffic_lights.items()}
    draw_map(ax, road_map, scenario.route_lane_ids, lights)
    draw_boxes(ax, tr, scenario.categories, step)
    for i in range(1, tr.shape[0]):  # other vehicles' future paths, faint
        if scenario.categories[i] in (types.ObjectCategory.VEHICLE, types.ObjectCategory.BICYCLE,
                                      types.ObjectCategory.PEDESTRIAN):
            v = tr.valid[i, step:]
            ax.plot(tr.x[i, step:][v], tr.y[i, step:][v], color="#74c0fc", lw=0.5, zorder=7)
    ax.plot(tr.x[0], tr.y[0], color="#1c7ed6", lw=1.5, ls=":", zorder=9, label="expert (log)")
    ego_c = geometry.box_corners(tr.x[0, step], tr.y[0, step], tr.heading[0, step],
                                 types.EGO.length_m, types.EGO.width_m)
    ax.add_patch(mpatches.Polygon(ego_c, closed=True, fc="#e03131", ec="black", lw=0.6, zorder=10,
                                  label="ego"))
    if rollout is not None:
        ax.plot(rollout[:, 0], rollout[:, 1], color="#e03131", lw=1.5, zorder=9, label=rollout_label)
        end = geometry.box_corners(rollout[-1, 0], rollout[-1, 1], rollout[-1, 2],
                                   types.EGO.length_m, types.EGO.width_m)
        ax.add_patch(mpatches.Polygon(end, closed=True, fc="none", ec="#e03131", lw=1.0, zorder=10))
    _finish(fig, ax, tr.x[0], tr.y[0], tr.x[0, step], tr.y[0, step], radius_m,
            title or f"{scenario.scenario_id} ({scenario.scenario_type})", out)


def _finish(fig, ax, track_x: np.ndarray, track_y: np.ndarray, cx: float, cy: float, radius_m: float,
            title: str, out: str | os.PathLike) -> None:
    xs = np.r_[track_x, cx - radius_m, cx + radius_m]
    ys = np.r_[track_y, cy - radius_m, cy + radius_m]
    pad = 5.0
    ax.set_xlim(xs.min() - pad, xs.max() + pad)
    ax.set_ylim(ys.min() - pad, ys.max() + pad)
    save_figure(fig, ax, title, out)


def save_figure(fig, ax, title: str, out: str | os.PathLike, title_size: float = 9) -> None:
    """Equal axes in metres, the title and legend, then write the PNG and free the figure."""
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=title_size)
    ax.legend(loc="upper right", fontsize=7)
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def draw_drive(log: "drive_log.DriveLog", out_png: str | os.PathLike, step: int | None = None,
               title: str | None = None, radius_m: float = 60.0) -> None:
    """Save a PNG of a recorded drive (storage.drive_log.DriveLog, e.g. read back from MCAP) in
    render_scenario's style: map, objects at ``step`` (default: the first simulated step), the
    logged and the driven ego path, the ego box at ``step`` and at the end, and the plan made
    at ``step`` when plans were recorded."""
    sim_steps = np.flatnonzero(log.simulated & log.ego.valid)
    if step is None:
        step = int(sim_steps[0]) if len(sim_steps) else 0
    if not 0 <= step < log.num_steps:
        raise ValueError(f"step {step}: the drive has steps 0 … {log.num_steps - 1}")
    m = log.map
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    for k, kind in enumerate(m.polygon_kinds):  # as draw_map: exteriors filled, holes painted white
        colour, z = ("#e6e6e6", 0) if kind == "drivable" else AREA_STYLE.get(kind, ("#dddddd", 1))
        ax.fill(m.polygon_exteriors[k][:, 0], m.polygon_exteriors[k][:, 1], color=colour, zorder=z,
                alpha=1.0 if kind == "drivable" else 0.9, ec="#999999" if kind == "crosswalk" else "none", lw=0.5)
        for hole in (h for h, o in zip(m.polygon_holes, m.hole_polygon) if o == k):
            ax.fill(hole[:, 0], hole[:, 1], color="white", zorder=z)
    lights = {int(lane): int(log.light_states[j, step]) for j, lane in enumerate(log.light_lanes)}
    for i in range(len(m.lane_ids)):
        _draw_lane(ax, m.centerlines[i], m.left_boundaries[i], m.right_boundaries[i],
                   bool(m.is_connector[i]), bool(m.on_route[i]), lights.get(i))
    ag = log.agents
    zeros = np.zeros(ag.shape)
    tr = types.Trajectory(ag.x, ag.y, ag.heading, zeros, zeros, ag.length, ag.width, ag.valid)
    draw_boxes(ax, tr, log.agent_categories, step)
    moving = (types.ObjectCategory.VEHICLE, types.ObjectCategory.BICYCLE, types.ObjectCategory.PEDESTRIAN)
    for i in range(ag.shape[0]):  # other objects' future paths, faint
        if log.agent_categories[i] in moving:
            v = ag.valid[i, step:]
            ax.plot(ag.x[i, step:][v], ag.y[i, step:][v], color="#74c0fc", lw=0.5, zorder=7)
    if log.expert is not None:
        v = log.expert.valid
        ax.plot(log.expert.x[v], log.expert.y[v], color="#1c7ed6", lw=1.5, ls=":", zorder=9, label="expert (log)")
    ego = log.ego
    ego_c = geometry.box_corners(ego.x[step], ego.y[step], ego.heading[step], ego.length[step], ego.width[step])
    ax.add_patch(mpatches.Polygon(ego_c, closed=True, fc="#e03131", ec="black", lw=0.6, zorder=10, label="ego"))
    if len(sim_steps):
        label = log.metadata.get("planner", "simulated")
        if "score" in log.metadata:
            label += f" (score {float(log.metadata['score']):.2f})"
        ax.plot(ego.x[sim_steps], ego.y[sim_steps], color="#e03131", lw=1.5, zorder=9, label=label)
        e = sim_steps[-1]
        end = geometry.box_corners(ego.x[e], ego.y[e], ego.heading[e], ego.length[e], ego.width[e])
        ax.add_patch(mpatches.Polygon(end, closed=True, fc="none", ec="#e03131", lw=1.0, zorder=10))
    if log.has_plans and log.plan_valid[step]:
        plan = log.plan_poses[step]
        ax.plot(plan[:, 0], plan[:, 1], color="#f783ac", lw=1.2, zorder=11, label=f"plan at step {step}")
    valid = ego.valid
    _finish(fig, ax, ego.x[valid], ego.y[valid], float(ego.x[step]), float(ego.y[step]), radius_m,
            title or f"{log.scenario_id} ({log.scenario_type}) · step {step}", out_png)
