"""Kalman filter / RTS smoother (kernels/kalman.py): filterpy parity, noise below the input's,
zero-phase and causal lag against theory, the error-state rotation smoother on SO(3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from handtraj.kernels.orientation import quaternion_multiply
from handtraj.kernels.kalman import (
    kalman_filter,
    lomb_scargle,
    most_likely_pair,
    motion_model,
    noise_grid,
    psd_grid,
    quaternion_exp,
    residual_line_test,
    rotation_difference,
    rotation_smoother,
    rts_smoother,
    select_noise,
    select_psd,
    smooth_channels,
    steady_state_lag_s,
)

filterpy = pytest.importorskip("filterpy.kalman")


def irregular_times(rng, n, rate_hz=30.0, jitter=0.3):
    return np.concatenate(([0.0], np.cumsum((1 + jitter * rng.uniform(-1, 1, n - 1)) / rate_hz)))


def phase_lag_s(t, signal, frequency_hz):
    """Delay of ``signal`` behind ``sin(2 pi f t)``: least-squares fit of sin and cos."""
    w = 2 * np.pi * frequency_hz
    basis = np.stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)], axis=1)
    (a, b, _), *_ = np.linalg.lstsq(basis, signal, rcond=None)
    return -math.atan2(b, a) / w  # a sin + b cos = r sin(w t + phi), delay = -phi / w


@pytest.mark.parametrize("order", [2, 3])
def test_filterpy_parity_random_inputs(order):
    """Forward filter and RTS smoother equal filterpy's KalmanFilter.batch_filter / rts_smoother
    on random irregular times, per-sample variances and missing samples."""
    rng = np.random.default_rng(order)
    for trial in range(3):
        T = 40
        t = irregular_times(rng, T)
        z = np.cumsum(rng.normal(0, 0.01, T)) + rng.normal(0, 0.005, T)
        z[rng.choice(T, 5, replace=False)] = np.nan
        r = rng.uniform(1e-5, 1e-4, T)
        psd = float(rng.uniform(0.5, 20))
        F, Q = motion_model(torch.from_numpy(np.diff(t, prepend=t[0])), order, psd)
        x0 = np.zeros(order)
        x0[0] = np.nanmean(z)
        P0 = np.diag(rng.uniform(0.01, 1.0, order))
        kf = filterpy.KalmanFilter(dim_x=order, dim_z=1)
        kf.x, kf.P, kf.H = x0.copy(), P0.copy(), np.eye(1, order)
        zs = [None if np.isnan(v) else np.array([v]) for v in z]
        mu, cov, _, _ = kf.batch_filter(zs, Fs=list(F.numpy()), Qs=list(Q.numpy()), Rs=[np.array([[v]]) for v in r])
        xs, Ps, _, _ = kf.rts_smoother(mu, cov, Fs=list(F.numpy()), Qs=list(Q.numpy()))
        ours = kalman_filter(torch.from_numpy(z), torch.from_numpy(r), torch.from_numpy(t), psd, order,
                             torch.from_numpy(x0), torch.from_numpy(P0))
        smoothed = rts_smoother(ours)
        np.testing.assert_allclose(ours.mean.numpy(), mu, atol=1e-10)
        np.testing.assert_allclose(ours.covariance.numpy(), cov, atol=1e-12)
        np.testing.assert_allclose(smoothed.mean.numpy(), xs, atol=1e-9)
        np.testing.assert_allclose(smoothed.covariance.numpy(), Ps, atol=1e-11)


def test_batched_equals_one_channel_at_a_time():
    rng = np.random.default_rng(1)
    t = torch.from_numpy(irregular_times(rng, 30))
    z = torch.from_numpy(rng.normal(0, 0.01, (2, 3, 30)))
    r = torch.from_numpy(rng.uniform(1e-5, 1e-4, (2, 3, 30)))
    z[0, 1, 4:9] = float("nan")
    value, variance = smooth_channels(z, r, t, 4.0)
    for h, a in ((0, 1), (1, 2)):
        if True:
            v1, s1 = smooth_channels(z[h, a], r[h, a], t, 4.0)
            torch.testing.assert_close(value[h, a], v1, rtol=0, atol=1e-12)
            torch.testing.assert_close(variance[h, a], s1, rtol=0, atol=1e-14)
    assert bool((variance[0, 1, 5:8] > variance[0, 0, 5:8]).all())  # a gap is trusted less


def test_smoother_beats_noise_with_zero_phase(device, dtype):
    """A known 1.5 Hz motion (3 cm) sampled irregularly at ~30 Hz with 6 mm noise: the RTS output
    is closer to the truth than the measurements, and its phase lag is below one sample."""
    rng = np.random.default_rng(7)
    t = irregular_times(rng, 300)
    f, sigma = 1.5, 0.006
    truth = 0.03 * np.sin(2 * np.pi * f * t)
    z = truth + rng.normal(0, sigma, t.shape)
    as_t = lambda x: torch.as_tensor(x, dtype=dtype, device=device)  # noqa: E731
    value, _ = smooth_channels(as_t(z), as_t(np.full_like(z, sigma ** 2)), as_t(t), 4.0)
    assert value.dtype == dtype and value.device.type == device.type
    out = value.double().cpu().numpy()
    inner = slice(15, -15)
    rms = lambda e: float(np.sqrt(np.mean(e[inner] ** 2)))  # noqa: E731
    assert rms(out - truth) < 0.8 * rms(z - truth)
    assert abs(phase_lag_s(t, out, f)) < 1 / 30 / 4  # well below one sample (33 ms)


@pytest.mark.parametrize("frequency_hz", [0.5, 2.0, 4.0])
def test_causal_lag_matches_theory(frequency_hz):
    """The forward filter alone on a noiseless sinusoid: its measured delay equals the steady-state
    filter's phase delay (transfer function of the converged gain)."""
    rate, psd, variance = 30.0, 4.0, 0.006 ** 2
    t = np.arange(900) / rate
    z = np.sin(2 * np.pi * frequency_hz * t)
    value, _ = smooth_channels(torch.from_numpy(z), torch.full((900,), variance, dtype=torch.float64),
                               torch.from_numpy(t), psd, causal=True)
    steady = slice(300, None)
    measured = phase_lag_s(t[steady], value.numpy()[steady], frequency_hz)
    theory = steady_state_lag_s(frequency_hz, rate, psd, variance)
    assert measured == pytest.approx(theory, abs=2e-4)
    assert 0 < theory < 0.05  # the project's online target: at most 50 ms


