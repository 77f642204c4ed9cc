"""The batched One Euro filter against the authors' own per-sample implementation (PyPI ``OneEuroFilter``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from handtraj.kernels.one_euro import one_euro, one_euro_rotation

OneEuroFilter = pytest.importorskip("OneEuroFilter").OneEuroFilter

PARAMS = dict(min_cutoff_hz=1.0, beta=15.0, derivative_cutoff_hz=1.0)


def irregular_times(rng, n, rate=30.0):
    # starts at 1 s: the reference reads a timestamp of 0 as "none"
    return 1.0 + np.cumsum(rng.uniform(0.6, 1.4, n) / rate)


def reference(x: np.ndarray, t: np.ndarray, min_cutoff_hz, beta, derivative_cutoff_hz) -> np.ndarray:
    """Casiez's filter, one sample at a time; its first rate from the first step (as ours)."""
    f = OneEuroFilter(1.0 / (t[1] - t[0]), mincutoff=min_cutoff_hz, beta=beta, dcutoff=derivative_cutoff_hz)
    return np.array([f(float(v), float(s)) for v, s in zip(x, t)])


def test_matches_the_reference_implementation(dtype, device):
    rng = np.random.default_rng(4)
    t = irregular_times(rng, 120)
    x = 0.05 * np.sin(2 * np.pi * 1.3 * t)[None, :] + rng.normal(0, 0.005, (3, 120))
    x[1] *= 4.0  # a faster channel: the cut-off rises more
    out = one_euro(torch.as_tensor(x, dtype=dtype, device=device), torch.as_tensor(t, device=device), **PARAMS)
    assert out.dtype == dtype and out.device.type == device.type
    expected = np.stack([reference(x[c], t, **PARAMS) for c in range(3)])
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(out.double().cpu().numpy(), expected, rtol=0, atol=tol)


def test_missing_samples_are_skipped_and_long_gaps_restart():
    rng = np.random.default_rng(5)
    t = irregular_times(rng, 60)
    x = np.cumsum(rng.normal(0, 0.01, 60))
    missing = np.zeros(60, dtype=bool)
    missing[[7, 8, 20]] = True
    xm = np.where(missing, np.nan, x)
    out = one_euro(torch.from_numpy(xm), torch.from_numpy(t), **PARAMS).numpy()
    assert np.isnan(out[missing]).all()
    np.testing.assert_allclose(out[~missing], reference(x[~missing], t[~missing], **PARAMS), atol=1e-12)
    # a gap over max_gap_s: the filter starts afresh after it (the first sample passes unchanged)
    restarted = one_euro(torch.from_numpy(xm), torch.from_numpy(t), **PARAMS, max_gap_s=0.05).numpy()
    assert restarted[9] == pytest.approx(x[9], abs=0)
    np.testing.assert_allclose(restarted[9:20], reference(x[9:20], t[9:20], **PARAMS), atol=1e-12)


def ramp_lag_theory(v: float, dt: float, min_cutoff_hz: float, beta: float) -> float:
    """Steady-state delay of the filter on a ramp of slope ``v`` sampled every ``dt``.

    The low-pass lags a ramp by ``tau = 1 / (2 pi fc)``; the speed it sees is ``(x_k - xhat_{k-1}) / dt
    = v (1 + tau / dt)`` (it differences the sample against the previous *output*), so the cut-off
    ``fc = min_cutoff + beta v (1 + tau / dt)`` is the root of a scalar equation.
    """
    def residual(fc):
        tau = 1 / (2 * math.pi * fc)
        return fc - (min_cutoff_hz + beta * v * (1 + tau / dt))

    fc = brentq(residual, min_cutoff_hz, min_cutoff_hz + beta * v * 1e3 + 1)
    return 1 / (2 * math.pi * fc)


