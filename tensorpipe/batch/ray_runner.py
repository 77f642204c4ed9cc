"""The same jobs as Ray tasks, on a local Ray instance or a cluster (``pip install 'handtraj[cluster]'``).

Each session is one task running :func:`.work.run_job`, so outputs are those of the local pool.
On a cluster every node needs this package installed and must see the session folders and
``--out`` at the same paths (a shared file system); a task asks for one CPU, and one GPU when the
processing runs on ``cuda``.
"""

from __future__ import annotations

from typing import Any, Callable

from .plan import Job
from .work import _failed, run_job

OnDone = Callable[[dict[str, Any]], None]


def run_ray(jobs: list[Job], address: str | None, on_done: OnDone, *, workers: int | None = None) -> list[dict[str, Any]]:
    """Run ``jobs`` on Ray; ``on_done(result)`` as each finishes.

    Args:
        address: a cluster to join (``ray://host:10001``, ``host:6379`` or ``auto``); None starts
            a local Ray instance on this machine with ``workers`` CPUs (None: all).

    Raises:
        ImportError: Ray is not installed (names the extra to install).
    """
    try:
        import ray
    except ImportError:
        raise ImportError("--ray needs Ray: bash scripts/install.sh all,dev,cluster "
                          "(or pip install 'handtraj[cluster]')") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        gpus = 1 if any(job.settings.get("device") == "cuda" for job in jobs) else 0
        task = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=0)(run_job)
        pending = {task.remote(job): job for job in jobs}
        results = []
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                job = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a worker that died, a node that left
                    result = _failed(job, f"Ray task failed: {type(exc).__name__}: {exc}", 0.0)
                on_done(result)
                results.append(result)
        return results
    finally:
        if started_here:
            ray.shutdown()