def test_motion_model_known_values():
    F, Q = motion_model(torch.tensor(0.1, dtype=torch.float64), 2, 3.0)
    torch.testing.assert_close(F, torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float64))
    torch.testing.assert_close(Q, 3.0 * torch.tensor([[1e-3 / 3, 1e-2 / 2], [1e-2 / 2, 0.1]], dtype=torch.float64))
    F, Q = motion_model(torch.tensor(0.0, dtype=torch.float64), 3, 3.0)
    torch.testing.assert_close(F, torch.eye(3, dtype=torch.float64))
    assert float(Q.abs().max()) == 0.0
    with pytest.raises(ValueError, match="order"):
        motion_model(torch.tensor(0.1), 4, 1.0)


def test_rotation_smoother_about_one_axis_equals_linear_smoother():
    """Rotations about one fixed axis commute: the error-state smoother on SO(3) must then give
    exactly the linear smoother of the angle (its reference)."""
    rng = np.random.default_rng(3)
    t = irregular_times(rng, 80)
    angle = 0.8 * np.sin(2 * np.pi * 0.7 * t) + rng.normal(0, 0.05, t.shape)
    variance = rng.uniform(1e-3, 5e-3, t.shape)
    angle[[10, 11, 40]] = np.nan
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    q = quaternion_exp(torch.from_numpy(np.nan_to_num(angle)[:, None] * axis))
    q[np.isnan(angle)] = float("nan")
    q[::7] *= -1  # either sign is one rotation
    for causal in (False, True):
        result = rotation_smoother(q, torch.from_numpy(variance), torch.from_numpy(t), 150.0, causal=causal)
        reference, ref_var = smooth_channels(torch.from_numpy(angle), torch.from_numpy(variance), torch.from_numpy(t),
                                             150.0, causal=causal, derivative_prior_std=(5.0, 50.0))
        rotvec = rotation_difference(torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand_as(result.quaternion),
                                     result.quaternion)
        torch.testing.assert_close(rotvec, reference[:, None] * torch.from_numpy(axis), rtol=0, atol=1e-9)
        torch.testing.assert_close(result.variance, ref_var, rtol=0, atol=1e-12)
        signs = (result.quaternion[1:] * result.quaternion[:-1]).sum(-1)
        assert bool((signs > 0).all())  # sign-continuous


