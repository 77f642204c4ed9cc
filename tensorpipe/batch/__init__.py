"""``tensorpipe batch``: the processing of ``tensorpipe process`` (optionally detect and evaluate) over
many sessions, resumable, on a local process pool or a Ray cluster.

Modules, one job each: :mod:`.plan` (finding the sessions, the job of each, the fingerprint that
decides whether a session is up to date), :mod:`.work` (one session's work, run in a worker),
:mod:`.pool` (local process pool or one after another), :mod:`.ray_runner` (the same jobs as Ray
tasks), :mod:`.table` (the combined CSV / Markdown table), :mod:`.cli` (the click command).

Python entry point::

    from handtraj.tensorpipe.batch.cli import run_batch
"""
