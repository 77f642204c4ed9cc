"""Butterworth low-pass (thesis 3.1.4): design, zero-phase vs causal, gaps, rotations on SO(3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import signal
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.process.filters import butterworth_sos, lowpass, lowpass_masked, smooth_quaternions, valid_runs
from handtraj.kernels.orientation import quaternion_to_rotation, rotation_angle_between, rotation_to_quaternion


def delay_seconds(reference: np.ndarray, delayed: np.ndarray, rate_hz: float, max_lag_s: float = 2.0) -> float:
    """Lag of ``delayed`` behind ``reference`` by cross-correlation, refined by a parabola."""
    reference = reference - reference.mean()
    delayed = delayed - delayed.mean()
    lags = np.arange(-int(max_lag_s * rate_hz), int(max_lag_s * rate_hz) + 1)
    scores = np.array([np.dot(reference[max(0, -l): len(reference) - max(0, l)],
                              delayed[max(0, l): len(delayed) - max(0, -l)]) for l in lags])
    k = int(np.argmax(scores))
    if 0 < k < len(lags) - 1:
        a, b, c = scores[k - 1], scores[k], scores[k + 1]
        offset = 0.5 * (a - c) / (a - 2 * b + c)
    else:
        offset = 0.0
    return (lags[k] + offset) / rate_hz


def test_design_matches_scipy_and_refuses_nyquist():
    sos = butterworth_sos(6, 1.0, 15.0)
    assert sos.shape == (3, 6)
    b, a = signal.butter(6, 1.0, fs=15.0)
    w, h_sos = signal.sosfreqz(sos, worN=256, fs=15.0)
    _, h_ba = signal.freqz(b, a, worN=256, fs=15.0)
    np.testing.assert_allclose(np.abs(h_sos), np.abs(h_ba), atol=1e-8)
    assert abs(np.abs(h_sos[np.argmin(np.abs(w - 1.0))]) - 1 / math.sqrt(2)) < 0.02  # -3 dB at the cut-off
    with pytest.raises(ValueError, match="Nyquist"):
        butterworth_sos(6, 7.5, 15.0)
    with pytest.raises(ValueError, match="positive"):
        butterworth_sos(6, -1.0, 15.0)


def test_zero_phase_removes_noise_without_delay(device, dtype):
    rate = 15.0
    t = np.arange(0, 20, 1 / rate)
    clean = 0.1 * np.sin(2 * np.pi * 0.3 * t)
    rng = np.random.default_rng(0)
    noisy = clean + rng.normal(scale=0.01, size=t.shape)
    x = torch.tensor(np.stack([noisy, 2 * noisy]), dtype=dtype, device=device)  # (2, T) batch
    out = lowpass(x, rate, 1.0, 6, zero_phase=True)
    assert out.shape == x.shape and out.dtype == dtype and out.device == x.device
    err = out[0].cpu().double().numpy() - clean
    assert np.sqrt(np.mean(err[15:-15] ** 2)) < 0.004  # noise 10 mm -> < 4 mm
    np.testing.assert_allclose(out[1].cpu().double().numpy(), 2 * out[0].cpu().double().numpy(), atol=1e-5)
    assert abs(delay_seconds(clean, out[0].cpu().double().numpy(), rate)) < 0.01


def test_thesis_causal_filter_lag():
    """The thesis' causal lfilter (order 6, 1 Hz, at 15 Hz) delays the trajectory; zero-phase does not.

    Measured on a 0.3 Hz movement: the causal lag is the filter's low-frequency group delay,
    about 0.6 s (printed), against ~0 ms for sosfiltfilt.
    """
    rate = 15.0
    t = np.arange(0, 40, 1 / rate)
    movement = np.sin(2 * np.pi * 0.3 * t)
    x = torch.tensor(movement)
    causal = lowpass(x, rate, 1.0, 6, zero_phase=False).numpy()
    zero_phase = lowpass(x, rate, 1.0, 6, zero_phase=True).numpy()
    causal_lag_ms = 1000 * delay_seconds(movement, causal, rate)
    zero_lag_ms = 1000 * delay_seconds(movement, zero_phase, rate)
    sos = butterworth_sos(6, 1.0, rate)
    b, a = signal.sos2tf(sos)
    _, group_delay = signal.group_delay((b, a), w=[0.3], fs=rate)
    print(f"causal lag {causal_lag_ms:.0f} ms (group delay {1000 * group_delay[0] / rate:.0f} ms), zero-phase {zero_lag_ms:.1f} ms")
    assert 450 < causal_lag_ms < 800
    assert abs(causal_lag_ms - 1000 * group_delay[0] / rate) < 40
    assert abs(zero_lag_ms) < 10


def test_causal_matches_lfilter_from_rest():
    """causal_initial="zero" is exactly the thesis' ``lfilter(b, a, x)``."""
    rng = np.random.default_rng(2)
    x = rng.normal(size=300)
    b, a = signal.butter(6, 1.0, fs=15.0)
    expected = signal.lfilter(b, a, x)
    got = lowpass(torch.tensor(x), 15.0, 1.0, 6, zero_phase=False, causal_initial="zero").numpy()
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # the steady start removes the start-up transient of a constant offset
    steady = lowpass(torch.full((100,), 1.5, dtype=torch.float64), 15.0, zero_phase=False).numpy()
    np.testing.assert_allclose(steady, 1.5, atol=1e-9)


