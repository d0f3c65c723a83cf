"""`make serve`: a local Prefect server + process worker for the r2lpl deployments, in the foreground.

1. a Prefect server on 127.0.0.1 (SQLite in ``<store>/.prefect``, analytics and telemetry off,
   no outbound calls), started in its own process group; wait until /api/health answers;
2. the process work pool ``r2lpl`` and the deployments of prefect.yaml (``prefect deploy --all``);
3. a process worker, in its own process group (a worker started from a non-interactive shell
   ignores SIGINT, so it is stopped by pid: SIGTERM, then SIGKILL);
4. the pids go to ``<store>/.prefect/serve.pids``; on Ctrl-C or SIGTERM (or if either process
   dies) the worker and its flow runs are stopped, then the server, and the file is removed.

``python -m r2lpl.pipeline.serve --stop`` stops what a pids file names (e.g. after a kill -9).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import psutil

REPO = pathlib.Path(__file__).resolve().parents[2]
WORK_POOL = "r2lpl"
DEFAULT_PORT = 4200
HEALTH_TIMEOUT_S = 120.0
STOP_GRACE_S = 10.0
PIDS_FILE = "serve.pids"


def prefect_env(store: pathlib.Path, port: int, ui: bool = True) -> dict[str, str]:
    """Environment for the server, the worker, the CLI calls and the flow runs they start."""
    home = store / ".prefect"
    env = dict(os.environ)
    env.update({
        "PREFECT_HOME": str(home),
        "PREFECT_API_URL": f"http://127.0.0.1:{port}/api",
        "PREFECT_SERVER_API_HOST": "127.0.0.1",
        "PREFECT_SERVER_API_PORT": str(port),
        "PREFECT_SERVER_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{home / 'prefect.db'}",
        "PREFECT_SERVER_UI_API_URL": f"http://127.0.0.1:{port}/api",
        "PREFECT_SERVER_UI_ENABLED": "true" if ui else "false",
        # no outbound traffic: server analytics, SDK telemetry (DO_NOT_TRACK), cloud telemetry
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "DO_NOT_TRACK": "1",
        "PREFECT_CLOUD_ENABLE_ORCHESTRATION_TELEMETRY": "false",
        "PREFECT_TELEMETRY_ENABLE_RESOURCE_METRICS": "false",
        "PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT": "false",
        "PREFECT_LOGGING_EXTRA_LOGGERS": "r2lpl",  # library log lines show in the flow run's logs
        "R2LPL_STORE": str(store),
        "R2LPL_REPO": str(REPO),  # prefect.yaml's pull step: the worker runs flows from this checkout
    })
    return env


def _prefect() -> str:
    exe = pathlib.Path(sys.executable).with_name("prefect")
    return str(exe) if exe.exists() else "prefect"


def _start(cmd: list[str], env: dict[str, str], log_path: pathlib.Path) -> subprocess.Popen:
    log = open(log_path, "ab")  # noqa: SIM115 — the child keeps it
    try:
        return subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    finally:
        log.close()


def _tail(path: pathlib.Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def wait_healthy(port: int, proc: subprocess.Popen, log_path: pathlib.Path, timeout_s: float = HEALTH_TIMEOUT_S) -> None:
    url = f"http://127.0.0.1:{port}/api/health"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the Prefect server exited ({proc.returncode}); {log_path}:\n{_tail(log_path)}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise RuntimeError(f"the Prefect server did not answer {url} within {timeout_s:.0f} s; see {log_path}")


def _run_cli(args: list[str], env: dict[str, str], log_path: pathlib.Path, timeout_s: float = 300) -> None:
    with open(log_path, "ab") as log:
        res = subprocess.run([_prefect(), *args], env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, timeout=timeout_s)
    if res.returncode:
        raise RuntimeError(f"`prefect {' '.join(args)}` failed ({res.returncode}); {log_path}:\n{_tail(log_path)}")


def stop_pid(pid: int, grace_s: float = STOP_GRACE_S) -> None:
    """Stop a process started in its own group, and everything it started (flow runs start their
    own sessions): SIGTERM to the group and each descendant, then SIGKILL whatever is left."""
    try:
        proc = psutil.Process(pid)
        procs = [proc, *proc.children(recursive=True)]
    except psutil.NoSuchProcess:
        return
    try:
        os.killpg(pid, signal.SIGTERM)
    except (ProcessLookupError, PermissionError):
        pass
    for p in procs:
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(procs, timeout=grace_s)
    for p in alive:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    psutil.wait_procs(alive, timeout=5)


def stop_from_file(pids_path: pathlib.Path) -> list[int]:
    """Stop the worker, then the server, named in a pids file; removes the file."""
    if not pids_path.exists():
        return []
    pids = json.loads(pids_path.read_text())
    stopped = []
    for name in ("worker", "server"):
        if pids.get(name):
            stop_pid(int(pids[name]))
            stopped.append(int(pids[name]))
    pids_path.unlink(missing_ok=True)
    return stopped


class _Stop(Exception):
    pass


def _raise_stop(signum, frame) -> None:
    raise _Stop(signal.Signals(signum).name)


def serve(store: pathlib.Path, port: int = DEFAULT_PORT, ui: bool = True, ready_file: pathlib.Path | None = None) -> int:
    store = store.expanduser().resolve()
    home = store / ".prefect"
    home.mkdir(parents=True, exist_ok=True)
    pids_path = home / PIDS_FILE
    if pids_path.exists():
        old = json.loads(pids_path.read_text())
        if any(psutil.pid_exists(int(p)) for p in old.values() if p):
            print(f"error: {pids_path} names running processes {old}: another `make serve` on this store? "
                  f"Stop it with `python -m r2lpl.pipeline.serve --stop --store {store}`", file=sys.stderr)
            return 2
        pids_path.unlink()
    env = prefect_env(store, port, ui)
    pids: dict[str, int] = {}
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)
    server = worker = None
    try:
        print(f"[serve] Prefect server on http://127.0.0.1:{port} (home {home})", flush=True)
        server = _start([_prefect(), "server", "start", "--host", "127.0.0.1", "--port", str(port)], env,
                        home / "server.log")
        pids["server"] = server.pid
        pids_path.write_text(json.dumps(pids))
        wait_healthy(port, server, home / "server.log")
        print(f"[serve] work pool {WORK_POOL!r}, deployments from {REPO / 'prefect.yaml'}", flush=True)
        _run_cli(["work-pool", "create", WORK_POOL, "--type", "process", "--overwrite"], env, home / "deploy.log")
        _run_cli(["--no-prompt", "deploy", "--all"], env, home / "deploy.log")
        worker = _start([_prefect(), "worker", "start", "--pool", WORK_POOL, "--type", "process"], env,
                        home / "worker.log")
        pids["worker"] = worker.pid
        pids_path.write_text(json.dumps(pids))
        print(f"[serve] worker pid {worker.pid}, server pid {server.pid} ({pids_path})", flush=True)
        print(f"[serve] ready. In another shell:\n  export PREFECT_API_URL=http://127.0.0.1:{port}/api\n"
              f"  prefect deployment run evaluate/tiny -p run=demo --watch\n[serve] Ctrl-C stops everything.",
              flush=True)
        if ready_file is not None:
            ready_file.write_text(json.dumps(pids))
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=pathlib.Path,
                    default=pathlib.Path(os.environ.get("R2LPL_STORE") or "runs"), help="store folder (./runs)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT)
    ap.add_argument("--no-ui", action="store_true", help="serve the API only")
    ap.add_argument("--stop", action="store_true", help="stop the processes a previous serve left (pids file)")
    ap.add_argument("--ready-file", type=pathlib.Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.stop:
        stopped = stop_from_file(args.store.expanduser().resolve() / ".prefect" / PIDS_FILE)
        print(f"stopped {stopped}" if stopped else "nothing to stop")
        return 0
    return serve(args.store, args.port, ui=not args.no_ui, ready_file=args.ready_file)


if __name__ == "__main__":
    sys.exit(main())
