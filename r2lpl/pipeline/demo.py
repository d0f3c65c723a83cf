"""`make demo`: the embedded synthetic default, end to end, on a small budget.

Today this is the benchmark half of the product (the R²LPL rounds plug in after it):
1. generate a small synthetic benchmark (every scenario type),
2. evaluate the expert's log replay and the rule-based planners, NR and R,
3. print the table (score and the papers' metric columns) and draw one scenario.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from r2lpl.sim import evaluation, planners, render, runner
from r2lpl.sim import format as fmt
from r2lpl.sim.synthetic import splits

PLANNERS = ("log-replay", "pdm", "idm", "constant-velocity")
# The papers' per-metric columns (METRICS.md: collisions, TTC, drivable, comfort, progress).
COLUMNS = (
    ("no_ego_at_fault_collisions", "collisions"),
    ("time_to_collision_within_bound", "TTC"),
    ("drivable_area_compliance", "drivable"),
    ("ego_is_comfortable", "comfort"),
    ("ego_progress_along_expert_route", "progress"),
)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/demo"))
    ap.add_argument("--split", default="synth-random")
    ap.add_argument("--num", type=int, default=1, help="scenarios per type")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    console = Console(width=110)
    t0 = time.perf_counter()

    scen_dir = args.out / "scenarios" / args.split
    console.print(f"[bold]1. generate[/bold] {args.split}: {args.num} per type → {scen_dir}")
    scenario_set = splits.generate_split(args.split, num=args.num, seed=args.seed, workers=args.workers)
    fmt.write_scenario_set(scenario_set, scen_dir)
    scenario_set, _ = fmt.read_scenario_set(scen_dir)

    console.print(f"[bold]2. evaluate[/bold] {', '.join(PLANNERS)}, NR and R")
    rows = []
    for planner in PLANNERS:
        for agents, protocol in (("log", "NR"), ("idm", "R")):
            res = evaluation.evaluate_set(scenario_set, planner, runner.SimConfig(controller="lqr", agents=agents),
                                          workers=args.workers)
            res.write(args.out / "eval" / f"{planner}-{protocol}")
            rows.append((planner, protocol, res.summary))

    table = Table(title=f"{args.split} · {len(scenario_set)} scenarios · lqr controller")
    for name in ("planner", "protocol", "score") + tuple(c for _, c in COLUMNS):
        table.add_column(name, justify="left" if name in ("planner", "protocol") else "right")
    for planner, protocol, s in rows:
        table.add_row(planner, protocol, f"{s['score']:.2f}", *[f"{s['metrics'][m]:.3f}" for m, _ in COLUMNS])
    console.print(table)
    summary = {f"{p}/{pr}": s for p, pr, s in rows}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")

    console.print("[bold]3. render[/bold] one scenario with the pdm planner's drive")
    scenario = scenario_set.scenarios[0]
    road_maps = evaluation.road_maps_for(scenario_set)
    sim = runner.simulate(runner.make_batch([scenario], road_maps), planners.make_planner("pdm"))
    keep = sim.simulated[0]
    drive = np.stack([sim.ego.x[0, 0, keep], sim.ego.y[0, 0, keep], sim.ego.heading[0, 0, keep]], -1)
    picture = args.out / f"{scenario.scenario_id}.png"
    render.render_scenario(scenario, road_maps[scenario.map_id], picture, rollout=drive,
                           rollout_label=f"pdm (score {sim.metrics.score[0]:.2f})")
    console.print(f"wrote {args.out / 'summary.json'} and {picture} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
