"""Jobs on this machine: one after another in this process, or on a pool of worker processes."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

from .plan import Job
from .work import _failed, run_job

OnDone = Callable[[dict[str, Any]], None]


def run_serial(jobs: list[Job], on_done: OnDone) -> list[dict[str, Any]]:
    """Run ``jobs`` one after another in this process; ``on_done(result)`` after each."""
    results = []
    for job in jobs:
        result = run_job(job)
        on_done(result)
        results.append(result)
    return results


def run_pool(jobs: list[Job], workers: int, on_done: OnDone) -> list[dict[str, Any]]:
    """Run ``jobs`` on ``workers`` processes; ``on_done(result)`` as each finishes (any order).

    Workers are started with ``spawn``: each imports torch afresh instead of inheriting a forked
    copy of this process's threads. A worker that dies (out of memory, a crash in native code)
    fails the sessions it left unfinished, with that reason; the others still run.
    """
    if workers <= 1 or len(jobs) <= 1:
        return run_serial(jobs, on_done)
    results = []
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as executor:
        futures = {executor.submit(run_job, job): job for job in jobs}
        for future in as_completed(futures):
            job = futures[future]
            try:
                result = future.result()
            except BrokenProcessPool:
                result = _failed(job, "its worker process died (out of memory or a crash in native code)", 0.0)
            except Exception as exc:  # noqa: BLE001 - e.g. a result that does not pickle
                result = _failed(job, f"{type(exc).__name__}: {exc}", 0.0)
            on_done(result)
            results.append(result)
    return results
