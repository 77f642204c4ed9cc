"""Butterworth low-pass filtering of trajectories (thesis 3.1.4 and 4.3), positions and rotations.

Part of the trajectory stage (``filter.method: butterworth``, ``--preset thesis``), not of
``kernels/``: the filtering itself is scipy's on CPU float64 arrays, which is what the thesis ran
and what stays exact at order 6 and a low cut-off; only the masking around it is tensor code.

The filter is designed by ``scipy.signal.butter`` in second-order sections (numerically sound at
order 6 and low cut-off, where the thesis' ``(b, a)`` polynomial form loses digits) and applied
by scipy on CPU float64 arrays; tensors are converted at the boundary and come back with their
own dtype and device.

- Zero-phase (``sosfiltfilt``, forward then backward) is the default for offline data: no delay,
  squared magnitude response.
- Causal (``sosfilt``, the thesis' ``lfilter``) is kept for live use; it delays the signal by the
  filter's group delay (about 0.6 s for order 6 at 1 Hz, see ``tests/process/test_filters.py``).

Rotations are never filtered angle by angle (angles wrap and couple): unit quaternions are made
sign-continuous, filtered component-wise like any 4-channel signal and projected back onto the
unit sphere. For the slow, noisy hand rotations this is within second order of filtering on the
tangent space, and it stays exact for a constant rotation.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import signal
from torch import Tensor

from handtraj.kernels.orientation import quaternion_sign_continuity

#: How a causal filter starts: "steady" = as if the first sample had always been there (no
#: start-up transient); "zero" = from rest, exactly ``scipy.signal.lfilter``'s default (thesis).
CAUSAL_INITIAL = ("steady", "zero")


def butterworth_sos(order: int, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """Digital Butterworth low-pass in second-order sections.

    Args:
        order: filter order (thesis: 6).
        cutoff_hz: -3 dB frequency in Hz (thesis: 1 Hz).
        rate_hz: sampling rate of the signal in Hz.

    Returns:
        ``(ceil(order / 2), 6)`` float64 sections for ``scipy.signal.sosfilt``.

    Raises:
        ValueError: order < 1, a non-positive rate or cut-off, or a cut-off at or above Nyquist.
    """
    if int(order) != order or order < 1:
        raise ValueError(f"filter order must be a positive integer, got {order!r}")
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"sampling rate must be a positive number of Hz, got {rate_hz!r}")
    if not (np.isfinite(cutoff_hz) and cutoff_hz > 0):
        raise ValueError(f"cut-off must be a positive number of Hz, got {cutoff_hz!r}")
    nyquist = rate_hz / 2
    if cutoff_hz >= nyquist:
        raise ValueError(
            f"cut-off {cutoff_hz:g} Hz is at or above the Nyquist frequency {nyquist:g} Hz of a "
            f"{rate_hz:g} Hz signal; lower filter.cutoff_hz or resample to a higher rate"
        )
    return signal.butter(int(order), cutoff_hz, btype="low", output="sos", fs=rate_hz)


def _default_padlen(sos: np.ndarray) -> int:
    # scipy.signal.sosfiltfilt's own default (3 * number of filter taps, less trailing zeros)
    zeros = min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * (2 * len(sos) + 1 - zeros)


def _filter_array(
    array: np.ndarray, sos: np.ndarray, zero_phase: bool, causal_initial: str
) -> np.ndarray:
    """Filter a float64 ``(T, C)`` array along axis 0; ``T >= 1``; returns a new contiguous array."""
    length = array.shape[0]
    if length < 2:
        return array.copy()
    if zero_phase:
        # The least-squares line of the segment is taken out and put back: a low-pass passes a
        # line unchanged, and without it the short pads of a short segment bend its ends. A
        # segment shorter than scipy's default pad length gets the longest pad it can take.
        steps = np.arange(length, dtype=np.float64)
        slope, intercept = np.polyfit(steps, array, 1)
        trend = intercept[None, :] + steps[:, None] * slope[None, :]
        padlen = min(_default_padlen(sos), length - 1)
        residual = signal.sosfiltfilt(sos, array - trend, axis=0, padtype="odd", padlen=padlen)
        return np.ascontiguousarray(residual + trend)
    if causal_initial == "zero":
        return signal.sosfilt(sos, array, axis=0)
    zi = signal.sosfilt_zi(sos)[:, :, None] * array[0][None, None, :]  # (sections, 2, C)
    filtered, _ = signal.sosfilt(sos, array, axis=0, zi=zi)
    return filtered


def _check_causal_initial(causal_initial: str) -> None:
    if causal_initial not in CAUSAL_INITIAL:
        raise ValueError(f"causal_initial must be one of {CAUSAL_INITIAL}, got {causal_initial!r}")


def lowpass(
    x: Tensor,
    rate_hz: float,
    cutoff_hz: float = 1.0,
    order: int = 6,
    zero_phase: bool = True,
    dim: int = -1,
    causal_initial: str = "steady",
) -> Tensor:
    """Butterworth low-pass of uniformly sampled signals along one axis.

    Args:
        x: ``(*, T)`` signals (any unit), time along ``dim``; must be finite (use
            :func:`lowpass_masked` for signals with gaps).
        rate_hz: sampling rate in Hz.
        cutoff_hz, order: Butterworth design (thesis: 1 Hz, 6).
        zero_phase: forward-backward (True, offline) or causal like ``lfilter`` (False).
        dim: the time axis.
        causal_initial: causal start, see :data:`CAUSAL_INITIAL`.

    Returns:
        Filtered signals, same shape, dtype and device as ``x``.
    """
    _check_causal_initial(causal_initial)
    sos = butterworth_sos(order, cutoff_hz, rate_hz)
    if x.dim() == 0:
        raise ValueError("x must have a time axis, got a scalar")
    if not torch.isfinite(x).all():
        raise ValueError("lowpass needs finite samples; use lowpass_masked for signals with gaps")
    moved = x.detach().movedim(dim, 0)
    shape = moved.shape
    array = moved.reshape(shape[0], -1).cpu().numpy().astype(np.float64)
    filtered = _filter_array(array, sos, zero_phase, causal_initial)
    out = torch.from_numpy(filtered).reshape(shape).movedim(0, dim)
    return out.to(dtype=x.dtype, device=x.device)


def valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges of the runs of True in a 1-D bool array."""
    valid = np.asarray(valid, dtype=bool)
    edges = np.diff(np.concatenate(([False], valid, [False])).astype(np.int8))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), stops.tolist()))


