"""The integrand's data for the BQ entry points: checked and brought to the solve layer's shapes.

Shared by :func:`bq.integrate`, :func:`bq.integrate_fitted`, the sample design, the warped and the
marginal posteriors: the points ``x`` under a measure, the values ``y`` (one output or several),
the kernel (in the data's dtype and device), a prior mean and its integral, and the noise layouts.
"""

from __future__ import annotations

import copy
import itertools
import math
import warnings
import weakref

import torch
from gpytorch.kernels import Kernel
from torch import Tensor

from bq.exceptions import InputDataError
from bq.measures import Measure
from bq.validation import as_tensor, check_finite

__all__ = [
    "check_kernel",
    "check_outputs",
    "check_points",
    "check_values",
    "clamp_diagonal",
    "evaluate_integrand",
    "kernel_like",
    "noise_terms",
    "prior_mean_terms",
]


def check_points(x, measure: Measure) -> Tensor:
    """``x`` as a finite, non-empty ``batch x M x D`` tensor for a measure on ``R^D`` (``M``
    points of a one-dimensional measure may come without their last axis)."""
    x = _finite(as_tensor(x, "x"), "x")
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


def _finite(tensor: Tensor, name: str) -> Tensor:
    """:func:`~bq.validation.check_finite` with one read of the sum back to the host (no
    temporaries) when every entry is finite; the same error otherwise."""
    if tensor.numel() == 0 or math.isfinite(tensor.sum().item()):
        return tensor
    return check_finite(tensor, name)


def check_values(y, x: Tensor) -> tuple[Tensor, torch.Size]:
    """``y`` as a finite tensor in ``x``'s dtype and device, brought to ``batch x M x d`` by
    :func:`check_outputs` (with whether it had an output axis)."""
    y = _finite(as_tensor(y, "y", dtype=x.dtype, device=x.device), "y")
    return check_outputs(y, x)


def check_outputs(y: Tensor, x: Tensor) -> tuple[Tensor, torch.Size]:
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


#: the kernels :func:`kernel_like` has already warned about (each is told once)
_WARNED: weakref.WeakSet[Kernel] = weakref.WeakSet()


def kernel_like(kernel: Kernel, x: Tensor, *, warn: bool = True) -> Kernel:
    """The kernel with hyperparameters in ``x``'s dtype and device (a copy only if they differ).

    With ``warn``, say so when the copy cuts the kernel's parameters off from autograd: once per
    kernel object (a stock GPyTorch kernel is float32, so every call with float64 data would
    otherwise repeat it). ``kernel.double()`` (or ``kernel.to(x)``) avoids the copy and the
    warning.
    """
    check_kernel(kernel)
    tensors = itertools.chain(kernel.parameters(), kernel.buffers())
    dtype, device = x.dtype, x.device
    if all(t.dtype == dtype and t.device == device for t in tensors if t.is_floating_point()):
        return kernel
    floating = [t for t in (*kernel.parameters(), *kernel.buffers()) if t.is_floating_point()]
    if (
        warn
        and torch.is_grad_enabled()
        and any(p.requires_grad for p in kernel.parameters())
        and kernel not in _WARNED
    ):
        _WARNED.add(kernel)
        have, want = str(floating[0].dtype), str(dtype)
        if floating[0].device != device:
            have, want = f"{have} on {floating[0].device}", f"{want} on {device}"
        warnings.warn(
            f"The kernel's hyperparameters are {have} but the data are {want}: a converted "
            "copy is used on every call, so gradients do "
            "not reach the kernel. Convert the kernel once (`kernel.double()`, or "
            "`kernel.to(x)`) to avoid the copy and to differentiate through the integral; "
            "this warning is given once per kernel.",
            UserWarning,
            stacklevel=3,
        )
    return copy.deepcopy(kernel).to(dtype=x.dtype, device=x.device)


def check_kernel(kernel, name: str = "kernel") -> None:
    """Refuse anything but a GPyTorch kernel, naming the argument ``name``."""
    if not isinstance(kernel, Kernel):
        raise InputDataError(
            f"Expected `{name}` to be a gpytorch Kernel, got {type(kernel).__name__}."
        )


def prior_mean_terms(prior_mean, Y: Tensor, output_shape: torch.Size, measure: Measure):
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


def noise_terms(noise, Y: Tensor, m: int, output_shape: torch.Size):
    """Normalise ``noise`` to a diagonal ``batch x d' x M`` or a full ``batch x d' x M x M``.

    Layouts are tried in this order (the first match wins where shapes coincide): a number; a
    tensor shaped exactly like ``y`` without its output axis (per sample) or exactly like ``y``
    (per sample and output); then by trailing shape, ``M x d`` per-sample-and-output variances
    (with outputs), ``d' x M x M`` per-output matrices (with outputs), an ``M x M`` matrix, ``M``
    per-sample variances.
    """
    if _valid_number(noise):  # the common case, checked without a tensor
        return torch.full((1, m), float(noise), dtype=Y.dtype, device=Y.device), None
    noise = _finite(as_tensor(noise, "noise", dtype=Y.dtype, device=Y.device), "noise")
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


def _valid_number(noise) -> bool:
    """Whether ``noise`` is a plain Python number that the checks of :func:`noise_terms` accept
    (finite, non-negative, exactly representable when an integer)."""
    if type(noise) is int:
        return 0 <= noise <= 2**53
    return type(noise) is float and math.isfinite(noise) and noise >= 0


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


def clamp_diagonal(cov: Tensor) -> Tensor:
    """Clamp round-off negatives on the diagonal of a covariance to zero."""
    diag = cov.diagonal(dim1=-2, dim2=-1)
    if (diag < 0).any():
        cov = cov - torch.diag_embed(diag.clamp_max(0.0))
    return cov


def evaluate_integrand(f, x: Tensor) -> Tensor:
    """``f(x)`` for ``M`` points as ``M`` finite values in ``x``'s dtype and device, or a clear
    error naming ``f``."""
    values = torch.as_tensor(f(x), dtype=x.dtype, device=x.device).reshape(-1)
    if values.shape[0] != x.shape[0]:
        raise InputDataError(
            f"Expected `f` to return {x.shape[0]} values for {x.shape[0]} points, got "
            f"{values.shape[0]}."
        )
    return check_finite(values, "f(x)")
