"""Draws from the posterior laws: Gaussian from a covariance or a root, Student-t as a scale
mixture of Gaussians, and univariate Student-t draws by inversion.

A Gaussian draw is :math:`R \\varepsilon` for a root :math:`R R^\\top = \\Sigma` and standard
normal :math:`\\varepsilon`: the root of a ``LowRankRootLinearOperator`` is used as it is, a
diagonal covariance is sampled entrywise, anything else is factorised (:func:`eigen_root`, or
:func:`cholesky_root`). A multivariate Student-t with covariance :math:`\\Sigma` and
:math:`\\nu` degrees of freedom is a Gaussian draw of covariance :math:`\\Sigma` times
:func:`student_t_scale`, one factor per draw shared by its entries.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from linear_operator.operators import DiagLinearOperator, LinearOperator, LowRankRootLinearOperator
from torch import Tensor

from bq.exceptions import InputDataError
from bq.posteriors.quantiles import student_t_quantile
from bq.validation import check_int

__all__ = [
    "as_sample_shape",
    "cholesky_root",
    "eigen_root",
    "gaussian_draws",
    "student_t_draws",
    "student_t_scale",
]

#: the jitter of :func:`cholesky_root`, relative to the mean diagonal of the covariance
CHOLESKY_JITTER = 1e-12


def as_sample_shape(value) -> torch.Size:
    """``sample_shape`` as a ``torch.Size`` of integers >= 0 (an integer ``n`` is ``(n,)``).

    Raises:
        InputDataError: ``value`` is neither an integer >= 0 nor a sequence of them.
    """
    scalar = isinstance(value, Tensor) and value.dim() == 0
    if scalar or not isinstance(value, Tensor | tuple | list):
        value = (value,)
    try:
        return torch.Size([check_int(n, "sample_shape", minimum=0) for n in value])
    except InputDataError as exc:
        raise InputDataError(
            f"Expected `sample_shape` to be a sequence of integers >= 0, got {value!r}."
        ) from exc


def eigen_root(covariance: Tensor) -> Tensor:
    """A root ``R`` with ``R R^T = covariance`` from its eigen-decomposition, negative
    eigenvalues (rounding) set to zero: ``... x n x n``."""
    evals, evecs = torch.linalg.eigh(covariance)
    return evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)


def cholesky_root(covariance: Tensor) -> Tensor:
    """The Cholesky factor of ``covariance`` plus a relative jitter of
    :data:`CHOLESKY_JITTER`; :func:`eigen_root` when a matrix of the batch is only positive
    semi-definite."""
    eye = torch.eye(covariance.shape[-1], dtype=covariance.dtype, device=covariance.device)
    diagonal = covariance.diagonal(dim1=-2, dim2=-1)
    scale = diagonal.mean(-1).clamp_min(1e-300)[..., None, None]
    root, info = torch.linalg.cholesky_ex(covariance + CHOLESKY_JITTER * scale * eye)
    if (info > 0).any():
        return eigen_root(covariance)
    return root


def gaussian_draws(
    covariance: Tensor | LinearOperator,
    mean: Tensor,
    sample_shape: torch.Size,
    generator: torch.Generator | None = None,
    *,
    factor: Callable[[Tensor], Tensor] = eigen_root,
) -> Tensor:
    """Centred Gaussian draws of covariance ``covariance``, ``sample_shape + mean.shape``.

    Args:
        covariance: ``batch x n x n``, a tensor or an operator; its batch broadcasts against
            ``mean.shape[:-1]``.
        mean: ``... x n``; gives the shape, dtype and device of the draws (it is not added).
        sample_shape: the shape of the draws.
        generator: random generator.
        factor: the root of a dense covariance (:func:`eigen_root` or :func:`cholesky_root`).

    Returns:
        The draws, ``sample_shape + mean.shape``.
    """
    kw = {"dtype": mean.dtype, "device": mean.device, "generator": generator}
    if isinstance(covariance, DiagLinearOperator):
        std = covariance.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
        return std * torch.randn((*sample_shape, *mean.shape), **kw)
    if isinstance(covariance, LowRankRootLinearOperator):
        root = covariance.root.to_dense()
    else:
        dense = covariance.to_dense() if isinstance(covariance, LinearOperator) else covariance
        root = factor(dense)
    batch = torch.broadcast_shapes(mean.shape[:-1], root.shape[:-2])
    eps = torch.randn((*sample_shape, *batch, root.shape[-1], 1), **kw)
    return (root @ eps).squeeze(-1)


def student_t_scale(
    df, shape: torch.Size, generator: torch.Generator | None = None, *, like: Tensor
) -> Tensor:
    r"""Factors that turn Gaussian draws of covariance :math:`\Sigma` into Student-t draws of
    covariance :math:`\Sigma`: :math:`\sqrt{(\nu - 2) / \chi^2_\nu}`, one per entry of ``shape``.

    The :math:`\chi^2_\nu` variables come from uniforms of ``generator`` by inversion, so that
    any real ``df`` above 2 works and the draws are seeded.

    Args:
        df: the degrees of freedom (above 2), a number or a tensor broadcast against ``shape``.
        shape: one factor per draw: ``sample_shape + batch_shape``.
        generator: random generator.
        like: the result takes its dtype and device.
    """
    from scipy.special import gammaincinv

    u = torch.rand(shape, dtype=torch.float64, generator=generator, device=like.device).cpu()
    u = u.clamp(torch.finfo(torch.float64).tiny, 1 - torch.finfo(torch.float64).eps)
    nu = torch.as_tensor(df, dtype=torch.float64, device="cpu")
    chi2 = 2.0 * torch.as_tensor(
        gammaincinv((nu / 2).numpy(), u.numpy()), dtype=torch.float64, device="cpu"
    )
    return ((nu - 2) / chi2).sqrt().to(dtype=like.dtype, device=like.device)


def student_t_draws(
    df, count: int, generator: torch.Generator | None = None, *, like: Tensor
) -> Tensor:
    """``count`` draws of the standard Student-t law with ``df`` degrees of freedom, by
    inversion of uniforms (kept away from 0 and 1, so that no draw is infinite).

    Args:
        df: the degrees of freedom.
        count: the number of draws.
        generator: random generator.
        like: the draws take its dtype and device.
    """
    u = torch.rand(count, dtype=like.dtype, device=like.device, generator=generator)
    u = u.clamp(torch.finfo(like.dtype).tiny, 1 - torch.finfo(like.dtype).eps)
    return student_t_quantile(df, u).to(dtype=like.dtype, device=like.device)
