"""Process hygiene and offline behaviour (issue 16, item 6): bad inputs refused before anything
starts, telemetry off wherever Prefect starts, every server findable (pids file) and stopped
after a kill -9, a failed flow's state message naming its stage."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import psutil
import pytest
from typer.testing import CliRunner

from r2lpl.pipeline import cli, demo, flows, servers
from r2lpl.pipeline import serve as serve_lib
from r2lpl.tasks import evaluate_stage as evaluate_tasks

from conftest import tiny_overrides

MISSING = "/nonexistent/set"


# ----------------------------------------------------------------------------- inputs first


@pytest.mark.parametrize("app, args", [
    (cli.app, ["flow", "evaluate", "--preset", "tiny"]),
    (cli.app, ["flow", "rocl", "--preset", "tiny", "--round", "1"]),
    (demo.app, ["--preset", "tiny"]),
])
def test_a_missing_scenario_path_is_one_line_rc_2_and_nothing_written(app, args, tmp_path, monkeypatch) -> None:
    started = []  # every child servers.start_process would start (a Prefect server, a worker)

    def refuse(cmd, env, log_path):
        started.append(cmd)
        raise RuntimeError("a process was started before the inputs were checked")

    monkeypatch.setattr(servers, "start_process", refuse)
    children = set(psutil.Process().children(recursive=True))  # e.g. a session fixture's server
    store = tmp_path / "store"
    res = CliRunner().invoke(app, [*args, "--store", str(store), "--set", f"scenarios.path={MISSING}"])
    assert started == []  # refused before any server starts
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "scenarios.path" in lines[0] and MISSING in lines[0], res.output
    assert not store.exists()  # no store, no catalog, no server home
    assert set(psutil.Process().children(recursive=True)) <= children  # nor any other child process


def test_a_missing_base_checkpoint_is_refused_before_the_store_is_written(tmp_path) -> None:
    with pytest.raises(ValueError, match="pretrain.base_checkpoint: .*no such file"):
        flows.setup_run("r", str(tmp_path / "s"), None, "tiny", [f"pretrain.base_checkpoint={tmp_path}/x.pt"], None)
    assert not (tmp_path / "s").exists()


# ----------------------------------------------------------------------------- offline


def test_telemetry_is_off_in_every_environment_we_give_prefect(prefect_api, monkeypatch, tmp_path) -> None:
    env = servers.prefect_env(tmp_path, 4321)
    assert {k: env[k] for k in servers.OFFLINE_ENV} == servers.OFFLINE_ENV
    assert env["PREFECT_SERVER_ANALYTICS_ENABLED"] == "false" and env["DO_NOT_TRACK"] == "1"
    # `r2lpl flow`: the flow (and the temporary server, worker processes, Dask workers it starts)
    # runs with telemetry off even when the user's shell says nothing about it
    for k in servers.OFFLINE_ENV:
        monkeypatch.delenv(k, raising=False)
    seen = {}

    def fake_evaluate(**params):
        seen.update({k: os.environ.get(k) for k in servers.OFFLINE_ENV})
        return {}

    monkeypatch.setattr(flows, "evaluate", fake_evaluate)
    res = CliRunner().invoke(cli.app, ["flow", "evaluate", "--store", str(tmp_path / "s"), "--preset", "tiny"])
    assert res.exit_code == 0, res.output
    assert seen == servers.OFFLINE_ENV


def test_importing_the_flows_turns_telemetry_off_for_prefects_own_temporary_server(tmp_path) -> None:
    # flows called from Python with no server run on Prefect's temporary one, started with this
    # process's environment: before, it sent a telemetry heartbeat ("Failed to send telemetry")
    code = ("import os\n"
            f"for k in {sorted(servers.OFFLINE_ENV)!r}: os.environ.pop(k, None)\n"
            "os.environ['DO_NOT_TRACK'] = '0'  # a user's own choice is kept\n"
            "import r2lpl.pipeline.flows\n"
            f"print({{k: os.environ.get(k) for k in {sorted(servers.OFFLINE_ENV)!r}}})")
    res = subprocess.run([sys.executable, "-c", code], cwd=servers.REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert eval(res.stdout.strip().splitlines()[-1]) == {**servers.OFFLINE_ENV, "DO_NOT_TRACK": "0"}


# ----------------------------------------------------------------------------- pids files


def _sleeper() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True)


def _dead_pid() -> dict:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    e = servers.entry(p.pid)
    p.wait()
    return e


def test_clean_stale_stops_what_a_dead_owner_left_and_spares_a_live_one(tmp_path) -> None:
    home = tmp_path / ".prefect"
    home.mkdir()
    orphan, kept = _sleeper(), _sleeper()
    try:
        servers.write_pids(home / "demo-1.pids", {servers.OWNER: _dead_pid(), "server": servers.entry(orphan.pid)})
        servers.write_pids(home / "flow-2.pids", {servers.OWNER: servers.entry(os.getpid()),
                                                   "server": servers.entry(kept.pid)})
        # a pid since reused by an unrelated process is never stopped: its start time differs
        reused = {"pid": kept.pid, "started": servers.entry(kept.pid)["started"] - 100}
        servers.write_pids(home / "old-3.pids", {servers.OWNER: _dead_pid(), "server": reused})
        assert servers.clean_stale(home) == [orphan.pid]
        assert orphan.wait(timeout=10) is not None
        with pytest.raises(subprocess.TimeoutExpired):  # not killed, not even a moment later (its own group)
            kept.wait(timeout=1)
        assert sorted(p.name for p in home.iterdir()) == ["flow-2.pids"]
        assert servers.stop_all(home) == [kept.pid]  # `serve --stop`: every file, live owner or not
        assert kept.wait(timeout=10) is not None and not list(home.iterdir())
    finally:
        for p in (orphan, kept):
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.slow
def test_a_killed_demo_leaves_its_server_in_a_pids_file_and_serve_stop_stops_it(tmp_path) -> None:
    store = tmp_path / "store"
    home = store / ".prefect"
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", *servers.OFFLINE_ENV)}
    log = open(tmp_path / "demo.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "r2lpl.pipeline.demo", "--store", str(store), "--preset", "tiny"],
                            cwd=servers.REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    server = None
    try:
        deadline = time.monotonic() + 60
        while not list(home.glob("demo-*.pids")):
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "demo.log").read_text()[-2000:]
            time.sleep(0.2)
        (pids_file,) = home.glob("demo-*.pids")
        pids = json.loads(pids_file.read_text())
        assert pids[servers.OWNER]["pid"] == proc.pid
        server = psutil.Process(pids["server"]["pid"])
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        time.sleep(0.5)
        assert server.is_running() and server.status() != psutil.STATUS_ZOMBIE  # what the kill -9 leaves
        server_env = server.environ()
        assert {k: server_env.get(k) for k in servers.OFFLINE_ENV} == servers.OFFLINE_ENV  # telemetry off
        res = CliRunner().invoke(serve_lib.app, ["--stop", "--store", str(store)])
        assert res.exit_code == 0 and str(server.pid) in res.output, res.output
        psutil.wait_procs([server], timeout=10)
        assert not server.is_running() or server.status() == psutil.STATUS_ZOMBIE
        assert not list(home.glob("*.pids"))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        if server is not None and server.is_running():
            servers.stop_pid(server.pid)
        log.close()


# ----------------------------------------------------------------------------- failed flows


def test_a_failed_flow_names_the_stage_and_its_error_in_one_line(prefect_api, tiny_set_dir, tmp_path,
                                                                 monkeypatch) -> None:
    def broken(scenario_set, case):
        raise ValueError("injected failure\nwith a second line")

    monkeypatch.setattr(evaluate_tasks, "shard_rows", broken)
    state = flows.evaluate(run="f", store=str(tmp_path / "s"), preset="tiny", return_state=True,
                           overrides=tiny_overrides(tiny_set_dir, "evaluate.planners=[idm]", "evaluate.shards=1"))
    assert state.is_failed()
    msg = state.message
    assert "\n" not in msg and "stage 'idm/perfect/NR shard 1 of 1' failed" in msg, msg
    assert "ValueError: injected failure with a second line" in msg, msg


# ----------------------------------------------------------------------------- progress (item 7)


def test_progress_lines_go_to_the_task_run_log(prefect_api) -> None:
    import logging

    from prefect import flow, task

    from r2lpl.tasks import common

    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    @task
    def work() -> None:
        p = common.Progress("retrieve shard 1 of 1", 3, "mined frames", every_s=0.0)
        for _ in range(3):
            p.advance()

    @flow
    def long_work() -> None:
        work()

    handler = Keep()
    logging.getLogger("prefect.task_runs").addHandler(handler)  # the logger whose records the UI shows
    try:
        long_work()
    finally:
        logging.getLogger("prefect.task_runs").removeHandler(handler)
    lines = [r.getMessage() for r in records if "retrieve shard" in r.getMessage()]
    assert lines[-1].startswith("retrieve shard 1 of 1: 3/3 mined frames (100 %)"), lines
    assert all(getattr(r, "task_run_id", None) for r in records if "retrieve shard" in r.getMessage())
