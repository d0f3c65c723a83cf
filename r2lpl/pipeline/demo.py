"""`make demo`: R²LPL end to end on the embedded synthetic benchmark, on a small budget.

1. a local Prefect server on 127.0.0.1 (a free port; SQLite under ``<store>/.prefect``, analytics
   and telemetry off), started here and stopped by pid at the end;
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

import argparse
import os
import pathlib
import socket
import sys
import time

from rich.console import Console
from rich.table import Table

DEFAULT_STORE = pathlib.Path("runs")
RUN = "demo"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(store: pathlib.Path) -> tuple[object, dict[str, str]]:
    """A Prefect server for this process only (no UI); returns (process, the environment it needs)."""
    from r2lpl.pipeline import serve

    port = _free_port()
    env = serve.prefect_env(store, port, ui=False)
    home = pathlib.Path(env["PREFECT_HOME"])
    home.mkdir(parents=True, exist_ok=True)
    proc = serve._start([serve._prefect(), "server", "start", "--host", "127.0.0.1", "--port", str(port)], env,
                        home / "demo-server.log")
    try:
        serve.wait_healthy(port, proc, home / "demo-server.log")
    except BaseException:
        serve.stop_pid(proc.pid)
        raise
    return proc, env


def drain_prefect() -> None:
    """Flush Prefect's log and event workers while the server still answers: after it stops they
    retry at interpreter exit for minutes ("Error logging to API")."""
    if "prefect" not in sys.modules:
        return
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (APILogWorker, EventsWorker):
        try:
            worker.drain_all(timeout=15)
        except Exception:  # noqa: BLE001 — best effort: never hide the demo's own error
            pass


def stop_server(server) -> None:
    from r2lpl.pipeline import serve

    drain_prefect()
    serve.stop_pid(server.pid)


def round_table(store: pathlib.Path, run: str) -> tuple[Table, list[dict]]:
    """Table II from the catalog: per split x protocol and round, the policy's score and metrics."""
    from r2lpl.pipeline import report
    from r2lpl.storage import catalog as catalog_lib

    cat = catalog_lib.Catalog(store)
    info = report.run_info(cat, run)
    policy = report.policy_scores(cat, run)
    expert = {(e["split"], e["protocol"]): e["score"] for e in report.expert_scores(cat, run, info.expert)}
    table = Table(title=f"R²LPL ({info.variant}) · run {run} · score per round (round 0 = the pretrained base)")
    for name in ("split", "protocol", "round", "score", "Δ base") + tuple(h for _, h in report.METRIC_COLUMNS):
        table.add_column(name, justify="left" if name in ("split", "protocol") else "right")
    out = []
    for split, protocol in sorted({(r["split"], r["protocol"]) for r in policy}):
        for r in report.round_table_rows(policy, split, protocol):
            out.append({"split": split, "protocol": protocol, **r})
            table.add_row(split, protocol, str(r["round"]), f"{r['score']:.2f}", f"{r['delta']:+.2f}",
                          *[f"{r[h]:.1f}" for _, h in report.METRIC_COLUMNS])
        if (split, protocol) in expert:
            table.add_row(split, protocol, "expert", f"{expert[(split, protocol)]:.2f}", "", *[""] * 5,
                          style="dim")
    return table, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=pathlib.Path, default=DEFAULT_STORE, help="store folder (./runs)")
    ap.add_argument("--run", default=RUN)
    ap.add_argument("--preset", default="demo", help="run config preset (demo | tiny | cpu | paper)")
    ap.add_argument("--rounds", type=int, default=None, help="R (default: the preset's rocl.rounds)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="section.field=value")
    ap.add_argument("--report", type=pathlib.Path, default=None, help="report page (default <store>/<run>/report.html)")
    args = ap.parse_args(argv)
    console = Console(width=120)
    store = args.store.expanduser().resolve()
    store.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    from r2lpl.pipeline import config as config_lib

    try:
        cfg = config_lib.load_config(preset=args.preset, overrides=args.overrides)
    except config_lib.ConfigError as e:
        console.print(f"[red]error:[/red] {e}")
        return 2
    rounds = args.rounds or cfg.rocl.rounds
    console.print(f"[bold]1. Prefect server[/bold] on 127.0.0.1 (home {store / '.prefect'})")
    server, env = start_server(store)
    try:
        os.environ.update(env)  # before Prefect is imported: the flow runs against this server
        from r2lpl.pipeline import flows, report

        console.print(f"[bold]2. rocl loop[/bold]: preset {args.preset}, variant {cfg.rocl.variant}, {rounds} rounds "
                      f"on {cfg.scenarios.set_name} (pretraining on {cfg.pretrain.scenarios.set_name}) → {store}")
        flows.rocl_loop(run=args.run, store=str(store), preset=args.preset, rounds=rounds, overrides=args.overrides)
        elapsed = time.perf_counter() - t0
        table, _ = round_table(store, args.run)
        console.print(table)
        out = report.write_report(store, args.run, args.report or store / args.run / "report.html")
        console.print(f"[bold]3. report[/bold] {out}")
        console.print(f"demo done in {elapsed:.0f} s (rounds) / {time.perf_counter() - t0:.0f} s (all); "
                      f"query it: r2lpl sql --store {store} \"SELECT round, split, protocol, score FROM scores "
                      f"WHERE run = '{args.run}' ORDER BY ALL\"")
    finally:
        stop_server(server)
    return 0


if __name__ == "__main__":
    sys.exit(main())
