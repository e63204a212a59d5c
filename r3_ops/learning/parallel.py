"""Independent training jobs on the machine's cores (one torch thread each).

Every network of the project is seeded on its own and trained with one intra-op thread, so jobs
share nothing and the results do not depend on where or in which order they run: a job in a
worker process gives the same bytes as in this one (``tests/test_published.py`` checks it).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any


def worker_count(n_jobs: int, workers: int | None = None) -> int:
    """How many processes :func:`run_on_cores` uses for ``n_jobs`` jobs: ``workers`` (default
    one per core), at most one per job; 1 inside a daemonic process (a Celery worker's pool
    process may not start children; a worker slot is one core anyway)."""
    if multiprocessing.current_process().daemon:
        return 1
    return max(1, min(n_jobs, workers or os.cpu_count() or 1))


def run_on_cores(function: Callable[..., Any], jobs: Sequence[tuple], workers: int | None = None,
                 done: Callable[[int, Any], None] | None = None) -> list[Any]:
    """``function(*job)`` for every job, results in job order.

    :func:`worker_count` processes, started with ``spawn`` and given the jobs in the order listed
    (put the longest first); one after another in this process when that is 1.
    ``done(index, result)`` is called as each job finishes (progress lines). ``function`` must
    be importable by name (module level) and its arguments picklable.
    """
    workers = worker_count(len(jobs), workers)
    if workers < 2:
        results = []
        for index, job in enumerate(jobs):
            results.append(function(*job))
            if done is not None:
                done(index, results[-1])
        return results
    context = multiprocessing.get_context("spawn")
    results: list[Any] = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(function, *job): index for index, job in enumerate(jobs)}
        for future in as_completed(futures):
            index = futures[future]
            results[index] = future.result()
            if done is not None:
                done(index, results[index])
    return results