def lowpass_masked(
    x: Tensor,
    valid: Tensor,
    rate_hz: float,
    cutoff_hz: float = 1.0,
    order: int = 6,
    zero_phase: bool = True,
    causal_initial: str = "steady",
) -> Tensor:
    """Low-pass multi-channel signals with gaps, each valid run (segment) on its own.

    Filtering across a gap would smear whatever stands in for the missing samples into the good
    ones, so every contiguous run of valid samples is filtered separately; invalid samples come
    back as NaN.

    Args:
        x: ``(*, T, C)`` signals, time on the second-to-last axis, ``C`` channels (e.g. xyz).
        valid: ``(*, T)`` bool, True where the sample is real.
        rate_hz, cutoff_hz, order, zero_phase, causal_initial: as :func:`lowpass`.

    Returns:
        ``(*, T, C)`` filtered, NaN where ``valid`` is False; same dtype and device as ``x``.
    """
    _check_causal_initial(causal_initial)
    if x.dim() < 2:
        raise ValueError(f"x must have shape (*, T, C), got {tuple(x.shape)}")
    if valid.shape != x.shape[:-1]:
        raise ValueError(f"valid must have shape {tuple(x.shape[:-1])} (x without channels), got {tuple(valid.shape)}")
    sos = butterworth_sos(order, cutoff_hz, rate_hz)
    T, C = x.shape[-2], x.shape[-1]
    array = x.detach().reshape(-1, T, C).cpu().numpy().astype(np.float64)
    mask = valid.detach().reshape(-1, T).cpu().numpy() & np.isfinite(array).all(axis=-1)
    out = np.full_like(array, np.nan)
    for row in range(array.shape[0]):
        for start, stop in valid_runs(mask[row]):
            out[row, start:stop] = _filter_array(array[row, start:stop], sos, zero_phase, causal_initial)
    return torch.from_numpy(out).reshape(x.shape).to(dtype=x.dtype, device=x.device)


def smooth_quaternions(
    q: Tensor,
    valid: Tensor,
    rate_hz: float,
    cutoff_hz: float = 1.0,
    order: int = 6,
    zero_phase: bool = True,
    causal_initial: str = "steady",
) -> Tensor:
    """Low-pass a rotation trajectory on the rotation group.

    Signs are made continuous first (``q`` and ``-q`` are one rotation), then the four components
    of each valid run are filtered together and renormalised to unit length.

    Args:
        q: ``(*, T, 4)`` unit quaternions ``(w, x, y, z)``, time on the second-to-last axis.
        valid: ``(*, T)`` bool.
        rate_hz, cutoff_hz, order, zero_phase, causal_initial: as :func:`lowpass`.

    Returns:
        ``(*, T, 4)`` unit quaternions, sign-continuous, NaN where ``valid`` is False.
    """
    if q.dim() < 2 or q.shape[-1] != 4:
        raise ValueError(f"q must have shape (*, T, 4), got {tuple(q.shape)}")
    continuous = quaternion_sign_continuity(q, valid)
    filtered = lowpass_masked(continuous, valid, rate_hz, cutoff_hz, order, zero_phase, causal_initial)
    norm = torch.linalg.vector_norm(filtered, dim=-1, keepdim=True)
    return filtered / norm
