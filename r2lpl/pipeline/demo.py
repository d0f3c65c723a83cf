"""`make demo`: R²LPL end to end on the embedded synthetic benchmark, on a small budget.

1. a local Prefect server on 127.0.0.1 (a free port; SQLite under ``<store>/.prefect``, analytics
   and telemetry off), started here, named in ``<store>/.prefect/demo-<pid>.pids`` while it runs
   and stopped by pid at the end (after a ``kill -9`` of the demo, the next demo, `make serve`
   or ``python -m r2lpl.pipeline.serve --stop`` stops it: pipeline.servers);
2. the `rocl` loop flow, in this process, with the ``demo`` preset (pipeline.config): it
   generates the rounds' set (synth-hard, one per type) and the pretraining set (synth-train),
   pretrains the base pi_0 (round 0, with the expert's score beside it), then runs R rounds
   (rollout → mine → retrieve → train → memory update → evaluate NR and R);
3. prints the round table (score and the five metric columns per round, the paper's Table II)
   from the catalog, and writes the report page (pipeline.report).

The same code runs bigger: ``--preset cpu`` or ``--set section.field=value`` (e.g.
``--set scenarios.num=4 --set rocl.rounds=5``); a re-run with the same store reuses every
complete stage, so an interrupted demo goes on where it stopped.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import time
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

DEFAULT_STORE = pathlib.Path("runs")
RUN = "demo"


@contextlib.contextmanager
def prefect_server(store: pathlib.Path):
    """The demo's own Prefect server (API only, pipeline.servers.temporary_server); inside, this
    process (and what it starts) talks to it: set before Prefect is first imported."""
    from r2lpl.pipeline import servers

    with servers.temporary_server(store, "demo") as env:
        os.environ.update(env)
        yield env


def round_table(store: pathlib.Path, run: str) -> tuple[Table, list[dict]]:
    """Table II from the catalog: per split x protocol and round, the policy's score and metrics."""
    from r2lpl.pipeline import report
    from r2lpl.storage import catalog as catalog_lib

    cat = catalog_lib.Catalog(store)
    info = report.run_info(cat, run)
    policy = report.policy_scores(cat, run)
    # the named planners' rows under each split x protocol: the expert first, then the others
    reference: dict[str, dict] = {info.expert: {}}
    for r in report.rows(cat, "SELECT planner, split, protocol, avg(score) AS score FROM scores WHERE run = $run "
                              "AND role = 'reference' GROUP BY ALL ORDER BY ALL", run=run):
        reference.setdefault(r["planner"], {})[(r["split"], r["protocol"])] = r["score"]
    table = Table(title=f"R²LPL ({info.variant}) · run {run} · score per round (round 0 = the pretrained base)")
    for name in ("split", "protocol", "round", "score", "Δ base") + tuple(h for _, h in report.METRIC_COLUMNS):
        table.add_column(name, justify="left" if name in ("split", "protocol") else "right")
    out = []
    for split, protocol in sorted({(r["split"], r["protocol"]) for r in policy}):
        for r in report.round_table_rows(policy, split, protocol):
            out.append({"split": split, "protocol": protocol, **r})
            table.add_row(split, protocol, str(r["round"]), f"{r['score']:.2f}", f"{r['delta']:+.2f}",
                          *[f"{r[h]:.1f}" for _, h in report.METRIC_COLUMNS])
        for name, scores in reference.items():
            if (split, protocol) in scores:
                table.add_row(split, protocol, "expert" if name == info.expert else name,
                              f"{scores[(split, protocol)]:.2f}", "", *[""] * 5, style="dim")
    return table, out


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command(help=__doc__)
def main(
    store: Annotated[pathlib.Path, typer.Option(help="Store folder (catalog + artifacts).")] = DEFAULT_STORE,
    run: Annotated[str, typer.Option(help="Run id: the store folder the run writes under.")] = RUN,
    preset: Annotated[str, typer.Option(help="Run config preset: demo | tiny | cpu | paper.")] = "demo",
    rounds: Annotated[Optional[int], typer.Option(min=1, help="Last round R (default: the preset's rocl.rounds).")]
    = None,
    overrides: Annotated[Optional[list[str]], typer.Option(
        "--set", help="Override: section.field=value (repeatable).")] = None,
    report_path: Annotated[Optional[pathlib.Path], typer.Option(
        "--report", help="Report page (default <store>/<run>/report.html).")] = None,
) -> None:
    console = Console(width=120)
    overrides = list(overrides or [])
    t0 = time.perf_counter()

    from r2lpl.pipeline import config as config_lib

    try:  # the user's errors: one line, before a server starts or anything is written
        cfg = config_lib.load_config(preset=preset, overrides=overrides)
        config_lib.check_inputs(cfg)
    except config_lib.ConfigError as e:
        console.print(f"[red]error:[/red] {e}", soft_wrap=True)
        raise typer.Exit(2)
    store = store.expanduser().resolve()
    store.mkdir(parents=True, exist_ok=True)
    rounds = rounds or cfg.rocl.rounds
    console.print(f"[bold]1. Prefect server[/bold] on 127.0.0.1 (home {store / '.prefect'})")
    with prefect_server(store):
        from r2lpl.pipeline import flows, report

        console.print(f"[bold]2. rocl loop[/bold]: preset {preset}, variant {cfg.rocl.variant}, {rounds} rounds "
                      f"on {cfg.scenarios.set_name} (pretraining on {cfg.pretrain.scenarios.set_name}) → {store}")
        flows.rocl_loop(run=run, store=str(store), preset=preset, rounds=rounds, overrides=overrides)
        elapsed = time.perf_counter() - t0
        table, _ = round_table(store, run)
        console.print(table)
        out = report.write_report(store, run, report_path or store / run / "report.html")
        console.print(f"[bold]3. report[/bold] {out}")
        console.print(f"demo done in {elapsed:.0f} s (rounds) / {time.perf_counter() - t0:.0f} s (all); "
                      f"query it: r2lpl sql --store {store} \"SELECT round, split, protocol, score FROM scores "
                      f"WHERE run = '{run}' ORDER BY ALL\"")


if __name__ == "__main__":
    app()
