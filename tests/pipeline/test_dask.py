"""The Dask task runner against a real local `dask scheduler` + `dask worker` (127.0.0.1)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import pathlib

import psutil
import pytest

from r2lpl.pipeline import flows, servers

from conftest import tiny_overrides
from test_flows import files_under

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A `dask scheduler` + one `dask worker` on 127.0.0.1; yields (address, worker process).
    The worker is given no PREFECT_API_URL: a task learns the API from the flow that sent it."""
    tmp = tmp_path_factory.mktemp("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = str(pathlib.Path(sys.executable).with_name("dask"))
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    log = open(tmp / "dask.log", "wb")
    scheduler = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--dashboard-address", "127.0.0.1:0", "--no-show"], env=env, start_new_session=True,
                                 stdout=log, stderr=subprocess.STDOUT)
    worker = None
    try:
        worker = subprocess.Popen([dask, "worker", address, "--host", "127.0.0.1", "--nworkers", "1",
                                   "--nthreads", "2", "--no-dashboard", "--local-directory", str(tmp / "dw")],
                                  env=env, start_new_session=True, stdout=log, stderr=subprocess.STDOUT)
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:  # wait for the worker to join
            try:
                with Client(address, timeout=5) as c:
                    if c.scheduler_info()["workers"]:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, (tmp / "dask.log").read_text()[-2000:]
            time.sleep(0.5)
        yield address, worker
    finally:
        if worker is not None:
            _stop(worker)
        _stop(scheduler)
        log.close()
    assert scheduler.poll() is not None and worker.poll() is not None


def test_evaluate_on_an_existing_dask_cluster_matches_threads(prefect_api, dask_cluster, tiny_set_dir, tmp_path) -> None:
    address, _ = dask_cluster
    over = tiny_overrides(tiny_set_dir, "evaluate.planners=[idm]")
    out = flows.evaluate(run="d", store=str(tmp_path / "dask"), preset="tiny", overrides=over, dask_address=address)
    assert out["status"] == "completed"
    flows.evaluate(run="d", store=str(tmp_path / "threads"), preset="tiny", overrides=over)
    assert files_under(tmp_path / "dask", "d") == files_under(tmp_path / "threads", "d")


def _prefect_servers(procs) -> list[psutil.Process]:
    found = []
    for p in procs:
        try:
            cmd = " ".join(p.cmdline())
        except psutil.NoSuchProcess:
            continue
        if "prefect.server.api.server" in cmd or ("prefect" in cmd and " server start" in cmd):
            found.append(p)
    return found


def test_the_cli_on_dask_starts_one_server_of_its_own_and_no_worker_starts_another(dask_cluster, tiny_set_dir,
                                                                                   tmp_path) -> None:
    # `r2lpl flow … --dask-address` with no PREFECT_API_URL: before, the flow ran on Prefect's
    # temporary server and the Dask worker started a second one, which outlived its SIGTERM
    address, worker = dask_cluster
    store = tmp_path / "store"
    args = [sys.executable, "-m", "r2lpl.pipeline.cli", "flow", "evaluate", "--store", str(store), "--preset", "tiny",
            "--run", "cli-dask", "--dask-address", address]
    for o in tiny_overrides(tiny_set_dir, "evaluate.planners=[idm]", "evaluate.shards=2"):
        args += ["--set", o]
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300, cwd=servers.REPO)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert "Failed to send telemetry" not in res.stdout + res.stderr
    tree = psutil.Process(worker.pid).children(recursive=True)
    assert not _prefect_servers(tree), [p.cmdline() for p in _prefect_servers(tree)]
    assert not list((store / ".prefect").glob("*.pids"))  # the CLI's own server: stopped, file removed
    assert "evaluate" in res.stdout and "completed" in res.stdout
