"""The `r2lpl` command line: thin typed wrappers over library functions. This module holds the
commands on scenario sets and checkpoints (evaluate, generate, import, render, r2, pretrain);
`cli_store` those on a store and its run config (flow, report, sql, config)."""

from __future__ import annotations

import enum
import pathlib
from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from r2lpl.pipeline import cli_common

app = cli_common.app  # the `r2lpl` entry point (pyproject.toml)
console, out_console, _fail = cli_common.console, cli_common.out_console, cli_common.fail
import_app = typer.Typer(help="Convert real recorded logs into a scenario set (FORMAT.md).",
                         no_args_is_help=True)
app.add_typer(import_app, name="import")


class Controller(str, enum.Enum):
    lqr = "lqr"
    perfect = "perfect"


class Agents(str, enum.Enum):
    log = "log"
    idm = "idm"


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
    mcap_dir: Annotated[Optional[pathlib.Path], typer.Option(
        help="Also write each scenario's drive as <scenario_id>.mcap here (open in Foxglove).")] = None,
) -> None:
    """Closed-loop evaluation of a planner: per-scenario metrics and the benchmark score."""
    from r2lpl.model import policy
    from r2lpl.sim import evaluation, registry, runner

    policy.register()  # checkpoint:PATH
    try:
        registry.make_planner(planner)
    except (KeyError, ValueError) as e:
        _fail(str(e.args[0] if e.args else e))
    scenario_set = _read_set(scenarios, skip_invalid)
    cfg = runner.SimConfig(controller=controller.value, agents=agents.value)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=True) as progress:
        task = progress.add_task(f"{planner} {cfg.controller}/{cfg.agents}", total=len(scenario_set))
        result = evaluation.evaluate_set(scenario_set, planner, cfg, batch_size=batch_size,
                                         workers=workers, mcap_dir=mcap_dir,
                                         on_batch=lambda n: progress.advance(task, n))
    result.write(out)
    _print_summary(result.summary, f"{planner} · {cfg.controller} · "
                   f"{'NR' if cfg.agents == 'log' else 'R'} · {scenarios}")
    console.print(f"wrote {out / 'metrics.parquet'} and {out / 'summary.json'}")
    if mcap_dir is not None:
        console.print(f"wrote {len(scenario_set)} MCAP drive logs to {mcap_dir}")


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
    table.add_column("type", no_wrap=True)
    for name in ("kept", "candidates", "draws", "rejected", "discarded", "redrawn"):
        table.add_column(name, justify="right", no_wrap=True, min_width=len(name))
    for t, n in report.counts.items():
        table.add_row(t, str(n), str(report.candidates[t]), str(report.attempts[t]), str(report.rejected[t]),
                      str(report.discarded[t]), str(report.redrawn[t]))
    table.add_row("all", str(report.total), *(str(sum(getattr(report, k).values()))
                                              for k in ("candidates", "attempts", "rejected", "discarded", "redrawn")))
    out_console.print(table, width=max(out_console.width, 140))  # type names are up to 54 characters
    console.print(f"wrote {report.total} scenarios on {len(scenario_set.maps)} maps to {out}")


def _import(kind: str, sources: list[pathlib.Path], out: pathlib.Path, **options) -> None:
    from r2lpl.sim import format as fmt
    from r2lpl.sim import importers

    for src in sources:
        if not src.exists():
            _fail(f"{src}: no such file or folder")
    fn = importers.import_av2 if kind == "av2" else importers.import_scenarionet
    scenario_set, rejected = fn(sources, **options)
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
    ego_smoothing_s: Annotated[Optional[float], typer.Option(
        min=0.0, help="[s] Savitzky-Golay window of the ego's poses; 0 keeps the source's raw poses. "
                      "Default: the dataset's (nuScenes 3 s; others raw).")] = None,
) -> None:
    """ScenarioNet unified descriptions (nuScenes, Waymo, nuPlan conversions)."""
    _import("scenarionet", sources, out, ego_smoothing_s=ego_smoothing_s)


