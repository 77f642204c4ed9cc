"""Clock and frame alignment of an estimated trajectory with ground truth.

Clock: Vicon and the camera are not synchronised. Convention: ``offset`` is the time to add to
our clock to read the ground truth, ``t_truth = t_ours + offset``. Two estimators:

- :func:`estimate_time_offset_by_registration` (default): every offset on a fine grid is scored
  by how well ONE rigid transform maps all our 3D positions (both hands, all axes) onto the truth
  at that offset. Inspection movements are near-periodic, so the speed profiles repeat every
  period; the positions under a single rigid transform do not (sway, drift, the other hand).
  Where the truth has an orientation, its position marker is modelled as a point on the hand a
  constant lever from the joint we track (a marker on the skin of the back of the hand); the best
  candidate is refined on a finer grid of the same cost.
- :func:`estimate_time_offset`: the lag that maximises the normalised cross-correlation of the
  two speed profiles (speed does not depend on the frame either trajectory is expressed in).
  Reliable on long recordings of non-periodic movement, ambiguous by a period otherwise.

Frame: a similarity (Umeyama 1991; rotation by scipy's Kabsch ``Rotation.align_vectors``)
mapping our camera-frame points onto the Vicon frame, ``p_vicon = s R p_cam + t``, with
``s = 1`` unless scale is estimated. A scale different from 1 is a finding about the depth
calibration. A known camera-to-Vicon transform can be given instead.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from scipy.ndimage import uniform_filter1d
from scipy.optimize import minimize_scalar
from scipy.signal import correlate, correlation_lags
from scipy.spatial.transform import Rotation

from handtraj.kernels import resample
from handtraj.kernels.orientation import quaternion_to_rotation, rotation_to_quaternion


# ---------------------------------------------------------------------------- resampling
# The project's one resampler (kernels/resample.py) with the evaluation's rule: an output between
# two samples is valid only when both are valid (a missing sample is a gap; nothing is bridged).
def resample_positions(times: np.ndarray, positions: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation that never bridges a gap.

    Args:
        times: ``(N,)`` seconds, strictly increasing.
        positions: ``(N, D)``, NaN rows = missing.
        query: ``(M,)`` seconds.

    Returns:
        ``(M, D)`` values (NaN where a bracketing sample is missing or outside the span) and
        ``(M,)`` bool valid.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if len(times) == 0:
        return np.full((len(query), positions.shape[1]), np.nan), np.zeros(len(query), bool)
    values, ok, bridged = resample.resample_positions(
        torch.from_numpy(np.asarray(times, dtype=np.float64)), torch.from_numpy(positions),
        torch.from_numpy(np.isfinite(positions).all(axis=1)), torch.from_numpy(np.asarray(query, dtype=np.float64)),
        max_gap_s=math.inf)
    ok = (ok & ~bridged).numpy()
    values = values.numpy()
    values[~ok] = np.nan
    return values, ok


def resample_rotations(times: np.ndarray, rotations: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slerp between bracketing valid samples, never across a gap.

    Args:
        times: ``(N,)`` s, strictly increasing; rotations: ``(N, 3, 3)``, NaN = missing; query: ``(M,)`` s.

    Returns:
        ``(M, 3, 3)`` (NaN where not valid) and ``(M,)`` bool valid.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    valid = np.isfinite(rotations).all(axis=(1, 2))
    if not valid.any():
        return np.full((len(query), 3, 3), np.nan), np.zeros(len(query), bool)
    safe = torch.from_numpy(np.where(valid[:, None, None], rotations, np.eye(3)))
    quaternions, ok, bridged = resample.resample_rotations(
        torch.from_numpy(np.asarray(times, dtype=np.float64)), rotation_to_quaternion(safe), torch.from_numpy(valid),
        torch.from_numpy(np.asarray(query, dtype=np.float64)), max_gap_s=math.inf)
    ok = ok & ~bridged
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    out = quaternion_to_rotation(torch.where(ok[:, None], quaternions, identity))
    out[~ok] = math.nan
    return out.numpy(), ok.numpy()


def continuous_quaternions(rotations: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations (NaN = missing) to ``(N, 4)`` unit quaternions ``x y z w`` (scipy
    order), each on the hemisphere of the previous valid one, so that linear interpolation between
    neighbours is a normalised lerp (nlerp) of the short way round; NaN rows stay NaN."""
    out = np.full((len(rotations), 4), np.nan)
    valid = np.isfinite(rotations).all(axis=(1, 2))
    if valid.any():
        q = Rotation.from_matrix(rotations[valid]).as_quat()
        flips = np.concatenate([[False], np.einsum("ij,ij->i", q[1:], q[:-1]) < 0])
        q *= np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)[:, None]
        out[valid] = q
    return out