@pytest.mark.parametrize("causal", [False, True])
def test_rotation_smoother_beats_noise(causal, dtype):
    """A turning hand (about a moving axis) with 5 deg noise per frame: output closer to the truth."""
    rng = np.random.default_rng(5)
    t = torch.from_numpy(irregular_times(rng, 240))
    rates = torch.stack([0.6 * torch.sin(2 * math.pi * 0.5 * t), 1.0 * torch.cos(2 * math.pi * 0.3 * t), 0.3 + 0 * t], -1)
    truth = [torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)]
    for k in range(1, len(t)):
        step = quaternion_exp(rates[k] * (t[k] - t[k - 1]))
        w1, x1, y1, z1 = truth[-1]
        w2, x2, y2, z2 = step
        truth.append(torch.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                                  w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]))
    truth = torch.stack(truth)
    noise = quaternion_exp(torch.from_numpy(rng.normal(0, math.radians(5), (len(t), 3))))
    measured = quaternion_multiply(truth, noise).to(dtype)
    variance = torch.full((len(t),), math.radians(5) ** 2, dtype=dtype)
    result = rotation_smoother(measured, variance, t.to(dtype), 150.0, causal=causal)
    assert result.quaternion.dtype == dtype
    error = rotation_difference(result.quaternion.double(), truth).norm(dim=-1)[10:-10]
    raw = rotation_difference(measured.double(), truth).norm(dim=-1)[10:-10]
    assert float(error.median()) < (0.9 if causal else 0.75) * float(raw.median())


def test_outlier_gate_refuses_a_wrong_point_and_takes_up_a_real_jump():
    """A 10 cm outlier in one frame is refused (and flagged); a lasting 10 cm jump is taken up again."""
    rng = np.random.default_rng(11)
    t = torch.from_numpy(irregular_times(rng, 90))
    truth = torch.zeros(3, 90, dtype=torch.float64)
    z = truth + torch.from_numpy(rng.normal(0, 0.004, (3, 90)))
    z[:, 30] += torch.tensor([0.1, -0.05, 0.08], dtype=torch.float64)
    variance = torch.full((3, 90), 0.004 ** 2, dtype=torch.float64)
    gated = kalman_filter(z, variance, t, 4.0, gate=16.3, gate_dim=0)
    assert gated.rejected[:, 30].all() and int(gated.rejected.sum()) <= 6
    smoothed = rts_smoother(gated).mean[..., 0]
    plain = rts_smoother(kalman_filter(z, variance, t, 4.0)).mean[..., 0]
    assert float(smoothed[:, 30].abs().max()) < 0.01 < float(plain[:, 30].abs().max())
    jump = z.clone()
    jump[:, 60:] += 0.1
    out = rts_smoother(kalman_filter(jump, variance, t, 4.0, gate=16.3, gate_dim=0)).mean[..., 0]
    assert float((out[:, 70:] - 0.1).abs().max()) < 0.015


def test_most_likely_psd_recovers_the_process_that_made_the_data():
    """Channels drawn from the constant-velocity model itself with known PSDs (slow and fast) plus
    known noise: the maximum-likelihood PSD of a 9-point grid spanning 1/30..30 x lands within a
    factor of 3 of each true one, and the pooled (x, y, z) estimate is one value."""
    rng = np.random.default_rng(11)
    t = irregular_times(rng, 600)
    sigma = 0.005
    true_psd = np.array([0.2, 4.0, 60.0])
    F, Q = motion_model(torch.from_numpy(np.diff(t)), 2, 1.0)
    L = np.linalg.cholesky(Q.numpy())  # (599, 2, 2) unit-PSD process noise per step
    z = np.zeros((3, 2, 600))
    for c, q in enumerate(true_psd):
        x = np.zeros((2, 2))  # (axis, state)
        drive = np.einsum("kij,akj->aki", L, rng.standard_normal((2, 599, 2))) * math.sqrt(q)
        for k in range(599):
            x = x @ F[k].numpy().T + drive[:, k]
            z[c, :, k + 1] = x[:, 0]
    z += rng.normal(0, sigma, z.shape)
    psd = select_psd(torch.from_numpy(z), torch.full(z.shape, sigma ** 2, dtype=torch.float64), torch.from_numpy(t),
                     psd_grid(4.0, 30.0), pool_dims=(1,))
    assert psd.shape == (3, 2) and bool((psd[:, 0] == psd[:, 1]).all())
    ratio = psd[:, 0].numpy() / true_psd
    assert np.all((ratio > 1 / 3) & (ratio < 3)), ratio


