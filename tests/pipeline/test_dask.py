"""The Dask task runner against a real local `dask scheduler` + `dask worker` (127.0.0.1)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import pathlib

import pytest

from r2lpl.pipeline import flows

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


def test_evaluate_on_an_existing_dask_cluster_matches_threads(prefect_api, tiny_set_dir, tmp_path) -> None:
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = str(pathlib.Path(sys.executable).with_name("dask"))
    env = {**os.environ, "PREFECT_API_URL": prefect_api}
    log = open(tmp_path / "dask.log", "wb")
    scheduler = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--dashboard-address", "127.0.0.1:0", "--no-show"], env=env, start_new_session=True,
                                 stdout=log, stderr=subprocess.STDOUT)
    worker = None
    try:
        worker = subprocess.Popen([dask, "worker", address, "--host", "127.0.0.1", "--nworkers", "1",
                                   "--nthreads", "2", "--no-dashboard", "--local-directory", str(tmp_path / "dw")],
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
            assert time.monotonic() < deadline, (tmp_path / "dask.log").read_text()[-2000:]
            time.sleep(0.5)

        over = tiny_overrides(tiny_set_dir, "evaluate.planners=[idm]")
        out = flows.evaluate(run="d", store=str(tmp_path / "dask"), preset="tiny", overrides=over,
                             dask_address=address)
        assert out["status"] == "completed"
        flows.evaluate(run="d", store=str(tmp_path / "threads"), preset="tiny", overrides=over)
        assert files_under(tmp_path / "dask", "d") == files_under(tmp_path / "threads", "d")
    finally:
        if worker is not None:
            _stop(worker)
        _stop(scheduler)
        log.close()
    assert scheduler.poll() is not None and worker.poll() is not None
