"""The machine: what a benchmark ran on, in one line (every script in scripts/ prints it beside its
figures), and how many CPU threads torch gets for a run (:func:`torch_threads`)."""

from __future__ import annotations

import os
import platform
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


def cpu_model() -> str:
    """The CPU's marketing name from /proc/cpuinfo (Linux), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def describe_machine() -> str:
    """CPU, cores usable by this process, load average, OS, Python and the numeric libraries.

    Machines here are shared: the load average says how much else was running.
    """
    import numpy
    import scipy
    import torch

    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = " ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no CUDA device"
    return (f"{cpu_model()}, {os.cpu_count()} logical cores ({usable} usable), load average {load}; "
            f"{gpu}; {platform.system()} {platform.release()}; Python {platform.python_version()}, "
            f"torch {torch.__version__} ({torch.get_num_threads()} threads), numpy {numpy.__version__}, "
            f"scipy {scipy.__version__}")


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch intra-op CPU threads, then restore the previous count.

    The pipeline's tensor work is many small operations (the lifting fit's solver: a few hundred
    ops on ~10^5 elements per energy evaluation); splitting each over threads gains little and,
    when other jobs share the cores, every op waits at a barrier for a descheduled thread. Measured
    on a 2-core machine at load 5: ``process`` of a 60 s session 4.2 s with 1 thread, 32.3 s with 2
    (the fit 2.7 s against 28.3 s). None leaves torch's setting as it is. The count is process-wide
    (``torch.set_num_threads``): not for code that runs torch on other threads meanwhile.
    """
    import torch

    if threads is None:
        yield
        return
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)