def test_rotation_smoother_takes_a_psd_per_sequence():
    """A PSD per batch row is the same as running each row with its own scalar PSD."""
    rng = np.random.default_rng(12)
    t = torch.from_numpy(irregular_times(rng, 50))
    q = quaternion_exp(torch.from_numpy(rng.normal(0, 0.3, (2, 50, 3))))
    var = torch.full((2, 50), 0.003, dtype=torch.float64)
    both = rotation_smoother(q, var, t, torch.tensor([10.0, 500.0], dtype=torch.float64))
    for row, psd in enumerate((10.0, 500.0)):
        alone = rotation_smoother(q[row], var[row], t, psd)
        torch.testing.assert_close(both.quaternion[row], alone.quaternion, rtol=0, atol=1e-12)
        torch.testing.assert_close(both.log_likelihood[row], alone.log_likelihood, rtol=1e-12, atol=1e-9)


def _cv_channels(rng, t, psd, sigma, channels):
    """``(channels, T)`` positions drawn from the constant-velocity model itself plus white noise."""
    F, Q = motion_model(torch.from_numpy(np.diff(t)), 2, 1.0)
    L = np.linalg.cholesky(Q.numpy())
    x = np.zeros((channels, 2))
    truth = np.zeros((channels, len(t)))
    drive = np.einsum("kij,ckj->cki", L, rng.standard_normal((channels, len(t) - 1, 2))) * math.sqrt(psd)
    for k in range(len(t) - 1):
        x = x @ F[k].numpy().T + drive[:, k]
        truth[:, k + 1] = x[:, 0]
    return truth, truth + rng.normal(0, sigma, truth.shape)


def test_select_noise_finds_the_white_part_of_a_conservative_sigma():
    """Measurements with 4 mm white noise, claimed at 12 mm (variance 9x): the most likely scale
    of the claimed variance is the grid value nearest 1/9, the PSD within a factor 3 of the one
    that made the data, one scale shared by the pooled channels."""
    rng = np.random.default_rng(21)
    t = irregular_times(rng, 800)
    truth, z = _cv_channels(rng, t, 4.0, 0.004, 3)
    claimed = torch.full(z.shape, 0.012 ** 2, dtype=torch.float64)
    scales = noise_grid(10.0)
    psd, scale = select_noise(torch.from_numpy(z), claimed, torch.from_numpy(t), psd_grid(4.0, 30.0), scales,
                              noise_pool_dims=(0,))
    assert psd.shape == scale.shape == (3,) and bool((scale == scale[0]).all())
    nearest = scales[torch.argmin((scales.log() - math.log(1 / 9)).abs())]
    assert float(scale[0]) == pytest.approx(float(nearest))
    assert np.all((psd.numpy() / 4.0 > 1 / 3) & (psd.numpy() / 4.0 < 3)), psd


def test_select_noise_follows_an_input_without_white_noise(device, dtype):
    """An input that is already smooth (a slowly varying error of 10 mm, no white noise) claimed at
    10 mm: the smallest scale wins, and the smoother then follows the input within a millimetre
    instead of smoothing its (real) motion away."""
    rng = np.random.default_rng(22)
    t = irregular_times(rng, 600)
    motion = 0.03 * np.sin(2 * np.pi * 2.0 * t)
    error = 0.01 * np.sin(2 * np.pi * 0.2 * t + 1.0)
    z = torch.from_numpy((motion + error)[None]).to(device=device, dtype=dtype)
    claimed = torch.full(z.shape, 0.01 ** 2, dtype=dtype, device=device)
    scales = noise_grid(10.0)
    t = torch.from_numpy(t).to(device=device, dtype=torch.float64)
    psd, scale = select_noise(z, claimed, t, psd_grid(4.0, 30.0), scales)
    assert psd.device.type == scale.device.type == device.type and psd.dtype == torch.float64
    assert float(scale[0]) == pytest.approx(float(scales[0]))
    value, _ = smooth_channels(z, claimed * scale[:, None].to(dtype), t, psd)
    assert value.dtype == dtype and value.device.type == device.type
    assert float((value - z).abs().max()) < 0.001


def test_huber_likelihood_is_pulled_less_by_outliers():
    """5 % of the samples 10 sigma off, the given sigma the upper end of the scale: the Gaussian
    likelihood explains the outliers as motion (a larger PSD); the Huber one, whose tail grows with
    the distance and not its square, stays closer to the PSD that made the data, never further."""
    errors = {10.83: [], None: []}
    for seed in (23, 24, 25):
        rng = np.random.default_rng(seed)
        t = irregular_times(rng, 800)
        _, z = _cv_channels(rng, t, 4.0, 0.004, 3)
        hit = rng.uniform(size=z.shape) < 0.05
        z = np.where(hit, z + rng.choice([-1, 1], z.shape) * 0.08, z)
        given = torch.full(z.shape, 0.008 ** 2, dtype=torch.float64)
        args = (torch.from_numpy(z), given, torch.from_numpy(t), psd_grid(4.0, 30.0), noise_grid(10.0))
        for robust in errors:
            psd, _ = select_noise(*args, noise_pool_dims=(0,), gate=16.3, gate_dim=0, robust=robust)
            errors[robust].append(np.abs(np.log(psd.numpy() / 4.0)))
    robust, gaussian = np.concatenate(errors[10.83]), np.concatenate(errors[None])
    assert np.all(robust <= gaussian + 1e-12) and robust.sum() < gaussian.sum()


