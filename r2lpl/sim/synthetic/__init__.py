"""r2lpl.sim.synthetic: the seeded synthetic world (the embedded default scenario source).

Public API — road layouts (`layouts`, `road_layouts`, `intersections`):
- `Layout`: a `types.MapData` plus named routes, crosswalks, walkways, stop lines, signal
  groups and `meta`.
- `make_straight_road`, `make_curved_road`, `make_lane_drop`, `make_merge`,
  `make_pickup_dropoff`, `make_four_way`, `make_t_junction`, `make_city_grid`:
  ``(map_id, rng, **params) -> Layout``.
- `layout_catalog(seed)` (`catalog`): the fixed named maps (`CATALOG_MAP_IDS`) generators draw from.
- `traffic_light_cycle`, `green_phase_offset`, `conflicting_groups`: signal states.
- `plot_layout(layout, ax)` (`plotting`): matplotlib drawing.
"""

from r2lpl.sim.synthetic.intersections import (
    conflicting_groups,
    green_phase_offset,
    make_city_grid,
    make_four_way,
    make_t_junction,
    traffic_light_cycle,
)
from r2lpl.sim.synthetic.catalog import CATALOG_MAP_IDS, layout_catalog
from r2lpl.sim.synthetic.layouts import Layout
from r2lpl.sim.synthetic.road_layouts import (
    make_curved_road,
    make_lane_drop,
    make_merge,
    make_pickup_dropoff,
    make_straight_road,
)
from r2lpl.sim.synthetic.plotting import plot_layout

__all__ = [
    "CATALOG_MAP_IDS", "Layout", "conflicting_groups", "green_phase_offset", "layout_catalog",
    "make_city_grid", "make_curved_road", "make_four_way", "make_lane_drop", "make_merge",
    "make_pickup_dropoff", "make_straight_road", "make_t_junction", "plot_layout",
    "traffic_light_cycle",
]