@app.command()
def render(
    out: Annotated[pathlib.Path, typer.Option(help="PNG file to write.")],
    scenarios: Annotated[Optional[pathlib.Path], typer.Option(help="Scenario set folder.")] = None,
    scenario_id: Annotated[Optional[str], typer.Option(help="Scenario to draw.")] = None,
    mcap: Annotated[Optional[pathlib.Path], typer.Option(
        help="Draw a recorded drive (.mcap from evaluate --mcap-dir) instead of a scenario set.")] = None,
    rollout: Annotated[Optional[str], typer.Option(
        help="Also simulate this planner and draw its drive (e.g. idm).")] = None,
    controller: Annotated[Controller, typer.Option()] = Controller.lqr,
    agents: Annotated[Agents, typer.Option()] = Agents.log,
    mined: Annotated[Optional[pathlib.Path], typer.Option(
        help="Draw a mined state: a targets .parquet (or a folder of them, e.g. `r2lpl r2 --out`).")] = None,
    row: Annotated[int, typer.Option(min=0, help="With --mined: the targets row to draw.")] = 0,
    anchors: Annotated[Optional[pathlib.Path], typer.Option(
        help="With --mined: anchors.npz or a checkpoint .pt (default: anchors.npz beside the targets).")] = None,
    rollout_strip: Annotated[Optional[pathlib.Path], typer.Option(
        help="Draw a rollout strip: a folder with rollout_steps*.parquet and targets*.parquet.")] = None,
) -> None:
    """Draw the map, lanes, boxes and the ego's drive of one scenario (or of an MCAP drive log,
    a mined state with its candidates: --mined, or a rollout's failure window: --rollout-strip)."""
    import numpy as np

    from r2lpl.sim import evaluation, registry, render as render_lib, runner

    if mined is not None or rollout_strip is not None:
        _render_r2(out, scenarios, scenario_id, mined, row, anchors, rollout_strip)
        return
    if mcap is not None:
        from r2lpl.storage import drive_log, mcap_log

        try:
            log = mcap_log.read_drive(mcap)
        except drive_log.DriveLogError as e:
            _fail(str(e))
        out.parent.mkdir(parents=True, exist_ok=True)
        render_lib.draw_drive(log, out)
        console.print(f"wrote {out}")
        return
    if scenarios is None or scenario_id is None:
        _fail("render: give --scenarios and --scenario-id, or --mcap FILE")
    scenario_set = _read_set(scenarios)
    try:
        scenario = scenario_set.by_id(scenario_id)
    except KeyError:
        _fail(f"{scenarios}: no scenario {scenario_id!r}")
    road_maps = evaluation.road_maps_for(scenario_set)
    drive, label = None, "simulated"
    if rollout:
        from r2lpl.model import policy

        policy.register()  # checkpoint:PATH
        cfg = runner.SimConfig(controller=controller.value, agents=agents.value)
        res = runner.simulate(runner.make_batch([scenario], road_maps), registry.make_planner(rollout), cfg)
        sim = res.simulated[0]
        drive = np.stack([res.ego.x[0, 0, sim], res.ego.y[0, 0, sim], res.ego.heading[0, 0, sim]], -1)
        label = f"{rollout} (score {res.metrics.score[0]:.2f})"
    out.parent.mkdir(parents=True, exist_ok=True)
    render_lib.render_scenario(scenario, road_maps[scenario.map_id], out, rollout=drive, rollout_label=label)
    console.print(f"wrote {out}")


def stored_retrieve_config(path: pathlib.Path):
    """The retrieve section a ``targets`` file (or folder) was made with: that of its run when it
    lies in a store (``<store>/<run>/round=<r>/...`` beside ``catalog.duckdb``), so a drawing
    recomputes the scores the run stored; the defaults elsewhere (e.g. `r2lpl r2 --out`)."""
    from r2lpl.pipeline import config as config_lib
    from r2lpl.storage import catalog as catalog_lib
    from r2lpl.storage import catalog_file
    from r2lpl.tasks import retrieve as retrieve_lib

    here = path.resolve()
    for root in here.parents:
        if (root / catalog_file.CATALOG_FILE).is_file():
            config = catalog_lib.Catalog(root).run_config(here.relative_to(root).parts[0])
            if config is not None:
                return config_lib.section_of("retrieve", config.get("retrieve"))
            break
    return retrieve_lib.RetrievalConfig()