@pytest.mark.parametrize("speed", [0.0, 0.1, 0.5])
def test_causal_lag_matches_theory(speed):
    """On a ramp the output trails the input by exactly the theory's delay; faster = less lag."""
    rate = 30.0
    t = 1.0 + np.arange(300) / rate
    x = 0.2 + speed * t
    if speed == 0.0:  # a step at rest instead: lag of a constant is undefined; check the time constant
        x = np.where(t > 2.0, 1.0, 0.0)
    out = one_euro(torch.from_numpy(x), torch.from_numpy(t), min_cutoff_hz=1.0, beta=15.0).numpy()
    if speed == 0.0:
        # a unit step (speed estimate inflated by the jump): output monotone, converges to 1
        assert np.all(np.diff(out) >= -1e-12) and out[-1] == pytest.approx(1.0, abs=1e-6)
        return
    measured = float(np.mean((x[200:] - out[200:]) / speed))
    assert measured == pytest.approx(ramp_lag_theory(speed, 1 / rate, 1.0, 15.0), rel=1e-6)
    assert measured < 0.05  # the online target at brisk speed


def test_rotation_about_one_axis_is_the_scalar_filter(dtype, device):
    rng = np.random.default_rng(6)
    t = irregular_times(rng, 100)
    angle = 0.8 * np.sin(2 * np.pi * 0.9 * t) + rng.normal(0, 0.03, 100)
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    base = Rotation.from_euler("xyz", [0.4, -1.0, 2.0])
    q = (base * Rotation.from_rotvec(angle[:, None] * axis)).as_quat()[:, [3, 0, 1, 2]]
    q[::3] *= -1  # either sign
    params = dict(min_cutoff_hz=1.0, beta=2.0, derivative_cutoff_hz=1.0)
    out = one_euro_rotation(torch.as_tensor(q, dtype=dtype, device=device), torch.as_tensor(t, device=device), **params)
    assert out.dtype == dtype and out.shape == (100, 4)
    filtered = base.inv() * Rotation.from_quat(out.double().cpu().numpy()[:, [1, 2, 3, 0]])
    expected = reference(angle, t, **params)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    np.testing.assert_allclose(filtered.as_rotvec() @ axis, expected, atol=tol)
    np.testing.assert_allclose(np.linalg.norm(np.cross(filtered.as_rotvec(), axis), axis=-1), 0, atol=tol)


def test_rotation_filter_is_batched_and_removes_jitter():
    rng = np.random.default_rng(8)
    t = irregular_times(rng, 200)
    truth = Rotation.from_rotvec(np.stack([0.5 * np.sin(2 * np.pi * 0.5 * t), 0.3 * t, 0 * t], -1))
    noise = Rotation.from_rotvec(rng.normal(0, math.radians(4), (2, 200, 3)))
    q = np.stack([(truth * noise[h]).as_quat()[:, [3, 0, 1, 2]] for h in range(2)])
    q[1, 50:55] = np.nan
    out = one_euro_rotation(torch.from_numpy(q), torch.from_numpy(t), min_cutoff_hz=1.0, beta=2.0).numpy()
    assert np.isnan(out[1, 50:55]).all() and np.isfinite(out[0]).all()
    alone = one_euro_rotation(torch.from_numpy(q[0]), torch.from_numpy(t), min_cutoff_hz=1.0, beta=2.0).numpy()
    np.testing.assert_allclose(out[0], alone, atol=1e-12)
    err = lambda qq: np.degrees((truth[20:].inv() * Rotation.from_quat(qq[20:, [1, 2, 3, 0]])).magnitude())  # noqa: E731
    assert np.median(err(out[0])) < 0.8 * np.median(err(q[0]))


def test_refuses_bad_parameters_and_shapes():
    t = torch.arange(5, dtype=torch.float64)
    with pytest.raises(ValueError, match="min_cutoff"):
        one_euro(torch.zeros(5), t, min_cutoff_hz=0.0)
    with pytest.raises(ValueError, match="increasing"):
        one_euro(torch.zeros(5), torch.zeros(5))
    with pytest.raises(ValueError, match=r"\(\*, T, 4\)"):
        one_euro_rotation(torch.zeros(5, 3), t)
