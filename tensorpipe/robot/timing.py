"""Joint velocities and accelerations along a solved trajectory, and time scaling.

Time scaling keeps the path (the joint samples) and changes only the times between them:

- ``toppra`` (default where the ``toppra`` package is installed): TOPP-RA (Pham & Pham 2018,
  time-optimal path parametrisation by reachability analysis) along a cubic spline through each
  connected run of samples, under the joint speed and acceleration limits and one more bound,
  ``ds/dt <= 1`` with the path parameter ``s`` the demonstration's own time: the arm is slowed where
  it has to be and never runs faster than the person did. Each run starts and ends at rest.
- ``stretch``: an interval whose fastest joint runs ``k`` times too fast is stretched by ``k``, one
  whose acceleration is ``k`` times too high by ``sqrt(k)`` (acceleration scales with the square of
  the time), spread over a few neighbouring samples so the slow-down has no step, and repeated
  until every limit holds.

Either way the result is checked with the same finite differences the feasibility check uses
(:func:`joint_rates`), and the stretch runs on top of TOPP-RA's times until that check passes (the
spline TOPP-RA follows is not the piecewise-linear path between the samples), so ``succeeded``
means every connected sample is within its limits.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d


def window_samples(t: np.ndarray, window_s: float) -> int:
    """Half-width ``m`` (intervals) of an acceleration window of ``window_s`` seconds, >= 1."""
    dt = np.diff(t)
    if window_s <= 0 or len(dt) == 0:
        return 1
    return max(1, int(round(window_s / (2.0 * float(np.median(dt))))))


def joint_rates(q: np.ndarray, t: np.ndarray, connected: np.ndarray, half_window: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference joint velocities and accelerations.

    Args:
        q: ``(N, J)`` radians.
        t: ``(N,)`` seconds, increasing.
        connected: ``(N - 1,)`` bool, interval ``i -> i + 1`` is a move the arm makes (both ends
            solved, no gap); other intervals get NaN.
        half_window: ``m``: the acceleration at sample ``i`` is the change of velocity from
            interval ``i - m`` to interval ``i + m - 1`` over the time between their midpoints
            (``m = 1``: neighbouring intervals). A wider window is the mean acceleration over it,
            which is what a controller interpolating the samples has to deliver; sample-to-sample
            differences of a linearly upsampled trajectory would report the knots as spikes.

    Returns:
        velocity ``(N - 1, J)`` rad/s per interval, acceleration ``(N, J)`` rad/s^2 per sample
        (NaN within ``m`` samples of the ends and next to unconnected intervals).
    """
    dt = np.diff(t)
    velocity = np.diff(q, axis=0) / dt[:, None]
    velocity[~connected] = np.nan
    acceleration = np.full(q.shape, np.nan)
    m = int(half_window)
    n = len(t)
    if n >= 2 * m + 1:
        midpoints = 0.5 * (t[1:] + t[:-1])
        later, earlier = slice(2 * m - 1, n - 1), slice(0, n - 2 * m)
        acceleration[m:n - m] = (velocity[later] - velocity[earlier]) / (midpoints[later] - midpoints[earlier])[:, None]
    return velocity, acceleration


def interval_overload(velocity, acceleration, v_max, a_max) -> tuple[np.ndarray, np.ndarray]:
    """How many times too fast each interval is: ``(N - 1,)`` for speed and for acceleration
    (the worse of its two end samples); values <= 1 mean within the limits, NaN not connected."""
    with np.errstate(invalid="ignore"):
        speed = np.nanmax(np.abs(velocity) / v_max, axis=1, initial=0.0)
        speed[np.all(np.isnan(velocity), axis=1)] = np.nan
        accel_sample = np.nanmax(np.abs(acceleration) / a_max, axis=1, initial=0.0)
    accel = np.maximum(accel_sample[1:], accel_sample[:-1])
    return speed, accel


@dataclass
class TimeScaling:
    """Result of :func:`scale_time`.

    Attributes:
        t: ``(N,)`` new sample times in seconds (same first time).
        factor: ``(N - 1,)`` how much each interval was stretched (1 = unchanged).
        succeeded: every connected interval within the limits after scaling.
        iterations: passes of the stretch made.
        method: what ran: ``toppra``, ``toppra+stretch`` (the stretch had to finish the job) or
            ``stretch``; ``note`` says why TOPP-RA did not run where it was asked for.
    """

    t: np.ndarray
    factor: np.ndarray
    succeeded: bool
    iterations: int
    method: str = "stretch"
    note: str = ""

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


def apply_factor(q, t, connected, factor, v_max, a_max, iterations: int = 0, half_window: int = 1) -> TimeScaling:
    """Stretch interval ``i`` of ``q(t)`` by ``factor[i]`` (``(N - 1,)``) and check the limits."""
    t = np.asarray(t, dtype=float)
    new_t = np.concatenate([[t[0]], t[0] + np.cumsum(np.diff(t) * factor)])
    velocity, acceleration = joint_rates(q, new_t, connected, half_window)
    speed, accel = interval_overload(velocity, acceleration, v_max, a_max)
    ok = bool(np.all(np.nan_to_num(speed) <= 1.0 + 1e-9) and np.all(np.nan_to_num(accel) <= 1.0 + 1e-9))
    return TimeScaling(new_t, np.asarray(factor, dtype=float), ok, iterations)


