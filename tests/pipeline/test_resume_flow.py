"""Resume: a failed or killed evaluation re-runs only what is missing and ends byte-identical."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from r2lpl.pipeline import flows
from r2lpl.storage import catalog as catalog_lib
from r2lpl.tasks import evaluate_stage as evaluate_tasks

from conftest import tiny_overrides
from test_flows import files_under, stage_counts

RUN = "res"


def _run(root: pathlib.Path, set_dir: pathlib.Path, *more: str) -> dict:
    return flows.evaluate(run=RUN, store=str(root), preset="tiny", overrides=tiny_overrides(set_dir, *more))


@pytest.fixture(scope="module")
def reference(prefect_api, tiny_set_dir, tmp_path_factory) -> dict[str, bytes]:
    """The files of an uninterrupted run."""
    root = tmp_path_factory.mktemp("reference")
    _run(root, tiny_set_dir)
    return files_under(root, RUN)


def test_a_failed_shard_fails_the_flow_naming_it_and_a_rerun_reuses_the_others(
        prefect_api, tiny_set_dir, tmp_path, monkeypatch, reference) -> None:
    real = evaluate_tasks.shard_rows

    def flaky(scenario_set, case):
        if case.planner == "idm" and "t1" in {s.scenario_id for s in scenario_set.scenarios}:
            raise RuntimeError("injected failure")
        return real(scenario_set, case)

    monkeypatch.setattr(evaluate_tasks, "shard_rows", flaky)
    root = tmp_path / "store"
    with pytest.raises(RuntimeError) as e:
        _run(root, tiny_set_dir)
    assert "1 of 6 evaluate shards failed" in str(e.value) and "idm/perfect/NR shard" in str(e.value)
    assert "injected failure" in str(e.value)
    assert stage_counts(root) == {"completed": 5, "failed": 1}
    assert not (root / RUN / "round=0" / "evaluate").exists()  # no merge after a failed shard

    monkeypatch.setattr(evaluate_tasks, "shard_rows", real)
    assert _run(root, tiny_set_dir)["status"] == "completed"
    assert stage_counts(root) == {"completed": 6, "failed": 1, "cached": 5}
    assert files_under(root, RUN) == reference


def test_a_truncated_or_altered_artifact_is_detected_and_recomputed(prefect_api, tiny_set_dir, tmp_path,
                                                                     reference) -> None:
    root = tmp_path / "store"
    _run(root, tiny_set_dir)
    shard_files = sorted((root / RUN / "round=0" / "evaluate-shard").glob("*.parquet"))
    truncated, altered = shard_files[0], shard_files[3]
    truncated.write_bytes(truncated.read_bytes()[:100])
    data = bytearray(altered.read_bytes())
    data[len(data) // 2] ^= 0xFF
    altered.write_bytes(bytes(data))
    assert _run(root, tiny_set_dir)["status"] == "cached"  # the merge's own inputs are unchanged
    assert stage_counts(root) == {"completed": 6 + 2, "cached": 4}
    assert files_under(root, RUN) == reference


_KILLED_SCRIPT = textwrap.dedent("""
    import pathlib, sys, time
    sys.path[:0] = {paths!r}
    from r2lpl.pipeline import flows
    from r2lpl.tasks import evaluate_stage as evaluate_tasks
    from conftest import tiny_overrides

    real = evaluate_tasks.shard_rows
    def hang(scenario_set, case):  # the last shard of idm never finishes: the process is killed there
        if case.planner == "idm" and "t4" in {{s.scenario_id for s in scenario_set.scenarios}}:
            pathlib.Path({marker!r}).write_text("hanging")
            time.sleep(600)
        return real(scenario_set, case)
    evaluate_tasks.shard_rows = hang
    flows.evaluate(run={run!r}, store={store!r}, preset="tiny",
                   overrides=tiny_overrides(pathlib.Path({set_dir!r}), "runner.workers=1"))
""")


@pytest.mark.slow
def test_kill_9_of_the_flow_process_then_rerun_reuses_completed_shards(prefect_api, tiny_set_dir, tmp_path,
                                                                        reference) -> None:
    root, marker = tmp_path / "store", tmp_path / "hanging"
    here = pathlib.Path(__file__).resolve().parent
    script = tmp_path / "killed.py"
    script.write_text(_KILLED_SCRIPT.format(paths=[str(here), str(here.parent / "sim"), str(here.parent)],
                                            marker=str(marker), run=RUN, store=str(root), set_dir=str(tiny_set_dir)))
    env = {**os.environ, "PREFECT_API_URL": prefect_api}
    proc = subprocess.Popen([sys.executable, str(script)], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not marker.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert marker.exists(), f"the flow never reached the hanging shard (exit {proc.poll()})"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    done = stage_counts(root).get("completed", 0)
    assert done >= 1
    assert _run(root, tiny_set_dir)["status"] == "completed"
    counts = stage_counts(root)
    assert counts["cached"] == done and counts["completed"] == 6
    assert files_under(root, RUN) == reference
    # the killed attempt is found by the re-run and marked abandoned (when found, which process); none is left running
    cat = catalog_lib.Catalog(root)
    assert cat.query("SELECT count(*) AS n FROM stage_runs WHERE status = 'running'").column("n")[0].as_py() == 0
    dead = cat.query("SELECT pid, abandoned FROM stage_runs WHERE status = 'abandoned'").to_pylist()
    assert dead and all(d["abandoned"] is not None and d["pid"] == proc.pid for d in dead), dead
