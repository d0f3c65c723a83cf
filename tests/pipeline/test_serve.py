"""`make serve` for real: server + worker via serve.py, deployment runs to completion (`evaluate/tiny`,
then a whole tiny ROCL round, `rocl/round-tiny`), a clean stop. One server for both: each start costs."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import psutil
import pytest

from r2lpl.pipeline import serve
from r2lpl.storage import catalog as catalog_lib

from conftest import tiny_overrides

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_runs_a_deployment_and_stops_everything(tiny_set_dir, tmp_path) -> None:
    store, ready, port = tmp_path / "store", tmp_path / "ready.json", _free_port()
    log = open(tmp_path / "serve.log", "wb")
    # the worker asks for scheduled runs every second, not every 10 s (Prefect's default): each
    # deployment run below would otherwise wait up to 10 s to be picked up
    env = {**os.environ, "PREFECT_WORKER_QUERY_SECONDS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "r2lpl.pipeline.serve", "--store", str(store), "--port", str(port),
                             "--no-ui", "--ready-file", str(ready)], cwd=serve.REPO, start_new_session=True,
                            env=env, stdout=log, stderr=subprocess.STDOUT)
    started: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 180
        while not ready.exists():
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "serve did not get ready in 180 s"
            time.sleep(0.5)
        pids = json.loads(ready.read_text())
        assert json.loads((store / ".prefect" / serve.PIDS_FILE).read_text()) == pids
        started = [psutil.Process(pids["server"]["pid"]), psutil.Process(pids["worker"]["pid"])]

        env = serve.prefect_env(store, port)
        overrides = json.dumps(tiny_overrides(tiny_set_dir, "evaluate.planners=[idm]"))
        res = subprocess.run([serve._prefect(), "deployment", "run", "evaluate/tiny", "-p", "run=served",
                              "-p", f"overrides={overrides}", "--watch", "--watch-timeout", "240"],
                             env=env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        assert "Completed" in res.stdout + res.stderr
        t = catalog_lib.Catalog(store).query("SELECT count(*) AS n FROM metrics WHERE run = 'served'")
        assert t.column("n")[0].as_py() == 6

        # the same server and worker run a whole tiny ROCL round (base pretrained on the way)
        rocl = json.dumps(["scenarios.scenario_types=[stopping_with_lead]", "rollout.shards=1", "evaluate.shards=1",
                           "rocl.evaluate_base=false", "pretrain.train={max_steps: 4}"])
        res = subprocess.run([serve._prefect(), "deployment", "run", "rocl/round-tiny", "-p", "run=served-rocl",
                              "-p", "round=1", "-p", f"overrides={rocl}", "--watch", "--watch-timeout", "400"],
                             env=env, capture_output=True, text=True, timeout=450)
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        assert "Completed" in res.stdout + res.stderr
        stages = catalog_lib.Catalog(store).query(
            "SELECT DISTINCT stage FROM stage_runs WHERE run = 'served-rocl' AND round = 1 AND flow_run_id IS NOT NULL "
            "AND status = 'completed'").column("stage").to_pylist()
        assert set(stages) >= {"rollout", "mine", "retrieve", "train", "memory", "evaluate", "backward-transfer"}
        started += [c for p in started if p.is_running() for c in p.children(recursive=True)]
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGINT)  # what Ctrl-C on `make serve` sends
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=30)
        log.close()
        left = [p for p in started if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
        for p in left:  # never leave anything behind, even when the test fails
            p.kill()
    assert proc.returncode == 0, (tmp_path / "serve.log").read_text()[-3000:]
    assert not left, f"still running after serve stopped: {left}"
    assert not (store / ".prefect" / serve.PIDS_FILE).exists()
