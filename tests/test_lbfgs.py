"""kernels/lbfgs.py: batched L-BFGS against scipy's L-BFGS-B on each problem alone."""

import numpy as np
import pytest
import scipy.optimize
import torch

from handtraj.kernels.lbfgs import compiled_advance, lbfgs_advance, lbfgs_start, lbfgs_trial, minimise_batched

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def rosenbrock(x: torch.Tensor) -> torch.Tensor:
    """``(B,)`` the n-dimensional Rosenbrock function of each row of ``x (B, n)``."""
    return (100 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1 - x[:, :-1]) ** 2).sum(-1)


def with_gradient(function):
    def evaluate(x: torch.Tensor):
        x = x.detach().requires_grad_(True)
        value = function(x)
        (gradient,) = torch.autograd.grad(value.sum(), x)
        return value.detach(), gradient
    return evaluate


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_each_problem_reaches_scipys_minimum(dtype, device):
    """Rosenbrock from six random starts: every problem ends where scipy's L-BFGS-B, run on it
    alone, ends (the global minimum at 1, or the local one some starts fall into)."""
    starts = torch.randn(6, 8, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    state = minimise_batched(with_gradient(rosenbrock), starts.to(device=device, dtype=dtype), iterations=300)
    for b in range(starts.shape[0]):
        reference = scipy.optimize.minimize(scipy.optimize.rosen, starts[b].numpy(), jac=scipy.optimize.rosen_der,
                                            method="L-BFGS-B", options={"gtol": 1e-10, "ftol": 1e-15})
        tolerance = 1e-3 if dtype == torch.float32 else 1e-6
        assert abs(float(state.f[b]) - reference.fun) < tolerance * max(1.0, reference.fun), b
        np.testing.assert_allclose(state.x[b].double().cpu().numpy(), reference.x, atol=20 * tolerance ** 0.5)


def test_problems_do_not_wait_for_each_other():
    """A problem's path is its own: solved in a batch beside a badly scaled one, it is where it is
    when solved alone (shared line searches would shorten its steps to the other's)."""
    scales = torch.tensor([1.0, 1e4])

    def quadratic(x):
        return 0.5 * (scales.view(-1, 1) * torch.linspace(1, 50, x.shape[1]) * x ** 2).sum(-1)

    start = torch.ones(2, 20, dtype=torch.float64)
    together = minimise_batched(with_gradient(quadratic), start, iterations=40)

    def first_alone(x):
        return 0.5 * (torch.linspace(1, 50, x.shape[1]) * x ** 2).sum(-1)

    alone = minimise_batched(with_gradient(first_alone), start[:1], iterations=40)
    torch.testing.assert_close(together.x[0], alone.x[0], rtol=0, atol=1e-12)
    assert bool((together.f < 1e-8 * quadratic(start)).all())  # both converged


def test_the_value_never_rises_and_bad_trials_are_refused():
    """Every accepted point has a value no higher than the one before (Armijo), and a trial
    whose value is not finite (outside the function's domain) is refused, the step shortened."""
    def log_barrier(x):  # finite only for x < 1, minimum at x = 0.5 in every coordinate
        inside = (x < 1).all(-1)
        value = ((x - 0.5) ** 2).sum(-1) * 50 - torch.log(1 - x).sum(-1)
        return torch.where(inside, value, torch.full_like(value, float("inf")))

    evaluate = with_gradient(log_barrier)
    x = torch.full((3, 4), -3.0, dtype=torch.float64)
    f, g = evaluate(x)
    state = lbfgs_start(x, f, g, history=5)
    values = [state.f]
    for _ in range(60):
        x_trial, direction = lbfgs_trial(state)
        f_trial, g_trial = evaluate(x_trial)
        state = lbfgs_advance(state, direction, x_trial, f_trial, g_trial)[0]
        assert bool(torch.isfinite(state.f).all())
        values.append(state.f)
    values = torch.stack(values)
    assert bool((values.diff(dim=0) <= 1e-12).all())
    root = scipy.optimize.brentq(lambda v: 100 * (v - 0.5) + 1 / (1 - v), -1, 0.999)  # where the derivative is 0
    torch.testing.assert_close(state.x, torch.full_like(state.x, root), rtol=0, atol=1e-6)


def test_compiled_advance_matches_the_eager_one():
    """:func:`compiled_advance` (one graph) takes the same steps as the eager update."""
    evaluate = with_gradient(rosenbrock)
    start = torch.randn(3, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    eager = minimise_batched(evaluate, start, iterations=40, history=5)
    compiled = minimise_batched(evaluate, start, iterations=40, history=5, compiled=True)
    torch.testing.assert_close(compiled.x, eager.x, rtol=1e-9, atol=1e-9)
    assert compiled_advance() is compiled_advance()  # built once per process


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(B, n\)"):
        lbfgs_start(torch.zeros(3), torch.zeros(1), torch.zeros(3))
