"""Sequential design: where to evaluate next, and a loop that integrates a black box."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from gpytorch.kernels import Kernel
from torch import Tensor

from bq import _linalg
from bq.embeddings import initial_variance, kernel_mean
from bq.embeddings.registry import check_pair
from bq.exceptions import InputDataError, UnsupportedError
from bq.fitting import check_lengthscales, fit_hyperparameters
from bq.inputs import check_kernel, evaluate_integrand, kernel_like
from bq.integrate import integrate
from bq.measures import Measure, UniformMeasure
from bq.measures.base import check_measure
from bq.posterior import IntegralPosterior
from bq.validation import as_tensor, check_finite, check_generator, check_int, check_real

__all__ = ["AdaptiveResult", "adaptive_integrate", "integral_variance", "select_points"]


def integral_variance(
    kernel: Kernel, measure: Measure, x: Tensor, candidates: Tensor, *, noise: float = 0.0
) -> Tensor:
    r"""Posterior variance of the integral after adding each candidate to the design ``x``.

    The variance does not depend on the values of the integrand, so it is known before they are
    observed. With :math:`v` the current variance, :math:`C = (K + \sigma^2 I)^{-1}`:

    .. math::
        v(x_*) = v - \frac{(z(x_*) - k_*^\top C Z)^2}{k(x_*, x_*) + \sigma^2 - k_*^\top C k_*}.

    Args:
        kernel: the GP kernel.
        measure: a scalar measure (one component).
        x: ``M x D`` current design (``M`` may be 0).
        candidates: ``N x D`` candidate points.
        noise: noise variance of every evaluation.

    Returns:
        ``N`` variances.
    """
    _check_design_pair(kernel, measure, "integral_variance")
    x = _points(x, "x", measure)
    candidates = _points(candidates, "candidates", measure, like=x, allow_empty=False)
    noise = check_real(noise, "noise", minimum=0.0)
    kernel = kernel_like(kernel, candidates, warn=False)
    measure = measure.to(dtype=candidates.dtype, device=candidates.device)
    z0 = initial_variance(kernel, measure).reshape(())
    zc = kernel_mean(kernel, measure, candidates).squeeze(-1)  # N
    kcc = kernel(candidates, diag=True) + noise  # N
    if x.shape[-2] == 0:
        return (z0 - zc.square() / kcc).clamp_min(0.0)
    gram = kernel(x).to_dense() + noise * torch.eye(x.shape[-2], dtype=x.dtype, device=x.device)
    chol = _linalg.cholesky(gram)
    w = torch.linalg.solve_triangular(chol, kernel_mean(kernel, measure, x), upper=False)  # M x 1
    a = torch.linalg.solve_triangular(chol, kernel(x, candidates).to_dense(), upper=False)  # M x N
    current = z0 - w.square().sum()
    gain = (zc - (a * w).sum(-2)).square()
    denom = (kcc - a.square().sum(-2)).clamp_min(torch.finfo(x.dtype).eps * kcc.abs().max())
    return (current - gain / denom).clamp_min(0.0)


def select_points(
    kernel: Kernel,
    measure: Measure,
    x: Tensor,
    num_points: int | None = None,
    *,
    batch_size: int | None = None,
    noise: float = 0.0,
    candidates: Tensor | None = None,
    num_candidates: int = 1024,
    refine_steps: int = 30,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Choose ``num_points`` new points that minimise the integral's posterior variance: a
    batch to evaluate in parallel.

    Points are chosen greedily, one at a time, each as if the ones before it had been observed
    (fantasised observations: the variance does not depend on the unseen values, so nothing is
    guessed). With fixed hyperparameters and the same candidates the batch is therefore exactly
    the points that sequential design would choose one evaluation at a time; it differs from
    sequential design only in that the hyperparameters cannot be refitted inside the batch.
    Each point is the best of ``candidates`` (by default ``num_candidates`` draws from the
    measure's sampling law), then refined by gradient descent on the variance for
    ``refine_steps`` Adam steps (kept inside a box measure).

    Args:
        kernel: the GP kernel.
        measure: a scalar measure.
        x: ``M x D`` current design (``M`` may be 0).
        num_points: how many points to add (an integer >= 1; 1 by default).
        batch_size: the same as ``num_points``, by its name in parallel evaluation (give one of
            the two).
        noise: noise variance of every evaluation (>= 0).
        candidates: ``N x D`` candidate points (``N >= 1``); by default fresh draws of the measure.
        num_candidates: how many draws when ``candidates`` is not given (>= 1).
        refine_steps: Adam steps refining each chosen point (>= 0).
        generator: random generator for the candidate draws.

    Returns:
        ``num_points x D`` points.
    """
    _check_design_pair(kernel, measure, "select_points")
    x = _points(x, "x", measure)
    if candidates is not None:
        candidates = _points(candidates, "candidates", measure, like=x, allow_empty=False)
    if num_points is not None and batch_size is not None:
        raise InputDataError(
            f"Expected `num_points` or `batch_size`, not both; got {num_points!r} and "
            f"{batch_size!r}."
        )
    if batch_size is not None:
        num_points = check_int(batch_size, "batch_size", minimum=1)
    num_points = check_int(1 if num_points is None else num_points, "num_points", minimum=1)
    noise = check_real(noise, "noise", minimum=0.0)
    num_candidates = check_int(num_candidates, "num_candidates", minimum=1)
    refine_steps = check_int(refine_steps, "refine_steps", minimum=0)
    check_generator(generator)
    chosen = []
    design = x
    for _ in range(num_points):
        pool = candidates
        if pool is None:
            pool = measure.sample(num_candidates, generator=generator).to(x)
        with torch.no_grad():
            scores = integral_variance(kernel, measure, design, pool, noise=noise)
        best = pool[scores.argmin()].clone()
        if refine_steps > 0:
            best = _refine(kernel, measure, design, best, noise, refine_steps)
        chosen.append(best)
        design = torch.cat([design, best.unsqueeze(0)], dim=0)
    return torch.stack(chosen)


