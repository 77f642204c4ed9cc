"""Kalman filter and Rauch-Tung-Striebel smoother for hand trajectories, batched on torch tensors.

The motion model is a chain of integrators driven by white noise (Bar-Shalom, Li & Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 6.2-6.3), on the *real*
sample times (any, irregular spacing):

- ``order=2`` constant velocity: state ``(position, velocity)``, white acceleration of power
  spectral density ``psd`` (unit^2 / s^3);
- ``order=3`` constant acceleration: state ``(position, velocity, acceleration)``, white jerk of
  PSD ``psd`` (unit^2 / s^5).

For a step ``dt`` the transition is ``F[i, j] = dt^(j-i) / (j-i)!`` (``j >= i``) and the discrete
process noise ``Q[i, j] = psd dt^(m) / (m (n-1-i)! (n-1-j)!)`` with ``m = 2n-1-i-j``.

Each channel (one coordinate of one hand) measures the first state component, ``H = [1, 0, ...]``,
with its own variance per sample; a sample whose value or variance is not finite is a missing
measurement (prediction only), so gaps and occlusions are bridged with a growing uncertainty
instead of being filled with made-up measurements.

:func:`kalman_filter` is the causal, online form (each output uses only the past);
:func:`rts_smoother` the zero-phase offline form (Rauch, Tung & Striebel 1965).
:func:`rotation_smoother` is the error-state ("multiplicative") form of the same filter on SO(3):
the mean is a unit quaternion (w, x, y, z) with body-frame angular velocity (and acceleration),
the error a rotation vector. The error-state transition is approximated to first order
(``exp(-w dt) ~ I``: ``|w dt|`` is ~0.1 rad for a 3 rad/s turn at 30 Hz), which makes the error
covariance isotropic over the three axes, so rotations share the scalar covariance recursion.

The recursion over time is a Python loop (it is sequential by nature); every step is batched over
all leading dimensions (hands, axes). Internally float64 on the input's device; results come back
in the input's dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from kornia.geometry.conversions import axis_angle_to_quaternion, quaternion_to_axis_angle
from torch import Tensor

#: supported model orders: 2 = constant velocity, 3 = constant acceleration
ORDERS = (2, 3)


def _check_order(order: int) -> None:
    if order not in ORDERS:
        raise ValueError(f"order must be 2 (constant velocity) or 3 (constant acceleration), got {order!r}")


def motion_model(dt: Tensor, order: int, psd: Tensor | float) -> tuple[Tensor, Tensor]:
    """Transition and process noise of the white-noise integrator chain for steps ``dt``.

    Args:
        dt: ``(*,)`` step lengths in seconds (>= 0; 0 gives ``F = I, Q = 0``).
        order: 2 (constant velocity) or 3 (constant acceleration).
        psd: power spectral density of the driving noise (scalar or broadcastable to ``(*,)``):
            acceleration (unit^2/s^3) for order 2, jerk (unit^2/s^5) for order 3.

    Returns:
        ``F (*, n, n)`` and ``Q (*, n, n)``, ``n = order``, dtype of ``dt``.
    """
    _check_order(order)
    n = order
    psd = torch.as_tensor(psd, dtype=dt.dtype, device=dt.device)
    F = dt.new_zeros((*dt.shape, n, n))
    Q = dt.new_zeros((*dt.shape, n, n))
    for i in range(n):
        for j in range(n):
            if j >= i:
                F[..., i, j] = dt ** (j - i) / math.factorial(j - i)
            m = 2 * n - 1 - i - j
            Q[..., i, j] = psd * dt ** m / (m * math.factorial(n - 1 - i) * math.factorial(n - 1 - j))
    return F, Q


@dataclass
class KalmanResult:
    """A filter's or smoother's states over time.

    Attributes:
        mean: ``(*, T, n)`` state (position, velocity[, acceleration]) at each sample time.
        covariance: ``(*, T, n, n)``.
        predicted_mean, predicted_covariance: the forward filter's one-step predictions (before the
            sample's measurement); None for a smoother result.
        transition: ``(*, T, n, n)`` ``F`` from sample ``k-1`` to ``k`` (``F[..., 0]`` = I).
    """

    mean: Tensor
    covariance: Tensor
    predicted_mean: Tensor | None = None
    predicted_covariance: Tensor | None = None
    transition: Tensor | None = None


def _times(t: Tensor, shape: torch.Size, device) -> Tensor:
    t = torch.as_tensor(t, dtype=torch.float64, device=device)
    if t.shape[-1] != shape[-1]:
        raise ValueError(f"t must have shape (*, T={shape[-1]}), got {tuple(t.shape)}")
    dt = torch.diff(t, dim=-1, prepend=t[..., :1])
    if bool((dt < 0).any()) or not bool(torch.isfinite(dt).all()):
        raise ValueError("t must be finite and non-decreasing")
    return dt.expand(shape)


def _symmetric(P: Tensor) -> Tensor:
    return 0.5 * (P + P.transpose(-1, -2))


def _initial_state(z: Tensor, measured: Tensor, variance: Tensor, order: int, prior_std: tuple[float, ...]):
    """Prior at the first sample time: the first measured value (0 where none), its variance, and
    ``prior_std`` for the derivatives."""
    first = torch.argmax(measured.to(torch.int8), dim=-1, keepdim=True)
    value = torch.where(measured.any(-1, keepdim=True), torch.gather(torch.nan_to_num(z), -1, first), 0.0)[..., 0]
    var0 = torch.gather(torch.where(measured, variance, 1.0), -1, first)[..., 0]
    mean = z.new_zeros((*z.shape[:-1], order))
    mean[..., 0] = value
    covariance = z.new_zeros((*z.shape[:-1], order, order))
    covariance[..., 0, 0] = var0
    for i in range(1, order):
        covariance[..., i, i] = float(prior_std[i - 1]) ** 2
    return mean, covariance


def kalman_filter(
    z: Tensor,
    variance: Tensor,
    t: Tensor,
    psd: float | Tensor,
    order: int = 2,
    initial_mean: Tensor | None = None,
    initial_covariance: Tensor | None = None,
    derivative_prior_std: tuple[float, ...] = (1.0, 10.0),
) -> KalmanResult:
    """Causal Kalman filter of scalar channels under the integrator-chain model (module notes).

    Args:
        z: ``(*, T)`` measurements (e.g. metres), NaN where missing.
        variance: ``(*, T)`` measurement variance (unit^2) per sample; inf / NaN = missing.
        t: ``(T,)`` or ``(*, T)`` sample times in seconds, non-decreasing (irregular is fine).
        psd: driving-noise PSD (see :func:`motion_model`), scalar or ``(*,)`` per channel.
        order: 2 (constant velocity) or 3 (constant acceleration).
        initial_mean, initial_covariance: ``(*, n)`` / ``(*, n, n)`` prior at ``t[0]``; default:
            the channel's first measurement with its variance, derivatives 0 with standard
            deviations ``derivative_prior_std`` (velocity, acceleration; units/s, units/s^2).

    Returns:
        :class:`KalmanResult` with ``(*, T, n)`` filtered means (each uses samples up to its own).
    """
    _check_order(order)
    if z.dim() < 1 or variance.shape != z.shape:
        raise ValueError(f"z and variance must have one shape (*, T), got {tuple(z.shape)} / {tuple(variance.shape)}")
    dtype, device = z.dtype, z.device
    z64, var64 = z.detach().double(), variance.detach().to(device=device, dtype=torch.float64)
    measured = torch.isfinite(z64) & torch.isfinite(var64) & (var64 > 0)
    dt = _times(t, z.shape, device)
    psd = torch.as_tensor(psd, dtype=torch.float64, device=device)
    F, Q = motion_model(dt, order, psd[..., None] if psd.dim() else psd)
    if initial_mean is None or initial_covariance is None:
        x, P = _initial_state(z64, measured, var64, order, derivative_prior_std)
    else:
        x = initial_mean.detach().to(device=device, dtype=torch.float64).expand(*z.shape[:-1], order).clone()
        P = initial_covariance.detach().to(device=device, dtype=torch.float64).expand(*z.shape[:-1], order, order).clone()
    T = z.shape[-1]
    means, covs, pmeans, pcovs = [], [], [], []
    zero = z64.new_zeros(())
    for k in range(T):
        Fk = F[..., k, :, :]
        xp = (Fk @ x.unsqueeze(-1)).squeeze(-1)
        Pp = _symmetric(Fk @ P @ Fk.transpose(-1, -2) + Q[..., k, :, :])
        m = measured[..., k]
        S = Pp[..., 0, 0] + torch.where(m, var64[..., k], 1.0)
        K = Pp[..., :, 0] / S.unsqueeze(-1)
        innovation = torch.where(m, z64[..., k] - xp[..., 0], zero)
        x = xp + K * innovation.unsqueeze(-1)
        P = torch.where(m[..., None, None], _symmetric(Pp - K.unsqueeze(-1) * K.unsqueeze(-2) * S[..., None, None]), Pp)
        means.append(x)
        covs.append(P)
        pmeans.append(xp)
        pcovs.append(Pp)
    cast = lambda items, dim: torch.stack(items, dim=dim).to(dtype)  # noqa: E731
    return KalmanResult(cast(means, -2), cast(covs, -3), cast(pmeans, -2), cast(pcovs, -3), F.to(dtype))


def _smoother_gains(filtered: KalmanResult) -> Tensor:
    """``G[k] = P_f[k] F[k+1]^T P_p[k+1]^-1`` for ``k = 0..T-2``: ``(*, T-1, n, n)`` (no recursion)."""
    Pf = filtered.covariance[..., :-1, :, :].double()
    Pp = filtered.predicted_covariance[..., 1:, :, :].double()
    F = filtered.transition[..., 1:, :, :].double()
    # G^T = Pp^-1 (F Pf) since Pp and Pf are symmetric
    return torch.linalg.solve(Pp, F @ Pf).transpose(-1, -2)


def rts_smoother(filtered: KalmanResult) -> KalmanResult:
    """Rauch-Tung-Striebel backward pass over a :func:`kalman_filter` result (zero phase).

    Returns:
        :class:`KalmanResult` with the smoothed ``(*, T, n)`` means and covariances (each uses
        every sample of the channel).
    """
    if filtered.predicted_mean is None:
        raise ValueError("rts_smoother needs a forward kalman_filter result (with its predictions)")
    dtype = filtered.mean.dtype
    T = filtered.mean.shape[-2]
    xf, Pf = filtered.mean.double(), filtered.covariance.double()
    if T < 2:
        return KalmanResult(filtered.mean.clone(), filtered.covariance.clone(), transition=filtered.transition)
    xp, Pp = filtered.predicted_mean.double(), filtered.predicted_covariance.double()
    G = _smoother_gains(filtered)
    xs, Ps = [xf[..., -1, :]], [Pf[..., -1, :, :]]
    for k in range(T - 2, -1, -1):
        Gk = G[..., k, :, :]
        x = xf[..., k, :] + (Gk @ (xs[-1] - xp[..., k + 1, :]).unsqueeze(-1)).squeeze(-1)
        P = _symmetric(Pf[..., k, :, :] + Gk @ (Ps[-1] - Pp[..., k + 1, :, :]) @ Gk.transpose(-1, -2))
        xs.append(x)
        Ps.append(P)
    xs.reverse()
    Ps.reverse()
    return KalmanResult(torch.stack(xs, -2).to(dtype), torch.stack(Ps, -3).to(dtype), transition=filtered.transition)


def smooth_channels(
    z: Tensor, variance: Tensor, t: Tensor, psd: float | Tensor, order: int = 2, causal: bool = False
) -> tuple[Tensor, Tensor]:
    """Filter (``causal``) or smooth scalar channels; the value and its variance.

    Args:
        z, variance, t, psd, order: as :func:`kalman_filter`.
        causal: forward filter only (online use; lags) instead of the RTS smoother.

    Returns:
        ``value (*, T)`` (first state component) and ``value_variance (*, T)``.
    """
    result = kalman_filter(z, variance, t, psd, order)
    if not causal:
        result = rts_smoother(result)
    return result.mean[..., 0], result.covariance[..., 0, 0]


# ---------------------------------------------------------------------------- rotations
def _q_mul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack((
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ), dim=-1)


def _q_conj(q: Tensor) -> Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quaternion_exp(rotvec: Tensor) -> Tensor:
    """``(*, 3)`` rotation vectors (radians) to ``(*, 4)`` unit quaternions (w, x, y, z) (kornia)."""
    return axis_angle_to_quaternion(rotvec)


def quaternion_log(q: Tensor) -> Tensor:
    """``(*, 4)`` unit quaternions (w, x, y, z) to ``(*, 3)`` rotation vectors of angle <= pi (kornia)."""
    q = torch.where(q[..., :1] < 0, -q, q)  # the shorter of the two arcs
    return quaternion_to_axis_angle(q)


def rotation_difference(q_a: Tensor, q_b: Tensor) -> Tensor:
    """Body-frame rotation vector ``log(q_a^-1 q_b)``: ``(*, 4), (*, 4) -> (*, 3)`` radians."""
    return quaternion_log(_q_mul(_q_conj(q_a), q_b))


@dataclass
class RotationResult:
    """Rotation filter / smoother output.

    Attributes:
        quaternion: ``(*, T, 4)`` unit, w first, sign-continuous over time.
        rates: ``(*, T, n-1, 3)`` body-frame angular velocity (rad/s) [and acceleration (rad/s^2)].
        variance: ``(*, T)`` variance of the rotation error per axis (rad^2).
    """

    quaternion: Tensor
    rates: Tensor
    variance: Tensor


def rotation_smoother(
    q: Tensor,
    variance: Tensor,
    t: Tensor,
    psd: float,
    order: int = 2,
    causal: bool = False,
    derivative_prior_std: tuple[float, ...] = (5.0, 50.0),
) -> RotationResult:
    """Error-state Kalman filter (``causal``) or RTS smoother of rotations on SO(3).

    Args:
        q: ``(*, T, 4)`` measured unit quaternions (w, x, y, z), NaN where missing; either sign.
        variance: ``(*, T)`` per-axis variance of each measurement's rotation error (rad^2);
            inf / NaN = missing.
        t: ``(T,)`` or ``(*, T)`` seconds, non-decreasing.
        psd: PSD of the white angular acceleration (rad^2/s^3, order 2) or angular jerk
            (rad^2/s^5, order 3), the same on the three axes.
        order: 2 (constant angular velocity) or 3 (constant angular acceleration).
        causal: forward filter only.
        derivative_prior_std: prior standard deviations of angular velocity (rad/s) and
            acceleration (rad/s^2) at the first sample.

    Returns:
        :class:`RotationResult` in ``q``'s dtype and device.
    """
    _check_order(order)
    if q.dim() < 2 or q.shape[-1] != 4 or variance.shape != q.shape[:-1]:
        raise ValueError(f"q must be (*, T, 4) with variance (*, T), got {tuple(q.shape)} / {tuple(variance.shape)}")
    dtype, device = q.dtype, q.device
    n = order
    q64 = q.detach().double()
    var64 = variance.detach().to(device=device, dtype=torch.float64)
    measured = torch.isfinite(q64).all(-1) & torch.isfinite(var64) & (var64 > 0)
    q64 = torch.where(measured.unsqueeze(-1), q64, q64.new_tensor([1.0, 0.0, 0.0, 0.0]))
    q64 = q64 / torch.linalg.vector_norm(q64, dim=-1, keepdim=True)
    shape = q.shape[:-1]
    dt = _times(t, shape, device)
    F, Q = motion_model(dt, order, float(psd))
    # prior: the first measured rotation (identity where none) with its variance
    first = torch.argmax(measured.to(torch.int8), dim=-1)
    rot = torch.gather(q64, -2, first[..., None, None].expand(*shape[:-1], 1, 4))[..., 0, :]
    rates = q64.new_zeros((*shape[:-1], n - 1, 3))
    P = q64.new_zeros((*shape[:-1], n, n))
    P[..., 0, 0] = torch.gather(torch.where(measured, var64, 1.0), -1, first[..., None])[..., 0]
    for i in range(1, n):
        P[..., i, i] = float(derivative_prior_std[i - 1]) ** 2
    T = shape[-1]
    f_rot, f_rates, f_cov, p_rot, p_rates, p_cov = [], [], [], [], [], []
    for k in range(T):
        Fk = F[..., k, :, :]
        step = (Fk[..., 0, 1:].unsqueeze(-1) * rates).sum(-2)  # integral of the rates over the step
        rot_p = _q_mul(rot, quaternion_exp(step))
        rates_p = Fk[..., 1:, 1:] @ rates
        Pp = _symmetric(Fk @ P @ Fk.transpose(-1, -2) + Q[..., k, :, :])
        m = measured[..., k]
        S = Pp[..., 0, 0] + torch.where(m, var64[..., k], 1.0)
        K = Pp[..., :, 0] / S.unsqueeze(-1)  # (*, n), the same on each axis
        innovation = torch.where(m.unsqueeze(-1), rotation_difference(rot_p, q64[..., k, :]), 0.0)  # (*, 3)
        rot = _q_mul(rot_p, quaternion_exp(K[..., :1] * innovation))
        rot = rot / torch.linalg.vector_norm(rot, dim=-1, keepdim=True)
        rates = rates_p + K[..., 1:, None] * innovation.unsqueeze(-2)
        P = torch.where(m[..., None, None], _symmetric(Pp - K.unsqueeze(-1) * K.unsqueeze(-2) * S[..., None, None]), Pp)
        f_rot.append(rot)
        f_rates.append(rates)
        f_cov.append(P)
        p_rot.append(rot_p)
        p_rates.append(rates_p)
        p_cov.append(Pp)
    if causal or T < 2:
        return RotationResult(torch.stack(f_rot, -2).to(dtype), torch.stack(f_rates, -3).to(dtype),
                              torch.stack(f_cov, -3)[..., 0, 0].to(dtype))
    Pf, Pp_all = torch.stack(f_cov, -3), torch.stack(p_cov, -3)
    G = torch.linalg.solve(Pp_all[..., 1:, :, :], F[..., 1:, :, :] @ Pf[..., :-1, :, :]).transpose(-1, -2)
    s_rot, s_rates, s_cov = [f_rot[-1]], [f_rates[-1]], [f_cov[-1]]
    for k in range(T - 2, -1, -1):
        Gk = G[..., k, :, :]
        # error of the smoothed next state against the prediction, as (n, 3): rotation vector, rates
        delta = torch.cat((rotation_difference(p_rot[k + 1], s_rot[-1]).unsqueeze(-2), s_rates[-1] - p_rates[k + 1]), -2)
        correction = Gk @ delta  # (*, n, 3)
        s_rot.append(_q_mul(f_rot[k], quaternion_exp(correction[..., 0, :])))
        s_rates.append(f_rates[k] + correction[..., 1:, :])
        s_cov.append(_symmetric(Pf[..., k, :, :] + Gk @ (s_cov[-1] - Pp_all[..., k + 1, :, :]) @ Gk.transpose(-1, -2)))
    for items in (s_rot, s_rates, s_cov):
        items.reverse()
    return RotationResult(torch.stack(s_rot, -2).to(dtype), torch.stack(s_rates, -3).to(dtype),
                          torch.stack(s_cov, -3)[..., 0, 0].to(dtype))


def steady_state_lag_s(
    frequency_hz: float, rate_hz: float, psd: float, variance: float, order: int = 2, iterations: int = 5000
) -> float:
    """Theoretical delay of the causal filter at one frequency, uniform sampling, steady state.

    The steady-state gain ``K`` (Riccati recursion iterated to convergence) gives the linear
    filter ``x_k = (I - K H) F x_{k-1} + K z_k``; its phase at ``frequency_hz`` over the angular
    frequency is the delay (seconds; positive = the output lags the input).
    """
    import numpy as np

    dt = 1.0 / rate_hz
    F, Q = motion_model(torch.tensor(dt, dtype=torch.float64), order, psd)
    F, Q = F.numpy(), Q.numpy()
    P = np.eye(order)
    for _ in range(iterations):
        Pp = F @ P @ F.T + Q
        K = Pp[:, 0] / (Pp[0, 0] + variance)
        P = Pp - np.outer(K, K) * (Pp[0, 0] + variance)
    H = np.zeros(order)
    H[0] = 1.0
    A = (np.eye(order) - np.outer(K, H)) @ F
    w = 2 * np.pi * frequency_hz
    zf = np.exp(1j * w * dt)
    response = H @ np.linalg.solve(zf * np.eye(order) - A, K) * zf
    return float(-np.angle(response) / w)
