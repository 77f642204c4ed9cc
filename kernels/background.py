"""One background worker for long jobs beside a real-time loop: a thread, or a process of its own.

A live loop that must answer every frame cannot wait for a job of seconds (the online fit's
calibration), so the job runs beside it. On a thread it shares the interpreter's lock: a job of
many small torch calls (an L-BFGS fit) holds the lock most of the time, and every short call of
the loop waits for it (the live lift's steps took ~3x as long while the calibration ran on a
thread). A process of its own shares only the cores.

The process is this module run by the same interpreter (``python -m
handtraj.kernels.background``), started once, ahead of the first job (it imports torch: seconds),
and fed jobs as pickles over its standard input; results come back over a pipe of their own (the
job's prints go to standard error). Unlike ``multiprocessing``'s spawn it does not import the
caller's main module again, so a script without an ``if __name__ == "__main__"`` guard is not
re-run in it. A job is a function importable by name (a module's top-level function: not one
defined in ``__main__``) with picklable arguments and result (plain numbers, numpy arrays).

If the process dies (killed, out of memory) the job is run again on a thread, with a warning, and
so is every later one: nothing is lost but the isolation.
"""

from __future__ import annotations

import importlib
import os
import pickle
import subprocess
import sys
import threading
import warnings
import weakref
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable

#: the ways a job can run
MODES = ("thread", "process")


class WorkerDied(RuntimeError):
    """The worker process ended (killed, crashed) before it returned a job's result."""