def test_most_likely_pair_profiles_the_psd_per_group():
    """Two channels share the scale but not the PSD: each takes its own best PSD at the scale of
    the highest total; a channel without any measurement gets the middle PSD and the scale nearest 1."""
    grid, scales = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), torch.tensor([0.1, 1.0], dtype=torch.float64)
    ll = torch.zeros(3, 2, 2)
    ll[:, 0, 0] = torch.tensor([5.0, 1.0, 0.0])  # channel 0 at scale 0.1: best PSD 1
    ll[:, 1, 0] = torch.tensor([0.0, 2.0, 0.0])
    ll[:, 0, 1] = torch.tensor([0.0, 0.0, 1.0])  # channel 1 at scale 0.1: best PSD 3 (total 6 > 2 + 3)
    ll[:, 1, 1] = torch.tensor([0.0, 3.0, 0.0])
    psd, scale = most_likely_pair(ll, grid, scales, noise_pool_dims=(0,))
    assert psd.tolist() == [1.0, 3.0] and scale.tolist() == [0.1, 0.1]
    psd, scale = most_likely_pair(torch.zeros(3, 2, 1), grid, scales)
    assert psd.tolist() == [2.0] and scale.tolist() == [1.0]


def test_most_likely_pair_keeps_the_given_scale_unless_the_data_reject_it():
    """A likelihood-ratio test against the scale nearest 1: a gain of 2 nats (chi-square 4 < 10.83)
    keeps the given variances, a gain of 10 nats (20 > 10.83) does not."""
    grid, scales = torch.tensor([1.0], dtype=torch.float64), torch.tensor([0.1, 1.0], dtype=torch.float64)
    ll = torch.tensor([[[2.0, 10.0], [0.0, 0.0]]], dtype=torch.float64)  # (G=1, S=2, 2 channels)
    _, scale = most_likely_pair(ll, grid, scales)
    assert scale.tolist() == [0.1, 0.1]
    _, scale = most_likely_pair(ll, grid, scales, keep_given=10.83)
    assert scale.tolist() == [1.0, 0.1]


def _gated_filter_reference(z, r, t, psd, gate, x0, P0):
    """Plain per-sample reference of the gated filter for one 3D point: ``z (3, T)``, ``r (T,)``
    shared variance; matrices written out, one sample at a time."""
    T = z.shape[-1]
    x, P = np.tile(x0, (3, 1)).astype(float), P0.astype(float)
    means, log_likelihood = [], 0.0
    for k in range(T):
        dt = t[k] - t[k - 1] if k else 0.0
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = psd * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        x = x @ F.T
        P = F @ P @ F.T + Q
        if np.isfinite(z[:, k]).all() and np.isfinite(r[k]):
            S = P[0, 0] + r[k]
            innovation = z[:, k] - x[:, 0]
            log_likelihood -= 0.5 * (3 * np.log(S) + (innovation ** 2).sum() / S)
            inflate = max((innovation ** 2).sum() / S / gate, 1.0) ** 2
            S = P[0, 0] + r[k] * inflate
            K = P[:, 0] / S
            x = x + innovation[:, None] * K[None, :]
            P = P - np.outer(K, K) * S
        means.append(x[:, 0].copy())
    return np.stack(means, -1), log_likelihood


