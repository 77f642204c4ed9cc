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
the error a rotation vector (exp / log maps written out here in a few torch calls each: they run
once per sample inside the recursion). The error-state transition is approximated to first order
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
        rejected: ``(*, T)`` measurements down-weighted by the outlier gate (forward result only).
        log_likelihood: ``(*,)`` float64 Gaussian log-likelihood of the measurements under the
            model (sum over the innovations, each with its prediction's variance before any gate;
            constants left out); forward result only.
    """

    mean: Tensor
    covariance: Tensor
    predicted_mean: Tensor | None = None
    predicted_covariance: Tensor | None = None
    transition: Tensor | None = None
    rejected: Tensor | None = None
    log_likelihood: Tensor | None = None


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
    gate: float | None = None,
    gate_dim: int | None = None,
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
        gate: outlier gate on the normalised innovation squared ``NIS = innovation^2 / S``
            (chi-square, summed over ``gate_dim``): beyond it the measurement's variance is
            multiplied by ``(NIS / gate)^2``, so a wrong keypoint hardly moves the trajectory while a
            lasting jump is still taken up; None = off.
        gate_dim: the batch dimension whose channels form one vector measurement (e.g. x, y, z
            of one point), pooled for the gate; None = every channel on its own.

    Returns:
        :class:`KalmanResult` with ``(*, T, n)`` filtered means (each uses samples up to its own);
        ``rejected`` ``(*, T)`` marks the measurements the gate down-weighted.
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
    if gate_dim is not None and gate_dim < 0:
        gate_dim = z.dim() + gate_dim
    return _linear_forward(z64, var64, measured, F, Q, x, P, dtype, gate, gate_dim)


def _linear_forward(z64, var64, measured, F, Q, x, P, dtype, gate=None, gate_dim=None) -> KalmanResult:
    """The forward recursion; per-step tensors are sliced once up front (each torch call costs
    tens of microseconds on a busy CPU, so the loop body keeps to ~15 of them)."""
    T = z64.shape[-1]
    mask = measured.to(torch.float64)
    innovations_z = torch.where(measured, z64, 0.0).unbind(-1)
    variances = torch.where(measured, var64, 1.0).unbind(-1)
    masks = mask.unbind(-1)
    Fs, Qs = F.unbind(-3), Q.unbind(-3)
    FTs = F.transpose(-1, -2).unbind(-3)
    x = x.unsqueeze(-1)  # (*, n, 1) column
    means, covs, pmeans, pcovs, accepted = [], [], [], [], []
    log_likelihood = z64.new_zeros(z64.shape[:-1])
    for k in range(T):
        xp = Fs[k] @ x
        Pp = Fs[k] @ P @ FTs[k] + Qs[k]
        S = (Pp[..., 0, 0] + variances[k])[..., None, None]
        K = Pp[..., :, :1] / S
        m = masks[k]
        innovation = (innovations_z[k] - xp[..., 0, 0]) * m
        # the Gaussian score of the innovation under the model's own prediction (before any gate:
        # a score with the gate's inflated variance makes every sample an outlier "explained" for
        # free and favours a process that follows nothing)
        log_likelihood = log_likelihood - 0.5 * m * (torch.log(S[..., 0, 0]) + innovation ** 2 / S[..., 0, 0])
        if gate is not None:
            # beyond the gate the measurement's variance grows with the square of its distance (a
            # redescending weight): a wrong joint barely moves the state, yet the filter never
            # locks out the real motion the way a hard reject can after a run of refused samples
            nis = innovation ** 2 / S[..., 0, 0]
            if gate_dim is not None:
                nis = nis.sum(gate_dim, keepdim=True)
            inflate = (nis / gate).clamp_min(1.0) ** 2
            S = (Pp[..., 0, 0] + variances[k] * inflate)[..., None, None]
            K = Pp[..., :, :1] / S
            accepted.append(inflate.expand_as(m) == 1.0)

        x = xp + K * innovation[..., None, None]
        P = Pp - (K @ K.transpose(-1, -2)) * (S * m[..., None, None])
        means.append(x)
        covs.append(P)
        pmeans.append(xp)
        pcovs.append(Pp)
    stack = lambda items, dim: torch.stack(items, dim=dim).to(dtype)  # noqa: E731
    covariance = _symmetric(torch.stack(covs, dim=-3)).to(dtype)
    predicted = _symmetric(torch.stack(pcovs, dim=-3)).to(dtype)
    rejected = measured & ~torch.stack(accepted, -1) if accepted else torch.zeros_like(measured)
    return KalmanResult(stack(means, -3)[..., 0], covariance, stack(pmeans, -3)[..., 0], predicted, F.to(dtype), rejected,
                        log_likelihood)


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
    Gs, GTs = G.unbind(-3), G.transpose(-1, -2).unbind(-3)
    xf_k, Pf_k = xf.unsqueeze(-1).unbind(-3), Pf.unbind(-3)
    xp_k, Pp_k = xp.unsqueeze(-1).unbind(-3), Pp.unbind(-3)
    xs, Ps = [xf_k[-1]], [Pf_k[-1]]
    for k in range(T - 2, -1, -1):
        xs.append(xf_k[k] + Gs[k] @ (xs[-1] - xp_k[k + 1]))
        Ps.append(Pf_k[k] + Gs[k] @ (Ps[-1] - Pp_k[k + 1]) @ GTs[k])
    xs.reverse()
    Ps.reverse()
    xs = [x[..., 0] for x in xs]
    Ps = [_symmetric(torch.stack(Ps, -3))]
    return KalmanResult(torch.stack(xs, -2).to(dtype), Ps[0].to(dtype), transition=filtered.transition)


def smooth_channels(
    z: Tensor, variance: Tensor, t: Tensor, psd: float | Tensor, order: int = 2, causal: bool = False,
    derivative_prior_std: tuple[float, ...] = (1.0, 10.0),
    gate: float | None = None,
    gate_dim: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Filter (``causal``) or smooth scalar channels; the value and its variance.

    Args:
        z, variance, t, psd, order, derivative_prior_std, gate, gate_dim: as :func:`kalman_filter`.
        causal: forward filter only (online use; lags) instead of the RTS smoother.

    Returns:
        ``value (*, T)`` (first state component) and ``value_variance (*, T)``.
    """
    result = kalman_filter(z, variance, t, psd, order, derivative_prior_std=derivative_prior_std, gate=gate, gate_dim=gate_dim)
    if not causal:
        result = rts_smoother(result)
    return result.mean[..., 0], result.covariance[..., 0, 0]


