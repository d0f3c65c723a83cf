"""Draw the README gallery: the first scenario of each type of a set (default synth-random, seed 0).

    .venv/bin/r2lpl generate --split synth-random --out runs/sets/synth-random
    .venv/bin/python docs/gallery/make_gallery.py --scenarios runs/sets/synth-random

The same picture as `r2lpl render --scenarios DIR --scenario-id ID --out FILE.png` (the map,
the logged boxes at the scenario's current step, the expert's drive), one file per type.
"""

from __future__ import annotations

import argparse
import pathlib

from r2lpl.sim import evaluation, render, types
from r2lpl.sim import format as fmt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=pathlib.Path, required=True)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent)
    args = ap.parse_args()
    scenario_set, _ = fmt.read_scenario_set(args.scenarios)
    first = {}
    for s in scenario_set.scenarios:
        first.setdefault(s.scenario_type, s)
    used = {s.map_id for s in first.values()}
    road_maps = evaluation.road_maps_for(types.ScenarioSet(list(first.values()),
                                                           {m: scenario_set.maps[m] for m in used}))
    for t in types.SCENARIO_TYPES:
        s = first[t]
        out = args.out / f"{t}.png"
        render.render_scenario(s, road_maps[s.map_id], out)
        print(f"{t}: {s.scenario_id} -> {out}")


if __name__ == "__main__":
    main()