def _render_r2(out, scenarios, scenario_id, mined, row, anchors, rollout_strip) -> None:
    from r2lpl.model import anchors as anchors_lib
    from r2lpl.model import checkpoint as checkpoint_lib
    from r2lpl.sim import evaluation
    from r2lpl.tasks import pictures

    if scenarios is None:
        _fail("render --mined/--rollout-strip: give --scenarios, the set the rollout ran on")
    scenario_set = _read_set(scenarios)
    road_maps = evaluation.road_maps_for(scenario_set)
    try:
        targets = pictures.read_tables(mined or rollout_strip, "targets")
    except ValueError as e:
        _fail(str(e))
    if mined is not None:
        if row >= targets.num_rows:
            _fail(f"{mined}: --row {row} but the targets have {targets.num_rows} rows")
        rec = targets.slice(row, 1).to_pylist()[0]
        src = anchors or ((mined if mined.is_dir() else mined.parent) / "anchors.npz")
        try:
            lib = (checkpoint_lib.load_checkpoint(src)[1] if src.suffix == ".pt" else anchors_lib.load_library(src))
        except (OSError, ValueError) as e:
            _fail(f"{src}: cannot read the anchors ({e}); give --anchors anchors.npz or a checkpoint .pt")
        scenario = scenario_set.by_id(rec["scenario_id"])
        pictures.mined_state_figure(rec, scenario, road_maps[scenario.map_id], lib, out,
                                    stored_retrieve_config(mined))
    else:
        steps = pictures.read_tables(rollout_strip, "rollout_steps")
        if scenario_id is None:  # the scenario with the most failure-window frames
            ids = [r["scenario_id"] for r in targets.select(["scenario_id", "reasons"]).to_pylist()
                   if "failure" in r["reasons"]] or targets.column("scenario_id").to_pylist()
            if not ids:
                _fail(f"{rollout_strip}: no mined frame to draw; give --scenario-id")
            scenario_id = max(sorted(set(ids)), key=ids.count)
        try:
            scenario = scenario_set.by_id(scenario_id)
        except KeyError:
            _fail(f"{scenarios}: no scenario {scenario_id!r}")
        pictures.rollout_strip_figure(steps, targets, scenario, road_maps[scenario.map_id], out)
    console.print(f"wrote {out}")


class RetrievalMode(str, enum.Enum):
    r2 = "r2"
    road = "road"


