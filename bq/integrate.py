"""``bq.integrate``: the posterior of an integral under a GP prior (DESIGN section 1)."""

from __future__ import annotations

import gpytorch
from gpytorch.kernels import Kernel
from linear_operator.operators import LinearOperator
from torch import Tensor

from bq.embeddings.registry import ResolvedPair, resolve_pair
from bq.exceptions import InputDataError, UnsupportedError
from bq.inputs import (
    check_kernel,
    check_points,
    check_values,
    clamp_diagonal,
    kernel_like,
    noise_terms,
    prior_mean_terms,
)
from bq.measures import Measure
from bq.measures.base import check_measure
from bq.models import model_parts
from bq.noise import Fixed, NoiseModel
from bq.posterior import IntegralPosterior
from bq.solve import kernel_space, low_rank_features, weight_space
from bq.validation import broadcast_batch

__all__ = ["integrate"]


def integrate(
    kernel: Kernel | gpytorch.models.ExactGP,
    measure: Measure,
    x: Tensor | None = None,
    y: Tensor | None = None,
    *,
    noise=0.0,
    prior_mean=None,
) -> IntegralPosterior:
    r"""Posterior of :math:`\rho = \int f(x) \, d\nu(x)` given ``y = f(x) + eps``.

    With :math:`Z = \int k(X, x) d\nu(x)`, :math:`Z_0 = \iint k \, d\nu \, d\nu^\top` and
    :math:`C = (K + \Sigma)^{-1}`:

    .. math::
        E[\rho_j] = \rho_{0,j} + (y_j - f_{0,j})^\top C Z, \qquad
        \mathrm{Cov}[\rho_j, \rho_l] = \delta_{jl} (Z_0 - Z^\top C Z).

    ``bq.integrate(model, measure)`` integrates a trained model instead: a GPyTorch
    ``ExactGP`` in eval mode (a zero, constant or linear mean; a ``GaussianLikelihood`` or
    ``FixedNoiseGaussianLikelihood``), or a BoTorch ``SingleTaskGP`` with ``Normalize`` and
    ``Standardize`` (``measure`` in the original units). The result is ``bq.integrate`` on the
    model's parts (:func:`bq.models.model_parts`), mapped back through ``Standardize``; a batch
    or multi-output model gives one integral per batch entry (its outputs last).

    Args:
        kernel: a GPyTorch kernel with a registered embedding under ``measure``. Its
            hyperparameters are used as they are (see :func:`bq.integrate_fitted` to fit them).
            Or a trained ``gpytorch.models.ExactGP``, with ``x`` and ``y`` left out.
        measure: the measure :math:`\nu` (``m`` components).
        x: ``batch x M x D`` inputs (``M`` or ``M x 1`` when ``D = 1``).
        y: ``batch x M`` values of a scalar integrand, or ``batch x M x d`` for ``d`` outputs.
        noise: exactly what is added to the kernel matrix's diagonal, :math:`\Sigma`. A number
            (:math:`\sigma^2 I`); ``batch x M`` per-sample variances; for ``d`` outputs,
            ``batch x M x d`` per-sample and per-output variances; a ``batch x M x M`` matrix
            shared by the outputs (write it ``batch x 1 x M x M`` when ``d = M``); or
            ``batch x d x M x M``, one matrix per output. A tensor shaped exactly like ``y``
            (or like ``y`` without its output axis) is always read as variances, even when a
            batch size happens to equal ``M``. Or a :class:`bq.noise.NoiseModel`: a fitted one
            (``bq.noise.Homoscedastic()``, ``bq.noise.Sandwich()``) fits the noise and the
            prior's output scale to ``y`` (one problem, zero prior mean), ``bq.noise.Fixed(v)``
            is ``noise=v``.
        prior_mean: ``None`` (zero mean), a constant (a number, or a ``d`` tensor of per-output
            constants) whose integral is the constant times the measure's mass, or a pair
            ``(f0, rho0)`` of the prior mean at ``x`` (shaped like ``y``) and its known integral
            (``d x m`` or broadcastable).

    Returns:
        An :class:`~bq.IntegralPosterior` with ``event_shape = (d,)? + measure.event_shape``.

    Example:
        >>> import torch, gpytorch, bq
        >>> kernel = gpytorch.kernels.RBFKernel().double().requires_grad_(False)
        >>> nu = bq.measures.GaussianMeasure(torch.zeros(1), 1.0)
        >>> x = torch.linspace(-3, 3, 15, dtype=torch.float64).unsqueeze(-1)
        >>> post = bq.integrate(kernel, nu, x, x.squeeze(-1) ** 2, noise=1e-10)
        >>> round(post.mean.item(), 2), post.stddev.item() < 1e-3
        (1.0, True)
    """
    if isinstance(kernel, gpytorch.models.ExactGP):
        return _integrate_model(kernel, measure, x, y, noise, prior_mean)
    _check_data_given(x, y)
    if isinstance(noise, Fixed):
        noise = noise.variance
    elif isinstance(noise, NoiseModel):
        if prior_mean is not None:
            raise UnsupportedError(
                f"A noise model object ({type(noise).__name__}) in bq.integrate takes a zero "
                "prior mean; got `prior_mean`. Subtract the prior mean from `y` and add its "
                "integral instead."
            )
        check_kernel(kernel)
        return noise.integral_posterior(kernel, measure, x, y)
    check_measure(measure)
    x = check_points(x, measure)
    num_points = x.shape[-2]
    Y, output_shape = check_values(y, x)
    check_kernel(kernel)
    measure = measure.to(dtype=x.dtype, device=x.device)  # itself when nothing changes
    pair = resolve_pair(kernel, measure)  # a pair without a closed form fails before any work
    kernel = kernel_like(kernel, x)

    # With no prior mean, f0 and rho0 are zeros: nothing to check, subtract or add.
    f0 = rho0 = None
    if prior_mean is not None:
        f0, rho0 = prior_mean_terms(prior_mean, Y, output_shape, measure)
    noise_diag, noise_full = noise_terms(noise, Y, num_points, output_shape)
    noise_batch = noise_diag.shape[:-2] if noise_full is None else noise_full.shape[:-3]
    batch = broadcast_batch(
        x.shape[:-2],
        Y.shape[:-2],
        measure.batch_shape,
        kernel.batch_shape,
        noise_batch,
        _batch_of(f0),
        _batch_of(rho0),
        names=("x", "y", "measure", "kernel", "noise", "prior_mean[0]", "prior_mean[1]"),
    )
    resid = (Y if f0 is None else Y - f0).mT.unsqueeze(-1)  # batch x d x M x 1

    features = low_rank_features(kernel, measure, x, noise_diag, pair=pair)
    if features is not None:
        solution = weight_space(features.phi, features.a, noise_diag, resid)
        mean, cov = solution.mean, solution.covariance
    else:
        mean, cov = _dense_posterior(kernel, pair, x, noise_diag, noise_full, resid)
    if rho0 is not None:
        mean = rho0 + mean
    cov = _symmetrised(cov)
    mean = mean.expand(*batch, *mean.shape[-2:])
    cov = cov.expand(*batch, *cov.shape[-3:])
    return IntegralPosterior(mean, cov, output_shape, measure.event_shape)


