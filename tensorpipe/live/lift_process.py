"""The live lift in a worker process of its own (``pipeline.lift_process``).

The online fit's step is hundreds of short torch calls, and each gives the interpreter's lock
away and must take it back. In the live pipeline the other stages (reading the frames, the
keypoints and their depths, the palm frame and the filters) are Python too and hold that lock
while they work, so every one of those calls waits behind them: in one process a step took 2-3x
its time alone (a busy Python thread beside a step alone made it ~75x slower). In a process of its
own the lift shares the cores, not the lock.

:class:`LiftProcess` has :class:`~.hand_state.OnlineLift`'s interface; the lift itself lives in
the worker (:class:`handtraj.kernels.background.WorkerProcess`), each call is one job there
(the frame's keypoints and depths pickled over, its :class:`~.hand_state.LiftedFrame` back,
~1.3 kB each way). If the worker dies, the lift goes on in this process, started afresh (what
the fit had learned, its bone lengths included, is lost), with a warning.
"""

from __future__ import annotations

import itertools
import os
import warnings

from handtraj.kernels.background import WorkerDied, WorkerProcess

#: in the worker process: the lifts it holds, by key
_LIFTS: dict = {}
_KEYS = itertools.count()


def _create(key: str, camera, config, fit, lossless: bool) -> None:
    from .hand_state import OnlineLift

    _LIFTS[key] = OnlineLift(camera, config, fit, lossless)


def _call(key: str, method: str, *args):
    return getattr(_LIFTS[key], method)(*args)


def _close(key: str) -> None:
    lift = _LIFTS.pop(key, None)
    if lift is not None:
        lift.close()


class LiftProcess:
    """:class:`~.hand_state.OnlineLift` (same arguments, same methods) run in a worker process.

    The worker is started here and imports torch meanwhile (seconds); the first call that needs
    an answer (:meth:`warm_up`, :meth:`step`) waits for it.
    """

    def __init__(self, camera, config, fit, lossless: bool = False) -> None:
        self._arguments = (camera, config, fit, lossless)
        self._fit = fit
        self._key = f"{os.getpid()}-{next(_KEYS)}"
        self._local = None  # the OnlineLift in this process, once the worker died
        self._process: WorkerProcess | None = WorkerProcess()
        self._created = self._process.submit(_create, self._key, *self._arguments)

    @property
    def compiles(self) -> bool:
        """The online fit's energy is (to be) compiled (``fit.compile``)."""
        return self._fit.compile if self._local is None else self._local.compiles

    @property
    def lag(self) -> int:
        """Frames a lifted frame waits for (``fit.lag``)."""
        return self._fit.lag

    def warm_up(self) -> bool:
        """As ``OnlineLift.warm_up``, in the worker (the compilation runs there)."""
        return self._run("warm_up")

    def step(self, t: float, keypoints, measured_depth):
        """As ``OnlineLift.step``: the lifted frame ``lag`` steps back, or None."""
        return self._run("step", t, keypoints, measured_depth)

    def flush(self) -> list:
        """As ``OnlineLift.flush``."""
        return self._run("flush")

    def close(self) -> None:
        """Stop the worker (and the lift's calibration worker with it)."""
        if self._local is not None:
            self._local.close()
        if self._process is not None:
            try:
                self._process.submit(_close, self._key).result(timeout=10.0)
            except Exception:  # noqa: BLE001  (a worker that died or hangs is stopped all the same)
                pass
            self._process.stop()
            self._process = None

    def _run(self, method: str, *args):
        if self._local is None:
            try:
                self._created.result()  # re-raises the worker's error in making the lift
                return self._process.submit(_call, self._key, method, *args).result()
            except WorkerDied as exc:
                from .hand_state import OnlineLift

                warnings.warn(f"the live lift's worker process died ({exc}); lifting in this process, "
                              "started afresh (the bone lengths are calibrated again)", RuntimeWarning, stacklevel=3)
                self._process.stop()
                self._process = None
                self._local = OnlineLift(*self._arguments)
        return getattr(self._local, method)(*args)