@app.command("r2")
def r2(
    checkpoint: Annotated[pathlib.Path, typer.Option(help="Policy checkpoint pi_r (.pt).")],
    scenarios: Annotated[pathlib.Path, typer.Option(help="Scenario set folder (FORMAT.md).")],
    out: Annotated[pathlib.Path, typer.Option(help="Folder for the tables, samples.npz and summary.json.")],
    mode: Annotated[RetrievalMode, typer.Option(help="r2: retrieved targets; road: RoaD-style (log re-anchored).")]
    = RetrievalMode.r2,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (one rollout batch each).")] = 1,
    batch_size: Annotated[int, typer.Option(min=1, help="Scenarios simulated in lockstep.")] = 64,
) -> None:
    """The R² check: rollout → mine → retrieve, then 4 s from each mined state with the target vs
    the policy's own choice (collision and off-road rates)."""

    from r2lpl.model import checkpoint as checkpoint_lib
    from r2lpl.sim import evaluation
    from r2lpl.tasks import r2check, retrieve, rollout

    try:
        _, library, _ = checkpoint_lib.load_checkpoint(checkpoint)
    except (OSError, ValueError) as e:
        _fail(str(e))
    scenario_set = _read_set(scenarios)
    cfg = r2check.R2CheckConfig(rollout=rollout.RolloutConfig(batch_size=batch_size),
                                retrieval=retrieve.RetrievalConfig(mode=mode.value))
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=True) as progress:
        task = progress.add_task(f"R² check ({mode.value})", total=len(scenario_set))
        result = r2check.r2check(scenario_set.scenarios, evaluation.road_maps_for(scenario_set), str(checkpoint), cfg,
                                 workers=workers, on_chunk=lambda n: progress.advance(task, n))
    r2check.write(result, out, library)
    _print_r2(result.summary, f"{checkpoint.name} · {scenarios.name} · mode {mode.value}")
    console.print(f"wrote {out}/ (rollout_steps, rollout_events, mined_frames, targets, resim .parquet; "
                  "samples.npz, anchors.npz, summary.json)")


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _print_r2(s: dict, title: str) -> None:
    t = Table(title=f"mined frames by reason · {title}")
    for c in ("reason", "frames", "as primary", "discarded", "discarded %"):
        t.add_column(c, justify="left" if c == "reason" else "right")
    for name, r in s["by_reason"].items():
        t.add_row(name, str(r["frames"]), str(r["primary"]), str(r["discarded"]), _pct(r["discarded_fraction"]))
    t.add_row("[bold]all[/bold]", str(s["mined"]), str(s["mined"]), str(s["discarded"]), _pct(s["discarded_fraction"]))
    out_console.print(t)
    t = Table(title="mined frames by class (METHOD.md §5.1)")
    for c in ("class", "frames", "kept", "discarded"):
        t.add_column(c, justify="left" if c == "class" else "right")
    for name, r in s["by_class"].items():
        t.add_row(name, str(r["frames"]), str(r["kept"]), str(r["frames"] - r["kept"]))
    out_console.print(t)
    t = Table(title="unrecoverable (discarded) by reason")
    t.add_column("reason")
    t.add_column("frames", justify="right")
    t.add_column("of mined", justify="right")
    for k, v in s["unrecoverable"].items():
        t.add_row(k, str(v), _pct(v / s["mined"] if s["mined"] else None))
    out_console.print(t)
    t = Table(title=f"re-simulated {s['horizon_steps'] / 10:.0f} s from each kept mined state (LQR, NR)")
    for c in ("frames", "plan held", "collision", "off-road", "either"):
        t.add_column(c, justify="left" if c in ("frames", "plan held") else "right")
    for group, rows in [("all", s["resim"])] + [(k, v) for k, v in s["resim_by_reason"].items() if v["frames"]]:
        for who, label in (("target", "retrieved target"), ("own", "policy's own choice")):
            r = rows[who]
            t.add_row(f"{group} ({rows['frames']})" if who == "target" else "", label, _pct(r["collision"]),
                      _pct(r["off_road"]), _pct(r["failure"]))
    out_console.print(t)


