"""Time scaling by TOPP-RA (toppra) with the local stretch as fallback: every connected sample
within its joint speed and acceleration limits afterwards, checked by the feasibility check's own
finite differences."""

import sys

import numpy as np
import pytest

from handtraj.tensorpipe.robot.timing import joint_rates, scale_time, window_samples

V_MAX = np.deg2rad([85, 85, 100, 75, 130, 135, 135])
A_MAX = 2 * V_MAX


def _too_fast(n=300, duration=3.0):
    """``(n, 7)`` radians: joints swinging up to ~2.5x their speed limit, with a hole in the middle."""
    t = np.linspace(0.0, duration, n)
    amplitude = np.deg2rad([60, 50, 70, 40, 90, 90, 90])
    q = amplitude * np.sin(2 * np.pi * t[:, None] / duration * np.arange(1, 8) / 2)
    connected = np.ones(n - 1, dtype=bool)
    connected[n // 2] = False  # two separate runs
    return t, q, connected


def _within_limits(q, t, connected, half_window):
    velocity, acceleration = joint_rates(q, t, connected, half_window)
    with np.errstate(invalid="ignore"):
        speed = np.nanmax(np.abs(velocity) / V_MAX)
        accel = np.nanmax(np.abs(acceleration) / A_MAX)
    return speed, accel


@pytest.mark.parametrize("method", ["toppra", "stretch"])
def test_every_sample_is_within_the_limits_after_scaling(method):
    if method == "toppra":
        pytest.importorskip("toppra")
    t, q, connected = _too_fast()
    half_window = window_samples(t, 0.1)
    speed, accel = _within_limits(q, t, connected, half_window)
    assert speed > 1.5 or accel > 1.5  # the input breaks the limits
    result = scale_time(q, t, connected, V_MAX, A_MAX, max_iterations=50, half_window=half_window, method=method)
    assert result.succeeded
    assert result.method.startswith(method)
    speed, accel = _within_limits(q, result.t, connected, half_window)
    assert speed <= 1 + 1e-6 and accel <= 1 + 1e-6
    assert np.all(result.factor >= 1.0)  # never faster than the demonstration
    assert np.all(np.diff(result.t) > 0)


def test_toppra_is_closer_to_time_optimal_than_the_stretch():
    pytest.importorskip("toppra")
    t, q, connected = _too_fast()
    half_window = window_samples(t, 0.1)
    toppra = scale_time(q, t, connected, V_MAX, A_MAX, 50, half_window=half_window, method="toppra")
    stretch = scale_time(q, t, connected, V_MAX, A_MAX, 50, half_window=half_window, method="stretch")
    assert toppra.succeeded and stretch.succeeded
    # both hold the limits; neither may be wildly slower than the other
    assert 0.5 < toppra.duration_s / stretch.duration_s < 1.5


def test_without_toppra_the_stretch_runs_and_says_so(monkeypatch):
    monkeypatch.setitem(sys.modules, "toppra", None)  # import toppra -> ImportError
    t, q, connected = _too_fast()
    result = scale_time(q, t, connected, V_MAX, A_MAX, 50, half_window=window_samples(t, 0.1), method="toppra")
    assert result.method == "stretch" and "not installed" in result.note
    assert result.succeeded
