"""Fan a list of independent jobs out over worker processes, results in input order.

The one process-pool pattern of the package (evaluation batches, expert samples, split chunks,
map building, the R² check): submit every job, collect each as it finishes, put it back at its
input position and report progress per finished job. With ``workers <= 1`` the jobs run here,
one after the other, in input order, so a result never depends on the number of workers.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from typing import Callable, Sequence, TypeVar

R = TypeVar("R")


def map_ordered(fn: Callable[..., R], jobs: Sequence[tuple], workers: int = 1, *, start_method: str = "fork",
                on_done: Callable[[int], None] | None = None) -> list[R]:
    """``[fn(*job) for job in jobs]``, in ``workers`` processes when workers > 1.

    ``start_method`` is multiprocessing's: ``fork`` shares what this process already built (maps,
    caches); ``spawn`` starts clean interpreters (for torch, which must not be forked once it
    has threads). ``on_done(i)`` is called here as job i finishes (in completion order with
    workers). The first failing job's exception is raised once the pool has shut down.
    """
    results: list = [None] * len(jobs)
    if workers <= 1:
        for i, job in enumerate(jobs):
            results[i] = fn(*job)
            if on_done:
                on_done(i)
        return results
    ctx = multiprocessing.get_context(start_method)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        futures = {pool.submit(fn, *job): i for i, job in enumerate(jobs)}
        for fut in concurrent.futures.as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()
            if on_done:
                on_done(i)
    return results