def psd_grid(psd: float, span: float, points: int = 9) -> Tensor:
    """``(points,)`` float64 PSDs log-spaced from ``psd / span`` to ``psd * span`` (``psd`` in the middle)."""
    if span < 1 or points < 1:
        raise ValueError(f"psd_grid needs span >= 1 and points >= 1, got {span}, {points}")
    if span == 1 or points == 1:
        return torch.tensor([float(psd)], dtype=torch.float64)
    return float(psd) * torch.logspace(-math.log10(span), math.log10(span), points, dtype=torch.float64)


def most_likely(log_likelihood: Tensor, grid: Tensor) -> Tensor:
    """The grid value of highest log-likelihood: ``(G, *)`` over ``(G,)`` candidates -> ``(*,)``.

    Channels without a measurement (all log-likelihoods equal) get the grid's middle value.
    """
    best = torch.argmax(log_likelihood, dim=0)
    flat = (log_likelihood.amax(0) - log_likelihood.amin(0)) <= 0
    best = torch.where(flat, grid.numel() // 2, best)
    return grid.to(log_likelihood.device)[best]


def select_psd(
    z: Tensor, variance: Tensor, t: Tensor, grid: Tensor, order: int = 2, pool_dims: tuple[int, ...] = (),
    derivative_prior_std: tuple[float, ...] = (1.0, 10.0), gate: float | None = None, gate_dim: int | None = None,
) -> Tensor:
    """Maximum-likelihood process noise per channel: the PSD of ``grid`` under which the forward
    filter's innovations are most probable (the measurements' marginal likelihood, Mehra 1970).

    The measurement variances are taken as given (the lifting's own), so the PSD is the one free
    number: slow motion gets a small one (more smoothing), fast motion a large one (less lag).

    Args:
        z, variance, t, order, derivative_prior_std, gate, gate_dim: as :func:`kalman_filter`.
        grid: ``(G,)`` candidate PSDs (:func:`psd_grid`).
        pool_dims: dimensions of ``z[..., T]`` (non-negative, before T) whose channels share one
            PSD (e.g. x, y, z of a point): their log-likelihoods are summed.

    Returns:
        ``(*,)`` float64 PSD per channel (equal along ``pool_dims``).
    """
    G = grid.numel()
    zg, vg = z.unsqueeze(0).expand(G, *z.shape), variance.unsqueeze(0).expand(G, *variance.shape)
    psd = grid.to(z.device).reshape(G, *([1] * (z.dim() - 1))).expand(G, *z.shape[:-1])
    result = kalman_filter(zg, vg, t, psd, order, derivative_prior_std=derivative_prior_std, gate=gate,
                           gate_dim=None if gate_dim is None else gate_dim % z.dim() + 1)
    ll = result.log_likelihood
    for d in pool_dims:
        ll = ll.sum(d + 1, keepdim=True)
    return most_likely(ll, grid).expand(z.shape[:-1])


# ---------------------------------------------------------------------------- rotations
def _q_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of ``(*, 4)`` quaternions (w, x, y, z), in few torch calls (hot loop)."""
    wa, va = a[..., :1], a[..., 1:]
    wb, vb = b[..., :1], b[..., 1:]
    w = wa * wb - (va * vb).sum(-1, keepdim=True)
    v = wa * vb + wb * va + torch.linalg.cross(va, vb, dim=-1)
    return torch.cat((w, v), -1)


def _q_conj(q: Tensor) -> Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def _exp(rotvec: Tensor) -> Tensor:
    # sin(a/2)/a = sinc(a / 2pi) / 2 with torch's normalised sinc: exact at a = 0
    angle = torch.linalg.vector_norm(rotvec, dim=-1, keepdim=True)
    return torch.cat((torch.cos(0.5 * angle), rotvec * (0.5 * torch.sinc(angle / (2 * math.pi)))), -1)


def _log(q: Tensor) -> Tensor:
    q = torch.where(q[..., :1] < 0, -q, q)  # the shorter arc
    s = torch.linalg.vector_norm(q[..., 1:], dim=-1, keepdim=True)
    w = q[..., :1]
    # angle / s = 2 atan2(s, w) / s, -> 2 / w as s -> 0
    ratio = torch.where(s > 1e-12, 2.0 * torch.atan2(s, w) / s.clamp_min(1e-12), 2.0 / w)
    return q[..., 1:] * ratio


def quaternion_exp(rotvec: Tensor) -> Tensor:
    """``(*, 3)`` rotation vectors (radians) to ``(*, 4)`` unit quaternions (w, x, y, z)."""
    return _exp(rotvec)


def quaternion_log(q: Tensor) -> Tensor:
    """``(*, 4)`` unit quaternions (w, x, y, z) to ``(*, 3)`` rotation vectors of angle <= pi."""
    return _log(q)


def rotation_difference(q_a: Tensor, q_b: Tensor) -> Tensor:
    """Body-frame rotation vector ``log(q_a^-1 q_b)``: ``(*, 4), (*, 4) -> (*, 3)`` radians."""
    return _log(_q_mul(_q_conj(q_a), q_b))


@dataclass
class RotationResult:
    """Rotation filter / smoother output.

    Attributes:
        quaternion: ``(*, T, 4)`` unit, w first, sign-continuous over time.
        rates: ``(*, T, n-1, 3)`` body-frame angular velocity (rad/s) [and acceleration (rad/s^2)].
        variance: ``(*, T)`` variance of the rotation error per axis (rad^2).
        covariance: ``(*, T, n, n)`` the error state's covariance (rotation, rates; shared by the
            three axes); forward filter only, so that a causal filter can go on from its last sample.
        log_likelihood: ``(*,)`` float64, the forward pass's Gaussian log-likelihood of the
            measured rotation vectors (innovations).
    """

    quaternion: Tensor
    rates: Tensor
    variance: Tensor
    covariance: Tensor | None = None
    log_likelihood: Tensor | None = None


def rotation_smoother(
    q: Tensor,
    variance: Tensor,
    t: Tensor,
    psd: float | Tensor,
    order: int = 2,
    causal: bool = False,
    derivative_prior_std: tuple[float, ...] = (5.0, 50.0),
    gate: float | None = None,
    initial: RotationResult | None = None,
) -> RotationResult:
    """Error-state Kalman filter (``causal``) or RTS smoother of rotations on SO(3).

    Args:
        q: ``(*, T, 4)`` measured unit quaternions (w, x, y, z), NaN where missing; either sign.
        variance: ``(*, T)`` per-axis variance of each measurement's rotation error (rad^2);
            inf / NaN = missing.
        t: ``(T,)`` or ``(*, T)`` seconds, non-decreasing.
        psd: PSD of the white angular acceleration (rad^2/s^3, order 2) or angular jerk
            (rad^2/s^5, order 3), the same on the three axes; scalar or ``(*,)`` per sequence.
        order: 2 (constant angular velocity) or 3 (constant angular acceleration).
        causal: forward filter only.
        derivative_prior_std: prior standard deviations of angular velocity (rad/s) and
            acceleration (rad/s^2) at the first sample.
        gate: outlier gate on ``|innovation|^2 / S`` (chi-square, 3 degrees of freedom), as
            :func:`kalman_filter`; None = off.
        initial: the prior at ``t[0]``, for a causal filter that goes on sample by sample: a
            forward result whose last sample (``quaternion (*, S, 4)``, ``rates (*, S, n-1, 3)``,
            ``covariance (*, S, n, n)``) is taken; pass that sample's time as ``t[0]`` with no
            measurement there (NaN). Default: the first measured rotation with its variance, rates
            0 with ``derivative_prior_std``.

    Returns:
        :class:`RotationResult` in ``q``'s dtype and device; ``log_likelihood`` ``(*,)`` float64 is
        the forward pass's Gaussian log-likelihood of the measured rotation vectors (innovations).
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
    psd = torch.as_tensor(psd, dtype=torch.float64, device=device)
    F, Q = motion_model(dt, order, psd[..., None] if psd.dim() else psd)
    # prior: the first measured rotation (identity where none) with its variance
    first = torch.argmax(measured.to(torch.int8), dim=-1)
    rot = torch.gather(q64, -2, first[..., None, None].expand(*shape[:-1], 1, 4))[..., 0, :]
    rates = q64.new_zeros((*shape[:-1], n - 1, 3))
    P = q64.new_zeros((*shape[:-1], n, n))
    P[..., 0, 0] = torch.gather(torch.where(measured, var64, 1.0), -1, first[..., None])[..., 0]
    for i in range(1, n):
        P[..., i, i] = float(derivative_prior_std[i - 1]) ** 2
    if initial is not None:
        if initial.covariance is None:
            raise ValueError("initial must be a forward (causal) rotation_smoother result with its covariance")
        rot = initial.quaternion[..., -1, :].detach().to(device=device, dtype=torch.float64).expand_as(rot).clone()
        rates = initial.rates[..., -1, :, :].detach().to(device=device, dtype=torch.float64).expand_as(rates).clone()
        P = initial.covariance[..., -1, :, :].detach().to(device=device, dtype=torch.float64).expand_as(P).clone()
    T = shape[-1]
    masks = measured.to(torch.float64).unbind(-1)
    variances = torch.where(measured, var64, 1.0).unbind(-1)
    targets = q64.unbind(-2)
    Fs, Qs, FTs = F.unbind(-3), Q.unbind(-3), F.transpose(-1, -2).unbind(-3)
    rate_steps = [Fk[..., 0, 1:].unsqueeze(-1) for Fk in Fs]  # integral weights of the rates over a step
    rate_maps = [Fk[..., 1:, 1:] for Fk in Fs]
    f_rot, f_rates, f_cov, p_rot, p_rates, p_cov = [], [], [], [], [], []
    log_likelihood = q64.new_zeros(shape[:-1])
    for k in range(T):
        rot_p = _q_mul(rot, _exp((rate_steps[k] * rates).sum(-2)))
        rates_p = rate_maps[k] @ rates
        Pp = Fs[k] @ P @ FTs[k] + Qs[k]
        S = (Pp[..., 0, 0] + variances[k])[..., None, None]
        K = Pp[..., :, :1] / S  # (*, n, 1), the same on each axis
        m = masks[k]
        innovation = rotation_difference(rot_p, targets[k]) * m[..., None]  # (*, 3)
        if gate is not None:
            m = m * ((innovation ** 2).sum(-1) / S[..., 0, 0] <= gate)
            innovation = innovation * m[..., None]
        log_likelihood = log_likelihood - 0.5 * m * (3 * torch.log(S[..., 0, 0]) + (innovation ** 2).sum(-1) / S[..., 0, 0])
        rot = _q_mul(rot_p, _exp(K[..., 0, :] * innovation))
        rates = rates_p + K[..., 1:, :] * innovation.unsqueeze(-2)
        P = Pp - (K @ K.transpose(-1, -2)) * (S * m[..., None, None])
        f_rot.append(rot)
        f_rates.append(rates)
        f_cov.append(P)
        p_rot.append(rot_p)
        p_rates.append(rates_p)
        p_cov.append(Pp)
    unit = lambda items: (lambda q: q / torch.linalg.vector_norm(q, dim=-1, keepdim=True))(torch.stack(items, -2))  # noqa: E731
    if causal or T < 2:
        covariance = torch.stack(f_cov, -3)
        return RotationResult(unit(f_rot).to(dtype), torch.stack(f_rates, -3).to(dtype),
                              covariance[..., 0, 0].to(dtype), covariance.to(dtype), log_likelihood)
    Pf, Pp_all = _symmetric(torch.stack(f_cov, -3)), _symmetric(torch.stack(p_cov, -3))
    G = torch.linalg.solve(Pp_all[..., 1:, :, :], F[..., 1:, :, :] @ Pf[..., :-1, :, :]).transpose(-1, -2)
    Gs, GTs = G.unbind(-3), G.transpose(-1, -2).unbind(-3)
    Pf_k, Pp_k = Pf.unbind(-3), Pp_all.unbind(-3)
    s_rot, s_rates, s_cov = [f_rot[-1]], [f_rates[-1]], [Pf_k[-1]]
    for k in range(T - 2, -1, -1):
        # error of the smoothed next state against the prediction, as (n, 3): rotation vector, rates
        delta = torch.cat((rotation_difference(p_rot[k + 1], s_rot[-1]).unsqueeze(-2), s_rates[-1] - p_rates[k + 1]), -2)
        correction = Gs[k] @ delta  # (*, n, 3)
        s_rot.append(_q_mul(f_rot[k], _exp(correction[..., 0, :])))
        s_rates.append(f_rates[k] + correction[..., 1:, :])
        s_cov.append(Pf_k[k] + Gs[k] @ (s_cov[-1] - Pp_k[k + 1]) @ GTs[k])
    for items in (s_rot, s_rates, s_cov):
        items.reverse()
    return RotationResult(unit(s_rot).to(dtype), torch.stack(s_rates, -3).to(dtype),
                          torch.stack(s_cov, -3)[..., 0, 0].to(dtype), log_likelihood=log_likelihood)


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