def _check_data_given(x, y) -> None:
    if x is None or y is None:
        raise InputDataError(
            "Expected `x` and `y` with a kernel (only a trained model brings its own data), got "
            f"x={'None' if x is None else 'a tensor'} and y={'None' if y is None else 'a tensor'}."
        )


def _integrate_model(model, measure, x, y, noise, prior_mean) -> IntegralPosterior:
    """``bq.integrate(model, measure)``: the model's parts integrated, ``Standardize`` undone."""
    default_noise = isinstance(noise, (int, float)) and not isinstance(noise, bool) and noise == 0
    given = [name for name, v in (("x", x), ("y", y), ("prior_mean", prior_mean)) if v is not None]
    given += [] if default_noise else ["noise"]
    if given:
        raise InputDataError(
            "A trained model brings its own data, prior mean and noise; expected none of them "
            f"besides it, got {', '.join(given)}."
        )
    parts = model_parts(model, measure)
    posterior = integrate(
        parts.kernel,
        parts.measure,
        parts.x,
        parts.y,
        noise=parts.noise,
        prior_mean=parts.prior_mean,
    )
    if parts.outcome is None:
        return posterior
    shift, event = parts.outcome.shift, parts.measure.event_shape
    offset = shift.reshape(shift.shape + (1,) * len(event)) * parts.measure.mass
    return posterior.affine(parts.outcome.scale, offset)


def _batch_of(term: Tensor | None) -> tuple[int, ...]:
    """The batch shape of a prior-mean term (``batch x d x m`` or ``batch x M x d``)."""
    return () if term is None or term.dim() <= 2 else term.shape[:-2]


def _dense_posterior(kernel, pair: ResolvedPair, x, noise_diag, noise_full, resid):
    """``Z^T C (y - f0)`` and ``Z0 - Z^T C Z`` through a Cholesky factor of ``K + Sigma``."""
    z, z0 = pair.kernel_mean_and_initial_variance(kernel, x)  # batch x M x m, batch x m x m
    gram = _kernel_matrix(kernel, x)  # batch x M x M
    solution = kernel_space(gram, z, noise_diag, noise_full, resid)
    return solution.mean, z0.unsqueeze(-3) - solution.root.mT @ solution.root


def _kernel_matrix(kernel: Kernel, x: Tensor) -> Tensor:
    """``kernel(x)`` evaluated, as a dense ``batch x M x M`` tensor.

    When GPyTorch's ``Kernel.__call__`` would only pass ``x`` through (no ``active_dims``, no
    dimension to check, no override), the kernel's ``forward`` is called as that method calls it,
    without building the lazy tensor around it: the same matrix, for less fixed cost.
    """
    with gpytorch.settings.lazily_evaluate_kernels(False):
        if _passes_through(kernel, x):
            out = kernel.forward(x, x, last_dim_is_batch=False)
            if isinstance(out, Tensor):
                return out
            if isinstance(out, LinearOperator):
                return out.to_dense()
        return kernel(x).to_dense()


def _passes_through(kernel: Kernel, x: Tensor) -> bool:
    """Whether ``Kernel.__call__`` on ``x`` (``batch x M x D``) would call ``forward(x, x)``."""
    if type(kernel).__call__ is not Kernel.__call__ or kernel.active_dims is not None:
        return False
    ard = kernel.ard_num_dims
    return not (gpytorch.settings.debug.on() and ard is not None and ard != x.shape[-1])


def _symmetrised(cov: Tensor) -> Tensor:
    """``(cov + cov^T) / 2`` with round-off negatives on the diagonal set to zero (in place on
    the fresh tensor unless it is tracked by autograd)."""
    cov = 0.5 * (cov + cov.mT)
    if cov.requires_grad:
        return clamp_diagonal(cov)
    cov.diagonal(dim1=-2, dim2=-1).clamp_(min=0.0)
    return cov