def test_gated_filter_equals_a_plain_reference():
    """The elementwise recursion with the pooled outlier gate equals a per-sample loop with the
    matrices written out (random irregular times, missing samples, outliers)."""
    rng = np.random.default_rng(31)
    T = 60
    t = irregular_times(rng, T)
    z = np.cumsum(rng.normal(0, 0.01, (3, T)), -1) + rng.normal(0, 0.004, (3, T))
    z[:, rng.choice(T, 4, replace=False)] += 0.1  # outliers the gate down-weights
    z[:, rng.choice(T, 5, replace=False)] = np.nan
    r = rng.uniform(1e-5, 4e-5, T)
    x0, P0 = np.array([np.nanmean(z[0]), 0.0]), np.diag([1e-4, 1.0])
    expected, expected_ll = _gated_filter_reference(z, r, t, 6.0, 16.3, x0, P0)
    ours = kalman_filter(torch.from_numpy(z), torch.from_numpy(np.broadcast_to(r, z.shape).copy()), torch.from_numpy(t),
                         6.0, 2, torch.from_numpy(np.tile(x0, (3, 1))), torch.from_numpy(np.tile(P0, (3, 1, 1))),
                         gate=16.3, gate_dim=0)
    np.testing.assert_allclose(ours.mean[..., 0].numpy(), expected, atol=1e-12)
    assert float(ours.log_likelihood.sum()) == pytest.approx(expected_ll, rel=1e-12)
    assert bool(ours.rejected.any())


def test_likelihood_in_blocks_equals_the_whole_sum():
    """A likelihood-only pass sums its innovations' scores a block of steps at a time (bounded
    memory over many candidates): the same as the stored pass over a session longer than a block."""
    from handtraj.kernels import kalman

    rng = np.random.default_rng(41)
    T = kalman._LIKELIHOOD_BLOCK * 2 + 37
    t = irregular_times(rng, T)
    z = np.cumsum(rng.normal(0, 0.01, (2, 3, T)), -1) + rng.normal(0, 0.004, (2, 3, T))
    z[:, :, rng.choice(T, 50, replace=False)] = np.nan
    c = kalman._channels(z, np.full(z.shape, 2e-5), t, np.array([[2.0], [9.0]]), 2)
    whole = kalman._forward(c, 16.3, 1, store=True, robust=10.83).log_likelihood
    blocks = kalman._forward(c, 16.3, 1, store=False, robust=10.83).log_likelihood
    np.testing.assert_allclose(blocks, whole, rtol=1e-12)


def _gappy_rotations(rng, T, dtype, device):
    q = quaternion_exp(torch.from_numpy(rng.normal(0, 0.05, (2, T, 3)).cumsum(1)))
    q = q * torch.where(torch.from_numpy(rng.random((2, T, 1)) < 0.3), -1.0, 1.0).double()  # either sign
    q[:, rng.random(T) < 0.15] = float("nan")
    var = torch.full((2, T), 0.03 ** 2, dtype=torch.float64)
    var[:, rng.random(T) < 0.05] = float("inf")
    return q.to(dtype=dtype, device=device), var.to(dtype=dtype, device=device)


@pytest.mark.parametrize("order", [2, 3])
def test_rotation_log_likelihood_is_the_forward_pass_likelihood(order, dtype, device, monkeypatch):
    """The likelihood-only pass over PSD candidates gives, bit for bit, the causal filter's
    likelihood on the expanded input, also when it scores its steps in several blocks."""
    import handtraj.kernels.kalman as kalman

    monkeypatch.setattr(kalman, "_LIKELIHOOD_BLOCK", 64)
    rng = np.random.default_rng(order)
    T = 300
    t = torch.from_numpy(irregular_times(rng, T)).to(device)
    q, var = _gappy_rotations(rng, T, dtype, device)
    grid = psd_grid(30.0, 30.0).to(device)
    G = grid.numel()
    for options in ({}, {"robust": 16.3}, {"gate": 16.3, "robust": 16.3}):
        ours = kalman.rotation_log_likelihood(q, var, t, grid[:, None].expand(G, 2), order, **options)
        full = rotation_smoother(q.expand(G, *q.shape), var.expand(G, *var.shape), t, grid[:, None].expand(G, 2), order,
                                 causal=True, **options).log_likelihood
        assert ours.shape == (G, 2) and ours.dtype == torch.float64 and ours.device.type == device.type
        assert torch.equal(ours, full), options


def test_smoothers_in_blocks_equal_one_pass(monkeypatch):
    """Gains solved and covariances symmetrised a block of steps at a time, and only the first
    components kept by smooth_channels: the same bits as with one block for the whole session."""
    import handtraj.kernels.kalman as kalman

    rng = np.random.default_rng(5)
    T = 500
    t = torch.from_numpy(irregular_times(rng, T))
    z = torch.from_numpy(np.cumsum(rng.normal(0, 0.01, (2, 3, T)), -1))
    z[:, :, rng.random(T) < 0.2] = float("nan")
    var = torch.full((2, 3, T), 0.005 ** 2, dtype=torch.float64)
    q, rvar = _gappy_rotations(rng, T, torch.float64, torch.device("cpu"))

    def run():
        value, value_var = smooth_channels(z, var, t, 4.0, gate=16.3, gate_dim=1)
        filtered = kalman_filter(z, var, t, 4.0, gate=16.3, gate_dim=1)
        smoothed = rts_smoother(filtered)
        rot = rotation_smoother(q, rvar, t, 30.0)
        return [value, value_var, filtered.covariance, smoothed.mean, smoothed.covariance, rot.quaternion, rot.rates,
                rot.variance]

    one = run()
    monkeypatch.setattr(kalman, "_STEP_BLOCK", 37)
    for a, b in zip(one, run()):
        assert torch.equal(a, b)
    # the variance kept alone is the full smoother's covariance [0, 0]
    assert torch.equal(one[1], one[4][..., 0, 0])


