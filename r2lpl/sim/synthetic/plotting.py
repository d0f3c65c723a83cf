"""Drawing a synthetic layout with matplotlib (lanes, connectors, crosswalks, walkways, stop
lines, car parks)."""

from __future__ import annotations

import numpy as np
import shapely

from r2lpl.sim.synthetic import layouts


_STYLE = {
    "walkway": dict(facecolor="#e3d7bf", edgecolor="none", zorder=0),
    "carpark": dict(facecolor="#b9cde3", edgecolor="#6d8fb3", zorder=1),
    "intersection": dict(facecolor="#d9d9d9", edgecolor="none", zorder=1),
    "lane": dict(facecolor="#bdbdbd", edgecolor="#ffffff", linewidth=0.4, zorder=2),
    "lane_connector": dict(facecolor="#cfcfcf", edgecolor="none", alpha=0.6, zorder=2),
    "crosswalk": dict(facecolor="none", edgecolor="#ffffff", hatch="|||", linewidth=0.5, zorder=4),
    "stop_line": dict(facecolor="#d62728", edgecolor="#d62728", zorder=5),
}


def _fill(ax, geom, **style) -> None:
    from matplotlib.patches import Polygon as PolygonPatch

    for poly in layouts.polygon_parts(geom, min_area_m2=0.0):
        ax.add_patch(PolygonPatch(np.asarray(poly.exterior.coords), closed=True, **style))


def plot_layout(layout: layouts.Layout, ax, show_centerlines: bool = True) -> None:
    """Draw lanes, connectors, crosswalks, walkways, stop lines and car parks on ``ax``."""
    for area in layout.map.areas:
        if area.kind in ("walkway", "carpark", "intersection"):
            _fill(ax, area.geometry, **_STYLE[area.kind])
    for lane in layout.map.lanes:
        ring = np.concatenate([lane.left_boundary, lane.right_boundary[::-1]])
        _fill(ax, shapely.Polygon(ring), **_STYLE[lane.kind])
    if show_centerlines:
        for lane in layout.map.lanes:
            c = lane.centerline
            color = "#1f77b4" if lane.kind == "lane" else "#ff7f0e"
            ax.plot(c[:, 0], c[:, 1], color=color, linewidth=0.5, zorder=3)
            mid = len(c) // 2
            d = c[min(mid + 1, len(c) - 1)] - c[mid - 1 if mid else 0]
            ax.annotate("", xy=c[mid] + 0.1 * d, xytext=c[mid],
                        arrowprops=dict(arrowstyle="-|>", color=color, lw=0.5), zorder=3)
    for area in layout.map.areas:
        if area.kind in ("crosswalk", "stop_line"):
            _fill(ax, area.geometry, **_STYLE[area.kind])
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_title(layout.map_id)
