"""tasks.common.run_stage: a stage's files are registered together with its completion."""

from __future__ import annotations

import pyarrow as pa
import pytest

from r2lpl.storage import schemas
from r2lpl.tasks import common


def _rows(n: int) -> pa.Table:
    return schemas.placeholder_rows("rollout_events", n)


def _compute(root, seen: list, fail: bool = False):
    st, cat = common.open_store(str(root))

    def compute(key: str) -> list[common.ArtifactRef]:
        refs = []
        for shard in range(2):
            rel = st.artifact_path("demo", 1, "rollout", "rollout_events", shard)
            refs.append(common.register(cat, run="demo", round_=1, stage="rollout", shard=shard,
                                        name="rollout_events", file=st.write_parquet(rel, _rows(shard + 1)), key=key))
        seen.append(cat.query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py())
        if fail:
            raise RuntimeError("shard 1 exploded")
        return refs
    return compute


def test_files_registered_in_a_stage_land_with_its_completion(tmp_path) -> None:
    seen: list[int] = []
    res = common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={"x": 1}, inputs=[],
                           compute=_compute(tmp_path, seen))
    _, cat = common.open_store(str(tmp_path))
    rows = cat.query("SELECT a.key, a.num_rows, s.status FROM artifacts a JOIN stage_runs s ON a.key = s.key "
                     "ORDER BY a.id").to_pylist()
    assert seen == [0]  # nothing registered while computing
    assert [(r["key"], r["num_rows"], r["status"]) for r in rows] == [(res.key, 1, "completed"), (res.key, 2, "completed")]
    again = common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={"x": 1}, inputs=[],
                             compute=_compute(tmp_path, seen))
    assert again.status == "cached" and again.files == res.files and seen == [0]


def test_a_failed_stage_registers_nothing_and_a_rerun_computes(tmp_path) -> None:
    seen: list[int] = []
    with pytest.raises(RuntimeError, match="exploded"):
        common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={}, inputs=[],
                         compute=_compute(tmp_path, seen, fail=True))
    _, cat = common.open_store(str(tmp_path))
    assert cat.query("SELECT count(*) AS n FROM artifacts").column("n")[0].as_py() == 0
    assert cat.query("SELECT status FROM stage_runs").column("status").to_pylist() == ["failed"]
    res = common.run_stage(tmp_path, run="demo", round_=1, stage="rollout", section={}, inputs=[],
                           compute=_compute(tmp_path, seen))
    assert res.status == "completed" and len(res.files) == 2


def test_register_outside_a_stage_writes_at_once(tmp_path) -> None:
    st, cat = common.open_store(str(tmp_path))
    rel = st.artifact_path("demo", 0, "import", "rollout_events")
    common.register(cat, run="demo", round_=0, stage="import", shard=None, name="rollout_events",
                    file=st.write_parquet(rel, _rows(3)), key="k")
    assert cat.query("SELECT num_rows FROM artifacts").column("num_rows").to_pylist() == [3]


# ----------------------------------------------------------------------------- progress


class _Lines:
    def __init__(self):
        self.lines: list[str] = []

    def info(self, fmt, *args):
        self.lines.append(fmt % args)


def test_progress_is_throttled_and_says_done_total_rate_and_time_left() -> None:
    now = [0.0]
    log = _Lines()
    p = common.Progress("rollout shard 1 of 2", 2000, "scenarios", every_s=5.0, log=log, clock=lambda: now[0])
    for i in range(2000):  # 100 items/s for 20 s
        now[0] = (i + 1) / 100
        p.advance()
    assert len(log.lines) == 4, log.lines  # at 5, 10, 15 s, and the last (20 s: done)
    assert log.lines[0] == "rollout shard 1 of 2: 500/2000 scenarios (25 %), 100 scenarios/s, ~15 s left"
    assert log.lines[-1].startswith("rollout shard 1 of 2: 2000/2000 scenarios (100 %)")
    assert log.lines[-1].endswith("done in 20 s")


def test_short_work_prints_no_progress_and_a_step_count_carries_its_loss() -> None:
    now = [0.0]
    log = _Lines()
    quick = common.Progress("mine", 10, every_s=5.0, log=log, clock=lambda: now[0])
    for _ in range(10):
        now[0] += 0.1
        quick.advance()
    assert log.lines == []  # done within one interval: run_stage's own line says it
    steps = common.Progress("train", 300, "steps", every_s=5.0, log=log, clock=lambda: now[0])
    now[0] += 130.0
    steps.update(100, "loss 1.2345")
    assert log.lines == ["train: 100/300 steps (33 %), 0.769 steps/s, ~4 min 20 s left, loss 1.2345"]


def test_progress_logs_nothing_between_lines() -> None:
    """200 000 calls inside one throttle interval write no line (the cost per call, goal < 5 us,
    is bench/micro.py's ``progress_advance_us_per_call``)."""
    log = _Lines()
    p = common.Progress("x", 10**6, every_s=3600.0, log=log)
    for _ in range(200_000):
        p.advance()
    assert log.lines == []


class _Future:
    def __init__(self, value=None, error: BaseException | None = None) -> None:
        self.value, self.error, self.asked = value, error, False

    def result(self):
        self.asked = True
        if self.error is not None:
            raise self.error
        return self.value


def test_resolve_all_names_every_failed_shard_but_an_interrupt_stops_it_at_once() -> None:
    futures = [_Future(1), _Future(error=ValueError("bad record")), _Future(3), _Future(error=OSError("disk"))]
    with pytest.raises(RuntimeError, match=r"2 of 4 shards failed: b \(ValueError: bad record\); d \(OSError: disk\)"):
        common.resolve_all(futures, ["a", "b", "c", "d"], "shards")
    assert common.resolve_all([_Future(1), _Future(2)], ["a", "b"], "shards") == [1, 2]
    # SIGTERM in the waiting process (SystemExit from its handler) is not a shard's failure
    for interrupt in (SystemExit(143), KeyboardInterrupt()):
        later = _Future(2)
        with pytest.raises(type(interrupt)):
            common.resolve_all([_Future(error=interrupt), later], ["a", "b"], "shards")
        assert not later.asked  # it does not wait for the other shards first