def test_residual_line_test_keeps_residuals_of_the_assumed_noise(device, dtype):
    """White residuals of the assumed variance (or less: a smoother's residuals under its own
    model), on irregular times, are rejected at about the test's false-alarm rate or less."""
    rng = np.random.default_rng(31)
    t = irregular_times(rng, 300, rate_hz=12.0, jitter=0.6)
    sigma = 0.01 * (1 + rng.uniform(0, 1, (200, 300)))  # a per-sample variance
    residual = torch.from_numpy(rng.normal(0, 1, sigma.shape) * sigma).to(device=device, dtype=dtype)
    variance = torch.from_numpy(sigma ** 2).to(device=device, dtype=dtype)
    t = torch.from_numpy(t)
    rejected = residual_line_test(residual, variance, t, p=0.02)
    assert rejected.shape == (200,) and rejected.dtype == torch.bool and rejected.device.type == device.type
    assert float(rejected.double().mean()) <= 0.05
    assert not bool(residual_line_test(0.5 * residual, variance, t, p=0.02).any())


def test_residual_line_test_finds_a_removed_oscillation(device, dtype):
    """A 3.7 Hz oscillation at 12 stored frames/s (what a smoother removes when it calls it noise)
    of 1.5 sigma stands out from the assumed noise in every block of a long session; within a
    variance ten times larger it does not; outliers clipped at the gate are no line."""
    rng = np.random.default_rng(32)
    t = irregular_times(rng, 1000, rate_hz=12.0, jitter=0.6)
    line = 0.015 * np.sin(2 * np.pi * 3.7 * t)
    noise = rng.normal(0, 0.01, t.shape)
    variance = torch.full((1, t.size), 0.01 ** 2, dtype=dtype, device=device)
    as_tensor = lambda a: torch.from_numpy(a[None]).to(device=device, dtype=dtype)  # noqa: E731
    tt = torch.from_numpy(t)
    assert bool(residual_line_test(as_tensor(line + noise), variance, tt)[0])
    assert not bool(residual_line_test(as_tensor(line + noise), 10 * variance, tt)[0])
    # the oscillation in only 150 samples of 1000 (a few seconds of the session) still shows
    burst = np.where((t > 30) & (t < 42.5), line, 0.0)
    assert bool(residual_line_test(as_tensor(burst + noise), variance, tt)[0])
    spikes = noise.copy()
    spikes[rng.choice(t.size, 5, replace=False)] = 0.5  # 50 sigma
    assert bool(residual_line_test(as_tensor(spikes), variance, tt)[0])
    assert not bool(residual_line_test(as_tensor(spikes), variance, tt, clip=math.sqrt(10.83))[0])
    # missing samples (NaN residual or infinite variance) are left out; too few: not rejected
    gappy = as_tensor(line + noise)
    gappy[0, ::4] = float("nan")
    assert bool(residual_line_test(gappy, variance, tt)[0])
    assert not bool(residual_line_test(as_tensor(line + noise)[:, :7], variance[:, :7], tt[:7])[0])


