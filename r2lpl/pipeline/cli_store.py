"""The `r2lpl` commands on a store and its run config: ``flow …`` (the pipeline's Prefect flows),
``report``, ``sql`` and ``config`` (every section's fields, defaults, bounds and descriptions)."""

from __future__ import annotations

import pathlib
from typing import Annotated, Optional

import typer
from rich.table import Table

from r2lpl.pipeline import cli_common


flow_app = typer.Typer(help="Run a pipeline flow (Prefect) against a store: scenarios, evaluate, pretrain, "
                            "rocl (one ROCL round), rocl-loop (rounds 1..R).",
                       no_args_is_help=True)
cli_common.app.add_typer(flow_app, name="flow")
StoreOpt = Annotated[Optional[pathlib.Path], typer.Option(
    "--store", envvar="R2LPL_STORE", help="Store folder (catalog + artifacts); default ./runs.")]
ConfigOpt = Annotated[Optional[pathlib.Path], typer.Option(help="Run config, YAML or JSON (r2lpl.pipeline.config).")]
PresetOpt = Annotated[Optional[str], typer.Option(
    help="tiny | cpu | demo | paper (default: the file's, else cpu).")]
RunOpt = Annotated[str, typer.Option(help="Run id: the store folder the run writes under.")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help=(
    "Override: section.field=value (repeatable); `r2lpl config` lists every field, its default and bounds."))]
DaskOpt = Annotated[Optional[str], typer.Option(help="tcp://HOST:PORT of a Dask scheduler (runner = dask).")]


def _flow(name: str, **params) -> None:
    import contextlib
    import json
    import os

    from r2lpl.pipeline import config as config_lib
    from r2lpl.pipeline import servers

    try:  # the user's errors: one line, before a server starts or anything is written
        cfg = config_lib.load_config(params["config"], preset=params["preset"], overrides=params["overrides"] or [])
        config_lib.check_inputs(cfg)
    except config_lib.ConfigError as e:
        cli_common.fail(str(e))
    servers.ensure_offline()  # before Prefect reads its settings
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from r2lpl.pipeline import flows
    from r2lpl.tasks import common

    params = {k: (str(v) if isinstance(v, pathlib.Path) else v) for k, v in params.items()}
    with contextlib.ExitStack() as stack:
        if not PREFECT_API_URL.value():  # no server given: our own, findable (pids file) and stopped at the end
            store = common.resolve_store(params["store"])
            cli_common.console.print(f"starting a temporary Prefect server (home {servers.home_of(store)}; "
                          f"set PREFECT_API_URL to use a running one)")
            env = stack.enter_context(servers.temporary_server(store, "flow"))
            os.environ.update({k: env[k] for k in ("PREFECT_API_URL", *servers.OFFLINE_ENV)})  # worker processes
            stack.enter_context(temporary_settings({PREFECT_API_URL: env["PREFECT_API_URL"]}))
        result = getattr(flows, name)(**params)
    cli_common.out_console.print_json(json.dumps(result))


@flow_app.command("scenarios")
def flow_scenarios(store: StoreOpt = None, config: ConfigOpt = None, preset: PresetOpt = None,
                   run: RunOpt = "default", set_: SetOpt = None, dask_address: DaskOpt = None) -> None:
    """Generate (or copy in) the run's scenario set and register it in the catalog."""
    _flow("scenarios", run=run, store=store, config=config, preset=preset, overrides=set_, dask_address=dask_address)


@flow_app.command("evaluate")
def flow_evaluate(store: StoreOpt = None, config: ConfigOpt = None, preset: PresetOpt = None,
                  run: RunOpt = "default", round_: Annotated[int, typer.Option(
                      "--round", min=0, help="Round whose artifacts the evaluation writes (0: before any ROCL round).")] = 0,
                  set_: SetOpt = None, dask_address: DaskOpt = None) -> None:
    """Sharded closed-loop evaluation; completed shards are reused on a re-run."""
    _flow("evaluate", run=run, store=store, config=config, preset=preset, round=round_, overrides=set_,
          dask_address=dask_address)


@flow_app.command("pretrain")
def flow_pretrain(store: StoreOpt = None, config: ConfigOpt = None, preset: PresetOpt = None,
                  run: RunOpt = "default", set_: SetOpt = None, dask_address: DaskOpt = None) -> None:
    """Anchors, expert samples and imitation pretraining of the base planner."""
    _flow("pretrain", run=run, store=store, config=config, preset=preset, overrides=set_, dask_address=dask_address)


@flow_app.command("rocl")
def flow_rocl(store: StoreOpt = None, config: ConfigOpt = None, preset: PresetOpt = None,
              run: RunOpt = "default", round_: Annotated[int, typer.Option(
                  "--round", min=1, help="Round r to run: it starts from round r-1's checkpoint and memory.")] = 1,
              set_: SetOpt = None, dask_address: DaskOpt = None) -> None:
    """One ROCL round (rollout, mine, retrieve, train, memory, evaluate) from round r-1's outputs."""
    _flow("rocl_round", run=run, store=store, config=config, preset=preset, round=round_, overrides=set_,
          dask_address=dask_address)


