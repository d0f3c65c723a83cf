"""r2lpl.parallel: results in input order and one progress call per job, for any workers."""

from __future__ import annotations

import os
import time

import pytest

from r2lpl import parallel


def _slow_square(x: int, delay_s: float) -> tuple[int, int]:
    time.sleep(delay_s)  # later jobs finish first with workers
    return x * x, os.getpid()


def _fail(x: int) -> int:
    if x == 2:
        raise ValueError(f"job {x} failed")
    return x


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_back_in_input_order_with_one_call_per_job(workers):
    jobs = [(x, 0.05 * (4 - x)) for x in range(5)]
    done: list[int] = []
    out = parallel.map_ordered(_slow_square, jobs, workers, on_done=done.append)
    assert [r[0] for r in out] == [0, 1, 4, 9, 16]
    assert sorted(done) == list(range(5))
    pids = {r[1] for r in out}
    assert (pids == {os.getpid()}) if workers == 1 else (os.getpid() not in pids)


def test_a_plain_loop_and_the_pool_agree_and_spawn_works():
    jobs = [(x, 0.0) for x in range(4)]
    serial = [r[0] for r in parallel.map_ordered(_slow_square, jobs)]
    assert [r[0] for r in parallel.map_ordered(_slow_square, jobs, 2, start_method="spawn")] == serial
    assert parallel.map_ordered(_slow_square, [], 2) == []


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_job_raises_its_error(workers):
    with pytest.raises(ValueError, match="job 2 failed"):
        parallel.map_ordered(_fail, [(x,) for x in range(4)], workers)
