"""The fixed catalog of named maps scenario generators draw from (the "cities": one catalog per
seed): road layouts (`layouts`) and junctions (`intersections`), each map seeded by its name."""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from r2lpl.sim.synthetic import intersections, layouts, road_layouts


def _catalog_makers() -> dict[str, tuple[Callable[..., layouts.Layout], dict[str, Any]]]:
    return {
        "city-grid-0": (intersections.make_city_grid, {}),
        "four-way-0": (intersections.make_four_way, {}),
        "t-junction-0": (intersections.make_t_junction, {}),
        "highway-0": (road_layouts.make_straight_road, dict(lanes_per_direction=3, speed_limit_mps=29.0,
                                                    length_m=1000.0, sidewalks=False)),
        "straight-0": (road_layouts.make_straight_road, dict(lanes_per_direction=2, length_m=500.0,
                                                     speed_limit_mps=15.0, sidewalks=True)),
        "curves-0": (road_layouts.make_curved_road, dict(min_radius_m=15.0)),
        "merge-0": (road_layouts.make_merge, dict(lanes=2)),
        "lane-drop-0": (road_layouts.make_lane_drop, {}),
        "pickup-0": (road_layouts.make_pickup_dropoff, {}),
    }


CATALOG_MAP_IDS: tuple[str, ...] = ("city-grid-0", "four-way-0", "t-junction-0", "highway-0", "straight-0",
                                     "curves-0", "merge-0", "lane-drop-0", "pickup-0")


def layout_catalog(seed: int = 0, names: Sequence[str] | None = None) -> dict[str, layouts.Layout]:
    """The fixed set of named maps scenario generators draw from, built from ``seed``.

    Each map draws from its own generator keyed by (seed, name), so adding a map to the
    catalog leaves the others unchanged.
    """
    makers = _catalog_makers()
    out = {}
    for name in names or CATALOG_MAP_IDS:
        fn, params = makers[name]
        rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
        out[name] = fn(name, rng, **params)
        out[name].meta["catalog_seed"] = seed
    return out
