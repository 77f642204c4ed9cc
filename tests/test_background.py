"""kernels.background: a job beside the caller, on a thread or in a worker process of its own."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from handtraj.kernels.background import BackgroundWorker


def _process_and_sum(values: np.ndarray) -> tuple[int, float]:
    return os.getpid(), float(values.sum())


def _die_in_a_worker_process(caller_pid: int, values: np.ndarray) -> float:
    if os.getpid() != caller_pid:  # in the worker process: die as if killed
        os._exit(3)
    return float(values.sum())


def _fail(message: str) -> None:
    raise KeyError(message)


def _sleep(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_a_job_runs_on_the_worker_and_returns_its_result(mode):
    worker = BackgroundWorker(mode, "test")
    try:
        worker.start()
        pid, total = worker.result(worker.submit(_process_and_sum, np.arange(10.0)))
        assert total == 45.0
        assert (pid != os.getpid()) == (mode == "process")
    finally:
        worker.close()


def test_a_job_whose_process_died_runs_again_on_a_thread():
    worker = BackgroundWorker("process", "test")
    try:
        future = worker.submit(_die_in_a_worker_process, os.getpid(), np.ones(4))
        with pytest.warns(RuntimeWarning, match="worker process died"):
            assert worker.result(future) == 4.0
        assert worker.mode == "thread"
        assert worker.result(worker.submit(_process_and_sum, np.ones(2)))[0] == os.getpid()
    finally:
        worker.close()


def test_close_stops_a_process_in_the_middle_of_a_job():
    worker = BackgroundWorker("process", "test")
    worker.result(worker.submit(_sleep, 0.0))  # started
    process = worker._executor._popen
    worker.submit(_sleep, 60.0)
    tick = time.monotonic()
    worker.close()
    assert process.poll() is not None  # ended, not left running its minute
    assert time.monotonic() - tick < 10.0


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_a_job_s_error_is_raised_by_its_result(mode):
    worker = BackgroundWorker(mode, "test")
    try:
        with pytest.raises(KeyError, match="no such joint"):
            worker.result(worker.submit(_fail, "no such joint"))
        assert worker.result(worker.submit(_sleep, 0.0)) == 0.0  # and the worker goes on
    finally:
        worker.close()


def test_a_worker_process_refuses_a_function_it_cannot_import():
    worker = BackgroundWorker("process", "test")
    try:
        with pytest.raises(ValueError, match="importable by name"):
            worker.submit(lambda: 1)
    finally:
        worker.close()


def test_an_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="mode must be one of"):
        BackgroundWorker("fork")


def _niceness() -> int:
    return os.nice(0)


@pytest.mark.skipif(not hasattr(os, "nice"), reason="POSIX niceness")
def test_a_worker_process_runs_at_the_niceness_asked_for():
    worker = BackgroundWorker("process", "test", nice=5)
    try:
        assert worker.result(worker.submit(_niceness)) == min(os.nice(0) + 5, 19)
    finally:
        worker.close()


@pytest.mark.skipif(not hasattr(os, "kill") or os.name != "posix", reason="POSIX signals")
def test_a_worker_process_outlives_a_ctrl_c_meant_for_its_caller():
    """Ctrl-C reaches the whole process group; the caller finishes its frames and stops the worker."""
    import signal

    worker = BackgroundWorker("process", "test")
    try:
        assert worker.result(worker.submit(_sleep, 0.0)) == 0.0  # started, its handlers set
        os.kill(worker._executor._popen.pid, signal.SIGINT)
        assert worker.result(worker.submit(_process_and_sum, np.ones(3)))[1] == 3.0
        assert worker.mode == "process"
    finally:
        worker.close()


def test_a_worker_process_that_cannot_start_leaves_its_jobs_to_a_thread(monkeypatch):
    import sys

    monkeypatch.setattr(sys, "executable", "/nonexistent/python")
    worker = BackgroundWorker("process", "test")
    try:
        with pytest.warns(RuntimeWarning, match="could not start"):
            worker.start()
        assert worker.mode == "thread"
        assert worker.result(worker.submit(_process_and_sum, np.ones(2)))[0] == os.getpid()
    finally:
        worker.close()