@flow_app.command("rocl-loop")
def flow_rocl_loop(store: StoreOpt = None, config: ConfigOpt = None, preset: PresetOpt = None,
                   run: RunOpt = "default", rounds: Annotated[Optional[int], typer.Option(
                       min=1, help="Last round R (default: rocl.rounds).")] = None,
                   set_: SetOpt = None, dask_address: DaskOpt = None) -> None:
    """Rounds 1..R; complete rounds are reused from the catalog."""
    _flow("rocl_loop", run=run, store=store, config=config, preset=preset, rounds=rounds, overrides=set_,
          dask_address=dask_address)


@cli_common.app.command("report")
def report_cmd(
    run: Annotated[str, typer.Option(help="Run id to report.")],
    out: Annotated[pathlib.Path, typer.Option(help="HTML file to write (one self-contained page).")] = pathlib.Path(
        "report.html"),
    store: StoreOpt = None,
    compare: Annotated[Optional[list[str]], typer.Option(
        help="Runs for the variants table (repeatable; RUN@STORE: a run of another store); default: runs "
             "sharing RUN's prefix.")] = None,
) -> None:
    """An HTML report of a run's ROCL rounds: curves, tables, data evolution, worst scenarios."""
    from r2lpl.pipeline import report
    from r2lpl.storage import catalog as catalog_lib

    try:
        path = report.write_report(store or pathlib.Path("runs"), run, out, compare)
    except (report.ReportError, catalog_lib.CatalogError) as e:
        cli_common.fail(str(e))
    cli_common.console.print(f"wrote {path}")


def _sql_cell(value) -> str:
    from rich.markup import escape

    if value is None:
        return "[dim]NULL[/dim]"
    if isinstance(value, float):
        return f"{value:.6g}"
    return escape(str(value))  # a list prints as "[1, 2]", which rich would read as markup


@cli_common.app.command("sql")
def sql(
    query: Annotated[str, typer.Argument(help="SQL over the catalog tables (runs, artifacts, stage_runs) and "
                                              "views (rollout_steps, …, memory, metrics, scores). Read-only.")],
    store: Annotated[Optional[pathlib.Path], typer.Option(
        "--store", envvar="R2LPL_STORE", help="Store folder holding catalog.duckdb; default ./runs.")] = None,
    as_csv: Annotated[bool, typer.Option("--csv", help="Print all rows as CSV.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print all rows as a JSON array of objects.")] = False,
    max_rows: Annotated[int, typer.Option(min=1, help="Rows shown in the table view.")] = 100,
) -> None:
    """Query a store's catalog read-only and print a table (docs/sql_examples.md has examples)."""
    from r2lpl.storage import catalog as catalog_lib
    from r2lpl.storage import sql as sql_lib

    if as_csv and as_json:
        cli_common.fail("choose one of --csv and --json")
    try:
        result = catalog_lib.Catalog(store or pathlib.Path("runs")).query(query, read_only=True)
    except catalog_lib.CatalogError as e:
        from rich.markup import escape

        # One line however narrow the terminal, and SQL's brackets are not rich markup.
        cli_common.console.print(f"[red]error:[/red] {escape(str(e))}", soft_wrap=True)
        raise typer.Exit(2)
    if as_csv:
        typer.echo(sql_lib.to_csv(result), nl=False)
        return
    if as_json:
        typer.echo(sql_lib.to_json(result))
        return
    table = Table(caption=f"{result.num_rows} row{'s' * (result.num_rows != 1)}"
                          + (f", first {max_rows} shown (--csv / --json print all)" if result.num_rows > max_rows else ""))
    for field in result.schema:
        table.add_column(field.name, justify="right" if _sql_numeric(field.type) else "left", overflow="fold")
    for row in zip(*(col.to_pylist() for col in result.slice(0, max_rows).columns)):
        table.add_row(*(_sql_cell(v) for v in row))
    cli_common.out_console.print(table)


@cli_common.app.command("config")
def config_fields(
    section: Annotated[Optional[str], typer.Argument(help="One section (retrieve, memory, lpl, …); default all.")] = None,
    markdown: Annotated[bool, typer.Option(help="Print docs/config.md (every section as a Markdown table).")] = False,
) -> None:
    """The run config's sections and fields: type, default and description (r2lpl.pipeline.config)."""
    from rich.markup import escape

    from r2lpl.pipeline import config as config_lib

    if section is not None and section not in config_lib.SECTIONS:
        cli_common.fail(f"section {section!r}: choose one of {', '.join(config_lib.SECTIONS)}")
    if markdown:
        typer.echo(config_lib.markdown(), nl=False)
        return
    for name, cls in config_lib.SECTIONS.items():
        if section not in (None, name):
            continue
        table = Table(title=f"{name} ({cls.__module__}.{cls.__name__})", title_justify="left")
        for col in ("field", "type", "default", "description"):
            table.add_column(col, overflow="fold")
        for field, type_, default, doc in config_lib.fields_of(cls):
            table.add_row(*(escape(v) for v in (field, type_, repr(default), doc)))
        cli_common.out_console.print(table)


def _sql_numeric(t) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_decimal(t)
