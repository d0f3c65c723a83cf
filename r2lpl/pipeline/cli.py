"""The `r2lpl` command line: thin typed wrappers over library functions."""

from __future__ import annotations

import enum
import pathlib
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(help="R²LPL: rollout-retrieval lifelong policy learning for driving planners.",
                  no_args_is_help=True, pretty_exceptions_enable=False)
import_app = typer.Typer(help="Convert real recorded logs into a scenario set (FORMAT.md).",
                         no_args_is_help=True)
app.add_typer(import_app, name="import")
console = Console(stderr=True)
out_console = Console()


class Controller(str, enum.Enum):
    lqr = "lqr"
    perfect = "perfect"


class Agents(str, enum.Enum):
    log = "log"
    idm = "idm"


def _fail(message: str) -> None:
    console.print(f"[red]error:[/red] {message}")
    raise typer.Exit(2)


def _read_set(path: pathlib.Path, skip_invalid: bool = False):
    from r2lpl.sim import format as fmt

    try:
        scenario_set, skipped = fmt.read_scenario_set(path, skip_invalid=skip_invalid)
    except fmt.ScenarioFormatError as e:
        _fail(str(e))
    for reason in skipped:
        console.print(f"[yellow]skipped:[/yellow] {reason}")
    return scenario_set


def _print_summary(summary: dict, title: str) -> None:
    from r2lpl.sim import metrics

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("mean", justify="right")
    table.add_row("[bold]score[/bold] (× 100)", f"[bold]{summary['score']:.2f}[/bold]")
    table.add_row("scenarios", str(summary["num_scenarios"]))
    for name in metrics.METRIC_NAMES:
        table.add_row(name, f"{summary['metrics'][name]:.3f}")
    out_console.print(table)
    if len(summary.get("by_type", {})) > 1:
        per_type = Table(title="by scenario type")
        per_type.add_column("type")
        per_type.add_column("n", justify="right")
        per_type.add_column("score", justify="right")
        for t, row in summary["by_type"].items():
            per_type.add_row(t, str(row["num_scenarios"]), f"{row['score']:.2f}")
        out_console.print(per_type)


@app.command()
def evaluate(
    scenarios: Annotated[pathlib.Path, typer.Option(help="Scenario set folder (FORMAT.md).")],
    planner: Annotated[str, typer.Option(help="log-replay | constant-velocity | idm | …")],
    out: Annotated[pathlib.Path, typer.Option(help="Folder for metrics.parquet and summary.json.")],
    controller: Annotated[Controller, typer.Option(help="Ego controller.")] = Controller.lqr,
    agents: Annotated[Agents, typer.Option(help="log = non-reactive (NR), idm = reactive (R).")] = Agents.log,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 1,
    batch_size: Annotated[int, typer.Option(min=1, help="Scenarios simulated in lockstep.")] = 64,
    skip_invalid: Annotated[bool, typer.Option(help="Skip invalid scenarios with a reason.")] = False,
) -> None:
    """Closed-loop evaluation of a planner: per-scenario metrics and the benchmark score."""
    from r2lpl.sim import evaluation, planners, runner

    try:
        planners.make_planner(planner)
    except (KeyError, ValueError) as e:
        _fail(str(e.args[0] if e.args else e))
    scenario_set = _read_set(scenarios, skip_invalid)
    cfg = runner.SimConfig(controller=controller.value, agents=agents.value)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=True) as progress:
        task = progress.add_task(f"{planner} {cfg.controller}/{cfg.agents}", total=len(scenario_set))
        result = evaluation.evaluate_set(scenario_set, planner, cfg, batch_size=batch_size,
                                         workers=workers,
                                         on_batch=lambda n: progress.advance(task, n))
    result.write(out)
    _print_summary(result.summary, f"{planner} · {cfg.controller} · "
                   f"{'NR' if cfg.agents == 'log' else 'R'} · {scenarios}")
    console.print(f"wrote {out / 'metrics.parquet'} and {out / 'summary.json'}")


class Split(str, enum.Enum):
    synth_val = "synth-val"
    synth_random = "synth-random"
    synth_hard = "synth-hard"
    synth_train = "synth-train"