def resample_rotations_nlerp(times: np.ndarray, quaternions: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations at ``query`` by nlerp between bracketing valid samples (never across a gap).

    Within one sample interval of a densely sampled truth (60 Hz) nlerp and slerp differ by far
    less than a marker's noise, and nlerp is a few array operations for every candidate offset
    (scipy's slerp is ~100x slower on the 10^6 queries of a search).

    Args:
        times: ``(N,)`` s; quaternions: ``(N, 4)`` from :func:`continuous_quaternions`; query: ``(M,)`` s.

    Returns:
        ``(M, 3, 3)`` rotation matrices (NaN where not valid) and ``(M,)`` bool valid.
    """
    q, ok = resample_positions(times, quaternions, query)
    out = np.full((len(query), 3, 3), np.nan)
    if ok.any():
        out[ok] = Rotation.from_quat(q[ok]).as_matrix()  # from_quat normalises
    return out, ok


# ---------------------------------------------------------------------------- clock
@dataclass
class OffsetEstimate:
    """Result of :func:`estimate_time_offset`.

    Attributes:
        offset_s: ``t_truth = t_ours + offset_s`` at the best score.
        correlation: the pooled correlation there (-1..1).
        lags_s: ``(L,)`` candidate offsets tried; scores: ``(L,)`` their pooled correlation
            (NaN where the overlap was too short).
    """

    offset_s: float
    correlation: float
    lags_s: np.ndarray
    scores: np.ndarray

    def candidates(self, count: int) -> list[float]:
        """The ``count`` best local maxima of the score (sub-sample refined), best first."""
        s = np.where(np.isfinite(self.scores), self.scores, -np.inf)
        peaks = [i for i in range(len(s)) if np.isfinite(s[i]) and (i == 0 or s[i] >= s[i - 1])
                 and (i == len(s) - 1 or s[i] >= s[i + 1])]
        peaks.sort(key=lambda i: -s[i])
        return [_parabolic(self.lags_s, s, i) for i in peaks[:count]]


def _parabolic(lags: np.ndarray, scores: np.ndarray, best: int) -> float:
    """Sub-sample peak position from a parabola through the peak and its neighbours."""
    offset = float(lags[best])
    if 0 < best < len(scores) - 1 and np.isfinite(scores[best - 1]) and np.isfinite(scores[best + 1]):
        y0, y1, y2 = scores[best - 1], scores[best], scores[best + 1]
        curvature = y0 - 2 * y1 + y2
        if curvature < 0:
            offset += 0.5 * (y0 - y2) / curvature * float(lags[1] - lags[0])
    return offset


def speed_profile(times: np.ndarray, positions: np.ndarray, grid: np.ndarray, smoothing_s: float = 0.0) -> np.ndarray:
    """``(G,)`` speed (m/s, NaN in gaps) of a trajectory on a uniform time ``grid``.

    ``smoothing_s``: width of a moving average over the speed (NaN-aware), which takes the
    marker jitter out before correlating (differentiation amplifies it).
    """
    on_grid, ok = resample_positions(times, positions, grid)
    dt = grid[1] - grid[0]
    velocity = np.gradient(on_grid, dt, axis=0)
    speed = np.linalg.norm(velocity, axis=1)
    finite = np.isfinite(speed)
    width = int(round(smoothing_s / dt))
    if width > 1 and finite.any():
        total = uniform_filter1d(np.where(finite, speed, 0.0), width, mode="constant")
        count = uniform_filter1d(finite.astype(float), width, mode="constant")
        speed = np.where(count > 0, total / np.maximum(count, 1e-12), np.nan)
    return np.where(finite, speed, np.nan)


def masked_correlation(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pearson correlation of ``a[n + k]`` with ``b[n]`` over the samples both have, for every lag ``k``.

    Masked normalised cross-correlation (Padfield 2012): every sum over the overlap is one FFT
    correlation of values or masks, so NaN gaps and partial overlaps are handled exactly.

    Args:
        a: ``(A,)``, b: ``(B,)``; NaN = missing.

    Returns:
        ``lags`` ``(A + B - 1,)`` ints, ``rho`` (NaN where the overlap has no variance) and
        ``count`` (samples in the overlap).
    """
    ma, mb = np.isfinite(a), np.isfinite(b)
    a0, b0 = np.where(ma, a, 0.0), np.where(mb, b, 0.0)
    fa, fb = ma.astype(float), mb.astype(float)

    def xc(x, y):
        return correlate(x, y, mode="full", method="fft")

    n = np.round(xc(fa, fb))
    sa, sb = xc(a0, fb), xc(fa, b0)
    sab, saa, sbb = xc(a0, b0), xc(a0 * a0, fb), xc(fa, b0 * b0)
    safe = np.maximum(n, 1)
    covariance = sab - sa * sb / safe
    variance = (saa - sa * sa / safe) * (sbb - sb * sb / safe)
    ok = (n >= 3) & (variance > 1e-12 * np.maximum(saa * sbb, 1e-300))
    rho = np.where(ok, covariance / np.sqrt(np.where(ok, variance, 1.0)), np.nan)
    return correlation_lags(len(a), len(b), mode="full"), np.clip(rho, -1, 1), n


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of the finite values scaled to 0..1 (NaN stays NaN): a correlation of ranks ignores
    how far a spike goes, only that it is high."""
    out = np.full(x.shape, np.nan)
    finite = np.isfinite(x)
    if finite.sum() > 1:
        order = np.argsort(np.argsort(x[finite], kind="stable"), kind="stable")
        out[finite] = order / (finite.sum() - 1)
    return out


def estimate_time_offset(pairs: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], rate_hz: float,
                         max_offset_s: float, min_overlap: float = 0.5, smoothing_s: float = 0.1,
                         ranks: bool = True) -> OffsetEstimate:
    """Time offset between our trajectories and the truth by cross-correlating speed profiles.

    Args:
        pairs: ``(t_ours (N,), p_ours (N, 3), t_truth (M,), p_truth (M, 3))`` per tracked point
            (e.g. both hands: one camera, one clock, so their correlations are pooled). Any frame,
            any common unit up to a scale; NaN = missing.
        rate_hz: rate of the common grid the speeds are compared on.
        max_offset_s: search range ``[-max_offset_s, max_offset_s]`` around the offset that lines
            up the starts of both recordings.
        min_overlap: a lag needs this fraction of the shorter speed profile's valid samples in
            the overlap.
        smoothing_s: moving-average width over the speeds (see :func:`speed_profile`).
        ranks: correlate the speeds' ranks (Spearman) rather than their values, so a few
            outlier jumps in our trajectory (depth from the background) cannot dominate.

    Each pair's correlation is weighted by the overlap and by the spread of its ground-truth
    speed, so a hand that holds still (thesis "1H" movements) adds little but its noise.

    Returns:
        :class:`OffsetEstimate`, sub-sample by a parabola through the peak and its neighbours.
    """
    if not pairs:
        raise ValueError("estimate_time_offset needs at least one trajectory pair")
    dt = 1.0 / rate_hz
    pooled: dict[int, list[float]] = {}
    base = None
    for t_ours, p_ours, t_truth, p_truth in pairs:
        grid_ours = np.arange(t_ours[0], t_ours[-1] + dt / 2, dt)
        grid_truth = np.arange(t_truth[0], t_truth[-1] + dt / 2, dt)
        s_ours = speed_profile(t_ours, p_ours, grid_ours, smoothing_s)
        s_truth = speed_profile(t_truth, p_truth, grid_truth, smoothing_s)
        valid_ours, valid_truth = int(np.isfinite(s_ours).sum()), int(np.isfinite(s_truth).sum())
        if valid_ours < 3 or valid_truth < 3:
            continue
        weight = float(np.nanstd(s_truth))
        if ranks:
            s_ours, s_truth = _ranks(s_ours), _ranks(s_truth)
        k, rho, n = masked_correlation(s_truth, s_ours)
        start = grid_truth[0] - grid_ours[0]
        base = start if base is None else base
        shift = int(round((start - base) / dt))
        enough = n >= min_overlap * min(valid_ours, valid_truth)
        for lag, r, count, ok in zip(k + shift, rho, n, enough):
            entry = pooled.setdefault(int(lag), [0.0, 0.0])
            if ok and np.isfinite(r):
                entry[0] += weight * count * r
                entry[1] += weight * count
    if base is None:
        raise ValueError("not enough valid samples to estimate the time offset")
    lags = np.array(sorted(pooled))
    sums = np.array([pooled[int(lag)] for lag in lags])
    offsets = base + lags * dt
    window = np.abs(offsets - base) <= max_offset_s + 1e-9
    scores = np.where(window & (sums[:, 1] > 0), sums[:, 0] / np.maximum(sums[:, 1], 1e-300), np.nan)
    if not np.isfinite(scores).any():
        raise ValueError("no lag within the search range overlaps enough; raise max_offset_s or pass --time-offset")
    offsets, scores = offsets[window], scores[window]
    best = int(np.nanargmax(scores))
    return OffsetEstimate(_parabolic(offsets, scores, best), float(scores[best]), offsets, scores)


@dataclass
class RegisteredOffsetEstimate:
    """Result of :func:`estimate_time_offset_by_registration`.

    Attributes:
        offset_s: ``t_truth = t_ours + offset_s`` at the best (smallest) score, refined below the
            candidate spacing (finer grid of the same cost, then a parabola).
        score: the score there: trimmed RMS residual of the rigid registration divided by the RMS
            spread of the truth it pairs (the fraction of the movement left unexplained), or in
            metres when not normalised.
        lags_s: ``(L,)`` candidate offsets tried; scores: ``(L,)`` their score (NaN where too few
            samples overlap); pairs: ``(L,)`` paired samples at each.
    """

    offset_s: float
    score: float
    lags_s: np.ndarray
    scores: np.ndarray
    pairs: np.ndarray

    def candidates(self, count: int, separation_s: float = 0.5) -> list[tuple[float, float]]:
        """The ``count`` best local minima ``(offset_s, score)``, best first. Minima closer
        than ``separation_s`` to a better one are wiggles of the same basin (noise on a slow
        movement), not another candidate (scipy.signal.find_peaks ``distance``)."""
        from scipy.signal import find_peaks

        finite = np.isfinite(self.scores)
        if not finite.any():
            return []
        step = float(self.lags_s[1] - self.lags_s[0]) if len(self.lags_s) > 1 else 1.0
        worst = float(np.nanmax(self.scores))
        score = -np.where(finite, self.scores, worst + 1.0)
        padded = np.concatenate([[-np.inf], score, [-np.inf]])  # minima at the range ends count too
        peaks, _ = find_peaks(padded, distance=max(1, int(round(separation_s / step))))
        peaks = [p - 1 for p in peaks if finite[p - 1]]
        peaks.sort(key=lambda i: self.scores[i])
        return [(float(self.lags_s[i]), float(self.scores[i])) for i in peaks[:count]]

    def interval(self, tolerance: float) -> tuple[float, float]:
        """The contiguous offsets around the best whose score is within ``tolerance`` (a fraction)
        of the best: how sharply the data pin the offset down (a slow movement against a noisy
        trajectory gives a wide, flat basin)."""
        best = int(np.nanargmin(self.scores))
        good = np.isfinite(self.scores) & (self.scores <= self.scores[best] * (1.0 + tolerance))
        left, right = np.flatnonzero(~good[:best]), np.flatnonzero(~good[best:])
        lo = int(left[-1]) + 1 if len(left) else 0
        hi = best + int(right[0]) - 1 if len(right) else len(good) - 1
        return float(self.lags_s[lo]), float(self.lags_s[hi])

    def margin(self, separation_s: float = 0.5) -> float:
        """Relative gap between the best and the second-best candidate,
        ``1 - best / second`` (0: equally good, 1: only one fits; 1 when there is no second)."""
        best = self.candidates(2, separation_s)
        if len(best) < 2 or not best[1][1] > 0:
            return 1.0
        return 1.0 - best[0][1] / best[1][1]


#: alternations of a standalone lever fit from zero levers (the levers are small against the movement)
LEVER_ITERATIONS = 4


def _weighted_sum(weight: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``(C, K)`` sums ``sum_n weight[c, n] values[c, n, :]`` of ``(C, N)`` weights and ``(C, N, K)``
    values (a batched matrix product: far faster than the equivalent einsum)."""
    return (weight[:, None, :] @ values)[:, 0]


def _weighted_kabsch(source: np.ndarray, target: np.ndarray, weight: np.ndarray,
                     with_scale: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid fit ``target ~ R source + t`` per candidate (Kabsch), or the
    similarity ``target ~ s R source + t`` (Umeyama) with ``with_scale``.

    Args:
        source: ``(N, 3)``; target: ``(C, N, 3)`` (finite where weighted); weight: ``(C, N)`` >= 0.

    Returns:
        ``s R`` ``(C, 3, 3)`` (proper rotations times the scale) and ``t`` ``(C, 3)`` (target units).
    """
    safe = np.maximum(weight.sum(axis=1), 1e-300)[:, None]
    target = np.where(weight[..., None] > 0, target, 0.0)
    mu_s = weight @ source / safe  # (C, 3)
    mu_t = _weighted_sum(weight, target) / safe
    xs = source[None] - mu_s[:, None]  # (C, N, 3)
    xt = target - mu_t[:, None]
    H = np.swapaxes(xs * weight[..., None], 1, 2) @ xt  # sum w xs^T xt
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    sign = np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))
    V[:, :, 2] *= np.where(sign == 0, 1.0, sign)[:, None]  # proper rotation (no reflection)
    R = V @ np.swapaxes(U, 1, 2)  # xt ~ R xs
    if with_scale:  # Umeyama: s = sum w xt . R xs / sum w |xs|^2
        spread = np.maximum((weight[..., None] * xs * xs).sum(axis=(1, 2)), 1e-300)
        R = R * ((xt * weight[..., None] * (xs @ np.swapaxes(R, 1, 2))).sum(axis=(1, 2)) / spread)[:, None, None]
    return R, mu_t - (R @ mu_s[..., None])[..., 0]


def _solve_translation_and_levers(residual_target: np.ndarray, frames: np.ndarray, has_lever: np.ndarray,
                                  groups: np.ndarray, count: int, weight: np.ndarray,
                                  ridge: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``y_n ~ t + Q_n d_g(n)`` for ``t`` and one lever ``d_g`` per group, per candidate,
    with a ridge ``ridge |d_g|^2`` (a zero-mean Gaussian prior on the levers).

    Args:
        residual_target: ``(C, N, 3)`` ``y = target - R source``; frames: ``(C, N, 3, 3)`` ``Q``
            (rotations; all zero for a sample without a lever); has_lever: ``(C, N)`` bool, which
            are not zero; groups: ``(N,)`` ints < count; weight: ``(C, N)``; ridge: ``(C,)``.

    Returns:
        ``t`` ``(C, 3)`` and ``d`` ``(C, count, 3)``.
    """
    C = residual_target.shape[0]
    size = 3 + 3 * count
    A = np.zeros((C, size, size))
    b = np.zeros((C, size))
    eye = np.eye(3)
    A[:, :3, :3] = weight.sum(axis=1)[:, None, None] * eye
    y = np.where(weight[..., None] > 0, residual_target, 0.0)
    b[:, :3] = _weighted_sum(weight, y)
    qty = (np.swapaxes(frames, 2, 3) @ y[..., None])[..., 0]  # (C, N, 3): Q^T y
    for g in range(count):
        w = np.where(groups[None] == g, weight, 0.0)
        block = slice(3 + 3 * g, 6 + 3 * g)
        S = _weighted_sum(w, frames.reshape(*frames.shape[:2], 9)).reshape(-1, 3, 3)  # sum w Q
        A[:, :3, block] = S
        A[:, block, :3] = np.swapaxes(S, 1, 2)
        A[:, block, block] = ((w * has_lever).sum(axis=1) + ridge)[:, None, None] * eye  # Q^T Q = I or 0
        b[:, block] = _weighted_sum(w, qty)  # sum w Q^T y
    x = np.linalg.solve(A + 1e-12 * np.eye(size), b[..., None])[..., 0]
    return x[:, :3], x[:, 3:].reshape(C, count, 3)


def batched_rigid_residuals(source: np.ndarray, target: np.ndarray, weight: np.ndarray, frames: np.ndarray | None = None,
                            groups: np.ndarray | None = None, lever_prior_m: float = 0.03,
                            iterations: int = LEVER_ITERATIONS, with_scale: bool = False) -> np.ndarray:
    """Residuals of the weighted least-squares rigid fit ``target ~ R source + t`` (Kabsch),
    one fit per candidate, all candidates at once.

    With ``frames`` (the truth's body-to-world rotations at each pair) the target is a marker
    fixed to the body a constant lever ``d`` away from the point our trajectory tracks:
    ``target_n ~ R source_n + t + Q_n d_g(n)``, one ``d`` (body frame) per group (hand). A Vicon
    marker sits on the skin of the back of the hand (thesis Figure 57), 1-3 cm from the joint
    centre we estimate; unmodelled, that lever turns every rotation of the hand into a position
    difference the rigid fit can partly absorb by shifting the clock. Solved by alternating
    Kabsch (levers fixed) with a linear solve of ``t`` and the levers (rotation fixed), under a
    zero-mean Gaussian prior of standard deviation ``lever_prior_m`` on each lever component
    (MAP: ridge ``sigma_residual^2 / lever_prior_m^2``), so a hand that hardly turns keeps its
    lever near 0 instead of using it as a free per-hand translation.

    Args:
        source: ``(N, 3)`` points shared by every candidate (e.g. our positions, camera frame).
        target: ``(C, N, 3)`` their partners under each of ``C`` candidates (finite where weighted).
        weight: ``(C, N)`` >= 0 (0 = not paired).
        frames: ``(C, N, 3, 3)`` rotations (finite where weighted) or None (no lever).
        groups: ``(N,)`` ints: the lever each sample uses (None: one lever).
        lever_prior_m: prior standard deviation of a lever component (target units).
        iterations: alternations (a few suffice: the levers are small against the movement).
        with_scale: fit a similarity (Umeyama scale) instead of a rigid transform.

    Returns:
        ``(C, N)`` distances ``|R_c source_n + t_c (+ Q_cn d_c) - target_cn|`` (target units), NaN
        where the candidate has fewer than 3 weighted pairs.
    """
    target, frames = _finite(target, frames)
    return _fit_residuals(source, target, weight, frames, groups, lever_prior_m, iterations, with_scale)[0]


def _finite(target: np.ndarray, frames: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Unpaired entries (NaN) to 0: every paired sample then gets its true residual, weighted or
    not (the trimming picks the kept pairs from them), and a missing orientation is no lever."""
    return np.nan_to_num(target), None if frames is None else np.nan_to_num(frames)


def _fit_residuals(source: np.ndarray, target: np.ndarray, weight: np.ndarray, frames: np.ndarray | None,
                   groups: np.ndarray | None, lever_prior_m: float, iterations: int, with_scale: bool,
                   levers: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`batched_rigid_residuals` on finite ``target`` and ``frames`` (:func:`_finite`), started
    from ``levers`` ``(C, G, 3)`` (None: zero); also returns the levers it ends with (None without
    ``frames``)."""
    total = weight.sum(axis=1)
    if frames is None:
        R, t = _weighted_kabsch(source, target, weight, with_scale)
        residual = np.linalg.norm(source @ np.swapaxes(R, 1, 2) + t[:, None] - target, axis=2)
        return np.where((total >= 3)[:, None], residual, np.nan), None
    groups = np.zeros(len(source), dtype=int) if groups is None else np.asarray(groups)
    count = int(groups.max()) + 1 if len(groups) else 1
    has_lever = frames[..., 0, 0] ** 2 + frames[..., 1, 0] ** 2 + frames[..., 2, 0] ** 2 > 0.5  # unit columns or 0
    safe = np.maximum(total, 1e-300)
    levers = np.zeros((len(target), count, 3)) if levers is None else levers
    lever_points = (frames @ levers[:, groups][..., None])[..., 0]  # Q d
    R, t = _weighted_kabsch(source, target - lever_points, weight, with_scale)
    fitted = source @ np.swapaxes(R, 1, 2) + t[:, None] + lever_points
    for _ in range(iterations):
        sigma2 = (weight * ((fitted - target) ** 2).sum(axis=2)).sum(axis=1) / (3 * safe)
        rotated = source @ np.swapaxes(R, 1, 2)
        t, levers = _solve_translation_and_levers(target - rotated, frames, has_lever, groups, count, weight,
                                                  sigma2 / lever_prior_m ** 2)
        lever_points = (frames @ levers[:, groups][..., None])[..., 0]
        R, t = _weighted_kabsch(source, target - lever_points, weight, with_scale)
        fitted = source @ np.swapaxes(R, 1, 2) + t[:, None] + lever_points
    residual = np.linalg.norm(fitted - target, axis=2)
    return np.where((total >= 3)[:, None], residual, np.nan), levers


def trimmed_rigid_residual(source: np.ndarray, target: np.ndarray, paired: np.ndarray, keep: int,
                           iterations: int = 3, frames: np.ndarray | None = None, groups: np.ndarray | None = None,
                           lever_prior_m: float = 0.03, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Least-trimmed-squares rigid fit per candidate: the RMS residual of the ``keep`` pairs that
    fit best, and the RMS spread of those targets.

    Fits on all pairs, then ``iterations`` times refits on the ``keep`` pairs with the smallest
    residuals. ``keep`` is the same count for every candidate, so every candidate explains the
    same number of our samples: one that pairs fewer than ``keep`` cannot be scored (a short
    overlap cannot win by leaving the hard part out), and gross errors of our trajectory (depth
    read on the background) neither tilt the fit nor dominate the score.

    Args:
        source: ``(N, 3)``; target: ``(C, N, 3)``; paired: ``(C, N)`` bool; keep: 3..N.
        frames, groups, lever_prior_m, with_scale: the marker lever model and the similarity of
            :func:`batched_rigid_residuals`.

    Returns:
        ``(C,)`` RMS residual over the kept pairs and ``(C,)`` RMS distance of the kept targets
        from their mean (target units); NaN where fewer than ``keep`` are paired.
    """
    keep = int(min(max(keep, 3), source.shape[0]))
    enough = paired.sum(axis=1) >= keep
    weight = paired.astype(float)
    target_finite, frames = _finite(target, frames)
    model = (frames, groups, lever_prior_m)
    # one lever alternation per fit, each refit starting from the last levers: the trimming and
    # the lever fit converge together, so more alternations per fit only cost time
    residual, levers = _fit_residuals(source, target_finite, weight, *model, 1, with_scale)
    for _ in range(iterations):
        masked = np.where(paired & np.isfinite(residual), residual, np.inf)
        threshold = np.partition(masked, keep - 1, axis=1)[:, keep - 1]
        weight = (paired & (masked <= threshold[:, None])).astype(float)
        residual, levers = _fit_residuals(source, target_finite, weight, *model, 1, with_scale, levers)
    kept = np.maximum(weight.sum(axis=1), 1.0)
    y = np.where(weight[..., None] > 0, target, 0.0)
    mean = np.einsum("cn,cnk->ck", weight, y) / kept[:, None]
    spread = np.sqrt(np.einsum("cn,cn->c", weight, ((y - mean[:, None]) ** 2).sum(axis=2)) / kept)
    rms = np.sqrt(np.einsum("cn,cn->c", weight, np.nan_to_num(residual) ** 2) / kept)
    return np.where(enough, rms, np.nan), np.where(enough, spread, np.nan)


def estimate_time_offset_by_registration(
        pairs: Sequence[tuple], rate_hz: float, max_offset_s: float,
        keep: float = 0.8, max_samples: int = 400, normalise: bool = True,
        chunk: int = 128, lever: bool = True, lever_prior_m: float = 0.03,
        refine_step_s: float | None = 0.002, with_scale: bool = False) -> RegisteredOffsetEstimate:
    """Time offset that lets one rigid transform map our 3D positions onto the truth best.

    Every offset on a grid of ``1 / rate_hz`` over ``[-max_offset_s, max_offset_s]`` around lining
    up both recordings' starts is scored by the trimmed RMS residual of a rigid (Kabsch)
    registration of all points jointly (:func:`trimmed_rigid_residual`). Speed profiles are
    rotation invariant, so near-periodic movements give them near-equal peaks a period apart;
    positions are not: a wrong offset leaves the non-repeating part of the movement (sway, drift,
    the other hand's phase, every axis separately) unexplained by a single rigid transform.

    Where the truth has an orientation, its position marker is modelled as a point fixed to the
    hand a constant lever away from the joint our trajectory tracks (:func:`batched_rigid_residuals`):
    without it, the marker's extra motion whenever the hand turns is a residual the fit trades
    against the clock (on the simulated benchmark the minimum moved by 30-450 ms).

    The best grid candidate is then refined on a grid of ``refine_step_s`` over one coarse step
    either side, scored the same way (the truth interpolated in continuous time), with a
    parabola through the finest minimum.

    Args:
        pairs: ``(t_ours (N,), p_ours (N, 3), t_truth (M,), p_truth (M, 3)[, R_truth (M, 3, 3) | None])``
            per tracked point, one camera and one truth frame for all; metres; NaN = missing.
            ``R_truth``: the truth's body-to-world rotations for the lever model.
        rate_hz: coarse candidate spacing ``1 / rate_hz``.
        max_offset_s: search half-range (s).
        keep: a candidate must pair this fraction of our scored samples with truth and is scored
            on that many best-fitting pairs (:func:`trimmed_rigid_residual`).
        max_samples: our valid samples per point used for scoring (evenly spread; the cost is
            candidates x samples).
        normalise: divide the residual by the RMS spread of the truth positions it pairs (a
            fraction of the movement left unexplained, like 1 - correlation): an offset that pairs
            a quiet stretch of the truth cannot win by there being little to explain.
        chunk: candidates scored at once (bounds the memory: chunk x samples x 3 floats).
        lever: model the marker lever where ``R_truth`` is given.
        lever_prior_m: prior standard deviation of each lever component (m).
        refine_step_s: spacing of the sub-sample refinement (None: parabola on the coarse grid).
        with_scale: score by a similarity (the frame registration estimates a scale too).

    Returns:
        :class:`RegisteredOffsetEstimate` (``lags_s`` / ``scores``: the coarse grid).

    Raises:
        ValueError: no pairs, too few valid samples, or no candidate with enough overlap.
    """
    if not pairs:
        raise ValueError("estimate_time_offset_by_registration needs at least one trajectory pair")
    sources, times, truths, groups = [], [], [], []
    use_lever = False
    for group, pair in enumerate(pairs):
        t_ours, p_ours, t_truth, p_truth = pair[:4]
        rotations = pair[4] if len(pair) > 4 and lever else None
        ok = np.isfinite(p_ours).all(axis=1)
        index = np.flatnonzero(ok)
        if len(index) > max_samples:
            index = index[np.round(np.linspace(0, len(index) - 1, max_samples)).astype(int)]
        sources.append(p_ours[index])
        times.append(t_ours[index])
        quaternions = continuous_quaternions(rotations) if rotations is not None else None
        use_lever |= quaternions is not None
        truths.append((t_truth, p_truth, quaternions))
        groups.append(np.full(len(index), group))
    source, group_of = np.concatenate(sources), np.concatenate(groups)
    if len(source) < 3:
        raise ValueError("not enough valid samples to estimate the time offset")
    keep_count = int(np.ceil(keep * len(source)))

    def score(lags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(L,)`` scores and paired counts of candidate offsets, ``chunk`` at a time."""
        scores, counts = np.full(len(lags), np.nan), np.zeros(len(lags), dtype=int)
        for start in range(0, len(lags), chunk):
            block = lags[start:start + chunk]
            targets, paired, frames = [], [], []
            for t_src, (t_truth, p_truth, quaternions) in zip(times, truths):
                query = (t_src[None, :] + block[:, None]).ravel()
                values, ok = resample_positions(t_truth, p_truth, query)
                shape = (len(block), len(t_src))
                if use_lever:
                    if quaternions is not None:
                        # where the truth's orientation is missing the sample stays paired, without
                        # its lever (NaN -> 0 in the fit): a gappy segment must not cost positions
                        R, _ = resample_rotations_nlerp(t_truth, quaternions, query)
                    else:
                        R = np.zeros((len(query), 3, 3))  # no lever for this point
                    frames.append(R.reshape(*shape, 3, 3))
                targets.append(values.reshape(*shape, 3))
                paired.append(ok.reshape(shape))
            target, ok = np.concatenate(targets, axis=1), np.concatenate(paired, axis=1)
            counts[start:start + chunk] = ok.sum(axis=1)
            rms, spread = trimmed_rigid_residual(source, target, ok, keep_count,
                                                 frames=np.concatenate(frames, axis=1) if use_lever else None,
                                                 groups=group_of, lever_prior_m=lever_prior_m,
                                                 with_scale=with_scale)
            with np.errstate(all="ignore"):
                scores[start:start + chunk] = np.where(spread > 0, rms / spread, np.nan) if normalise else rms
        return scores, counts

    base = min(t[0] for t, _, _ in truths) - min(pair[0][0] for pair in pairs)
    dt = 1.0 / rate_hz
    steps = int(np.floor(max_offset_s / dt + 1e-9))
    lags = base + np.arange(-steps, steps + 1) * dt
    scores, counts = score(lags)
    if not np.isfinite(scores).any():
        raise ValueError("no offset within the search range overlaps enough; raise max_offset_s or pass --time-offset")
    best = int(np.nanargmin(scores))
    offset = _parabolic(lags, -scores, best)
    best_score = float(scores[best])
    if refine_step_s is not None and refine_step_s < dt:
        half = int(np.ceil(dt / refine_step_s))
        fine = lags[best] + np.arange(-half, half + 1) * refine_step_s
        fine_scores, _ = score(fine)
        if np.isfinite(fine_scores).any():
            finest = int(np.nanargmin(fine_scores))
            offset, best_score = _parabolic(fine, -fine_scores, finest), float(fine_scores[finest])
    return RegisteredOffsetEstimate(offset, best_score, lags, scores, counts)


# ---------------------------------------------------------------------------- frame
@dataclass(frozen=True)
class SimilarityTransform:
    """``p_target = scale * rotation @ p_source + translation``.

    Attributes:
        rotation: ``(3, 3)``; translation: ``(3,)`` target units; scale: unit-free.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float = 1.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``(*, 3)`` source points to target."""
        return self.scale * points @ self.rotation.T + self.translation

    def apply_rotation(self, rotations: np.ndarray) -> np.ndarray:
        """``(*, 3, 3)`` body-to-source rotations to body-to-target."""
        return self.rotation @ rotations

    def inverse(self) -> "SimilarityTransform":
        r_inv = self.rotation.T
        return SimilarityTransform(r_inv, -(r_inv @ self.translation) / self.scale, 1.0 / self.scale)

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` homogeneous matrix."""
        out = np.eye(4)
        out[:3, :3] = self.scale * self.rotation
        out[:3, 3] = self.translation
        return out

    def as_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "translation_m": self.translation.tolist(), "scale": self.scale,
                "rotation_angle_deg": float(np.degrees(Rotation.from_matrix(self.rotation).magnitude()))}


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> SimilarityTransform:
    """Least-squares similarity ``target ~ s R source + t`` (Umeyama 1991).

    Args:
        source, target: ``(N, 3)`` corresponding points, N >= 3 not collinear.
        with_scale: estimate ``s``; otherwise ``s = 1`` (Kabsch).

    Returns:
        :class:`SimilarityTransform`. The rotation is scipy's Kabsch solution on the centred
        points (proper rotation, det +1); Umeyama's scale is ``sum(y_i . R x_i) / sum(|x_i|^2)``.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"source and target must both be (N, 3), got {source.shape} and {target.shape}")
    if len(source) < 3:
        raise ValueError(f"need at least 3 point pairs to align frames, got {len(source)}")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    if np.linalg.matrix_rank(xs, tol=1e-9 * max(1.0, np.abs(xs).max())) < 2:
        raise ValueError("the trajectory points are (nearly) collinear; the rotation is not defined")
    rotation, _ = Rotation.align_vectors(xt, xs)  # rotates xs onto xt
    R = rotation.as_matrix()
    scale = float(np.sum(xt * (xs @ R.T)) / np.sum(xs * xs)) if with_scale else 1.0
    return SimilarityTransform(R, mu_t - scale * R @ mu_s, scale)


def robust_umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False, inlier_factor: float = 3.0,
                   min_threshold: float = 0.01, iterations: int = 10) -> tuple[SimilarityTransform, np.ndarray]:
    """:func:`umeyama` refitted on its inliers until they stop changing.

    A pair is an inlier when its residual is at most ``max(inlier_factor * median residual,
    min_threshold)`` (target units). Gross errors of our trajectory (depth read on the background)
    then cannot tilt the registration, while every error is still counted by the metrics.

    Returns:
        The transform and the ``(N,)`` bool inlier mask of the last fit.
    """
    transform = umeyama(source, target, with_scale)
    inliers = np.ones(len(source), dtype=bool)
    for _ in range(iterations):
        residual = np.linalg.norm(transform.apply(source) - target, axis=1)
        threshold = max(inlier_factor * float(np.median(residual)), min_threshold)
        updated = residual <= threshold
        if updated.sum() < 3 or np.array_equal(updated, inliers):
            break
        inliers = updated
        transform = umeyama(source[inliers], target[inliers], with_scale)
    return transform, inliers


def load_transform(path: str | Path) -> SimilarityTransform:
    """A known camera-to-Vicon transform: a 4x4 homogeneous matrix (metres) in ``.json``
    (a list, or ``{"matrix": ...}``), ``.yaml``, ``.npy`` or whitespace text. A uniform scale in
    the upper 3x3 block is kept as ``scale``."""
    path = Path(path)
    try:
        if path.suffix == ".npy":
            matrix = np.load(path)
        elif path.suffix == ".json":
            data = json.loads(path.read_text(encoding="utf-8"))
            matrix = np.asarray(data["matrix"] if isinstance(data, dict) else data, dtype=np.float64)
        elif path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(path.read_text(encoding="utf-8"))
            matrix = np.asarray(data["matrix"] if isinstance(data, dict) else data, dtype=np.float64)
        else:
            matrix = np.loadtxt(path)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: cannot read a 4x4 transform ({exc})") from None
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise ValueError(f"{path}: expected a finite 4x4 matrix, got shape {matrix.shape}")
    block = matrix[:3, :3]
    scale = float(np.cbrt(np.linalg.det(block)))
    if scale <= 0:
        raise ValueError(f"{path}: the 3x3 block is not a rotation (determinant {np.linalg.det(block):.3g})")
    R = block / scale
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4):
        raise ValueError(f"{path}: the 3x3 block is not a (scaled) rotation")
    return SimilarityTransform(R, matrix[:3, 3], scale)


def refine_time_offset(offset_s: float, search_s: float, aligned_error) -> float:
    """Refine an offset by minimising ``aligned_error(offset) -> float`` (e.g. the RMSE after
    registration) over ``[offset - search_s, offset + search_s]`` (bounded Brent, scipy)."""
    result = minimize_scalar(aligned_error, bounds=(offset_s - search_s, offset_s + search_s), method="bounded",
                             options={"xatol": 1e-4})
    return float(result.x) if result.success and result.fun <= aligned_error(offset_s) else float(offset_s)
