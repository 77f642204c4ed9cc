"""The evaluation's resampling rule in plain numpy / scipy: the reference that
``evaluate.align.resample_positions`` / ``resample_rotations`` (the project's one resampler,
``kernels/resample.py``, with never-bridge-a-gap) are checked against."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _plain_bracket(times: np.ndarray, valid: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Indices ``i0, i1`` of the samples around each query time, the weight of ``i1``, and whether
    both are valid and the query lies inside the sampled span."""
    i1 = np.searchsorted(times, query, side="left")
    i1 = np.clip(i1, 1, len(times) - 1) if len(times) > 1 else np.zeros_like(i1)
    i0 = np.maximum(i1 - 1, 0)
    span = times[i1] - times[i0]
    weight = np.where(span > 0, (query - times[i0]) / np.where(span > 0, span, 1), 0.0)
    inside = (query >= times[0]) & (query <= times[-1])
    ok = inside & valid[i0] & valid[i1]
    # A query exactly on a valid sample is valid even when the neighbour is not.
    exact0 = inside & np.isclose(weight, 0) & valid[i0]
    exact1 = inside & np.isclose(weight, 1) & valid[i1]
    weight = np.where(exact0 & ~ok, 0.0, np.where(exact1 & ~ok, 1.0, weight))
    return i0, i1, weight, ok | exact0 | exact1


def plain_resample_positions(times: np.ndarray, positions: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation that never bridges a gap.

    Args:
        times: ``(N,)`` seconds, increasing.
        positions: ``(N, D)``, NaN rows = missing.
        query: ``(M,)`` seconds.

    Returns:
        ``(M, D)`` values (NaN where a bracketing sample is missing or outside the span) and
        ``(M,)`` bool valid.
    """
    valid = np.isfinite(positions).all(axis=1)
    if len(times) == 0:
        return np.full((len(query), positions.shape[1]), np.nan), np.zeros(len(query), bool)
    i0, i1, w, ok = _plain_bracket(times, valid, query)
    out = positions[i0] * (1 - w)[:, None] + positions[i1] * w[:, None]
    # 0 * NaN of an exact hit on a valid sample beside a gap
    out = np.where((w == 0)[:, None], positions[i0], np.where((w == 1)[:, None], positions[i1], out))
    out[~ok] = np.nan
    return out, ok


def plain_resample_rotations(times: np.ndarray, rotations: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slerp (scipy) between bracketing valid samples, never across a gap.

    Args:
        times: ``(N,)`` s; rotations: ``(N, 3, 3)``, NaN = missing; query: ``(M,)`` s.

    Returns:
        ``(M, 3, 3)`` (NaN where not valid) and ``(M,)`` bool valid.
    """
    valid = np.isfinite(rotations).all(axis=(1, 2))
    out = np.full((len(query), 3, 3), np.nan)
    if valid.sum() < 1:
        return out, np.zeros(len(query), bool)
    i0, i1, w, ok = _plain_bracket(times, valid, query)
    if ok.any():
        safe = np.where(valid[:, None, None], rotations, np.eye(3))
        r0 = Rotation.from_matrix(safe[i0[ok]])
        r1 = Rotation.from_matrix(safe[i1[ok]])
        delta = (r0.inv() * r1).as_rotvec()
        out[ok] = (r0 * Rotation.from_rotvec(delta * w[ok, None])).as_matrix()
    return out, ok
