"""L-BFGS over a batch of independent problems, one evaluation per iteration, on torch tensors.

``torch.optim.LBFGS`` solves one problem: a batch of independent ones (the online fit's hands and
starts) shares its history, its step and its line search, so one problem that needs a short step
holds every other back, and each iteration runs a strong-Wolfe line search in Python (tens of
small tensor calls besides the evaluation). On the online fit's windows (6 frames, a few hands) the
evaluation is ~0.1 ms and that bookkeeping several times more. This one keeps everything per
problem and spends exactly one evaluation per iteration:

- the direction from the two-loop recursion over the last ``history`` pairs ``(s, y)`` of that
  problem, the initial inverse Hessian ``gamma I`` with ``gamma = s.y / y.y`` of its newest pair
  (Nocedal & Wright, "Numerical Optimization", 2nd ed., 2006, algorithms 7.4-7.5); a problem
  without history, or whose direction is not a descent one, takes the steepest descent
  ``-g / max(1, |g|_1)`` (``torch.optim.LBFGS``' first step);
- a trial step ``x + t d`` evaluated for every problem at once; accepted per problem where it
  satisfies Armijo's sufficient decrease (``f(x + t d) <= f(x) + c1 t g.d``), else ``t`` shrinks to
  the minimiser of the quadratic through ``f(x)``, ``g.d`` and ``f(x + t d)``, clamped to
  ``[0.1 t, 0.5 t]`` (backtracking, N&W sec. 3.5), and the problem waits at ``x``; after an
  accepted step the next trial starts again at ``t = 1`` (no extrapolation: the quasi-Newton step
  is scaled by ``gamma``);
- an accepted pair is stored only with positive curvature (``s.y > 0``), so the inverse Hessian
  stays positive definite without Wolfe's curvature condition.

Every operation is over the whole batch with ``torch.where`` for the per-problem choices: no
branch on a tensor's value, so a step is the same sequence of calls at every iteration, and the
update between two evaluations compiles into one graph (:func:`compiled_advance`). Reference: :func:`scipy.optimize.minimize` (``L-BFGS-B``)
on each problem alone reaches the same minima (``tests/test_lbfgs.py``).
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import torch
from torch import Tensor

#: Armijo's sufficient-decrease constant (N&W's usual 1e-4)
ARMIJO_C1 = 1e-4


class LbfgsState(NamedTuple):
    """Where each of ``B`` problems stands (``n`` variables each, ``m`` pairs of history).

    x: ``(B, n)`` the accepted point. f: ``(B,)`` its value. g: ``(B, n)`` its gradient.
    s, y: ``(m, B, n)`` the last steps and gradient changes, newest last; rho: ``(m, B)``
    ``1 / s.y`` of each pair, 0 for an empty slot. t: ``(B,)`` the next trial's step length.
    """

    x: Tensor
    f: Tensor
    g: Tensor
    s: Tensor
    y: Tensor
    rho: Tensor
    t: Tensor


def lbfgs_start(x: Tensor, f: Tensor, g: Tensor, history: int = 10) -> LbfgsState:
    """The state at ``x (B, n)`` with value ``f (B,)`` and gradient ``g (B, n)``, no history yet."""
    if x.dim() != 2 or g.shape != x.shape or f.shape != x.shape[:1]:
        raise ValueError(f"x and g must be (B, n) and f (B,), got {tuple(x.shape)}, {tuple(g.shape)}, {tuple(f.shape)}")
    empty = x.new_zeros((history,) + tuple(x.shape))
    return LbfgsState(x, f, g, empty, empty.clone(), x.new_zeros((history, x.shape[0])), torch.ones_like(f))


def lbfgs_direction(state: LbfgsState, filled: int | None = None) -> Tensor:
    """``(B, n)`` the L-BFGS direction ``-H g`` of each problem (two-loop recursion; steepest
    descent ``-g / max(1, |g|_1)`` where a problem has no history or ``-H g`` is not a descent direction).

    ``filled``: at most this many of the newest slots hold a pair (the iterations so far: one pair
    per iteration at most); the recursion skips the rest, which are empty. None: all ``m``.
    """
    m = state.s.shape[0]
    filled = m if filled is None else max(1, min(int(filled), m))
    g, s, y, rho = state.g, state.s[m - filled:], state.y[m - filled:], state.rho[m - filled:]
    q = g
    alphas = []
    for i in range(s.shape[0] - 1, -1, -1):  # newest first; an empty slot has rho 0 and does nothing
        alpha = rho[i] * (s[i] * q).sum(-1)
        q = q - alpha.unsqueeze(-1) * y[i]
        alphas.append(alpha)
    newest_sy = torch.where(rho[-1] > 0, 1.0 / rho[-1].clamp(min=torch.finfo(rho.dtype).tiny), 0.0)
    yy = (y[-1] * y[-1]).sum(-1)
    has_history = (rho[-1] > 0) & (yy > 0)
    gamma = torch.where(has_history, newest_sy / yy.clamp(min=torch.finfo(yy.dtype).tiny), 1.0)
    r = gamma.unsqueeze(-1) * q
    for i, alpha in zip(range(s.shape[0]), reversed(alphas)):  # oldest first
        beta = rho[i] * (y[i] * r).sum(-1)
        r = r + (alpha - beta).unsqueeze(-1) * s[i]
    quasi_newton = -r
    steepest = -g / g.abs().sum(-1, keepdim=True).clamp(min=1.0)
    descent = has_history & ((quasi_newton * g).sum(-1) < 0)
    return torch.where(descent.unsqueeze(-1), quasi_newton, steepest)


def lbfgs_trial(state: LbfgsState, filled: int | None = None) -> tuple[Tensor, Tensor]:
    """``(x_trial (B, n), direction (B, n))``: the point each problem evaluates next (``filled``:
    :func:`lbfgs_direction`'s)."""
    direction = lbfgs_direction(state, filled)
    return state.x + state.t.unsqueeze(-1) * direction, direction


def lbfgs_step(state: LbfgsState, direction: Tensor, x_trial: Tensor, f_trial: Tensor, g_trial: Tensor) -> LbfgsState:
    """Accept or reject each problem's trial (:func:`lbfgs_trial`) given its value ``f_trial (B,)``
    and gradient ``g_trial (B, n)``; the new state (history and step length per problem)."""
    t = state.t
    slope = (state.g * direction).sum(-1)  # (B,) g.d < 0
    finite = torch.isfinite(f_trial) & torch.isfinite(g_trial).all(-1)
    accept = finite & (f_trial <= state.f + ARMIJO_C1 * t * slope)
    step = x_trial - state.x
    change = g_trial - state.g
    sy = (step * change).sum(-1)
    store = accept & (sy > 1e-10 * (change * change).sum(-1).sqrt() * (step * step).sum(-1).sqrt())
    rolled = lambda old, new: torch.cat((old[1:], new.unsqueeze(0)), dim=0)  # noqa: E731
    keep = store.view(1, -1, 1)
    s = torch.where(keep, rolled(state.s, step), state.s)
    y = torch.where(keep, rolled(state.y, change), state.y)
    rho = torch.where(store.view(1, -1), rolled(state.rho, 1.0 / torch.where(store, sy, 1.0)), state.rho)
    # a rejected trial: the minimiser of the quadratic through f(x), the slope and f(x + t d)
    rise = torch.where(finite, f_trial - state.f - slope * t, torch.inf)
    shrunk = (-slope * t * t / (2 * rise.clamp(min=torch.finfo(t.dtype).tiny))).clamp(0.1 * t, 0.5 * t)
    shrunk = torch.where(torch.isfinite(shrunk), shrunk, 0.5 * t)
    a = accept.unsqueeze(-1)
    return LbfgsState(torch.where(a, x_trial, state.x), torch.where(accept, f_trial, state.f),
                      torch.where(a, g_trial, state.g), s, y, rho, torch.where(accept, torch.ones_like(t), shrunk))


def lbfgs_advance(state: LbfgsState, direction: Tensor, x_trial: Tensor, f_trial: Tensor,
                  g_trial: Tensor) -> tuple[LbfgsState, Tensor, Tensor]:
    """:func:`lbfgs_step` then :func:`lbfgs_trial` (over every history slot): ``(state, x_trial,
    direction)`` for the next evaluation, one pure function of fixed shapes (:func:`compiled_advance`)."""
    state = lbfgs_step(state, direction, x_trial, f_trial, g_trial)
    return (state,) + lbfgs_trial(state)


@functools.cache
def compiled_advance():
    """:func:`lbfgs_advance` through ``torch.compile`` (inductor), built once per process: one call
    instead of ~100 small ones per iteration, where the problems are small enough (a few hundred
    variables each: the online fit) that those calls' dispatch is the iteration's cost. (Compiled
    into one graph with the online fit's energy and gradient, an iteration took longer.)"""
    return torch.compile(lbfgs_advance, dynamic=False)


def minimise_batched(evaluate: Callable[[Tensor], tuple[Tensor, Tensor]], x0: Tensor, iterations: int,
                     history: int = 10, compiled: bool = False) -> LbfgsState:
    """Minimise ``B`` independent problems from ``x0 (B, n)``.

    Args:
        evaluate: ``x (B, n) -> (f (B,), g (B, n))``, each problem's value and gradient (problem
            ``b``'s ``f`` may depend only on ``x[b]``).
        iterations: how many trial evaluations after the one at ``x0`` (each problem's accepted
            steps are at most this many).
        history: pairs kept per problem.
        compiled: the update between evaluations by :func:`compiled_advance` (one graph, the
            recursion over every history slot); else eager, over the slots filled so far.

    Returns:
        :class:`LbfgsState` after the last iteration (``x`` the best point found per problem).
    """
    f, g = evaluate(x0)
    state = lbfgs_start(x0, f, g, history)
    x_trial, direction = lbfgs_trial(state, filled=0)
    for iteration in range(iterations):
        f_trial, g_trial = evaluate(x_trial)
        if iteration + 1 == iterations:
            return lbfgs_step(state, direction, x_trial, f_trial, g_trial)
        if compiled:
            state, x_trial, direction = compiled_advance()(state, direction, x_trial, f_trial, g_trial)
        else:
            state = lbfgs_step(state, direction, x_trial, f_trial, g_trial)
            x_trial, direction = lbfgs_trial(state, filled=iteration + 1)
    return state
