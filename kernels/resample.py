"""Irregularly timed samples onto a uniform clock: positions (linear / cubic) and rotations (slerp).

Frames do not arrive at a fixed rate (the thesis assumed 15 Hz; storage drops frames), so every
trajectory is interpolated from its real timestamps. The rules, for each output time ``t``:

- ``t`` is bracketed by the nearest *valid* source samples before and after it (or coincides with
  one). If both exist and are at most ``max_gap_s`` apart, the output is interpolated and valid;
  otherwise it is invalid (NaN) - a long gap is never bridged, and splits the trajectory into
  segments (:func:`segments`).
- ``interpolated`` marks outputs whose bracket skips at least one source frame (a short gap of
  missing or invalid frames was filled), as opposed to outputs between two consecutive good frames.

Positions are interpolated linearly (thesis) or by a natural cubic spline per segment
(``scipy.interpolate.CubicSpline``); rotations by spherical linear interpolation of unit
quaternions ``(w, x, y, z)`` (batched torch, checked against ``scipy.spatial.transform.Slerp``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.interpolate import CubicSpline
from torch import Tensor

POSITION_METHODS = ("linear", "cubic")


@dataclass
class Bracket:
    """Where each output time falls among the valid source samples.

    Shapes: ``(*, N)`` for ``N`` output times and the leading dims of the source mask.

    Attributes:
        before, after: source indices of the bracketing valid samples (0 where invalid).
        weight: position between them in ``[0, 1]`` (0 = at ``before``).
        valid: True where the output can be interpolated (both exist, gap <= max_gap).
        interpolated: True where valid and the bracket bridges at least one missing source frame.
    """

    before: Tensor
    after: Tensor
    weight: Tensor
    valid: Tensor
    interpolated: Tensor


def clock_length(start_s: float, stop_s: float, rate_hz: float) -> int:
    """The number of samples of :func:`uniform_clock` ``(start_s, stop_s, rate_hz)``."""
    if not rate_hz > 0:
        raise ValueError(f"rate must be positive, got {rate_hz!r}")
    if not (np.isfinite(start_s) and np.isfinite(stop_s)):
        raise ValueError(f"clock bounds must be finite, got {start_s!r}..{stop_s!r}")
    return int(np.floor((stop_s - start_s) * rate_hz + 1e-9)) + 1 if stop_s >= start_s else 0


def uniform_clock(start_s: float, stop_s: float, rate_hz: float, samples: tuple[int, int] | None = None) -> Tensor:
    """``start_s, start_s + 1/rate, ...`` up to ``stop_s`` (inclusive within 1e-9 s).

    Args:
        samples: ``[lo, hi)``: only those samples of the clock (the same values as slicing the
            whole clock, without it).

    Returns:
        ``(N,)`` float64 seconds, ``N >= 1`` when ``stop_s >= start_s``.
    """
    count = clock_length(start_s, stop_s, rate_hz)
    lo, hi = (0, count) if samples is None else (max(0, int(samples[0])), min(count, int(samples[1])))
    return start_s + torch.arange(lo, max(lo, hi), dtype=torch.float64) / rate_hz


def _check_times(t_src: Tensor) -> None:
    if t_src.dim() != 1:
        raise ValueError(f"source times must have shape (T,), got {tuple(t_src.shape)}")
    if t_src.numel() > 1 and not bool((t_src[1:] > t_src[:-1]).all()):
        raise ValueError("source times must be strictly increasing (sort frames and drop duplicates first)")


def bracket(t_src: Tensor, valid: Tensor, t_dst: Tensor, max_gap_s: float) -> Bracket:
    """Bracket output times by valid source samples (see the module rules).

    Args:
        t_src: ``(T,)`` source times in seconds, strictly increasing.
        valid: ``(*, T)`` bool, which source samples are usable.
        t_dst: ``(N,)`` output times in seconds (any order).
        max_gap_s: the longest time between two valid samples that is interpolated across.

    Returns:
        :class:`Bracket` with ``(*, N)`` fields on ``valid``'s device.
    """
    _check_times(t_src)
    if valid.shape[-1:] != t_src.shape:
        raise ValueError(f"valid must have shape (*, {t_src.shape[0]}), got {tuple(valid.shape)}")
    device = valid.device
    t_src = t_src.to(device=device, dtype=torch.float64)
    t_dst = t_dst.to(device=device, dtype=torch.float64)
    T = t_src.shape[0]
    lead = valid.shape[:-1]
    steps = torch.arange(T, device=device).expand(valid.shape)
    last_valid = torch.where(valid, steps, torch.full_like(steps, -1)).cummax(dim=-1).values
    next_valid = torch.where(valid, steps, torch.full_like(steps, T)).flip(-1).cummin(dim=-1).values.flip(-1)
    # right: first source index with t_src > t_dst; the sample at or before t is right - 1
    right = torch.searchsorted(t_src.contiguous(), t_dst.contiguous(), right=True)
    at_or_before = (right - 1).clamp(min=0).expand(*lead, -1)
    after_pos = right.clamp(max=T - 1).expand(*lead, -1)
    before = torch.gather(last_valid, -1, at_or_before)
    before = torch.where((right - 1 >= 0).expand_as(before), before, torch.full_like(before, -1))
    after = torch.gather(next_valid, -1, after_pos)
    after = torch.where((right <= T - 1).expand_as(after), after, torch.full_like(after, T))
    # an output exactly on a valid sample needs no partner
    exact = (before >= 0) & (t_src[before.clamp(min=0)] == t_dst.expand_as(before))
    after = torch.where(exact, before, after)
    has_both = (before >= 0) & (after < T)
    before_c, after_c = before.clamp(0, T - 1), after.clamp(0, T - 1)
    t0, t1 = t_src[before_c], t_src[after_c]
    gap = t1 - t0
    ok = has_both & (gap <= max_gap_s + 1e-9)
    span = torch.where(gap > 0, gap, torch.ones_like(gap))
    weight = torch.where(gap > 0, (t_dst - t0) / span, torch.zeros_like(gap)).clamp(0, 1)
    interpolated = ok & (after_c - before_c > 1)
    zero = torch.zeros_like(before_c)
    return Bracket(
        before=torch.where(ok, before_c, zero),
        after=torch.where(ok, after_c, zero),
        weight=torch.where(ok, weight, torch.zeros_like(weight)),
        valid=ok,
        interpolated=interpolated,
    )


def _gather_time(x: Tensor, index: Tensor) -> Tensor:
    """``x`` ``(*, T, C)`` at ``index`` ``(*, N)`` -> ``(*, N, C)``."""
    return torch.gather(x, -2, index.unsqueeze(-1).expand(*index.shape, x.shape[-1]))


def resample_positions(
    t_src: Tensor,
    x: Tensor,
    valid: Tensor,
    t_dst: Tensor,
    max_gap_s: float,
    method: str = "linear",
) -> tuple[Tensor, Tensor, Tensor]:
    """Interpolate point trajectories onto new times.

    Args:
        t_src: ``(T,)`` source times, seconds, strictly increasing.
        x: ``(*, T, C)`` values (e.g. ``C = 3`` positions in metres); ignored where not ``valid``.
        valid: ``(*, T)`` bool.
        t_dst: ``(N,)`` output times, seconds.
        max_gap_s: longest bridged gap, seconds.
        method: ``"linear"`` (thesis) or ``"cubic"`` (natural cubic spline through the valid
            samples of each segment; segments of fewer than 3 samples fall back to linear).

    Returns:
        ``values`` ``(*, N, C)`` (NaN where invalid, dtype/device of ``x``), ``valid`` ``(*, N)``,
        ``interpolated`` ``(*, N)``.
    """
    if method not in POSITION_METHODS:
        raise ValueError(f"method must be one of {POSITION_METHODS}, got {method!r}")
    if x.dim() < 2 or x.shape[:-1] != valid.shape:
        raise ValueError(f"x must have shape (*, T, C) matching valid {tuple(valid.shape)}, got {tuple(x.shape)}")
    valid = valid & torch.isfinite(x).all(dim=-1)
    b = bracket(t_src, valid, t_dst, max_gap_s)
    x0, x1 = _gather_time(x, b.before), _gather_time(x, b.after)
    w = b.weight.to(x.dtype).unsqueeze(-1)
    values = torch.lerp(torch.nan_to_num(x0), torch.nan_to_num(x1), w)
    if method == "cubic":
        values = _cubic(t_src, x, valid, t_dst, b, values, max_gap_s)
    values = torch.where(b.valid.unsqueeze(-1), values, torch.full_like(values, float("nan")))
    return values, b.valid, b.interpolated


def _cubic(
    t_src: Tensor, x: Tensor, valid: Tensor, t_dst: Tensor, b: Bracket, linear: Tensor, max_gap_s: float
) -> Tensor:
    """Natural cubic splines per segment (scipy at the boundary); ``linear`` where too short."""
    T, C = x.shape[-2], x.shape[-1]
    N = t_dst.shape[0]
    times = t_src.detach().cpu().numpy().astype(np.float64)
    dst = t_dst.detach().cpu().numpy().astype(np.float64)
    src = x.detach().reshape(-1, T, C).cpu().numpy().astype(np.float64)
    mask = valid.reshape(-1, T).cpu().numpy()
    out_valid = b.valid.reshape(-1, N).cpu().numpy()
    out = linear.detach().reshape(-1, N, C).cpu().numpy().astype(np.float64)
    for row in range(src.shape[0]):
        good = np.flatnonzero(mask[row])
        # a segment ends wherever bracket() refused to bridge: two valid samples too far apart
        breaks = np.flatnonzero(np.diff(times[good]) > max_gap_s + 1e-9) + 1
        for idx in np.split(good, breaks):
            if idx.size < 3:
                continue
            inside = out_valid[row] & (dst >= times[idx[0]]) & (dst <= times[idx[-1]])
            if inside.any():
                spline = CubicSpline(times[idx], src[row, idx], axis=0, bc_type="natural")
                out[row, inside] = spline(dst[inside])
    return torch.from_numpy(out).reshape(linear.shape).to(dtype=x.dtype, device=x.device)


def slerp(q0: Tensor, q1: Tensor, weight: Tensor) -> Tensor:
    """Spherical linear interpolation of unit quaternions ``(w, x, y, z)``, shortest arc.

    Args:
        q0, q1: ``(*, 4)`` unit quaternions (broadcast).
        weight: ``(*,)`` in ``[0, 1]`` (0 gives ``q0``).

    Returns:
        ``(*, 4)`` unit quaternions.
    """
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    w = weight.unsqueeze(-1)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    # near-identical rotations: the slerp weights tend to the lerp weights
    small = sin_theta < (1e-6 if q0.dtype == torch.float64 else 1e-3)
    safe_sin = torch.where(small, torch.ones_like(sin_theta), sin_theta)
    a = torch.where(small, 1 - w, torch.sin((1 - w) * theta) / safe_sin)
    c = torch.where(small, w, torch.sin(w * theta) / safe_sin)
    out = a * q0 + c * q1
    return out / torch.linalg.vector_norm(out, dim=-1, keepdim=True)


def resample_rotations(
    t_src: Tensor, q: Tensor, valid: Tensor, t_dst: Tensor, max_gap_s: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Slerp rotation trajectories onto new times.

    Args:
        t_src: ``(T,)`` source times, seconds, strictly increasing.
        q: ``(*, T, 4)`` unit quaternions ``(w, x, y, z)``; ignored where not ``valid``.
        valid: ``(*, T)`` bool.
        t_dst: ``(N,)`` output times.
        max_gap_s: longest bridged gap, seconds.

    Returns:
        ``q`` ``(*, N, 4)`` (NaN where invalid), ``valid`` ``(*, N)``, ``interpolated`` ``(*, N)``.
    """
    if q.dim() < 2 or q.shape[-1] != 4 or q.shape[:-1] != valid.shape:
        raise ValueError(f"q must have shape (*, T, 4) matching valid {tuple(valid.shape)}, got {tuple(q.shape)}")
    valid = valid & torch.isfinite(q).all(dim=-1)
    b = bracket(t_src, valid, t_dst, max_gap_s)
    identity = torch.zeros_like(q)
    identity[..., 0] = 1
    safe = torch.where(valid.unsqueeze(-1), q, identity)
    out = slerp(_gather_time(safe, b.before), _gather_time(safe, b.after), b.weight.to(q.dtype))
    out = torch.where(b.valid.unsqueeze(-1), out, torch.full_like(out, float("nan")))
    return out, b.valid, b.interpolated


def segments(valid: Tensor) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges of the runs of True in a ``(N,)`` validity mask."""
    if valid.dim() != 1:
        raise ValueError(f"valid must have shape (N,), got {tuple(valid.shape)}")
    mask = valid.detach().cpu().numpy().astype(bool)
    edges = np.diff(np.concatenate(([False], mask, [False])).astype(np.int8))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))
