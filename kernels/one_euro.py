"""The One Euro filter (Casiez, Roussel & Vogel, CHI 2012), batched on torch tensors.

A first-order low-pass whose cut-off rises with the signal's speed: at rest it removes jitter
(``min_cutoff_hz``), in fast motion it follows with little lag (``beta`` per unit of speed).
For samples ``x_k`` at times ``t_k`` (``dt_k = t_k - t_{k-1}``, real and irregular):

    alpha(fc, dt) = 1 / (1 + 1 / (2 pi fc dt))
    dx_k   = (x_k - xhat_{k-1}) / dt_k                      (speed; 0 at the first sample)
    edx_k  = alpha(d_cutoff, dt_k) dx_k + (1 - alpha) edx_{k-1}
    fc_k   = min_cutoff + beta |edx_k|
    xhat_k = alpha(fc_k, dt_k) x_k + (1 - alpha) xhat_{k-1}

exactly as the authors' reference implementation (PyPI ``OneEuroFilter``) does per scalar signal.
:func:`one_euro` filters scalar channels (each coordinate on its own, as the reference);
:func:`one_euro_rotation` is its form on SO(3): the step towards the measurement is the rotation
vector ``log(qhat_{k-1}^-1 q_k)``, the speed that step over ``dt`` (body angular velocity, rad/s,
low-passed as a vector; its norm raises the cut-off, the same whichever way the frame turns), and
the update
``qhat_k = qhat_{k-1} exp(alpha * step)`` (slerp by ``alpha``); about one fixed axis it is the
scalar filter of the angle.

A missing sample (NaN) leaves the state as it was; the next sample's ``dt`` counts from the last
one measured. A gap longer than ``max_gap_s`` restarts the filter at the next sample (no speed
estimate carried across a long occlusion). Causal by construction: each output uses only the past.
The recursion over time is a Python loop (sequential by nature), each step batched over all
leading dimensions; float64 inside, results in the input's dtype and device.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .kalman import _q_mul, quaternion_exp, rotation_difference


def _alpha(cutoff_hz: Tensor, dt: Tensor) -> Tensor:
    """Smoothing factor of the first-order low-pass for a cut-off and a step (both broadcast)."""
    return 1.0 / (1.0 + 1.0 / (2.0 * math.pi * cutoff_hz * dt))


def _check(min_cutoff_hz: float, beta: float, derivative_cutoff_hz: float) -> None:
    if not (min_cutoff_hz > 0 and derivative_cutoff_hz > 0 and beta >= 0):
        raise ValueError(f"one euro needs min_cutoff_hz > 0, derivative_cutoff_hz > 0 and beta >= 0, got "
                         f"{min_cutoff_hz}, {derivative_cutoff_hz}, {beta}")


def _steps(t: Tensor, measured: Tensor, max_gap_s: float):
    """Per step: time since the channel's last measured sample ``(*, T)`` and whether the filter
    (re)starts there (the first measured sample, or the first after a gap over ``max_gap_s``)."""
    T = measured.shape[-1]
    t = t.expand(measured.shape)
    index = torch.arange(T, device=measured.device).expand(measured.shape)
    last = torch.where(measured, index, -1)
    last = torch.cummax(last, dim=-1).values  # last measured sample at or before k
    previous = torch.cat((torch.full_like(last[..., :1], -1), last[..., :-1]), -1)  # strictly before k
    t_prev = torch.gather(t, -1, previous.clamp_min(0))
    dt = torch.where(previous >= 0, t - t_prev, float("inf"))
    start = measured & ((previous < 0) | (dt > max_gap_s))
    return dt, start


def _times(t: Tensor, shape: torch.Size, device) -> Tensor:
    t = torch.as_tensor(t, dtype=torch.float64, device=device)
    if t.shape[-1] != shape[-1]:
        raise ValueError(f"t must have shape (*, T={shape[-1]}), got {tuple(t.shape)}")
    if t.shape[-1] > 1 and (bool((torch.diff(t, dim=-1) <= 0).any()) or not bool(torch.isfinite(t).all())):
        raise ValueError("t must be finite and strictly increasing")
    return t


def one_euro(
    x: Tensor, t: Tensor, min_cutoff_hz: float = 1.0, beta: float = 0.0, derivative_cutoff_hz: float = 1.0,
    max_gap_s: float = math.inf,
) -> Tensor:
    """One Euro filter of scalar channels (module notes).

    Args:
        x: ``(*, T)`` samples (any unit, e.g. metres), NaN where missing.
        t: ``(T,)`` or ``(*, T)`` seconds, strictly increasing (irregular is fine).
        min_cutoff_hz: cut-off at rest (Hz).
        beta: cut-off increase per unit of speed (Hz per unit/s).
        derivative_cutoff_hz: cut-off of the speed estimate (Hz).
        max_gap_s: a longer gap restarts the filter.

    Returns:
        ``(*, T)`` filtered, NaN where ``x`` is missing; ``x``'s dtype and device.
    """
    _check(min_cutoff_hz, beta, derivative_cutoff_hz)
    if x.dim() < 1:
        raise ValueError(f"x must be (*, T), got {tuple(x.shape)}")
    x64 = x.detach().double()
    t64 = _times(t, x.shape, x.device)
    measured = torch.isfinite(x64)
    dt, start = _steps(t64, measured, max_gap_s)
    state = torch.zeros(x.shape[:-1], dtype=torch.float64, device=x.device)
    speed = torch.zeros_like(state)
    d_cut = torch.as_tensor(derivative_cutoff_hz, dtype=torch.float64, device=x.device)
    out = []
    for xk, dtk, mk, sk in zip(x64.unbind(-1), dt.unbind(-1), measured.unbind(-1), start.unbind(-1)):
        dtk = torch.where(mk & ~sk, dtk, 1.0)  # placeholders where unused
        xk = torch.where(mk, xk, state)
        dx = torch.where(sk, 0.0, (xk - state) / dtk)
        a_d = _alpha(d_cut, dtk)
        new_speed = torch.where(sk, 0.0, a_d * dx + (1 - a_d) * speed)
        a = _alpha(min_cutoff_hz + beta * new_speed.abs(), dtk)
        new_state = torch.where(sk, xk, a * xk + (1 - a) * state)
        state = torch.where(mk, new_state, state)
        speed = torch.where(mk, new_speed, speed)
        out.append(torch.where(mk, state, float("nan")))
    return torch.stack(out, -1).to(x.dtype)


def one_euro_rotation(
    q: Tensor, t: Tensor, min_cutoff_hz: float = 1.0, beta: float = 0.0, derivative_cutoff_hz: float = 1.0,
    max_gap_s: float = math.inf,
) -> Tensor:
    """One Euro filter of rotations on SO(3) (module notes).

    Args:
        q: ``(*, T, 4)`` unit quaternions (w, x, y, z), either sign, NaN where missing.
        t: ``(T,)`` or ``(*, T)`` seconds, strictly increasing.
        min_cutoff_hz, derivative_cutoff_hz: Hz. beta: Hz per rad/s of angular speed.
        max_gap_s: a longer gap restarts the filter.

    Returns:
        ``(*, T, 4)`` unit quaternions, w first, sign-continuous over each run; NaN where missing.
    """
    _check(min_cutoff_hz, beta, derivative_cutoff_hz)
    if q.dim() < 2 or q.shape[-1] != 4:
        raise ValueError(f"q must be (*, T, 4), got {tuple(q.shape)}")
    q64 = q.detach().double()
    q64 = q64 / torch.linalg.vector_norm(q64, dim=-1, keepdim=True)
    shape = q.shape[:-1]
    t64 = _times(t, shape, q.device)
    measured = torch.isfinite(q64).all(-1)
    dt, start = _steps(t64, measured, max_gap_s)
    state = q64.new_zeros((*shape[:-1], 4))
    state[..., 0] = 1.0
    speed = q64.new_zeros((*shape[:-1], 3))
    d_cut = torch.as_tensor(derivative_cutoff_hz, dtype=torch.float64, device=q.device)
    out = []
    for qk, dtk, mk, sk in zip(q64.unbind(-2), dt.unbind(-1), measured.unbind(-1), start.unbind(-1)):
        dtk = torch.where(mk & ~sk, dtk, 1.0)
        qk = torch.where(mk.unsqueeze(-1), qk, state)
        step = rotation_difference(state, qk)  # (*, 3) body-frame rotation vector
        restart = sk.unsqueeze(-1)
        dx = torch.where(restart, 0.0, step / dtk.unsqueeze(-1))  # angular velocity, rad/s
        a_d = _alpha(d_cut, dtk).unsqueeze(-1)
        new_speed = torch.where(restart, 0.0, a_d * dx + (1 - a_d) * speed)
        a = _alpha(min_cutoff_hz + beta * torch.linalg.vector_norm(new_speed, dim=-1), dtk)
        moved = _q_mul(state, quaternion_exp(a.unsqueeze(-1) * step))
        new_state = torch.where(sk.unsqueeze(-1), torch.where(qk[..., :1] < 0, -qk, qk), moved)
        new_state = new_state / torch.linalg.vector_norm(new_state, dim=-1, keepdim=True)
        state = torch.where(mk.unsqueeze(-1), new_state, state)
        speed = torch.where(mk.unsqueeze(-1), new_speed, speed)
        out.append(torch.where(mk.unsqueeze(-1), state, float("nan")))
    return torch.stack(out, -2).to(q.dtype)