def _points(
    value, name: str, measure: Measure, like: Tensor | None = None, allow_empty: bool = True
) -> Tensor:
    """An ``N x D`` finite tensor (in ``like``'s dtype when given)."""
    points = check_finite(as_tensor(value, name, dtype=None if like is None else like.dtype), name)
    if points.dim() != 2 or points.shape[-1] != measure.dim:
        raise InputDataError(
            f"Expected `{name}` of shape `N x {measure.dim}`, got {tuple(points.shape)}."
        )
    if not allow_empty and points.shape[0] == 0:
        raise InputDataError(f"Expected `{name}` to hold at least one point, got shape (0, D).")
    return points


def _check_design_pair(kernel, measure, caller: str) -> None:
    """The kernel and a scalar measure without batch dimensions, with an embedding."""
    check_kernel(kernel)
    check_measure(measure)
    if measure.num_components != 1:
        raise UnsupportedError(
            f"{caller} supports scalar measures only, got `measure` {type(measure).__name__} "
            f"with {measure.num_components} components."
        )
    if len(measure.batch_shape) or len(getattr(kernel, "batch_shape", ())):
        raise UnsupportedError(
            f"{caller} supports a kernel and a `measure` without batch dimensions, got "
            f"{tuple(kernel.batch_shape)} and {tuple(measure.batch_shape)}."
        )
    check_pair(kernel, measure)
    check_lengthscales(kernel, measure.dim, f"the measure lives on R^{measure.dim}")


def _refine(kernel, measure, design, start, noise, steps):
    point = start.clone().requires_grad_(True)
    scale = float(design.std(0).mean()) if design.shape[0] > 1 else 1.0
    optimizer = torch.optim.Adam([point], lr=0.02 * max(scale, 1e-3))
    best, best_value = start, None
    for _ in range(steps):
        value = integral_variance(kernel, measure, design, point.unsqueeze(0), noise=noise)[0]
        if best_value is None or value.item() < best_value:
            best, best_value = point.detach().clone(), value.item()
        # differentiate with respect to the point only: the kernel's parameters are left alone
        (point.grad,) = torch.autograd.grad(value, point)
        optimizer.step()
        if isinstance(measure, UniformMeasure):
            with torch.no_grad():
                point.copy_(torch.maximum(torch.minimum(point, measure.upper), measure.lower))
    return best