@app.command(add_help_option=False, context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def pretrain(ctx: typer.Context) -> None:
    """Pretrain the base policy on expert states (METHOD.md §3); its options: `r2lpl pretrain --help`."""
    def config_type() -> type:
        from r2lpl.tasks import pretrain as pretrain_lib

        return pretrain_lib.PretrainConfig

    cli_common.run_config_command(ctx, _pretrain, config_type, skip=("scenarios", "train", "base_checkpoint"))


def _pretrain(
    scenarios: Annotated[pathlib.Path, typer.Option(help="Training scenario set folder (FORMAT.md).")],
    out: Annotated[pathlib.Path, typer.Option(help="Folder for anchors.npz, planner.pt, pretrain.json.")],
    val_scenarios: Annotated[Optional[pathlib.Path], typer.Option(
        help="Validation set: its loss and the checkpoint's closed-loop NR score (default: the loss on "
             "held-out training scenarios, no closed loop).")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes for sampling and evaluation.")] = 1,
    overrides: list[str] = (),
) -> None:
    """Pretrain the base policy on expert states: anchor library, samples, training (METHOD.md §3).
    The options below --workers are the pipeline's `pretrain` section (`r2lpl config pretrain`)."""
    from r2lpl.pipeline import config as config_lib
    from r2lpl.tasks import pretrain as pretrain_lib

    try:
        cfg = config_lib.section_from("pretrain", {"scenarios": {"path": str(scenarios), "workers": workers}},
                                      overrides, "r2lpl pretrain")
    except config_lib.ConfigError as e:
        _fail(str(e))
    if cfg.base_checkpoint:
        _fail("r2lpl pretrain: base_checkpoint starts a run from a trained base; this command trains one")
    try:
        pretrain_lib.train_config(cfg)  # a bad train.* field: refused before any work
    except ValueError as e:
        _fail(f"r2lpl pretrain: {e}")
    train_set = _read_set(scenarios)
    val_set = None
    if val_scenarios:  # the same folder is read once: its maps are then built once
        same = val_scenarios.resolve() == scenarios.resolve()
        val_set = train_set if same else _read_set(val_scenarios)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console,
                  transient=True) as progress:
        def on_stage(name: str, total: int):
            task = progress.add_task(name.replace("_", " "), total=total, info="scenarios")
            return lambda n: progress.advance(task, n)

        train_task = None

        def on_progress(p: dict) -> None:
            nonlocal train_task
            if train_task is None:
                train_task = progress.add_task("train", total=p["total_steps"], info="")
            progress.update(train_task, completed=p["step"],
                            info=f"loss {p['loss']:.3f} · {p['samples_per_s']:.0f} samples/s")

        try:
            figures = pretrain_lib.pretrain_from_scenarios(train_set, val_set, cfg, out, on_stage=on_stage,
                                                           on_progress=on_progress)
        except ValueError as e:
            _fail(str(e))
        if val_set is not None:
            figures["closed_loop"] = _closed_loop_nr(val_set, out / "planner.pt", workers, progress)
    from r2lpl.model import train as train_lib

    train_lib.write_report(figures, out / "pretrain.json")
    t = figures["train"]
    table = Table(title=f"pretrain · {cfg.preset} · {scenarios}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_row("anchors K", str(figures["library"]["k"]))
    table.add_row("training samples (with a positive)", f"{t['num_samples']} (+{t['num_skipped']} without)")
    table.add_row("expert samples / s", f"{figures['train_samples']['samples_per_s']:.1f}")
    table.add_row("steps · epochs", f"{t['steps']} · {t['epochs']:.2f}")
    table.add_row("training samples / s", f"{t['samples_per_s']:.1f}")
    table.add_row("train loss · top-1", f"{t['train_loss']:.4f} · {t['train_top1']:.3f}")
    if t["val_loss"] is not None:
        table.add_row(f"validation loss · top-1 ({figures['validation']})",
                      f"{t['val_loss']:.4f} · {t['val_top1']:.3f}")
    if "closed_loop" in figures:
        table.add_row("[bold]closed-loop NR score[/bold] (× 100)", f"[bold]{figures['closed_loop']['score']:.2f}[/bold]")
    out_console.print(table)
    console.print(f"wrote {out / 'anchors.npz'}, {out / 'planner.pt'} and {out / 'pretrain.json'}")


def _closed_loop_nr(scenario_set, checkpoint: pathlib.Path, workers: int, progress: Progress) -> dict:
    """The checkpoint's NR benchmark summary (LQR controller, log agents) on a scenario set."""
    from r2lpl.model import policy
    from r2lpl.sim import evaluation, runner

    import torch

    policy.register()
    task = progress.add_task("closed loop NR", total=len(scenario_set), info="scenarios")
    # one intra-op thread: small per-step forwards on a shared CPU ran 27x slower with two
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = evaluation.evaluate_set(scenario_set, f"checkpoint:{checkpoint}", runner.SimConfig(),
                                         workers=workers, on_batch=lambda n: progress.advance(task, n))
    finally:
        torch.set_num_threads(threads)
    return result.summary


# the store's commands (flow, report, sql, config), listed after these in --help
from r2lpl.pipeline import cli_store  # noqa: E402, F401


def main() -> None:
    app()


if __name__ == "__main__":
    main()