def test_short_segments_and_constants():
    for length in (1, 2, 5, 21, 22):
        x = torch.full((2, length), 0.7, dtype=torch.float64)
        np.testing.assert_allclose(lowpass(x, 15.0).numpy(), 0.7, atol=1e-9)
    ramp = torch.linspace(0, 1, 8, dtype=torch.float64)
    np.testing.assert_allclose(lowpass(ramp, 15.0).numpy(), ramp.numpy(), atol=1e-6)  # odd padding keeps a line


def test_lowpass_refuses_nan():
    with pytest.raises(ValueError, match="lowpass_masked"):
        lowpass(torch.tensor([0.0, float("nan"), 1.0]), 15.0)


def test_masked_filters_each_segment_alone(device, dtype):
    rate = 15.0
    T = 120
    x = torch.zeros(2, T, 3, dtype=dtype, device=device)
    x[:, 60:] = 1.0  # a step hidden inside the gap
    valid = torch.ones(2, T, dtype=torch.bool, device=device)
    valid[:, 50:70] = False
    x[:, 50:70] = float("nan")
    out = lowpass_masked(x, valid, rate)
    assert out.shape == x.shape and out.device == x.device
    assert torch.isnan(out[:, 50:70]).all()
    torch.testing.assert_close(out[:, :50], torch.zeros_like(out[:, :50]), atol=1e-5, rtol=0)
    torch.testing.assert_close(out[:, 70:], torch.ones_like(out[:, 70:]), atol=1e-5, rtol=0)
    assert valid_runs(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 2), (3, 4), (6, 7)]


def test_smooth_quaternions_on_so3_not_angles(device, dtype):
    """A rotation turning through +-180 deg yaw (angles wrap, signs flip) smooths without jumps."""
    rate = 15.0
    t = np.arange(0, 10, 1 / rate)
    yaw = np.pi + 0.6 * np.sin(2 * np.pi * 0.2 * t)  # crosses the +-pi wrap repeatedly
    truth = Rotation.from_euler("xyz", np.stack([0.3 + 0 * t, 0.2 + 0 * t, yaw], axis=1))
    noise = Rotation.from_rotvec(np.random.default_rng(3).normal(scale=0.03, size=(len(t), 3)))
    noisy = (truth * noise).as_matrix()
    q = rotation_to_quaternion(torch.tensor(noisy, dtype=dtype, device=device))  # canonical: sign jumps
    valid = torch.ones(len(t), dtype=torch.bool, device=device)
    smooth = smooth_quaternions(q, valid, rate)
    assert torch.allclose(torch.linalg.vector_norm(smooth, dim=-1), torch.ones(len(t), dtype=dtype, device=device), atol=1e-5)
    error = rotation_angle_between(quaternion_to_rotation(smooth).cpu().double(), torch.tensor(truth.as_matrix()))
    raw_error = rotation_angle_between(torch.tensor(noisy), torch.tensor(truth.as_matrix()))
    assert float(error[10:-10].mean()) < 0.5 * float(raw_error.mean())
    assert float(error.max()) < 0.1  # no flip anywhere


def test_thesis_orientation_filtered_angle_by_angle():
    """The thesis filtered roll, pitch and yaw as three signals. Near yaw = +-180 deg the angles wrap,
    and the filter turns each wrap into a slow swing through 0: errors of tens of degrees. The same
    rotations smoothed as sign-continuous quaternions stay within a few degrees of the truth."""
    from handtraj.kernels.orientation import rotation_to_rpy, rpy_to_rotation

    rate = 15.0
    t = np.arange(0, 10, 1 / rate)
    yaw = np.pi + 0.4 * np.sin(2 * np.pi * 0.2 * t)
    truth = Rotation.from_euler("xyz", np.stack([0.2 + 0 * t, -0.1 + 0 * t, yaw], axis=1))
    noisy = truth * Rotation.from_rotvec(np.random.default_rng(4).normal(scale=0.02, size=(len(t), 3)))
    R = torch.tensor(noisy.as_matrix())
    true_R = torch.tensor(truth.as_matrix())
    angles = rotation_to_rpy(R)  # (T, 3), yaw wraps between +pi and -pi
    by_angle = lowpass(angles, rate, 1.0, 6, zero_phase=True, dim=0)
    error_angles = rotation_angle_between(rpy_to_rotation(by_angle), true_R)
    valid = torch.ones(len(t), dtype=torch.bool)
    error_so3 = rotation_angle_between(quaternion_to_rotation(smooth_quaternions(rotation_to_quaternion(R), valid, rate)), true_R)
    print(f"max error: angle by angle {np.degrees(float(error_angles.max())):.0f} deg, on SO(3) {np.degrees(float(error_so3.max())):.1f} deg")
    assert float(error_angles.max()) > math.radians(30)
    assert float(error_so3.max()) < math.radians(5)