@dataclass
class AdaptiveResult:
    """Outcome of :func:`adaptive_integrate`: the final posterior and the evaluations."""

    posterior: IntegralPosterior
    x: Tensor
    y: Tensor
    history: list[dict] = field(default_factory=list)
    converged: bool = False


def adaptive_integrate(
    f: Callable[[Tensor], Tensor],
    kernel: Kernel,
    measure: Measure,
    *,
    num_initial: int = 5,
    budget: int = 50,
    target_std: float | None = None,
    batch_size: int = 1,
    fit: bool = True,
    noise: float = 0.0,
    generator: torch.Generator | None = None,
    callback: Callable[[int, IntegralPosterior], None] | None = None,
) -> AdaptiveResult:
    """Integrate a black-box ``f`` by sequential Bayesian quadrature.

    Starts from ``num_initial`` draws of the measure, then adds ``batch_size`` points at a time
    chosen by :func:`select_points`, refitting the hyperparameters by marginal likelihood when
    ``fit`` is true, until the posterior standard deviation falls below ``target_std`` or
    ``budget`` evaluations have been spent.

    Args:
        f: maps ``N x D`` points to ``N`` values.
        kernel: the GP kernel (fitted in place when ``fit``).
        measure: a scalar measure.
        num_initial: initial design size.
        budget: total number of evaluations of ``f``.
        target_std: stop once the posterior standard deviation is at most this.
        batch_size: points added per round, chosen together by :func:`select_points` and
            evaluated as one call of ``f`` (with ``N = batch_size`` points: ``f`` may evaluate
            them in parallel); the hyperparameters are refitted between rounds.
        fit: refit hyperparameters (and noise) every round.
        noise: the noise variance when ``fit`` is false (or its floor when it is true).
        generator: random generator for the initial design and candidates.
        callback: called as ``callback(num_evaluations, posterior)`` after every round.

    Returns:
        An :class:`AdaptiveResult`.
    """
    if not callable(f):
        raise InputDataError(f"Expected `f` to be a callable, got {type(f).__name__}.")
    _check_design_pair(kernel, measure, "adaptive_integrate")
    num_initial = check_int(num_initial, "num_initial", minimum=1)
    budget = check_int(budget, "budget", minimum=1)
    batch_size = check_int(batch_size, "batch_size", minimum=1)
    if target_std is not None:
        target_std = check_real(target_std, "target_std", minimum=0.0)
    if not isinstance(fit, bool):
        raise InputDataError(f"Expected `fit` to be a bool, got {fit!r}.")
    noise = check_real(noise, "noise", minimum=0.0)
    check_generator(generator)
    if callback is not None and not callable(callback):
        raise InputDataError(
            f"Expected `callback` to be a callable or None, got {type(callback).__name__}."
        )
    x = measure.sample(min(num_initial, budget), generator=generator)
    y = evaluate_integrand(f, x)
    history: list[dict] = []
    fitted = False
    while True:
        if fit and x.shape[0] >= 3:
            # warm start from the previous round's optimum after the first fit
            result = fit_hyperparameters(kernel, x, y, initialize=not fitted, max_iter=100)
            fitted = True
            current_noise = max(float(result.noise), noise)
        else:
            current_noise = noise
        with torch.no_grad():
            posterior = integrate(kernel, measure, x, y, noise=current_noise)
        std = float(posterior.stddev)
        history.append({"num_evaluations": x.shape[0], "mean": float(posterior.mean), "std": std})
        if callback is not None:
            callback(x.shape[0], posterior)
        converged = target_std is not None and std <= target_std
        if converged or x.shape[0] >= budget:
            return AdaptiveResult(posterior, x, y, history, converged)
        q = min(batch_size, budget - x.shape[0])
        new = select_points(
            kernel, measure, x, batch_size=q, noise=current_noise, generator=generator
        )
        x = torch.cat([x, new.detach()], dim=0)
        y = torch.cat([y, evaluate_integrand(f, new.detach())], dim=0)