def test_lomb_scargle_equals_scipy_per_series():
    """The batched periodogram is scipy.signal.lombscargle's (unnormalised) one series at a time,
    on irregular times far from 0 and uncentred values."""
    from scipy.signal import lombscargle

    rng = np.random.default_rng(33)
    t = 500.0 + np.cumsum(rng.uniform(0.02, 0.1, (4, 90)), -1)
    y = 0.3 + rng.normal(size=(4, 90))
    step = 1.0 / (3 * (t[:, -1] - t[:, 0]))
    ours = lomb_scargle(t, y, step, 120)
    reference = np.stack([lombscargle(t[k], y[k], 2 * np.pi * step[k] * np.arange(1, 121), normalize=False)
                          for k in range(4)])
    np.testing.assert_allclose(ours, reference, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("gate", [None, 16.27])
def test_candidates_scaled_a_step_at_a_time_give_the_materialised_likelihoods_bit_for_bit(gate):
    """The noise search forms each candidate scale's variances one step at a time in the
    recursion (no (S, *, T) arrays): its log-likelihoods are those of the scaled variances built
    whole, bit for bit, with missing frames, a channel never measured and a robust likelihood."""
    from handtraj.kernels import kalman

    rng = np.random.default_rng(5)
    T = 300
    t = np.cumsum(rng.uniform(0.05, 0.09, T))
    z = np.cumsum(rng.normal(0, 0.01, (2, 3, T)), -1) + rng.normal(0, 0.004, (2, 3, T))
    variance = np.full((2, 3, T), 0.004 ** 2) * rng.uniform(0.5, 2.0, (2, 3, T))
    z[:, :, 40:55] = np.nan
    variance[0, 1, 100:120] = np.inf
    z[1, 2] = np.nan  # never measured: the prior keeps its unscaled unit variance
    grid, scales = kalman.psd_grid(0.5, 30.0), kalman.noise_grid(10.0)
    G, S = grid.numel(), scales.numel()
    fast = kalman._candidates_log_likelihood(torch.from_numpy(z), torch.from_numpy(variance), torch.from_numpy(t), grid,
                                             scales, 2, (1.0, 10.0), gate, 1 if gate else None, robust=10.83)
    variances = variance * scales.numpy().reshape(1, S, 1, 1, 1)
    psd = np.broadcast_to(grid.numpy().reshape(G, 1, 1, 1), (G, S, 2, 3))
    c = kalman._channels(z[None, None], variances, torch.from_numpy(t), psd, 2, shape=(G, S, 2, 3, T))
    whole = kalman._forward(c, gate, 3 if gate else None, store=False, robust=10.83).log_likelihood
    assert np.isfinite(fast.numpy()).all()
    np.testing.assert_array_equal(fast.numpy(), whole)


@pytest.mark.parametrize("order", [2, 3])
@pytest.mark.parametrize("store", ["files", "tensors"])
def test_smoothers_with_stored_forward_states_equal_in_memory(order, store, dtype, device, tmp_path, monkeypatch):
    """The forward states kept in an ``allocate``'s arrays (the work spool's files, read back a
    block at a time, or plain tensors), over several blocks: the smoothers' results bit for bit
    as with their own numpy arrays, smoothing and filtering, with and without the gate."""
    import handtraj.kernels.kalman as kalman
    from handtraj.tensorpipe.process.spool import WorkSpool

    monkeypatch.setattr(kalman, "_STEP_BLOCK", 53)
    monkeypatch.setattr(kalman, "_LIKELIHOOD_BLOCK", 41)
    rng = np.random.default_rng(17 + order)
    T = 400
    t = torch.from_numpy(irregular_times(rng, T)).to(device)
    z = torch.from_numpy(np.cumsum(rng.normal(0, 0.01, (2, 3, T)), -1))
    z[:, :, rng.random(T) < 0.2] = float("nan")
    z = z.to(dtype=dtype, device=device)
    var = torch.full((2, 3, T), 0.005 ** 2, dtype=dtype, device=device)
    q, rvar = _gappy_rotations(rng, T, dtype, device)
    if store == "files":
        allocate = WorkSpool(tmp_path / "work").reusing_allocator()
    else:
        allocate = lambda name, shape, kind, fill=None: torch.empty(shape, dtype=kind)  # noqa: E731
    for causal in (False, True):
        for gate in (None, 16.3):
            ours = smooth_channels(z, var, t, 4.0, order, causal, gate=gate, gate_dim=1, allocate=allocate)
            plain = smooth_channels(z, var, t, 4.0, order, causal, gate=gate, gate_dim=1)
            rot = rotation_smoother(q, rvar, t, 30.0, order, causal, gate=gate, allocate=allocate)
            rot_plain = rotation_smoother(q, rvar, t, 30.0, order, causal, gate=gate)
            for a, b in zip(ours, plain):
                assert a.dtype == dtype and a.device.type == device.type
                assert torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0)), (causal, gate)
            for name in ("quaternion", "rates", "variance", "covariance", "log_likelihood"):
                a, b = getattr(rot, name), getattr(rot_plain, name)
                assert (a is None) == (b is None) and (a is None or torch.equal(a, b)), (name, causal, gate)
    if store == "files":  # the re-runs reused their files
        assert len(list((tmp_path / "work").iterdir())) == 4 + 6  # four of smooth_channels, six of rotation_smoother