def _need(q, new_t, connected, v_max, a_max, half_window: int) -> np.ndarray:
    """``(N - 1,)`` stretch each interval needs (<= 1: none)."""
    velocity, acceleration = joint_rates(q, new_t, connected, half_window)
    speed, accel = interval_overload(velocity, acceleration, v_max, a_max)
    return np.fmax(np.nan_to_num(speed, nan=0.0), np.sqrt(np.nan_to_num(accel, nan=0.0)))


def runs(connected: np.ndarray) -> list[tuple[int, int]]:
    """``(N - 1,)`` bool per interval -> ``(first, last)`` sample indices of every run of connected
    intervals (``last`` inclusive)."""
    edges = np.diff(np.concatenate([[0], np.asarray(connected, dtype=np.int8), [0]]))
    return [(int(a), int(b)) for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))]


def toppra_factor(q, t, connected, v_max, a_max) -> np.ndarray:
    """``(N - 1,)`` stretch of each interval that TOPP-RA's time-optimal parametrisation gives,
    run by run (1 outside the connected runs). Arguments as :func:`scale_time`.

    Raises:
        ImportError: the ``toppra`` package is not installed.
        RuntimeError: TOPP-RA found no parametrisation for a run.
    """
    import toppra
    import toppra.algorithm
    import toppra.constraint

    logging.getLogger("toppra").setLevel(logging.ERROR)  # it logs every solver step at INFO
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    factor = np.ones(len(t) - 1)
    # one more path dimension equal to s (the demonstration's time) with speed limit 1: ds/dt <= 1
    v_limits = np.r_[np.asarray(v_max, dtype=float), 1.0]
    a_limits = np.r_[np.asarray(a_max, dtype=float), 1e9]
    constraints = [
        toppra.constraint.JointVelocityConstraint(np.c_[-v_limits, v_limits]),
        toppra.constraint.JointAccelerationConstraint(
            np.c_[-a_limits, a_limits], discretization_scheme=toppra.constraint.DiscretizationType.Interpolation),
    ]
    for first, last in runs(connected):
        s = t[first:last + 1] - t[first]
        if len(s) < 3:
            continue  # a spline needs three knots; the stretch handles single intervals
        path = toppra.SplineInterpolator(s, np.c_[q[first:last + 1], s])
        solver = toppra.algorithm.TOPPRA(constraints, path, gridpoints=s, parametrizer="ParametrizeConstAccel")
        sd = solver.compute_parameterization(0.0, 0.0)[1]
        if sd is None or not np.all(np.isfinite(sd)):
            raise RuntimeError(f"TOPP-RA found no parametrisation for t {t[first]:.2f}-{t[last]:.2f} s")
        mean_rate = np.maximum(0.5 * (sd[1:] + sd[:-1]), 1e-9)  # constant acceleration: dt = ds / mean(ds/dt)
        factor[first:last] = np.maximum(1.0 / mean_rate, 1.0)
    return factor


def scale_time(q, t, connected, v_max, a_max, max_iterations: int = 20, smoothing_samples: int = 5,
               half_window: int = 1, method: str = "stretch") -> TimeScaling:
    """Slow ``q(t)`` down until joint speeds and accelerations hold.

    Args:
        q: ``(N, J)`` radians; t: ``(N,)`` seconds; connected: ``(N - 1,)`` bool (see
            :func:`joint_rates`); v_max, a_max: ``(J,)`` rad/s and rad/s^2; method: ``toppra``
            or ``stretch`` (module docstring).
    """
    return scale_time_together([q], t, [connected], v_max, a_max, max_iterations, smoothing_samples,
                               half_window, method)[0]


def scale_time_together(qs, t, connecteds, v_max, a_max, max_iterations: int = 20,
                        smoothing_samples: int = 5, half_window: int = 1, method: str = "stretch") -> list[TimeScaling]:
    """One time base for several arms on the same samples ``t`` (two hands holding one piece):
    each interval is stretched by what the most demanding arm needs. Arguments as
    :func:`scale_time`, with lists ``qs`` and ``connecteds``, one entry per arm."""
    t = np.asarray(t, dtype=float)
    dt = np.diff(t)
    factor = np.ones_like(dt)
    any_connected = np.any(np.stack(connecteds), axis=0)
    ran, note = "stretch", ""
    if method == "toppra":
        try:
            factor = np.max([toppra_factor(q, t, c, v_max, a_max) for q, c in zip(qs, connecteds)], axis=0)
            ran = "toppra"
        except ImportError:
            note = "toppra is not installed (pip install 'handtraj[robot]'): the stretch ran alone"
        except (RuntimeError, ValueError) as exc:
            note = f"TOPP-RA failed ({exc}): the stretch ran alone"
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        new_t = np.concatenate([[t[0]], t[0] + np.cumsum(dt * factor)])
        need = np.max([_need(q, new_t, c, v_max, a_max, half_window) for q, c in zip(qs, connecteds)], axis=0)
        if np.all(need <= 1.0 + 1e-9):
            break
        stretch = np.maximum(need, 1.0) * np.where(need > 1.0, 1.02, 1.0)  # 2 % headroom converges faster
        stretch = maximum_filter1d(stretch, size=smoothing_samples, mode="nearest")
        factor = factor * np.where(any_connected, stretch, 1.0)
        if ran == "toppra":
            ran = "toppra+stretch"
    results = [apply_factor(q, t, c, factor, v_max, a_max, iteration, half_window) for q, c in zip(qs, connecteds)]
    for result in results:
        result.method, result.note = ran, note
    return results
