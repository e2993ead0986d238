"""``bq.integrate``: the posterior of an integral under a GP prior (DESIGN section 1)."""

from __future__ import annotations

import copy
import warnings

import gpytorch
import torch
from gpytorch.kernels import Kernel
from torch import Tensor

from bq.embeddings import initial_variance, kernel_mean
from bq.embeddings.registry import check_pair
from bq.exceptions import InputDataError
from bq.measures import Measure
from bq.posterior import IntegralPosterior
from bq.solve import kernel_space, low_rank_features, weight_space
from bq.validation import as_tensor, broadcast_batch, check_finite

__all__ = ["integrate"]


def integrate(
    kernel: Kernel,
    measure: Measure,
    x: Tensor,
    y: Tensor,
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

    Args:
        kernel: a GPyTorch kernel with a registered embedding under ``measure``. Its
            hyperparameters are used as they are (see :func:`bq.integrate_fitted` to fit them).
        measure: the measure :math:`\nu` (``m`` components).
        x: ``batch x M x D`` inputs (``M`` or ``M x 1`` when ``D = 1``).
        y: ``batch x M`` values of a scalar integrand, or ``batch x M x d`` for ``d`` outputs.
        noise: exactly what is added to the kernel matrix's diagonal, :math:`\Sigma`. A number
            (:math:`\sigma^2 I`); ``batch x M`` per-sample variances; for ``d`` outputs,
            ``batch x M x d`` per-sample and per-output variances; a ``batch x M x M`` matrix
            shared by the outputs (write it ``batch x 1 x M x M`` when ``d = M``); or
            ``batch x d x M x M``, one matrix per output. A tensor shaped exactly like ``y``
            (or like ``y`` without its output axis) is always read as variances, even when a
            batch size happens to equal ``M``.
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
    if not isinstance(measure, Measure):
        raise InputDataError(
            f"Expected `measure` to be a bq Measure, got {type(measure).__name__}."
        )
    x = _sample_points(x, measure)
    num_points = x.shape[-2]
    y = check_finite(as_tensor(y, "y", dtype=x.dtype, device=x.device), "y")
    Y, output_shape = _outputs(y, x)
    _check_kernel(kernel)
    check_pair(kernel, measure)  # a pair without a closed form fails before any work
    measure = measure.to(dtype=x.dtype, device=x.device)
    kernel = _kernel_like(kernel, x)

    f0, rho0 = _prior_mean(prior_mean, Y, output_shape, measure)
    noise_diag, noise_full = _noise(noise, Y, num_points, output_shape)
    noise_batch = noise_diag.shape[:-2] if noise_full is None else noise_full.shape[:-3]
    batch = broadcast_batch(
        x.shape[:-2],
        Y.shape[:-2],
        measure.batch_shape,
        kernel.batch_shape,
        noise_batch,
        f0.shape[:-2] if f0.dim() > 2 else (),
        rho0.shape[:-2] if rho0.dim() > 2 else (),
        names=("x", "y", "measure", "kernel", "noise", "prior_mean[0]", "prior_mean[1]"),
    )
    resid = (Y - f0).mT.unsqueeze(-1)  # batch x d x M x 1

    features = low_rank_features(kernel, measure, x, noise_diag)
    if features is not None:
        solution = weight_space(features.phi, features.a, noise_diag, resid)
        mean, cov = solution.mean, solution.covariance
    else:
        mean, cov = _dense_posterior(kernel, measure, x, noise_diag, noise_full, resid)
    mean = rho0 + mean
    cov = _clamp_diagonal(0.5 * (cov + cov.mT))
    mean = mean.expand(*batch, *mean.shape[-2:])
    cov = cov.expand(*batch, *cov.shape[-3:])
    return IntegralPosterior(mean, cov, output_shape, measure.event_shape)


def _dense_posterior(kernel, measure, x, noise_diag, noise_full, resid):
    """``Z^T C (y - f0)`` and ``Z0 - Z^T C Z`` through a Cholesky factor of ``K + Sigma``."""
    z = kernel_mean(kernel, measure, x)  # batch x M x m
    z0 = initial_variance(kernel, measure)  # batch x m x m
    with gpytorch.settings.lazily_evaluate_kernels(False):
        gram = kernel(x).to_dense()  # batch x M x M
    solution = kernel_space(gram, z, noise_diag, noise_full, resid)
    return solution.mean, z0.unsqueeze(-3) - solution.root.mT @ solution.root


def _sample_points(x, measure: Measure) -> Tensor:
    """``x`` as a finite, non-empty ``batch x M x D`` tensor for a measure on ``R^D`` (``M``
    points of a one-dimensional measure may come without their last axis)."""
    x = check_finite(as_tensor(x, "x"), "x")
    if x.dim() == 1 and measure.dim == 1:
        x = x.unsqueeze(-1)
    if x.dim() < 2 or x.shape[-1] != measure.dim:
        raise InputDataError(
            f"Expected `x` of shape `batch x M x {measure.dim}` for a measure on "
            f"R^{measure.dim}, got shape {tuple(x.shape)}."
        )
    if x.shape[-2] == 0:
        raise InputDataError("`x` is an empty sample (M = 0); give at least one point.")
    return x


def _outputs(y: Tensor, x: Tensor) -> tuple[Tensor, torch.Size]:
    """Bring ``y`` to ``batch x M x d`` and remember whether it had an output axis."""
    m = x.shape[-2]
    if y.dim() >= 1 and y.shape[-1] == m and (y.dim() < x.dim() or y.shape[-2] != m):
        return y.unsqueeze(-1), torch.Size()  # batch x M: one output (batches broadcast)
    if y.dim() >= 2 and y.shape[-2] == m:
        return y, torch.Size([y.shape[-1]])  # batch x M x d (a square y is read this way)
    raise InputDataError(
        f"Expected `y` of shape `batch x {m}` (one output) or `batch x {m} x d` to match `x` "
        f"{tuple(x.shape)}, got {tuple(y.shape)}."
    )


def _kernel_like(kernel: Kernel, x: Tensor, *, warn: bool = True) -> Kernel:
    """The kernel with hyperparameters in ``x``'s dtype and device (a copy only if they differ).

    With ``warn``, say so when the copy cuts the kernel's parameters off from autograd.
    """
    _check_kernel(kernel)
    tensors = [*kernel.parameters(), *kernel.buffers()]
    floating = [t for t in tensors if t.is_floating_point()]
    if all(t.dtype == x.dtype and t.device == x.device for t in floating):
        return kernel
    if warn and torch.is_grad_enabled() and any(p.requires_grad for p in kernel.parameters()):
        warnings.warn(
            f"The kernel's hyperparameters are {floating[0].dtype} but the data are {x.dtype}: "
            "a converted copy is used, so gradients do not reach the kernel. Convert it first "
            "(e.g. `kernel.double()`) to differentiate through the integral.",
            UserWarning,
            stacklevel=3,
        )
    return copy.deepcopy(kernel).to(dtype=x.dtype, device=x.device)


def _check_kernel(kernel) -> None:
    if not isinstance(kernel, Kernel):
        raise InputDataError(
            f"Expected `kernel` to be a gpytorch Kernel, got {type(kernel).__name__}."
        )


def _prior_mean(prior_mean, Y: Tensor, output_shape: torch.Size, measure: Measure):
    """Prior mean at the points (``batch x M x d``) and its integral (``batch x d x m``)."""
    d, m = Y.shape[-1], measure.num_components
    zero = torch.zeros((), dtype=Y.dtype, device=Y.device)
    if prior_mean is None:
        return zero, zero
    if isinstance(prior_mean, tuple):
        if len(prior_mean) != 2:
            raise InputDataError("Expected `prior_mean` as a pair (f0 at x, rho0).")
        f0, rho0 = (
            check_finite(as_tensor(v, name, dtype=Y.dtype, device=Y.device), name)
            for v, name in zip(prior_mean, ("prior_mean[0]", "prior_mean[1]"), strict=True)
        )
        event = output_shape + measure.event_shape
        try:
            f0 = f0 if output_shape else f0.unsqueeze(-1)
            torch.broadcast_shapes(f0.shape, Y.shape)
            rho0 = rho0.reshape(*rho0.shape[: rho0.dim() - len(event)], d, m)
        except RuntimeError as exc:
            raise InputDataError(
                f"Expected `prior_mean` = (f0 shaped like `y` {tuple(Y.shape)}, rho0 of shape "
                f"`batch x {tuple(event)}`), got f0 {tuple(f0.shape)} and rho0 "
                f"{tuple(rho0.shape)}."
            ) from exc
        return f0, rho0
    const = check_finite(
        as_tensor(prior_mean, "prior_mean", dtype=Y.dtype, device=Y.device), "prior_mean"
    )
    if const.dim() > 1 or (const.dim() == 1 and const.shape[0] not in (1, d)):
        raise InputDataError(
            f"Expected a constant `prior_mean`: a number or a tensor of {d} per-output constants, "
            f"got shape {tuple(const.shape)}."
        )
    const = const.reshape(-1)  # d or 1
    mass = measure.mass.reshape(*measure.batch_shape, 1, m)
    return const, const.unsqueeze(-1) * mass


def _noise(noise, Y: Tensor, m: int, output_shape: torch.Size):
    """Normalise ``noise`` to a diagonal ``batch x d' x M`` or a full ``batch x d' x M x M``.

    Layouts are tried in this order (the first match wins where shapes coincide): a number; a
    tensor shaped exactly like ``y`` without its output axis (per sample) or exactly like ``y``
    (per sample and output); then by trailing shape, ``M x d`` per-sample-and-output variances
    (with outputs), ``d' x M x M`` per-output matrices (with outputs), an ``M x M`` matrix, ``M``
    per-sample variances.
    """
    noise = check_finite(as_tensor(noise, "noise", dtype=Y.dtype, device=Y.device), "noise")
    d, multi = Y.shape[-1], len(output_shape) == 1
    tail = tuple(noise.shape[-3:])
    if noise.dim() == 0:
        diag, full = noise.reshape(1, 1).expand(1, m), None
    elif noise.shape == Y.shape[:-1]:  # exactly `batch x M`: per sample, whatever M is
        diag, full = noise.unsqueeze(-2), None
    elif multi and tail[-2:] == (m, d):
        diag, full = noise.mT, None
    elif multi and noise.dim() >= 3 and tail[0] in (1, d) and tail[1:] == (m, m):
        diag, full = None, noise
    elif tail[-2:] == (m, m):
        diag, full = None, noise.unsqueeze(-3)
    elif tail[-1] == m:
        diag, full = noise.unsqueeze(-2), None
    else:
        layouts = "a number, `batch x M`, `batch x M x M`"
        if multi:
            layouts += ", `batch x M x d`, `batch x d x M x M`"
        sizes = f"M={m}" + (f", d={d}" if multi else "")
        raise InputDataError(
            f"Expected `noise` as {layouts} with {sizes}, got shape {tuple(noise.shape)}."
        )
    if diag is not None:
        if (diag < 0).any():
            raise InputDataError(
                f"`noise` must be non-negative, got a minimum of {diag.min().item():.3g}."
            )
        return diag, None
    _check_noise_matrix(full)
    return None, full


def _check_noise_matrix(full: Tensor) -> None:
    diag = full.diagonal(dim1=-2, dim2=-1)
    if (diag < 0).any():
        raise InputDataError(
            f"`noise` must have a non-negative diagonal, got a minimum of {diag.min().item():.3g}."
        )
    asym = (full - full.mT).abs().max()
    if asym > 1e3 * torch.finfo(full.dtype).eps * diag.abs().max().clamp_min(1.0):
        raise InputDataError(
            f"`noise` must be a symmetric matrix, got asymmetry {asym.item():.3g}."
        )
    evals = torch.linalg.eigvalsh(0.5 * (full + full.mT))
    if (evals < -1e-8 * evals.abs().amax(-1, keepdim=True).clamp_min(1e-300)).any():
        raise InputDataError(
            f"`noise` must be positive semi-definite, got a smallest eigenvalue of "
            f"{evals.min().item():.3g}."
        )


def _clamp_diagonal(cov: Tensor) -> Tensor:
    """Clamp round-off negatives on the diagonal of a covariance to zero."""
    diag = cov.diagonal(dim1=-2, dim2=-1)
    if (diag < 0).any():
        cov = cov - torch.diag_embed(diag.clamp_max(0.0))
    return cov
