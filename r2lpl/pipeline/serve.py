"""`make serve`: a local Prefect server + process worker for the r2lpl deployments, in the foreground.

1. a Prefect server on 127.0.0.1 (SQLite in ``<store>/.prefect``, analytics and telemetry off,
   no outbound calls: pipeline.servers), started in its own process group; wait until
   /api/health answers;
2. the process work pool ``r2lpl`` and the deployments of prefect.yaml (``prefect deploy --all``);
3. a process worker, in its own process group (a worker started from a non-interactive shell
   ignores SIGINT, so it is stopped by pid: SIGTERM, then SIGKILL);
4. the pids (this process's too) go to ``<store>/.prefect/serve.pids`` before either answers;
   on Ctrl-C or SIGTERM (or if either process dies) the worker and its flow runs are stopped,
   then the server, and the file is removed. After a ``kill -9`` of this process the next
   start stops what the file names; ``--stop`` stops every server a pids file of the store
   names (this one's, and the temporary servers of `r2lpl flow` and the demo).
"""

from __future__ import annotations

import os
import pathlib
import signal
import sys
import time
from typing import Annotated, Optional

import typer

from r2lpl.pipeline import servers

REPO = servers.REPO
WORK_POOL = "r2lpl"
DEFAULT_PORT = 4200
PIDS_FILE = servers.SERVE_PIDS
# the names tests and the demo used before pipeline.servers held them
prefect_env = servers.prefect_env
_prefect = servers.prefect_exe
_start = servers.start_process
_tail = servers.tail
wait_healthy = servers.wait_healthy
stop_pid = servers.stop_pid


def _run_cli(args: list[str], env: dict[str, str], log_path: pathlib.Path, timeout_s: float = 300) -> None:
    import subprocess

    with open(log_path, "ab") as log:
        res = subprocess.run([_prefect(), *args], env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, timeout=timeout_s)
    if res.returncode:
        raise RuntimeError(f"`prefect {' '.join(args)}` failed ({res.returncode}); {log_path}:\n{_tail(log_path)}")


class _Stop(Exception):
    pass


def _raise_stop(signum, frame) -> None:
    raise _Stop(signal.Signals(signum).name)


def serve(store: pathlib.Path, port: int = DEFAULT_PORT, ui: bool = True, ready_file: pathlib.Path | None = None) -> int:
    store = store.expanduser().resolve()
    home = servers.home_of(store)
    home.mkdir(parents=True, exist_ok=True)
    pids_path = home / PIDS_FILE
    cleaned = servers.clean_stale(home)  # what a killed serve, demo or `r2lpl flow` left running
    if cleaned:
        print(f"[serve] stopped {cleaned}, left running by a killed run", flush=True)
    if pids_path.exists():
        print(f"error: {pids_path} names running processes: another `make serve` on this store? "
              f"Stop it with `python -m r2lpl.pipeline.serve --stop --store {store}`", file=sys.stderr)
        return 2
    env = prefect_env(store, port, ui)
    pids = {servers.OWNER: servers.entry(os.getpid())}
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)
    server = worker = None
    try:
        print(f"[serve] Prefect server on http://127.0.0.1:{port} (home {home})", flush=True)
        server = servers.start_server_process(env, home / "server.log")
        pids["server"] = servers.entry(server.pid)
        servers.write_pids(pids_path, pids)
        wait_healthy(port, server, home / "server.log")
        print(f"[serve] work pool {WORK_POOL!r}, deployments from {REPO / 'prefect.yaml'}", flush=True)
        _run_cli(["work-pool", "create", WORK_POOL, "--type", "process", "--overwrite"], env, home / "deploy.log")
        _run_cli(["--no-prompt", "deploy", "--all"], env, home / "deploy.log")
        worker = _start([_prefect(), "worker", "start", "--pool", WORK_POOL, "--type", "process"], env,
                        home / "worker.log")
        pids["worker"] = servers.entry(worker.pid)
        servers.write_pids(pids_path, pids)
        print(f"[serve] worker pid {worker.pid}, server pid {server.pid} ({pids_path})", flush=True)
        print(f"[serve] ready. In another shell:\n  export PREFECT_API_URL=http://127.0.0.1:{port}/api\n"
              f"  prefect deployment run evaluate/tiny -p run=demo --watch\n[serve] Ctrl-C stops everything.",
              flush=True)
        if ready_file is not None:
            ready_file.write_text(pids_path.read_text())
        while True:
            for name, proc in (("server", server), ("worker", worker)):
                if proc.poll() is not None:
                    log = home / f"{name}.log"
                    print(f"[serve] the {name} exited ({proc.returncode}); {log}:\n{_tail(log)}", file=sys.stderr)
                    return 1
            time.sleep(1.0)
    except _Stop as e:
        print(f"[serve] {e}: stopping", flush=True)
        return 0
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the shutdown short
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if worker is not None:
            stop_pid(worker.pid)
        if server is not None:
            stop_pid(server.pid)
        pids_path.unlink(missing_ok=True)
        print("[serve] stopped worker and server", flush=True)


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command(help=__doc__)
def main(
    store: Annotated[pathlib.Path, typer.Option(
        envvar="R2LPL_STORE", help="Store folder (catalog + artifacts; the server's home is <store>/.prefect).")]
    = pathlib.Path("runs"),
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port of the server on 127.0.0.1.")] = DEFAULT_PORT,
    no_ui: Annotated[bool, typer.Option("--no-ui", help="Serve the API only.")] = False,
    stop: Annotated[bool, typer.Option(
        "--stop", help="Stop every server and worker the store's pids files name (after a kill -9), then exit.")]
    = False,
    ready_file: Annotated[Optional[pathlib.Path], typer.Option(hidden=True)] = None,
) -> None:
    if stop:
        stopped = servers.stop_all(servers.home_of(store.expanduser().resolve()))
        print(f"stopped {stopped}" if stopped else "nothing to stop")
        return
    code = serve(store, port, ui=not no_ui, ready_file=ready_file)
    if code:
        raise typer.Exit(code)


if __name__ == "__main__":
    app()
