"""Every Prefect server the project starts: its offline environment, its pids file, its stop.

- `offline_env` / `ensure_offline`: server analytics, SDK telemetry and promotional content off,
  so that nothing a server or a client does tries to reach the network (the telemetry
  heartbeat of a server left with analytics on logs ``Failed to send telemetry`` after a DNS
  lookup). Everything that starts Prefect (the CLI flows, the demo, `make serve`, the worker
  and the flow runs it starts) gets it.
- A server is started in its own process group, and before it answers its pid goes into a
  pids file under ``<store>/.prefect`` (``serve.pids`` for `make serve`, ``<name>-<pid>.pids``
  for the temporary server of one command), with the owner (the process that started it) and
  each process's start time, so that a pid reused by an unrelated process is never stopped.
- `clean_stale` runs before every start: a pids file whose owner is gone (a ``kill -9``) has
  its server (and worker) stopped and is removed. ``python -m r2lpl.pipeline.serve --stop``
  stops every server and worker a pids file of the store names.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from typing import Iterator

import psutil

REPO = pathlib.Path(__file__).resolve().parents[2]
HEALTH_TIMEOUT_S = 120.0
STOP_GRACE_S = 10.0
SERVE_PIDS = "serve.pids"
OWNER = "owner"  # the role of the process that started the others (its death makes them stale)

# No outbound traffic: server analytics (the telemetry heartbeat), SDK telemetry (DO_NOT_TRACK),
# cloud orchestration telemetry, resource metrics, promotional content in the UI.
OFFLINE_ENV = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    "PREFECT_CLOUD_ENABLE_ORCHESTRATION_TELEMETRY": "false",
    "PREFECT_TELEMETRY_ENABLE_RESOURCE_METRICS": "false",
    "PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT": "false",
}


def offline_env() -> dict[str, str]:
    return dict(OFFLINE_ENV)


def ensure_offline(environ: dict | os._Environ = os.environ, override: bool = True) -> None:
    """Put the offline settings into ``environ`` (this process's by default): servers Prefect
    starts from here (its own temporary one too) and the processes they start inherit them.
    ``override=False`` keeps a value the user set (importing the flows does that)."""
    for k, v in OFFLINE_ENV.items():
        if override or k not in environ:
            environ[k] = v


def home_of(store: pathlib.Path) -> pathlib.Path:
    return store / ".prefect"


def prefect_env(store: pathlib.Path, port: int, ui: bool = True) -> dict[str, str]:
    """Environment for a server on ``port``, the worker, the CLI calls and the flow runs they start."""
    home = home_of(store)
    env = dict(os.environ)
    env.update({
        "PREFECT_HOME": str(home),
        "PREFECT_API_URL": f"http://127.0.0.1:{port}/api",
        "PREFECT_SERVER_API_HOST": "127.0.0.1",
        "PREFECT_SERVER_API_PORT": str(port),
        "PREFECT_SERVER_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{home / 'prefect.db'}",
        "PREFECT_SERVER_UI_API_URL": f"http://127.0.0.1:{port}/api",
        "PREFECT_SERVER_UI_ENABLED": "true" if ui else "false",
        **OFFLINE_ENV,
        "PREFECT_LOGGING_EXTRA_LOGGERS": "r2lpl",  # library log lines show in the flow run's logs
        "R2LPL_STORE": str(store),
        "R2LPL_REPO": str(REPO),  # prefect.yaml's pull step: the worker runs flows from this checkout
    })
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prefect_exe() -> str:
    exe = pathlib.Path(sys.executable).with_name("prefect")
    return str(exe) if exe.exists() else "prefect"


def start_process(cmd: list[str], env: dict[str, str], log_path: pathlib.Path) -> subprocess.Popen:
    """A child in its own session (so its whole group can be stopped), output to ``log_path``."""
    log = open(log_path, "ab")  # noqa: SIM115 — the child keeps it
    try:
        return subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    finally:
        log.close()


def start_server_process(env: dict[str, str], log_path: pathlib.Path) -> subprocess.Popen:
    port = env["PREFECT_SERVER_API_PORT"]
    return start_process([prefect_exe(), "server", "start", "--host", "127.0.0.1", "--port", port], env, log_path)


def tail(path: pathlib.Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def wait_healthy(port: int, proc: subprocess.Popen, log_path: pathlib.Path, timeout_s: float = HEALTH_TIMEOUT_S) -> None:
    url = f"http://127.0.0.1:{port}/api/health"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the Prefect server exited ({proc.returncode}); {log_path}:\n{tail(log_path)}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise RuntimeError(f"the Prefect server did not answer {url} within {timeout_s:.0f} s; see {log_path}")


def stop_pid(pid: int, grace_s: float = STOP_GRACE_S) -> None:
    """Stop a process started in its own group, and everything it started (flow runs start their
    own sessions): SIGTERM to the group and each descendant, then SIGKILL whatever is left."""
    try:
        proc = psutil.Process(pid)
        procs = [proc, *proc.children(recursive=True)]
    except psutil.NoSuchProcess:
        procs = []
    try:
        os.killpg(pid, signal.SIGTERM)  # also reaches a group whose leader is gone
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


# ----------------------------------------------------------------------------- pids files


def entry(pid: int) -> dict:
    """A pids-file entry: the pid and the process's start time (a reused pid has another)."""
    return {"pid": pid, "started": psutil.Process(pid).create_time()}


def write_pids(path: pathlib.Path, entries: dict[str, dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(entries))
    os.replace(tmp, path)


def read_pids(path: pathlib.Path) -> dict[str, dict]:
    """Role -> entry; an older file's bare pids read as entries with no start time."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return {k: (v if isinstance(v, dict) else {"pid": v}) for k, v in data.items() if v}


def _started_as(p: psutil.Process, e: dict) -> bool:
    """Whether ``p`` is the process the entry recorded: its start time (where recorded) within 1 s."""
    return e.get("started") is None or abs(p.create_time() - float(e["started"])) < 1.0


def is_alive(e: dict) -> bool:
    """Whether the process an entry names still runs (the same process, not a reused pid)."""
    try:
        p = psutil.Process(int(e["pid"]))
        return p.status() != psutil.STATUS_ZOMBIE and _started_as(p, e)
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return False


def stop_entries(entries: dict[str, dict]) -> list[int]:
    """Stop the processes of a pids file but its owner: the worker first, then the server."""
    stopped = []
    order = sorted((r for r in entries if r != OWNER), key=lambda r: r != "worker")
    for role in order:
        e = entries[role]
        if is_alive(e):
            stop_pid(int(e["pid"]))
            stopped.append(int(e["pid"]))
        elif e.get("started") is not None and not names_another_process(e):
            try:  # the group leader is gone; its group (uvicorn, flow runs) may not be
                os.killpg(int(e["pid"]), signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
    return stopped


def names_another_process(e: dict) -> bool:
    """Whether the entry's pid is now a different process (another start time): then the old
    group is gone too (Linux reuses no pid while a group or session of that id remains), and a
    group of that id is the new process's own, never to be stopped."""
    try:
        return not _started_as(psutil.Process(int(e["pid"])), e)
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return False


def pids_files(home: pathlib.Path) -> list[pathlib.Path]:
    return sorted(home.glob("*.pids")) if home.is_dir() else []


def clean_stale(home: pathlib.Path) -> list[int]:
    """Stop what pids files of dead owners (a killed run) name, and remove those files."""
    stopped = []
    for path in pids_files(home):
        entries = read_pids(path)
        owner = entries.get(OWNER)
        if owner is not None and is_alive(owner):
            continue
        if owner is None and any(is_alive(e) for e in entries.values()):
            continue  # an older file with no owner: only `--stop` may decide
        stopped += stop_entries(entries)
        path.unlink(missing_ok=True)
    return stopped


def stop_all(home: pathlib.Path) -> list[int]:
    """``serve --stop``: stop every server and worker the store's pids files name; remove them."""
    stopped = []
    for path in pids_files(home):
        stopped += stop_entries(read_pids(path))
        path.unlink(missing_ok=True)
    return stopped


# ----------------------------------------------------------------------------- a command's own server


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
        except Exception:  # noqa: BLE001 — best effort: never hide the command's own error
            pass


@contextlib.contextmanager
def temporary_server(store: pathlib.Path, name: str) -> Iterator[dict[str, str]]:
    """A Prefect server (API only) for this process, found in ``<store>/.prefect/<name>-<pid>.pids``
    while it runs; yields the environment that reaches it. Stale servers of killed runs go first."""
    home = home_of(store)
    home.mkdir(parents=True, exist_ok=True)
    clean_stale(home)
    port = free_port()
    env = prefect_env(store, port, ui=False)
    log = home / f"{name}-server.log"
    pids_path = home / f"{name}-{os.getpid()}.pids"
    proc = start_server_process(env, log)
    restore = _exit_on_sigterm()
    try:
        write_pids(pids_path, {OWNER: entry(os.getpid()), "server": entry(proc.pid)})
        wait_healthy(port, proc, log)
        yield env
    finally:
        drain_prefect()
        stop_pid(proc.pid)
        pids_path.unlink(missing_ok=True)
        restore()


def _exit_on_sigterm():
    """SIGTERM (a plain ``kill``) unwinds this process like Ctrl-C, so that its server is stopped;
    returns what puts the previous handler back. Only SIGKILL leaves a server to `clean_stale`."""
    import threading

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        return lambda: None

    def _raise(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _raise)
    return lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL)