@app.command()
def generate(
    split: Annotated[Split, typer.Option(help="Benchmark split or the training pool (recipes in "
                                              "r2lpl.sim.synthetic.splits).")],
    out: Annotated[pathlib.Path, typer.Option(help="Output scenario set folder (FORMAT.md).")],
    num: Annotated[Optional[int], typer.Option(min=1, help="Scenarios per type (synth-hard: kept of 5x as "
                                                           "many candidates); default: the split's.")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Split seed: same seed, byte-identical files.")] = 0,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 1,
) -> None:
    """Generate a synthetic scenario set: the 14 scenario types driven by the privileged expert."""
    from r2lpl.sim import format as fmt
    from r2lpl.sim.synthetic import splits

    total = sum(splits.candidate_counts(split.value, num).values())
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=True) as progress:
        task = progress.add_task(f"{split.value} (maps, then scenarios)", total=total)
        scenario_set, report = splits.generate_split_with_report(
            split.value, num=num, seed=seed, workers=workers, on_progress=lambda n: progress.advance(task, n))
    fmt.write_scenario_set(scenario_set, out)
    table = Table(title=f"{split.value} · seed {seed} · {report.seconds:.0f} s")
    table.add_column("type", no_wrap=True, min_width=max(len(t) for t in report.counts))
    for name in ("kept", "candidates", "draws", "rejected", "discarded", "redrawn"):
        table.add_column(name, justify="right")
    for t, n in report.counts.items():
        table.add_row(t, str(n), str(report.candidates[t]), str(report.attempts[t]), str(report.rejected[t]),
                      str(report.discarded[t]), str(report.redrawn[t]))
    table.add_row("all", str(report.total), *(str(sum(getattr(report, k).values()))
                                              for k in ("candidates", "attempts", "rejected", "discarded", "redrawn")))
    out_console.print(table)
    console.print(f"wrote {report.total} scenarios on {len(scenario_set.maps)} maps to {out}")


def _import(kind: str, sources: list[pathlib.Path], out: pathlib.Path) -> None:
    from r2lpl.sim import format as fmt
    from r2lpl.sim import importers

    for src in sources:
        if not src.exists():
            _fail(f"{src}: no such file or folder")
    fn = importers.import_av2 if kind == "av2" else importers.import_scenarionet
    scenario_set, rejected = fn(sources)
    for reason in rejected:
        console.print(f"[yellow]rejected:[/yellow] {reason}")
    if not scenario_set.scenarios:
        _fail(f"no scenario could be imported from {', '.join(map(str, sources))}")
    fmt.write_scenario_set(scenario_set, out)
    console.print(f"wrote {len(scenario_set)} scenarios ({len(rejected)} rejected) to {out}")


@import_app.command("av2")
def import_av2(
    sources: Annotated[list[pathlib.Path], typer.Argument(help="Scenario/log folders, or folders of them.")],
    out: Annotated[pathlib.Path, typer.Option(help="Output scenario set folder.")],
) -> None:
    """Argoverse 2 motion-forecasting scenarios and sensor-log annotations."""
    _import("av2", sources, out)


@import_app.command("scenarionet")
def import_scenarionet(
    sources: Annotated[list[pathlib.Path], typer.Argument(help="Pickled scenario files, or folders of them.")],
    out: Annotated[pathlib.Path, typer.Option(help="Output scenario set folder.")],
) -> None:
    """ScenarioNet unified descriptions (nuScenes, Waymo, nuPlan conversions)."""
    _import("scenarionet", sources, out)


@app.command()
def render(
    scenarios: Annotated[pathlib.Path, typer.Option(help="Scenario set folder.")],
    scenario_id: Annotated[str, typer.Option(help="Scenario to draw.")],
    out: Annotated[pathlib.Path, typer.Option(help="PNG file to write.")],
    rollout: Annotated[Optional[str], typer.Option(
        help="Also simulate this planner and draw its drive (e.g. idm).")] = None,
    controller: Annotated[Controller, typer.Option()] = Controller.lqr,
    agents: Annotated[Agents, typer.Option()] = Agents.log,
) -> None:
    """Draw the map, lanes, boxes and the ego's drive of one scenario."""
    import numpy as np

    from r2lpl.sim import evaluation, planners, render as render_lib, runner

    scenario_set = _read_set(scenarios)
    try:
        scenario = scenario_set.by_id(scenario_id)
    except KeyError:
        _fail(f"{scenarios}: no scenario {scenario_id!r}")
    road_maps = evaluation.road_maps_for(scenario_set)
    drive, label = None, "simulated"
    if rollout:
        cfg = runner.SimConfig(controller=controller.value, agents=agents.value)
        res = runner.simulate(runner.make_batch([scenario], road_maps), planners.make_planner(rollout), cfg)
        sim = res.simulated[0]
        drive = np.stack([res.ego.x[0, 0, sim], res.ego.y[0, 0, sim], res.ego.heading[0, 0, sim]], -1)
        label = f"{rollout} (score {res.metrics.score[0]:.2f})"
    out.parent.mkdir(parents=True, exist_ok=True)
    render_lib.render_scenario(scenario, road_maps[scenario.map_id], out, rollout=drive, rollout_label=label)
    console.print(f"wrote {out}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