class WorkerProcess:
    """A worker process of this module: jobs in over its stdin, results out in order, FIFO futures.

    A job may keep state in its module (a module-level dict of objects it made): the process runs
    its jobs one after another and keeps its imports from job to job.
    """

    def __init__(self, nice: int = 0) -> None:
        self._popen = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, close_fds=True)
        self._lock = threading.Lock()
        self._waiting: deque[Future] = deque()
        # the same imports as here (tests' helpers included), and its scheduling priority
        pickle.dump((list(sys.path), nice), self._popen.stdin)
        self._popen.stdin.flush()
        self._reader = threading.Thread(target=self._read, name="background-results", daemon=True)
        self._reader.start()

    def submit(self, function: Callable[..., Any], *args: Any) -> Future:
        """Run ``function(*args)`` there; raises :class:`WorkerDied` if the process has ended."""
        module, name = function.__module__, function.__qualname__
        if module == "__main__" or "<locals>" in name:
            raise ValueError(f"a worker process needs a function importable by name, got {module}.{name}")
        future: Future = Future()
        with self._lock:
            if self._popen.poll() is not None:
                raise WorkerDied(f"the worker process ended (exit status {self._popen.returncode})")
            future.set_running_or_notify_cancel()
            self._waiting.append(future)
            try:
                pickle.dump((module, name, args), self._popen.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                self._popen.stdin.flush()
            except (BrokenPipeError, OSError) as exc:
                self._waiting.remove(future)
                raise WorkerDied(f"the worker process ended ({exc})") from exc
        return future

    def _read(self) -> None:
        stream = self._popen.stdout
        while True:
            try:
                status, value = pickle.load(stream)
            except Exception:  # EOF or a torn message: the process is gone
                break
            with self._lock:
                future = self._waiting.popleft()
            (future.set_result if status == "ok" else future.set_exception)(value)
        code = self._popen.wait()
        with self._lock:
            waiting, self._waiting = list(self._waiting), deque()
        for future in waiting:
            future.set_exception(WorkerDied(f"the worker process ended (exit status {code}) during the job"))

    def stop(self) -> None:
        """Terminate it: a job in flight is abandoned."""
        try:
            self._popen.stdin.close()
        except OSError:
            pass
        if self._popen.poll() is None:
            self._popen.terminate()
        try:
            self._popen.wait(5.0)
        except subprocess.TimeoutExpired:
            self._popen.kill()
            self._popen.wait()


class BackgroundWorker:
    """Runs jobs one after another beside the caller, on a thread or in a worker process.

    Args:
        mode: "thread" or "process".
        name: names the thread (``name_0``) and the warnings.
        nice: added to the worker process's niceness (POSIX; higher: the scheduler prefers the
            caller's processes when the cores are short).
    """

    def __init__(self, mode: str = "thread", name: str = "background", nice: int = 0) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode, self.name, self.nice = mode, name, nice
        self._executor: WorkerProcess | ThreadPoolExecutor | None = None
        self._finalizer: weakref.finalize | None = None
        self._job: tuple[Callable[..., Any], tuple] | None = None  # the last job, to run again on a thread

    def start(self) -> None:
        """Start the thread or process now (a process takes seconds to import torch), not at the first job."""
        if self._executor is not None:
            return
        if self.mode == "process":
            try:
                self._executor = WorkerProcess(self.nice)
            except OSError as exc:  # no interpreter to start (an embedded Python), no processes left
                warnings.warn(f"the {self.name} worker process could not start ({exc}); running its jobs on a thread",
                              RuntimeWarning, stacklevel=2)
                self.mode = "thread"
                return self.start()
            self._finalizer = weakref.finalize(self, self._executor.stop)
        else:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=self.name)
            self._finalizer = weakref.finalize(self, self._executor.shutdown, wait=False, cancel_futures=True)

    def submit(self, function: Callable[..., Any], *args: Any) -> Future:
        """Run ``function(*args)`` on the worker; the future's ``result()`` is its return value or re-raises its error."""
        self.start()
        self._job = (function, args)
        try:
            return self._executor.submit(function, *args)
        except WorkerDied as exc:
            return self._on_a_thread(exc)

    def result(self, future: Future) -> Any:
        """The result of a future from :meth:`submit` (waits for it); if the worker process died
        under the job, the job again on a thread (and every later job there)."""
        try:
            return future.result()
        except WorkerDied as exc:
            return self._on_a_thread(exc).result()

    def close(self) -> None:
        """Stop the worker: a job in flight is abandoned (a process is terminated, a thread finishes on its own)."""
        if self._finalizer is not None:
            self._finalizer()
        self._executor, self._finalizer = None, None

    def _on_a_thread(self, error: Exception) -> Future:
        warnings.warn(f"the {self.name} worker process died ({error}); running its jobs on a thread",
                      RuntimeWarning, stacklevel=3)
        self.close()
        self.mode = "thread"
        function, args = self._job
        return self.submit(function, *args)


def _serve() -> None:
    """The worker process: jobs from stdin, ``("ok", result)`` or ``("error", exception)`` to the
    results pipe (the original stdout; the job's own prints go to stderr)."""
    import signal

    # Ctrl-C at a terminal reaches the whole process group: the caller handles it (and stops this
    # process when it is done); dying here would lose the job in the middle of the caller's shutdown
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    jobs = sys.stdin.buffer
    results = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    sys.path[:], nice = pickle.load(jobs)
    if nice and hasattr(os, "nice"):
        os.nice(nice)
    import torch

    torch.set_num_threads(1)  # the loop beside it keeps the other cores
    import torch._dynamo  # noqa: F401  (torch.optim.LBFGS imports it at its first use: 1-3 s a frame would wait)

    while True:
        try:
            module, name, args = pickle.load(jobs)
        except EOFError:
            return
        try:
            function = importlib.import_module(module)
            for part in name.split("."):
                function = getattr(function, part)
            answer = ("ok", function(*args))
        except Exception as exc:  # noqa: BLE001  (the caller re-raises it)
            answer = ("error", exc)
        try:
            payload = pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # noqa: BLE001  (an unpicklable result or exception)
            payload = pickle.dumps(("error", RuntimeError(f"{module}.{name}: {answer[0]} not picklable: {exc!r}")))
        results.write(payload)
        results.flush()


if __name__ == "__main__":
    _serve()
