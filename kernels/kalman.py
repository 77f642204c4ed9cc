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
:func:`select_noise` picks the most likely process and measurement noise;
:func:`residual_line_false_alarm` checks a smoother's residuals against the noise it assumed (a
line in their Lomb-Scargle periodogram, :func:`lomb_scargle`, is motion it removed as noise).
:func:`rotation_smoother` is the error-state ("multiplicative") form of the same filter on SO(3):
the mean is a unit quaternion (w, x, y, z) with body-frame angular velocity (and acceleration),
the error a rotation vector (exp / log maps written out here in a few torch calls each: they run
once per sample inside the recursion). The error-state transition is approximated to first order
(``exp(-w dt) ~ I``: ``|w dt|`` is ~0.1 rad for a 3 rad/s turn at 30 Hz), which makes the error
covariance isotropic over the three axes, so rotations share the scalar covariance recursion.

The recursion over time is a Python loop (it is sequential by nature), but each step is a handful
of elementwise numpy operations over all channels at once (hands x axes x PSD candidates): the
integrator chain's ``F`` is upper triangular with constant diagonals, so ``F P F^T`` is shifted
rows and columns added, the update a rank-one correction, and no tiny matrix is multiplied
(section "elementwise recursion"). The smoother gains ``G_k`` need no recursion and are solved in
batched calls, a block of steps at a time as the backward pass reaches them. Memory: a smoother
stores per step only what its backward pass reads (filtered and predicted states and
covariances, float64), written a block of steps at a time into arrays its caller may supply
(``allocate`` of :func:`smooth_channels` and :func:`rotation_smoother`: e.g. files of the work
spool, so a long session's states are not in memory) and read back a block at a time, last block
first, by the backward pass (the same numbers whatever holds them); a likelihood-only pass (the
noise searches: :func:`select_noise`, :func:`select_psd`, :func:`rotation_log_likelihood`) stores
nothing per step and per candidate, its measurements broadcast over the candidates and its
innovations scored a block of steps at a time. Internally float64 numpy on the CPU (a sequential
recursion of tiny operations is slower on a GPU); results come back in the input's dtype and
device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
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


# ---------------------------------------------------------------------------- elementwise recursion
# The integrator chain decouples per channel and its F is upper triangular with constant diagonals
# (F[i, i + d] = dt^d / d!), so one step of the recursion is a handful of elementwise numpy
# operations over every channel at once (hands x axes x PSD candidates): predicting adds shifted
# rows ("F P") and then shifted columns ("(F P) F^T") of the covariance, updating is a rank-one
# correction. Arrays are laid out step first, components next, channels last: states
# ``(T, n, *B)``, covariances ``(T, n, n, *B)``, so a step's slice is a view and no tiny matrix is
# multiplied. numpy rather than torch: a step is ~20 small operations, ~1 us each in numpy against
# ~5 us in torch; a sequential recursion of tiny operations would be slower still on a GPU, so it
# runs on the CPU whatever the input's device (results go back to that device).


def _np(x, dtype=np.float64) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _steps_first(a: np.ndarray, lead: int) -> np.ndarray:
    """``(*B, T, *c)`` -> ``(T, *c, *B)`` contiguous, ``lead = len(B)``."""
    return np.ascontiguousarray(a.transpose(list(range(lead, a.ndim)) + list(range(lead))))


def _steps_first_copy(a: np.ndarray, lead: int) -> np.ndarray:
    """:func:`_steps_first` into a new array, always (never a view of ``a``)."""
    view = a.transpose(list(range(lead, a.ndim)) + list(range(lead)))
    out = np.empty(view.shape, dtype=a.dtype)
    np.copyto(out, view)
    return out


def _steps_last(a: np.ndarray, lead: int) -> np.ndarray:
    """``(T, *c, *B)`` -> ``(*B, T, *c)``, ``lead = len(B)`` (inverse of :func:`_steps_first`)."""
    c = a.ndim - lead
    return a.transpose(list(range(c, a.ndim)) + list(range(c)))


def _time_steps(t, shape: tuple[int, ...]) -> np.ndarray:
    """``(T, *Bt)`` step lengths for measurements of ``shape = (*B, T)``, ``Bt`` broadcastable to
    ``B`` with ``len(Bt) == len(B)``; ``dt[0] = 0``."""
    t = _np(t)
    if t.ndim < 1 or t.shape[-1] != shape[-1] or t.ndim > len(shape):
        raise ValueError(f"t must have shape (*, T={shape[-1]}), got {tuple(t.shape)}")
    dt = np.diff(t, axis=-1, prepend=t[..., :1])
    if not np.isfinite(dt).all() or (dt < 0).any():
        raise ValueError("t must be finite and non-decreasing")
    dt = dt.reshape((1,) * (len(shape) - t.ndim) + dt.shape)
    np.broadcast_shapes(dt.shape, shape)  # raises on a t that does not fit the channels
    return _steps_first(dt, len(shape) - 1)


def _diagonals(dt: np.ndarray, order: int) -> list[np.ndarray]:
    """``[dt^d / d!]``, ``d = 0..order-1``: the diagonals of ``F`` per step."""
    return [dt ** d / math.factorial(d) for d in range(order)]


def _unit_noise(dt: np.ndarray, order: int) -> np.ndarray:
    """``(T, n, n, *Bt)`` process noise of unit PSD for steps ``dt (T, *Bt)`` (:func:`motion_model`)."""
    n = order
    Q = np.empty((n, n, *dt.shape))
    for i in range(n):
        for j in range(n):
            m = 2 * n - 1 - i - j
            Q[i, j] = dt ** m / (m * math.factorial(n - 1 - i) * math.factorial(n - 1 - j))
    return np.ascontiguousarray(np.moveaxis(Q, 2, 0))


def _transitions(f: list[np.ndarray], lead: int) -> np.ndarray:
    """``F (*Bt, T, n, n)`` from the per-step diagonals ``f[d] (T, *Bt)``."""
    n = len(f)
    F = np.zeros((n, n, *f[0].shape))
    for d in range(n):
        for i in range(n - d):
            F[i, i + d] = f[d]
    return _steps_last(np.moveaxis(F, 2, 0), lead)


def _predict_state(x: np.ndarray, fk: list) -> np.ndarray:
    """``F x`` for a state ``x (n, *rest)``, ``F[i, i + d] = fk[d]`` (``fk[0]`` unused: 1)."""
    xp = x.copy()
    for d in range(1, len(fk)):
        xp[:-d] += fk[d] * x[d:]
    return xp


def _predict_covariance(P: np.ndarray, fk: list, Q: np.ndarray) -> np.ndarray:
    """``F P F^T + Q`` elementwise: shifted rows, then shifted columns."""
    A = _predict_state(P, fk)
    Pp = A.copy()
    for d in range(1, len(fk)):
        Pp[:, :-d] += fk[d] * A[:, d:]
    return Pp + Q


#: steps per block where a pass over stored steps works a block at a time (symmetrising, gains)
_STEP_BLOCK = 4096


def _symmetrise_(P: np.ndarray) -> np.ndarray:
    """``(T, n, n, *B)`` covariances made exactly symmetric, in place (a block of steps at a time:
    no whole-length temporaries)."""
    for k0 in range(0, P.shape[0], _STEP_BLOCK):
        part = P[k0:k0 + _STEP_BLOCK]
        part[...] = 0.5 * (part + part.swapaxes(1, 2))
    return P


def _smoother_gains_np(Pf: np.ndarray, Pp: np.ndarray, f: list[np.ndarray]) -> np.ndarray:
    """``G[k] = Pf[k] F[k+1]^T Pp[k+1]^-1``, ``k = 0..T-2``, all at once (no recursion).

    ``Pf, Pp (T, n, n, *B)`` -> ``(T-1, n, n, *B)``."""
    lead = Pf.ndim - 3
    F = _transitions(f, lead)[..., 1:, :, :]
    Pf_b, Pp_b = _steps_last(Pf, lead)[..., :-1, :, :], _steps_last(Pp, lead)[..., 1:, :, :]
    # G^T = Pp^-1 (F Pf), Pp and Pf symmetric
    G = np.linalg.solve(Pp_b, F @ Pf_b).swapaxes(-1, -2)
    return _steps_first(G, lead)


#: ``allocate(name, shape, dtype)`` -> where a smoother keeps one per-step array of its forward
#: pass for the backward pass: a ``(T, ...)`` numpy array, torch tensor or anything with the same
#: row-slice reads and writes (``x[a:b]`` returns rows, ``x[a:b] = rows``; e.g. a file-backed
#: ``tensorpipe.process.spool.DiskRows``). The forward pass writes every row once, a block of steps
#: at a time; the backward pass reads them back a block at a time, last block first.
def _step_store(allocate, name: str, shape: tuple[int, ...]):
    """A ``(T, ...)`` float64 store from ``allocate`` (None: a numpy array)."""
    if allocate is None:
        return np.empty(shape)
    return allocate(name, tuple(int(s) for s in shape), torch.float64)


def _rows(store, k0: int, k1: int) -> np.ndarray:
    """Steps ``[k0, k1)`` of a store as float64 numpy (a view of a numpy store)."""
    if isinstance(store, np.ndarray):
        return store[k0:k1]
    rows = store[k0:k1]
    return rows.detach().cpu().numpy() if isinstance(rows, Tensor) else np.asarray(rows)


class _StepWriter:
    """Rows of one per-step array, kept for a block of steps and written into its store (covariances
    symmetrised first, :func:`_symmetrise_`) when :meth:`flush` is called."""

    def __init__(self, store, row_shape: tuple[int, ...], block: int, symmetric: bool = False):
        self.store, self.symmetric, self.start = store, symmetric, 0
        self.buffer = np.empty((block, *row_shape))

    def flush(self, stop: int) -> None:
        """Write the rows of steps ``[start, stop)`` (buffer rows ``[0, stop - start)``)."""
        part = self.buffer[:stop - self.start]
        if self.symmetric:
            _symmetrise_(part)
        if isinstance(self.store, Tensor):
            self.store[self.start:stop] = torch.from_numpy(part).to(self.store.device)
        else:
            self.store[self.start:stop] = part
        self.start = stop


def _backwards(stores: tuple, f: list[np.ndarray], T: int, pf: int = 1, pp: int = 3):
    """``(k, G[k], rows, b)`` for ``k = T-2 .. 0``, a block of steps at a time: ``rows[i]`` are
    steps ``[k0, k1]`` of ``stores[i]`` read back for the block that holds ``k`` (``b = k - k0``:
    row ``b`` is step ``k``, row ``b + 1`` step ``k + 1``); the gains :func:`_smoother_gains_np`
    solved for the block from its filtered (``stores[pf]``) and predicted (``stores[pp]``)
    covariances (no ``(T, n, n, *B)`` gain array, nothing of the other blocks in memory)."""
    for k1 in range(T - 1, 0, -_STEP_BLOCK):
        k0 = max(0, k1 - _STEP_BLOCK)
        rows = tuple(_rows(s, k0, k1 + 1) for s in stores)
        G = _smoother_gains_np(rows[pf], rows[pp], [d[k0:k1 + 1] for d in f])
        for k in range(k1 - 1, k0 - 1, -1):
            yield k, G[k - k0], rows, k - k0


def _backward_covariance(Ps: np.ndarray, Pf: np.ndarray, Pp_next: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``Pf + G (Ps - Pp_next) G^T`` elementwise, ``(n, n, *B)`` each."""
    return Pf + np.einsum("ia...,ab...,jb...->ij...", G, Ps - Pp_next, G)


@dataclass
class _Channels:
    """Scalar channels ready for the recursion, step first: ``(T, *B)`` each (see module notes)."""

    z: np.ndarray  # 0 where missing
    variance: np.ndarray  # 1 where missing
    measured: np.ndarray  # bool
    f: list  # diagonals of F, (T, *Bt) each
    unit_noise: np.ndarray  # (T, n, n, *Bt)
    psd: np.ndarray  # (1, 1, *B)
    x: np.ndarray  # (n, *B) prior mean
    P: np.ndarray  # (n, n, *B) prior covariance
    #: broadcastable to ``B``: the step's variance is ``variance[k] * variance_scale`` where
    #: measured (1 elsewhere), formed one step at a time (many candidates' scales of one input)
    variance_scale: np.ndarray | None = None


def _channels(z, variance, t, psd, order, initial_mean=None, initial_covariance=None,
              derivative_prior_std=(1.0, 10.0), shape: tuple[int, ...] | None = None) -> _Channels:
    """``shape``: the channels' ``(*B, T)`` when ``z`` and ``variance`` are only broadcastable to
    it (same number of dimensions; e.g. one input for many candidates): the per-step arrays then
    keep the inputs' own, smaller shape and the recursion broadcasts them. Default: ``z.shape``."""
    _check_order(order)
    z64, var64 = _np(z), _np(variance)
    if shape is None:
        if z64.ndim < 1 or var64.shape != z64.shape:
            raise ValueError(f"z and variance must have one shape (*, T), got {tuple(z64.shape)} / {tuple(var64.shape)}")
        shape = z64.shape
    elif not (z64.ndim == var64.ndim == len(shape)) or np.broadcast_shapes(z64.shape, var64.shape, shape) != tuple(shape):
        raise ValueError(f"z and variance must broadcast to {tuple(shape)}, got {tuple(z64.shape)} / {tuple(var64.shape)}")
    shape, lead = tuple(shape), len(shape) - 1
    with np.errstate(invalid="ignore"):
        measured = np.isfinite(z64) & np.isfinite(var64) & (var64 > 0)
    dt = _time_steps(t, shape)
    f = _diagonals(dt, order)
    psd = np.broadcast_to(_np(psd), shape[:-1])[None, None]
    if initial_mean is None or initial_covariance is None:
        # the first measured value (0 where none) with its variance, derivatives 0 with prior_std
        any_measured = measured.any(-1)
        first = np.argmax(measured, axis=-1)[..., None]
        value = np.where(any_measured, np.take_along_axis(np.nan_to_num(z64), first, -1)[..., 0], 0.0)
        var0 = np.take_along_axis(np.where(measured, var64, 1.0), first, -1)[..., 0]
        x = np.zeros((order, *shape[:-1]))
        x[0] = value
        P = np.zeros((order, order, *shape[:-1]))
        P[0, 0] = var0
        for i in range(1, order):
            P[i, i] = float(derivative_prior_std[i - 1]) ** 2
    else:
        x = np.moveaxis(np.broadcast_to(_np(initial_mean), (*shape[:-1], order)), -1, 0).copy()
        P = np.moveaxis(np.broadcast_to(_np(initial_covariance), (*shape[:-1], order, order)), (-2, -1), (0, 1)).copy()
    # step first, the missing samples' values replaced in place (no whole-length temporaries)
    measured_k = _steps_first(measured, lead)
    # (broadcast to the measured mask's shape, as np.where would; never the caller's memory)
    z_k, var_k = (_steps_first_copy(np.broadcast_to(a, measured.shape), lead) for a in (z64, var64))
    np.copyto(z_k, 0.0, where=~measured_k)
    np.copyto(var_k, 1.0, where=~measured_k)
    return _Channels(z_k, var_k, measured_k, f, _unit_noise(dt, order), psd, x, P)


@dataclass
class _Forward:
    """The forward recursion's output, step first (None where not stored)."""

    log_likelihood: np.ndarray  # (*B,)
    mean: np.ndarray | None = None  # (T, n, *B)
    covariance: np.ndarray | None = None  # (T, n, n, *B)
    predicted_mean: np.ndarray | None = None
    predicted_covariance: np.ndarray | None = None
    accepted: np.ndarray | None = None  # (T, *B) bool, gate only


def _forward(c: _Channels, gate: float | None = None, gate_dim: int | None = None, store: bool = True,
             robust: float | None = None, allocate=None, smoother_only: bool = False) -> _Forward:
    """The Kalman recursion over the steps of ``c``; ``store=False`` keeps only the likelihood;
    ``robust``: the likelihood's Huber threshold on each innovation's NIS (:func:`_huber`).

    With ``store`` the filtered and predicted states and covariances go into stores of
    ``allocate`` (:func:`_step_store`; None: numpy arrays), written a block of
    :data:`_STEP_BLOCK` steps at a time (covariances symmetrised); ``smoother_only``: only those
    (no likelihood, no gate decisions), what a smoother's backward pass reads."""
    T, n = c.z.shape[0], c.x.shape[0]
    batch = c.x.shape[1:]  # the channels; c.z and the other per-step inputs may be smaller (broadcast)
    mask = c.measured.astype(np.float64)
    likelihood = not smoother_only
    # the innovations and their variances before any gate, for the likelihood: kept for a block of
    # steps at a time, so that a search over many candidates needs no (T, candidates) arrays
    block = T if store else min(T, _LIKELIHOOD_BLOCK)
    if likelihood:
        innovations, variances = np.empty((block, *batch)), np.empty((block, *batch))
    log_likelihood = np.zeros(batch)
    writers = ()
    if store:
        shapes = {"filtered_mean": c.x.shape, "filtered_covariance": c.P.shape, "predicted_mean": c.x.shape,
                  "predicted_covariance": c.P.shape}
        stores = [_step_store(allocate, name, (T, *shape)) for name, shape in shapes.items()]
        writers = [_StepWriter(st, shape, min(T, _STEP_BLOCK), "covariance" in name)
                   for st, (name, shape) in zip(stores, shapes.items())]
        means, covs, pmeans, pcovs = (w.buffer for w in writers)
    accepted = np.ones((T, *batch), dtype=bool) if gate is not None and store and not smoother_only else None
    steps = [list(d) for d in c.f]
    x, P = c.x, c.P
    for k in range(T):
        fk = [None] + [steps[d][k] for d in range(1, n)]
        xp = _predict_state(x, fk)
        Pp = _predict_covariance(P, fk, c.unit_noise[k] * c.psd)
        Pp00 = Pp[0, 0]
        r = c.variance[k] if c.variance_scale is None else np.where(c.measured[k], c.variance[k] * c.variance_scale, 1.0)
        S = Pp00 + r
        m = mask[k]
        innovation = (c.z[k] - xp[0]) * m
        if likelihood:
            b = k % block
            innovations[b], variances[b] = innovation, S
            if b == block - 1 or k == T - 1:
                log_likelihood += _log_likelihood(innovations[:b + 1], variances[:b + 1], mask[k - b:k + 1], robust)
        if gate is not None:
            nis = innovation * innovation / S
            # beyond the gate the measurement's variance grows with the square of its distance (a
            # redescending weight): a wrong joint barely moves the state, yet the filter never
            # locks out the real motion the way a hard reject can after a run of refused samples
            pooled = nis if gate_dim is None else nis.sum(gate_dim, keepdims=True)
            inflate = np.maximum(pooled / gate, 1.0) ** 2
            S = Pp00 + r * inflate
            if accepted is not None:
                accepted[k] = inflate == 1.0
        K = Pp[:, 0] / S
        x = xp + K * innovation
        P = Pp - K[:, None] * K[None] * (S * m)
        if store:
            s = k % _STEP_BLOCK
            means[s], covs[s], pmeans[s], pcovs[s] = x, P, xp, Pp
            if s == _STEP_BLOCK - 1 or k == T - 1:
                for w in writers:
                    w.flush(k + 1)
    result = _Forward(log_likelihood if likelihood else None, accepted=accepted)
    if store:
        result.mean, result.covariance, result.predicted_mean, result.predicted_covariance = stores
    return result


#: steps whose innovations a likelihood-only pass keeps at a time
_LIKELIHOOD_BLOCK = 1024


def _log_likelihood(innovations: np.ndarray, variances: np.ndarray, mask: np.ndarray, robust: float | None) -> np.ndarray:
    """Summed over the steps: the Gaussian (or Huber) score of the innovations under the model's
    own predictions, before any gate (a score with the gate's inflated variance makes every sample
    an outlier "explained" for free and favours a process that follows nothing)."""
    nis = innovations ** 2 / variances
    return -0.5 * (mask * np.log(variances) + (nis if robust is None else _huber(nis, robust))).sum(0)


def _huber(nis: np.ndarray, threshold: float) -> np.ndarray:
    """Huber's loss on normalised innovations: ``nis`` up to ``threshold``, ``2 sqrt(threshold nis)
    - threshold`` beyond (linear in ``|innovation| / sqrt(S)``). Its density's normalisation does
    not depend on ``S``, so candidates still compete fairly through ``log S``; an outlier costs its
    distance, not its square, and cannot choose the model (the filter's gate down-weights it too)."""
    return np.where(nis <= threshold, nis, 2.0 * np.sqrt(threshold * nis) - threshold)


def _backward(fwd: _Forward, f: list[np.ndarray], full: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel pass over a stored forward result: smoothed ``(T, n, *B)``, ``(T, n, n, *B)``;
    with ``full=False`` only their first components ``(T, *B)``, ``(T, *B)`` (value and variance)
    are kept per step. The forward states are read back from their stores a block of steps at a
    time (:func:`_backwards`)."""
    stores = (fwd.mean, fwd.covariance, fwd.predicted_mean, fwd.predicted_covariance)
    T = stores[0].shape[0]
    x, P = (_rows(st, T - 1, T)[0].copy() for st in stores[:2])
    xs, Ps = (np.empty((T, *x.shape)), np.empty((T, *P.shape))) if full else (np.empty((T, *x.shape[1:])),
                                                                              np.empty((T, *P.shape[2:])))
    xs[-1], Ps[-1] = (x, P) if full else (x[0], P[0, 0])
    if T < 2:
        return xs, Ps
    for k, Gk, (xf, Pf, xp, Pp), b in _backwards(stores, f, T):
        x = xf[b] + np.einsum("ia...,a...->i...", Gk, x - xp[b + 1])
        P = _backward_covariance(P, Pf[b], Pp[b + 1], Gk)
        xs[k], Ps[k] = (x, P) if full else (x[0], P[0, 0])
    # symmetric to rounding already; made exact (P[0, 0] is its own mirror)
    return xs, (_symmetrise_(Ps) if full else Ps)


def _first_components(fwd: _Forward) -> tuple[np.ndarray, np.ndarray]:
    """The forward pass's values and variances ``(T, *B)`` each, read a block of steps at a time."""
    T = fwd.mean.shape[0]
    value, variance = np.empty((T, *fwd.mean.shape[2:])), np.empty((T, *fwd.covariance.shape[3:]))
    for k0 in range(0, T, _STEP_BLOCK):
        k1 = min(T, k0 + _STEP_BLOCK)
        value[k0:k1], variance[k0:k1] = _rows(fwd.mean, k0, k1)[:, 0], _rows(fwd.covariance, k0, k1)[:, 0, 0]
    return value, variance


def _torch(a: np.ndarray, like: Tensor, dtype=None) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(device=like.device, dtype=dtype or like.dtype)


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
    c = _channels(z, variance, t, psd, order, initial_mean, initial_covariance, derivative_prior_std)
    lead = z.dim() - 1
    if gate_dim is not None and gate_dim < 0:
        gate_dim = z.dim() + gate_dim
    fwd = _forward(c, gate, gate_dim)
    rejected = c.measured & ~fwd.accepted if fwd.accepted is not None else np.zeros_like(c.measured)
    to = lambda a: _torch(_steps_last(a, lead), z)  # noqa: E731
    return KalmanResult(to(fwd.mean), to(fwd.covariance), to(fwd.predicted_mean), to(fwd.predicted_covariance),
                        _torch(_transitions(c.f, lead), z).expand(*z.shape, order, order),
                        _torch(_steps_last(rejected, lead), z, torch.bool),
                        _torch(np.asarray(fwd.log_likelihood), z, torch.float64))


def rts_smoother(filtered: KalmanResult) -> KalmanResult:
    """Rauch-Tung-Striebel backward pass over a :func:`kalman_filter` result (zero phase).

    Returns:
        :class:`KalmanResult` with the smoothed ``(*, T, n)`` means and covariances (each uses
        every sample of the channel).
    """
    if filtered.predicted_mean is None:
        raise ValueError("rts_smoother needs a forward kalman_filter result (with its predictions)")
    T = filtered.mean.shape[-2]
    if T < 2:
        return KalmanResult(filtered.mean.clone(), filtered.covariance.clone(), transition=filtered.transition)
    lead = filtered.mean.dim() - 2
    first = lambda a: _steps_first(_np(a), lead)  # noqa: E731
    fwd = _Forward(None, first(filtered.mean), first(filtered.covariance), first(filtered.predicted_mean),
                   first(filtered.predicted_covariance))
    F = _np(filtered.transition)
    f = [_steps_first(np.diagonal(F, d, -2, -1)[..., 0], lead) for d in range(F.shape[-1])]
    xs, Ps = _backward(fwd, f)
    return KalmanResult(_torch(_steps_last(xs, lead), filtered.mean), _torch(_steps_last(Ps, lead), filtered.mean),
                        transition=filtered.transition)


def smooth_channels(
    z: Tensor, variance: Tensor, t: Tensor, psd: float | Tensor, order: int = 2, causal: bool = False,
    derivative_prior_std: tuple[float, ...] = (1.0, 10.0),
    gate: float | None = None,
    gate_dim: int | None = None,
    allocate=None,
) -> tuple[Tensor, Tensor]:
    """Filter (``causal``) or smooth scalar channels; the value and its variance.

    Args:
        z, variance, t, psd, order, derivative_prior_std, gate, gate_dim: as :func:`kalman_filter`.
        causal: forward filter only (online use; lags) instead of the RTS smoother.
        allocate: ``(name, shape, dtype) -> store`` for the forward pass's per-step states and
            covariances (``(T, n, *B)`` / ``(T, n, n, *B)`` float64, four of them), written and
            read back a block of steps at a time (e.g. ``spool.WorkSpool.allocator()``: files);
            None: numpy arrays. The result is the same, bit for bit.

    Returns:
        ``value (*, T)`` (first state component) and ``value_variance (*, T)``.
    """
    c = _channels(z, variance, t, psd, order, derivative_prior_std=derivative_prior_std)
    lead = z.dim() - 1
    fwd = _forward(c, gate, None if gate_dim is None else gate_dim % z.dim(), allocate=allocate, smoother_only=True)
    value, value_variance = _first_components(fwd) if causal else _backward(fwd, c.f, full=False)
    del fwd, c
    return _torch(_steps_last(value, lead), z), _torch(_steps_last(value_variance, lead), z)


def psd_grid(psd: float, span: float, points: int = 9) -> Tensor:
    """``(points,)`` float64 PSDs log-spaced from ``psd / span`` to ``psd * span`` (``psd`` in the middle)."""
    if span < 1 or points < 1:
        raise ValueError(f"psd_grid needs span >= 1 and points >= 1, got {span}, {points}")
    if span == 1 or points == 1:
        return torch.tensor([float(psd)], dtype=torch.float64)
    return float(psd) * torch.logspace(-math.log10(span), math.log10(span), points, dtype=torch.float64)


def noise_grid(span: float, points: int = 5) -> Tensor:
    """``(points,)`` float64 measurement-variance scales log-spaced from ``1 / span^2`` to 1: the
    measurement sigma from the given one (the upper end) down to ``sigma / span``."""
    if span < 1 or points < 1:
        raise ValueError(f"noise_grid needs span >= 1 and points >= 1, got {span}, {points}")
    if span == 1 or points == 1:
        return torch.ones(1, dtype=torch.float64)
    return torch.logspace(-2 * math.log10(span), 0.0, points, dtype=torch.float64)


def most_likely_pair(
    log_likelihood: Tensor, psd_grid: Tensor, noise_scales: Tensor,
    psd_pool_dims: tuple[int, ...] = (), noise_pool_dims: tuple[int, ...] = (),
    keep_given: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Maximum-likelihood (PSD, noise scale) from ``(G, S, *)`` log-likelihoods over ``G`` PSDs x
    ``S`` measurement-variance scales.

    The scale is shared by the channels along ``noise_pool_dims`` (dimensions of ``*``), the PSD
    by those along ``psd_pool_dims`` (a subset); each PSD group takes its own most likely PSD at
    every scale, and the scale of the highest total wins (a profile likelihood). Channels without a
    measurement (all log-likelihoods equal) get the PSD grid's middle and the scale nearest 1.
    ``keep_given``: a likelihood-ratio test against the scale nearest 1 (the given variances): the
    best scale replaces it only where twice the log-likelihood gain exceeds this chi-square value
    (1 dof; e.g. 10.83 for p = 0.001), so a short session does not talk the lifting out of its
    sigma by chance.

    Returns:
        ``psd (*,)`` and ``scale (*,)`` float64, expanded to ``*``.
    """
    shape = log_likelihood.shape[2:]
    ll = log_likelihood.double()
    for d in psd_pool_dims:
        ll = ll.sum(d + 2, keepdim=True)
    best_psd = torch.argmax(ll, dim=0)  # (S, *) per scale
    profile = ll.amax(0)  # (S, *)
    flat_psd = (ll.amax(0) - ll.amin(0)) <= 0
    best_psd = torch.where(flat_psd, psd_grid.numel() // 2, best_psd)
    total = profile
    for d in noise_pool_dims:
        total = total.sum(d + 1, keepdim=True)
    best_scale = torch.argmax(total, dim=0, keepdim=True)  # (1, *)
    given = int(torch.argmin(noise_scales.double().log().abs()))
    keep = (total.amax(0, keepdim=True) - total.amin(0, keepdim=True)) <= 0
    if keep_given is not None:
        keep = keep | (2 * (total.amax(0, keepdim=True) - total[given:given + 1]) <= keep_given)
    best_scale = torch.where(keep, given, best_scale)
    psd_index = torch.gather(best_psd, 0, best_scale.expand(1, *best_psd.shape[1:]))[0]
    psd = psd_grid.to(ll.device)[psd_index].expand(shape)
    scale = noise_scales.to(ll.device)[best_scale[0]].expand(shape)
    return psd, scale


def _candidates_log_likelihood(z, variance, t, psd_grid, noise_scales, order, derivative_prior_std, gate, gate_dim,
                               robust=None):
    """``(G, S, *)`` forward log-likelihoods of every (PSD, variance scale) candidate."""
    G, S = psd_grid.numel(), noise_scales.numel()
    zc, vc = _np(z), _np(variance)
    shape = (G, S, *zc.shape)
    # the measurements once for all candidates, the variances once per scale: no (T, G, S, ...)
    # input arrays (the recursion broadcasts them over the candidates)
    scales = _np(noise_scales)
    psd = np.broadcast_to(_np(psd_grid).reshape(G, 1, *([1] * (zc.ndim - 1))), shape[:-1])
    with np.errstate(invalid="ignore", over="ignore", under="ignore"):
        usable = np.isfinite(vc) & (vc > 0)
        # a scale that keeps which variances are usable (none overflows or underflows): the scaled
        # variances are formed a step at a time in the recursion, not as (S, *, T) arrays
        per_step = all(np.array_equal(usable, np.isfinite(vc * s) & (vc * s > 0)) for s in scales)
    if per_step:
        c = _channels(zc[None, None], vc[None, None], t, psd, order, derivative_prior_std=derivative_prior_std,
                      shape=shape)
        c.variance_scale = scales.reshape(1, S, *([1] * (zc.ndim - 1)))
        # the prior's variance is the first measured one's, scaled as the measurements are
        first_measured = (np.isfinite(zc) & usable).any(-1)
        c.P[0, 0] = np.where(first_measured, c.P[0, 0] * c.variance_scale, c.P[0, 0])
    else:
        variances = vc * scales.reshape(1, S, *([1] * zc.ndim))
        c = _channels(zc[None, None], variances, t, psd, order, derivative_prior_std=derivative_prior_std, shape=shape)
    ll = _forward(c, gate, None if gate_dim is None else gate_dim % zc.ndim + 2, store=False, robust=robust).log_likelihood
    return torch.from_numpy(np.asarray(ll))


def select_psd(
    z: Tensor, variance: Tensor, t: Tensor, grid: Tensor, order: int = 2, pool_dims: tuple[int, ...] = (),
    derivative_prior_std: tuple[float, ...] = (1.0, 10.0), gate: float | None = None, gate_dim: int | None = None,
) -> Tensor:
    """Maximum-likelihood process noise per channel: the PSD of ``grid`` under which the forward
    filter's innovations are most probable (the measurements' marginal likelihood, Mehra 1970),
    the measurement variances taken as given (:func:`select_noise` estimates them as well).

    Args:
        z, variance, t, order, derivative_prior_std, gate, gate_dim: as :func:`kalman_filter`.
        grid: ``(G,)`` candidate PSDs (:func:`psd_grid`).
        pool_dims: dimensions of ``z[..., T]`` (non-negative, before T) whose channels share one
            PSD (e.g. x, y, z of a point): their log-likelihoods are summed.

    Returns:
        ``(*,)`` float64 PSD per channel (equal along ``pool_dims``).
    """
    one = torch.ones(1, dtype=torch.float64)
    ll = _candidates_log_likelihood(z, variance, t, grid, one, order, derivative_prior_std, gate, gate_dim)
    return most_likely_pair(ll, grid, one, pool_dims, pool_dims)[0].to(z.device)


def select_noise(
    z: Tensor, variance: Tensor, t: Tensor, grid: Tensor, noise_scales: Tensor, order: int = 2,
    psd_pool_dims: tuple[int, ...] = (), noise_pool_dims: tuple[int, ...] = (),
    derivative_prior_std: tuple[float, ...] = (1.0, 10.0), gate: float | None = None, gate_dim: int | None = None,
    robust: float | None = None, keep_given: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Maximum-likelihood process noise *and* measurement noise: the (PSD, variance scale) pair of
    ``grid x noise_scales`` under which the forward filter's innovations are most probable.

    The measurement variance is ``scale * variance``: the given variances keep their shape over
    time (a joint the lifting trusts less stays trusted less), the one scale per pool says how much
    of the claimed noise is white, i.e. what a smoother can average away. An input whose errors are
    correlated in time (a lifting with its own motion prior carries an error from frame to frame)
    is mostly "motion" to any smoother: the likelihood then picks a small scale, and the smoother
    follows the input instead of smoothing real motion away to average a noise that is not there.

    Args:
        z, variance, t, order, derivative_prior_std, gate, gate_dim: as :func:`kalman_filter`.
        grid: ``(G,)`` candidate PSDs (:func:`psd_grid`); noise_scales: ``(S,)`` (:func:`noise_grid`).
        psd_pool_dims, noise_pool_dims: dimensions of ``z[..., T]`` (non-negative, before T) whose
            channels share one PSD / one scale (:func:`most_likely_pair`).
        robust: Huber threshold of the likelihood on each innovation's normalised square (e.g. the
            gate's 1-dof equivalent): beyond it an innovation costs its distance, not its square,
            so a few wrong joints do not choose the model; None = Gaussian.
        keep_given: the likelihood-ratio test that keeps the given variances (:func:`most_likely_pair`).

    Returns:
        ``psd (*,)`` and ``scale (*,)`` float64 per channel.
    """
    ll = _candidates_log_likelihood(z, variance, t, grid, noise_scales, order, derivative_prior_std, gate, gate_dim,
                                    robust)
    psd, scale = most_likely_pair(ll, grid, noise_scales, psd_pool_dims, noise_pool_dims, keep_given)
    return psd.to(z.device), scale.to(z.device)


def lomb_scargle(t: np.ndarray, y: np.ndarray, frequency_step_hz: np.ndarray, frequencies: int) -> np.ndarray:
    """Lomb-Scargle periodogram of many short series at once (Lomb 1976, Scargle 1982), at the
    frequencies ``f_m = m df``, ``m = 1 .. frequencies``, of each series' own step ``df``.

    ``P(f) = ((sum y cos w(t - tau))^2 / sum cos^2 w(t - tau) + (sum y sin w(t - tau))^2 /
    sum sin^2 w(t - tau)) / 2``, ``w = 2 pi f``, ``tan 2 w tau = sum sin 2wt / sum cos 2wt``: for
    independent ``y`` of unit variance each ordinate is exponential of mean 1. In complex form,
    with ``z = exp(i w t)``, ``Z2 = sum z^2`` and ``Y = sum y z exp(-i arg(Z2) / 2)``:
    ``P = Re(Y)^2 / (L + |Z2|) + Im(Y)^2 / (L - |Z2|)``. The powers ``z_m = z_1^m`` are built one
    frequency at a time over every series and sample at once (no trig per frequency). The same as
    ``scipy.signal.lombscargle(t, y, 2 pi f, normalize=False)`` one series at a time (tested),
    much faster on many short blocks.

    Args:
        t: ``(K, L)`` sample times (s) of ``K`` series; y: ``(K, L)`` values (not centred).
        frequency_step_hz: ``(K,)`` > 0. frequencies: ``M``.

    Returns:
        ``(K, M)`` ordinates.
    """
    L = t.shape[-1]
    # times from each series' start keep the powers' phases small (the periodogram is the same)
    step = np.exp(2j * np.pi * frequency_step_hz[:, None] * (t - t[:, :1]))  # (K, L)
    z = np.ones_like(step)
    Z2 = np.empty((t.shape[0], frequencies), dtype=np.complex128)
    Y = np.empty_like(Z2)
    for m in range(frequencies):
        z *= step
        Z2[:, m] = (z * z).sum(-1)
        Y[:, m] = (z * y).sum(-1)
    modulus = np.abs(Z2)
    Y *= np.exp(-0.5j * np.angle(Z2))
    return Y.real ** 2 / np.maximum(L + modulus, 1e-300) + Y.imag ** 2 / np.maximum(L - modulus, 1e-300)


def residual_line_test(
    residual: Tensor, variance: Tensor, t: Tensor, p: float = 1e-3, block: int = 128, clip: float | None = None,
    pool_dims: tuple[int, ...] = (), oversample: int = 4,
) -> Tensor:
    """``residual_line_false_alarm(...) < p`` (:func:`residual_line_false_alarm`): ``(*,)`` bool,
    True where the residuals reject the smoother's noise model at level ``p``."""
    if not 0 < p < 1:
        raise ValueError(f"residual_line_test needs 0 < p < 1, got {p}")
    return residual_line_false_alarm(residual, variance, t, block, clip, pool_dims, oversample) < p


def residual_line_false_alarm(
    residual: Tensor, variance: Tensor, t: Tensor, block: int = 128, clip: float | None = None,
    pool_dims: tuple[int, ...] = (), oversample: int = 4,
) -> Tensor:
    """Did a smoother remove motion as noise? A test of its residuals ``z - x_smoothed`` against
    the measurement noise it assumed, in the frequency domain.

    Under the smoother's own model the residual is the measurement noise less its estimate: at any
    frequency its spectrum is ``(1 - H)^2 (S_motion + R) = R^2 / (S_motion + R) <= R`` (the
    Wiener smoother ``H = S_motion / (S_motion + R)``), so the residuals normalised by ``sqrt(R)``
    have a Lomb-Scargle periodogram (:func:`lomb_scargle`, on the real sample times)
    whose ordinates are exponential of mean at most 1 (Scargle 1982: Fisher's test for a hidden
    periodicity, the noise variance known). A motion the model calls noise (e.g. a fast
    oscillation sampled a few times per cycle: no integrator chain predicts it, so the likelihood
    takes it for noise) leaves a line far above that: the largest ordinate's false-alarm
    probability ``1 - (1 - exp(-I_max))^M`` over the ``M`` ordinates tested is small.
    Errors the input carries from frame to frame within the assumed variance do not trigger it
    (their spectrum stays near ``R``), nor do outliers once clipped at the gate.

    Each channel's measured samples are taken in blocks of about ``block`` samples (a motion that
    lasts a few seconds of a long session shows in its blocks), each block at the frequencies
    ``k / (oversample span)``, ``k = 1 .. oversample L / 2`` (``span`` its duration, ``L`` its
    samples: up to the mean Nyquist frequency; oversampled so that a line between the ``1 / span``
    grid points keeps its height); ``M`` counts every ordinate evaluated (conservative: the
    oversampled ones are not independent).

    Args:
        residual: ``(*, T)`` measurement minus smoothed value, NaN where not measured.
        variance: ``(*, T)`` the measurement variance the smoother used (inf / NaN: not measured).
        t: ``(T,)`` seconds, non-decreasing.
        block: samples per block (blocks of ``block`` to ``2 block - 1`` samples).
        clip: normalised residuals are clipped to ``[-clip, clip]`` first (e.g. the square root of
            the outlier gate's 1-dof threshold); None = not clipped.
        pool_dims: dimensions of ``residual[..., T]`` (non-negative, before T) tested as one group
            (e.g. the three axes of one point): ``M`` is their total and the verdict is shared.
        oversample: frequencies per ``1 / span``.

    Returns:
        ``(*,)`` float64 false-alarm probability of the largest ordinate under the assumed noise
        (small: a line above it); 1 for channels with fewer than 8 measured samples.
    """
    r, v, times = _np(residual), _np(variance), _np(t).reshape(-1)
    if r.shape != v.shape or r.ndim < 1 or times.shape != r.shape[-1:]:
        raise ValueError(f"residual and variance must have one shape (*, T) and t (T,), got {tuple(r.shape)} / "
                         f"{tuple(v.shape)} / {tuple(times.shape)}")
    if block < 8 or oversample < 1:
        raise ValueError(f"residual_line_false_alarm needs block >= 8 and oversample >= 1, got {block}, {oversample}")
    with np.errstate(invalid="ignore", divide="ignore"):
        y = r / np.sqrt(v)
    ok = np.isfinite(y)
    if clip is not None:
        y = np.clip(y, -clip, clip)
    channels, ok_flat = y.reshape(-1, y.shape[-1]), ok.reshape(-1, y.shape[-1])
    peak = np.zeros(channels.shape[0])  # largest ordinate per channel
    count = np.zeros(channels.shape[0])  # ordinates tested per channel
    for c in range(channels.shape[0]):  # a few channels (hands x axes); their blocks at once
        seq, at = channels[c, ok_flat[c]], times[ok_flat[c]]
        n = seq.size
        if n < 8:
            continue
        k = max(1, n // block)
        L = n // k  # k blocks of L samples (fewer than k samples between them left out)
        index = np.round(np.linspace(0, n - L, k)).astype(np.int64)[:, None] + np.arange(L)
        block_t, block_y = at[index], seq[index]  # (k, L)
        span = block_t[:, -1] - block_t[:, 0]
        usable = span > 0
        if not usable.any():
            continue
        ordinates = lomb_scargle(block_t[usable], block_y[usable], 1.0 / (oversample * span[usable]),
                                 oversample * (L // 2))
        peak[c], count[c] = ordinates.max(), ordinates.size
    peak, count = peak.reshape(r.shape[:-1]), count.reshape(r.shape[:-1])
    for d in pool_dims:
        peak = np.broadcast_to(peak.max(d, keepdims=True), peak.shape)
        count = np.broadcast_to(count.sum(d, keepdims=True), count.shape)
    # false-alarm probability of the largest of `count` exponential ordinates, computed stably
    false_alarm = np.where(count > 0, -np.expm1(count * np.log1p(-np.exp(-np.maximum(peak, 1e-12)))), 1.0)
    return torch.from_numpy(np.asarray(false_alarm, dtype=np.float64)).to(residual.device)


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


def _product_table(conjugate_first: bool = False) -> np.ndarray:
    """``(16, 4)`` table ``C`` of the Hamilton product: ``(a b)_i = sum_j a_j (C b)_{4i+j}``
    (``a`` conjugated first when asked), so a product over all channels is one small matmul."""
    C = np.zeros((4, 4, 4))
    for i, j, k, sign in ((0, 0, 0, 1), (0, 1, 1, -1), (0, 2, 2, -1), (0, 3, 3, -1),
                          (1, 0, 1, 1), (1, 1, 0, 1), (1, 2, 3, 1), (1, 3, 2, -1),
                          (2, 0, 2, 1), (2, 2, 0, 1), (2, 3, 1, 1), (2, 1, 3, -1),
                          (3, 0, 3, 1), (3, 3, 0, 1), (3, 1, 2, 1), (3, 2, 1, -1)):
        C[i, j, k] = sign * (-1 if conjugate_first and j > 0 else 1)
    return C.reshape(16, 4)


_PRODUCT, _CONJUGATE_PRODUCT = _product_table(), _product_table(True)


def _np_q_mul(a: np.ndarray, b: np.ndarray, table: np.ndarray = _PRODUCT) -> np.ndarray:
    """Hamilton product of component-first quaternions ``(4, N)`` (w, x, y, z)."""
    return np.einsum("ijn,jn->in", (table @ b).reshape(4, 4, -1), a)


def _np_exp(rotvec: np.ndarray) -> np.ndarray:
    """``(3, N)`` rotation vectors -> ``(4, N)`` quaternions (as :func:`_exp`).

    ``sin(a / 2) / a`` needs no branch at ``a = 0``: the vector it multiplies is 0 there, and for
    a tiny ``a`` it is 1/2 to rounding."""
    angle = np.sqrt(np.add.reduce(rotvec * rotvec, 0))
    half = 0.5 * angle
    return np.concatenate((np.cos(half)[None], rotvec * (np.sin(half) / np.maximum(angle, 1e-300))[None]))


def _np_log(q: np.ndarray) -> np.ndarray:
    """``(4, N)`` quaternions -> ``(3, N)`` rotation vectors of the shorter arc (as :func:`_log`).

    ``angle / s = 2 atan2(s, w) / s`` needs no branch near ``s = 0``: atan2 of a tiny ``s`` is
    ``s / w`` to rounding, and at ``s = 0`` the vector part it multiplies is 0."""
    v = q[1:] * np.where(q[0] < 0, -1.0, 1.0)  # the shorter arc
    s = np.sqrt(np.add.reduce(v * v, 0))
    return v * (2.0 * np.arctan2(s, np.abs(q[0])) / np.maximum(s, 1e-300))


def _np_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``log(a^-1 b)``, component first."""
    return _np_log(_np_q_mul(a, b, _CONJUGATE_PRODUCT))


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
    robust: float | None = None,
    allocate=None,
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
        robust: Huber threshold of the log-likelihood on ``|innovation|^2 / S`` (as
            :func:`select_noise`; e.g. the 3-dof gate); None = Gaussian.
        allocate: where the forward pass keeps its per-step states (quaternions, rates and
            covariances and their predictions, ``(T, ...)`` float64, six of them) for the
            backward pass, as :func:`smooth_channels`'s; None: numpy arrays.

    Returns:
        :class:`RotationResult` in ``q``'s dtype and device; ``log_likelihood`` ``(*,)`` float64 is
        the forward pass's Gaussian log-likelihood of the measured rotation vectors (innovations).
    """
    _check_order(order)
    if q.dim() < 2 or q.shape[-1] != 4 or variance.shape != q.shape[:-1]:
        raise ValueError(f"q must be (*, T, 4) with variance (*, T), got {tuple(q.shape)} / {tuple(variance.shape)}")
    n = order
    r = _rotation_inputs(q, variance, t, psd, order, derivative_prior_std, initial)
    B, N, T, lead = r.batch, r.rot.shape[-1], r.T, len(r.batch)
    if B != tuple(q.shape[:-2]):
        raise ValueError(f"psd must be a scalar or broadcast to q's batch shape {tuple(q.shape[:-2])}, got {B}")
    # the forward states, their predictions and covariances (symmetrised for the backward pass),
    # written into their stores a block of steps at a time
    smoothing = not causal and T >= 2
    shapes = {"rotation": r.rot.shape, "rates": r.rates.shape, "covariance": r.P.shape}
    shapes.update({"predicted_" + name: shape for name, shape in shapes.items()})
    stores = [_step_store(allocate, name, (T, *shape)) for name, shape in shapes.items()]
    block = min(T, _LIKELIHOOD_BLOCK)
    writers = [_StepWriter(st, shape, block, smoothing and "covariance" in name)
               for st, (name, shape) in zip(stores, shapes.items())]
    log_likelihood = torch.from_numpy(np.asarray(-0.5 * _rotation_forward(r, gate, robust, writers)).reshape(B)).to(q.device)
    del writers
    unit = lambda a: a / np.sqrt((a * a).sum(1, keepdims=True))  # noqa: E731
    out = lambda a: _torch(_steps_last(a.reshape(*a.shape[:-1], *B), lead), q)  # noqa: E731
    if not smoothing:
        f_rot, f_rates, f_cov = (_rows(st, 0, T) for st in stores[:3])
        return RotationResult(out(unit(f_rot)), out(f_rates), out(f_cov[:, 0, 0]), out(f_cov), log_likelihood)
    # the backward pass: the forward states read back a block of steps at a time with their gains;
    # of the smoothed covariance only the variance is kept
    rot, rates, P = (_rows(st, T - 1, T)[0].copy() for st in stores[:3])
    s_rot, s_rates, s_var = np.empty((T, *rot.shape)), np.empty((T, *rates.shape)), np.empty((T, N))
    s_rot[-1], s_rates[-1], s_var[-1] = rot, rates, P[0, 0]
    delta = np.empty((n, *rates.shape[1:]))
    for k, Gk, (f_rot, f_rates, Pf, p_rot, p_rates, Pp), b in _backwards(stores, r.f, T, pf=2, pp=5):
        # error of the smoothed next state against the prediction, as (n, 3): rotation vector, rates
        delta[0] = _np_difference(p_rot[b + 1], rot)
        delta[1:] = rates - p_rates[b + 1]
        correction = np.einsum("ijn,jcn->icn", Gk, delta)  # (n, 3, N)
        rot = _np_q_mul(f_rot[b], _np_exp(correction[0]))
        rates = f_rates[b] + correction[1:]
        P = _backward_covariance(P, Pf[b], Pp[b + 1], Gk)
        s_rot[k], s_rates[k], s_var[k] = rot, rates, P[0, 0]
    del stores
    return RotationResult(out(unit(s_rot)), out(s_rates), out(s_var), log_likelihood=log_likelihood)


def _rotation_forward(r: "_RotationInputs", gate: float | None, robust: float | None, writers=()) -> np.ndarray:
    """The error-state filter's forward pass over ``r``'s steps, a block of
    :data:`_LIKELIHOOD_BLOCK` steps at a time: minus twice its log-likelihood ``(N,)`` (the steps'
    scores summed in the order of one ``(T, N)`` sum: each block's scores below their running sum,
    row 0). With ``writers`` (:class:`_StepWriter` of rotation, rates, covariance, then their
    predictions) every step's states are kept, each block written when it ends; no other
    per-step state (the measurements expanded to the channels a block at a time)."""
    B, N, T = r.batch, r.rot.shape[-1], r.T
    block = min(T, _LIKELIHOOD_BLOCK)
    squared_b, S_b, used_b = np.empty((block, N)), np.empty((block, N)), np.empty((block, N))
    scores = np.zeros((block + 1, N))
    buffers = [w.buffer for w in writers]
    steps = [list(d) for d in r.f]
    rot, rates, P = r.rot, r.rates, r.P
    for k0 in range(0, T, block):
        k1 = min(T, k0 + block)
        targets, mask, variances = (_expand_channels(a[k0:k1], c, B) for a, c in ((r.targets, 1), (r.mask, 0), (r.variances, 0)))
        for k in range(k0, k1):
            fk = [None] + [steps[d][k] for d in range(1, P.shape[0])]
            b = k - k0
            rot, rates, P, rot_p, rates_p, Pp, squared, S, m = _rotation_step(rot, rates, P, fk, r.unit_noise[k] * r.psd,
                                                                             variances[b], mask[b], targets[b], gate)
            squared_b[b], S_b[b], used_b[b] = squared, S, m
            if buffers:
                buffers[0][b], buffers[1][b], buffers[2][b] = rot, rates, P
                buffers[3][b], buffers[4][b], buffers[5][b] = rot_p, rates_p, Pp
        for w in writers:
            w.flush(k1)
        scores[1:k1 - k0 + 1] = _rotation_scores(squared_b[:k1 - k0], S_b[:k1 - k0], used_b[:k1 - k0], robust)
        scores[0] = scores[:k1 - k0 + 1].sum(0) if k0 else scores[1:k1 - k0 + 1].sum(0)
    return scores[0]


@dataclass
class _RotationInputs:
    """:func:`rotation_smoother`'s prior and per-step inputs, component first, channels last."""

    batch: tuple  # B, the channels' shape
    T: int
    rot: np.ndarray  # (4, N) prior quaternion, N = prod(B)
    rates: np.ndarray  # (n-1, 3, N)
    P: np.ndarray  # (n, n, N)
    f: list  # diagonals of F, (T, N) or (T, 1) each
    unit_noise: np.ndarray  # (T, n, n, N or 1)
    psd: np.ndarray  # (1, 1, N)
    targets: np.ndarray  # (T, 4, *Bq) measured quaternions (identity where missing), Bq broadcastable to B
    mask: np.ndarray  # (T, *Bq) 1.0 where measured
    variances: np.ndarray  # (T, *Bq) 1 where missing


def _rotation_inputs(q, variance, t, psd, order, derivative_prior_std, initial=None) -> _RotationInputs:
    """The channels ``B`` are ``q``'s batch shape broadcast with ``psd``'s (one measured sequence
    for many PSD candidates); the measurements keep ``q``'s own batch shape."""
    n = order
    q64, var64 = _np(q), _np(variance)
    shape = q64.shape[:-1]
    B = tuple(np.broadcast_shapes(shape[:-1], np.shape(_np(psd))))
    full = (*B, shape[-1])
    lead = len(shape) - 1
    with np.errstate(invalid="ignore"):
        measured = np.isfinite(q64).all(-1) & np.isfinite(var64) & (var64 > 0)
    q64 = np.where(measured[..., None], q64, np.array([1.0, 0.0, 0.0, 0.0]))
    q64 = q64 / np.linalg.norm(q64, axis=-1, keepdims=True)
    dt = _time_steps(t, full)
    f = _diagonals(dt, order)
    unit_noise = _unit_noise(dt, order)
    psd = np.broadcast_to(_np(psd), B)[None, None]
    # prior: the first measured rotation (identity where none) with its variance
    first = np.argmax(measured, axis=-1)
    rot = np.broadcast_to(np.take_along_axis(q64, first[..., None, None], -2)[..., 0, :], (*B, 4))
    rates = np.zeros((*B, n - 1, 3))
    P = np.zeros((*B, n, n))
    P[..., 0, 0] = np.take_along_axis(np.where(measured, var64, 1.0), first[..., None], -1)[..., 0]
    for i in range(1, n):
        P[..., i, i] = float(derivative_prior_std[i - 1]) ** 2
    if initial is not None:
        if initial.covariance is None:
            raise ValueError("initial must be a forward (causal) rotation_smoother result with its covariance")
        rot = np.broadcast_to(_np(initial.quaternion[..., -1, :]), rot.shape)
        rates = np.broadcast_to(_np(initial.rates[..., -1, :, :]), rates.shape)
        P = np.broadcast_to(_np(initial.covariance[..., -1, :, :]), P.shape)
    # component first, the channels flattened last (module notes)
    flat = lambda a, c: a.reshape(*a.shape[:c], -1)  # noqa: E731
    channels_last = lambda a, c: np.ascontiguousarray(flat(np.moveaxis(a, list(range(len(B))), list(range(-len(B), 0))), c))  # noqa: E731
    rot, rates, P = channels_last(rot, 1), channels_last(rates, 2), channels_last(P, 2)
    per_step = lambda a, c: flat(a if all(d == 1 for d in a.shape[c:]) else np.broadcast_to(a, (*a.shape[:c], *B)), c)  # noqa: E731
    return _RotationInputs(B, shape[-1], rot, rates, P, [per_step(d, 1) for d in f], per_step(unit_noise, 3),
                           flat(psd, 2), _steps_first(q64, lead), _steps_first(measured, lead).astype(np.float64),
                           _steps_first(np.where(measured, var64, 1.0), lead))


def _rotation_step(rot, rates, P, fk, noise, variance, m, target, gate):
    """One forward step of the error-state filter over channels ``N`` (component first): the
    predictions ``rot_p (4, N)``, ``rates_p (n-1, 3, N)``, ``Pp (n, n, N)``, the update, the
    squared innovation and its variance ``S``, and the mask the gate left."""
    n = P.shape[0]
    increment = fk[1] * rates[0]  # the rates' integral over the step
    if n == 3:
        increment = increment + fk[2] * rates[1]
    rot_p = _np_q_mul(rot, _np_exp(increment))
    rates_p = _predict_state(rates, fk[:n - 1])
    Pp = _predict_covariance(P, fk, noise)
    S = Pp[0, 0] + variance
    K = Pp[:, 0] / S  # (n, *B), the same on each axis
    innovation = _np_difference(rot_p, target) * m  # (3, *B)
    squared = np.add.reduce(innovation * innovation, 0)
    if gate is not None:
        m = m * (squared / S <= gate)
        innovation, squared = innovation * m, squared * m
    rot = _np_q_mul(rot_p, _np_exp(K[0] * innovation))
    rates = rates_p + K[1:, None] * innovation[None]
    P = Pp - K[:, None] * K[None] * (S * m)
    return rot, rates, P, rot_p, rates_p, Pp, squared, S, m


def _rotation_scores(squared, S, used, robust):
    """Per step, minus twice the log-likelihood of the 3-vector innovations (constants left out)."""
    nis = squared / S
    return used * 3 * np.log(S) + (nis if robust is None else _huber(nis, robust))


def rotation_log_likelihood(
    q: Tensor, variance: Tensor, t: Tensor, psd: Tensor | float, order: int = 2,
    derivative_prior_std: tuple[float, ...] = (5.0, 50.0), gate: float | None = None, robust: float | None = None,
) -> Tensor:
    """The forward pass's log-likelihood of :func:`rotation_smoother`, and nothing else: for a PSD
    search, one measured sequence against many candidates with no per-step state kept (the
    innovations are scored a block of steps at a time).

    Args:
        q, variance, t, order, derivative_prior_std, gate, robust: as :func:`rotation_smoother`.
        psd: ``(*P)`` PSDs, broadcast with ``q``'s batch ``(*Q)`` (e.g. ``(G, 2)`` candidates
            for ``q (2, T, 4)``).

    Returns:
        ``(*B,)`` float64, ``B`` = ``Q`` and ``P`` broadcast; equal to ``rotation_smoother(q`` and
        ``variance`` expanded to ``B, ..., causal=True).log_likelihood``.
    """
    _check_order(order)
    if q.dim() < 2 or q.shape[-1] != 4 or variance.shape != q.shape[:-1]:
        raise ValueError(f"q must be (*, T, 4) with variance (*, T), got {tuple(q.shape)} / {tuple(variance.shape)}")
    r = _rotation_inputs(q, variance, t, psd, order, derivative_prior_std)
    return torch.from_numpy(np.asarray(-0.5 * _rotation_forward(r, gate, robust)).reshape(r.batch)).to(q.device)


def _expand_channels(a: np.ndarray, c: int, B: tuple) -> np.ndarray:
    """``(K, *comp, *Bq)`` per-step inputs (``c`` component dimensions) -> ``(K, *comp, N)``
    contiguous, ``Bq`` broadcast to the channels ``B``, ``N = prod(B)``."""
    K, comp, Bq = a.shape[0], a.shape[1:1 + c], a.shape[1 + c:]
    pad = (1,) * (len(B) - len(Bq))
    return np.ascontiguousarray(np.broadcast_to(a.reshape(K, *comp, *pad, *Bq), (K, *comp, *B))).reshape(K, *comp, -1)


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
