r"""The solve layer: the posterior of an integral from a kernel matrix or from features.

Every posterior of the project, :func:`bq.integrate`, :func:`bq.integrate_fitted`, Models 1 and 2
and the actor-critic, is the formula of DESIGN section 1,

.. math::
    E[\rho_j] = \rho_{0,j} + (y_j - f_{0,j})^\top C Z, \qquad
    \mathrm{Cov}[\rho_j, \rho_l] = \delta_{jl} (Z_0 - Z^\top C Z), \qquad C = (K + \Sigma)^{-1},

computed in one of two spaces:

* **kernel space** (:func:`kernel_space`): a Cholesky factor of the ``M x M`` matrix
  :math:`K + \Sigma`, :math:`O(M^3)`; any kernel and any noise (diagonal or full);
* **weight space** (:func:`weight_space`): a kernel with ``r < M`` features,
  :math:`K = \Phi \Phi^\top` and :math:`Z = \Phi a`, under a positive diagonal noise ``D``: with
  :math:`S = \Phi^\top D^{-1} \Phi`, :math:`Z^\top C y = a^\top (I + S)^{-1} \Phi^\top D^{-1} y`
  and :math:`Z_0 - Z^\top C Z = a^\top (I + S)^{-1} a`, :math:`O(M r^2)`, linear in ``M``;
* for very large samples, **sufficient statistics** (:func:`accumulate_statistics`,
  :func:`statistics_solve`): ``S`` and :math:`\Phi^\top D^{-1} y` from one pass over the points,
  a chunk at a time.

The noise fits that choose :math:`\Sigma` from the data, one eigen-decomposition for every
candidate noise, live in :mod:`bq.spectral`; the Nystrom/ALD dictionary in :mod:`bq.sparsify`
and :class:`bq.kernels.NystromKernel`. The results are typed (:class:`WeightSpaceSolution`,
:class:`KernelSpaceSolution`), never bare tuples.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from gpytorch.lazy import LazyEvaluatedKernelTensor
from linear_operator.operators import RootLinearOperator
from torch import Tensor

from bq import _linalg
from bq.embeddings import feature_mean
from bq.embeddings.registry import ResolvedPair
from bq.spectral import CHUNK_ENTRIES
from bq.validation import broadcast_shapes

__all__ = [
    "CHUNK_ROWS",
    "STATISTICS_CHUNK",
    "Features",
    "KernelSpaceSolution",
    "WeightSpaceSolution",
    "accumulate_statistics",
    "cholesky_factors",
    "kernel_space",
    "low_rank_features",
    "statistics_solve",
    "weight_space",
]

#: weight-space precisions are accumulated over this many points at a time
CHUNK_ROWS = 16384

#: points per chunk of the sufficient statistics (the chunk's rows stay in cache)
STATISTICS_CHUNK = 32768


@dataclass(frozen=True)
class Features:
    """A finite-rank kernel in weight space: ``K = phi phi^T`` and ``Z = phi a``.

    Attributes:
        phi: ``batch x M x r`` features at the points.
        a: ``batch x r x m`` mean of the features under the measure.
    """

    phi: Tensor
    a: Tensor


@dataclass(frozen=True)
class WeightSpaceSolution:
    """The posterior of a weight-space solve.

    Attributes:
        mean: ``batch x d x m``, :math:`a^\\top (I + S)^{-1} \\Phi^\\top D^{-1} y` per output.
        covariance: ``batch x d' x m x m``, :math:`a^\\top (I + S)^{-1} a` per noise column
            (``d'`` is 1 when the outputs share their noise, else ``d``).
    """

    mean: Tensor
    covariance: Tensor


@dataclass(frozen=True)
class KernelSpaceSolution:
    """The posterior of a kernel-space solve.

    Attributes:
        mean: ``batch x d x m``, :math:`Z^\\top C (y - f_0)` per output.
        root: ``batch x d' x M x m``, :math:`W = L^{-1} Z`: the covariance is
            :math:`Z_0 - W^\\top W`.
        factor: the Cholesky factor ``L`` of :math:`K + \\Sigma` (``batch x 1 x M x M``) when one
            is shared by every output, else ``None``.
    """

    mean: Tensor
    root: Tensor
    factor: Tensor | None

    def solver(self) -> Callable[[Tensor], Tensor] | None:
        """:math:`v \\mapsto (K + \\Sigma)^{-1} v` (``... x batch x M``) from the shared factor,
        or ``None`` when the outputs have factors of their own."""
        if self.factor is None:
            return None
        factor = self.factor.squeeze(-3)

        def solve(v: Tensor) -> Tensor:
            return torch.cholesky_solve(v.unsqueeze(-1), factor).squeeze(-1)

        return solve


def kernel_space(
    gram: Tensor, z: Tensor, noise_diag: Tensor | None, noise_full: Tensor | None, resid: Tensor
) -> KernelSpaceSolution:
    """The kernel-space solve of ``gram`` (``batch x M x M``, may be overwritten), the kernel mean
    ``z`` (``batch x M x m``), a diagonal ``batch x d' x M`` or full ``batch x d' x M x M`` noise
    and the residuals ``resid`` (``batch x d x M x 1``).

    Outputs with their own noise have their own factor; they are factorised a few at a time
    (:data:`bq.spectral.CHUNK_ENTRIES`), so memory stays :math:`O(M^2)` whatever the number of
    outputs.
    """
    noise = noise_full if noise_full is not None else noise_diag
    lead = noise.dim() - (3 if noise_full is not None else 2)
    outputs = noise.shape[lead]
    num = gram.shape[-1]
    step = outputs if outputs == 1 else max(1, CHUNK_ENTRIES // (num * num))
    means, roots = [], []
    chol = None
    for start in range(0, outputs, step):
        part = noise if step >= outputs else noise.narrow(lead, start, min(step, outputs - start))
        res = resid if outputs == 1 else resid.narrow(-3, start, part.shape[lead])
        last = start + step >= outputs
        chol = cholesky_factors(gram, part, noise_full is not None, last)  # batch x d' x M x M
        solve = _shared_solve if chol.shape[-3] == 1 else _own_solve
        mean, root = solve(chol, z, res)
        means.append(mean)
        roots.append(root)
    if len(means) == 1:
        return KernelSpaceSolution(means[0], roots[0], chol if chol.shape[-3] == 1 else None)
    return KernelSpaceSolution(torch.cat(means, -2), torch.cat(roots, -3), None)


def _shared_solve(chol: Tensor, z: Tensor, res: Tensor) -> tuple[Tensor, Tensor]:
    """One factor for every output: the outputs are right-hand sides of one solve."""
    factor = chol.squeeze(-3)
    w = torch.linalg.solve_triangular(factor, z, upper=False)  # batch x M x m
    ys = res.squeeze(-1).mT  # batch x M x d
    if ys.shape[-1] > w.shape[-1]:  # more outputs than components: solve for C Z
        alpha = torch.linalg.solve_triangular(factor.mT, w, upper=True)  # C Z
        mean = ys.mT @ alpha  # batch x d x m
    else:
        r = torch.linalg.solve_triangular(factor, ys, upper=False)
        mean = (w.mT @ r).mT
    return mean, w.unsqueeze(-3)


def _own_solve(chol: Tensor, z: Tensor, res: Tensor) -> tuple[Tensor, Tensor]:
    """A factor per output."""
    w = torch.linalg.solve_triangular(chol, z.unsqueeze(-3), upper=False)
    r = torch.linalg.solve_triangular(chol, res, upper=False)  # batch x d x M x 1
    return (w.mT @ r).squeeze(-1), w


def cholesky_factors(gram: Tensor, noise: Tensor, full: bool, reuse: bool) -> Tensor:
    """Cholesky factors of ``K + noise`` for the outputs in ``noise`` (``batch x d' x M`` or, with
    ``full``, ``batch x d' x M x M``); ``reuse`` lets the noise be added to ``gram`` in place."""
    gram = gram.unsqueeze(-3)
    if full:
        return _linalg.cholesky(gram + noise)
    diag = gram.diagonal(dim1=-2, dim2=-1)
    shape = broadcast_shapes(diag.shape, noise.shape)
    if reuse and not gram.requires_grad and shape == diag.shape:
        diag.add_(noise)  # in place: a fresh M x M buffer is costly at large M
        return _linalg.cholesky(gram)
    matrix = torch.diagonal_scatter(
        gram.expand(*shape, gram.shape[-1]), diag + noise, dim1=-2, dim2=-1
    )
    return _linalg.cholesky(matrix)


def low_rank_features(
    kernel, measure, x: Tensor, noise_diag: Tensor | None, *, pair: ResolvedPair | None = None
) -> Features | None:
    """The kernel's :class:`Features` at ``x`` (``r < M``) when the embedding knows their mean and
    the noise is a positive diagonal; otherwise ``None`` (then :func:`kernel_space`).

    A kernel with explicit features says so by ``num_features`` and ``features(x)`` (the Fisher
    and Nystrom kernels); any other kernel qualifies when its kernel matrix is a low-rank root.
    ``pair``, the pair already looked up (:func:`bq.embeddings.registry.resolve_pair`), saves a
    look-up, and the noise test when its embedding has no feature mean.
    """
    if noise_diag is None or (pair is not None and not pair.has_feature_mean):
        return None
    if not bool((noise_diag > 0).all()):
        return None
    num_features = getattr(kernel, "num_features", None)
    if num_features is not None and num_features >= x.shape[-2]:
        return None
    # None for kernels without features: no work
    mean_features = feature_mean(kernel, measure) if pair is None else pair.feature_mean(kernel)
    if mean_features is None:
        return None
    if num_features is not None and callable(getattr(kernel, "features", None)):
        root = kernel.features(x)
        return Features(root, mean_features.to(root))
    op = kernel(x)
    if isinstance(op, LazyEvaluatedKernelTensor):
        op = op.evaluate_kernel()
    if not isinstance(op, RootLinearOperator):
        return None
    root = op.root.to_dense()
    if root.shape[-1] >= root.shape[-2]:
        return None
    return Features(root, mean_features.to(root))


def weight_space(phi: Tensor, a: Tensor, noise_diag: Tensor, resid: Tensor) -> WeightSpaceSolution:
    """The weight-space solve for ``K = Phi Phi^T``, ``Z = Phi a`` and a positive diagonal noise.

    Args:
        phi: ``batch x M x r`` features.
        a: ``batch x r x m`` their mean.
        noise_diag: ``batch x d' x M`` variances.
        resid: ``batch x d x M x 1`` observations minus the prior mean.

    ``S`` is accumulated :data:`CHUNK_ROWS` points at a time, so no second ``M x r`` array is
    made; outputs that share their noise share one factor of ``I + S``; the work is done in
    float64 (``r`` is small) and returned in ``phi``'s dtype, without cancellation for tiny noise.
    """
    if phi.dtype != torch.float64:
        out = weight_space(phi.double(), a.double(), noise_diag.double(), resid.double())
        return WeightSpaceSolution(out.mean.to(phi.dtype), out.covariance.to(phi.dtype))
    num = phi.shape[-2]
    inv = 1.0 / noise_diag  # batch x d' x M
    precision = None
    for start in range(0, num, CHUNK_ROWS):
        block = phi[..., start : start + CHUNK_ROWS, :].unsqueeze(-3)  # batch x 1 x c x r
        weights = inv[..., start : start + CHUNK_ROWS].unsqueeze(-1)  # batch x d' x c x 1
        term = block.mT @ (weights * block)
        precision = term if precision is None else precision + term
    precision.diagonal(dim1=-2, dim2=-1).add_(1.0)
    chol = _linalg.cholesky(precision, name="weight-space precision")  # batch x d' x r x r
    v = torch.linalg.solve_triangular(chol, a.unsqueeze(-3), upper=False)  # batch x d' x r x m
    scaled = resid.squeeze(-1) * inv  # batch x d x M: column j is y_j / D_j
    proj = phi.mT @ scaled.mT  # batch x r x d
    if chol.shape[-3] == 1:  # shared factor: the outputs are right-hand sides of one solve
        t = torch.linalg.solve_triangular(chol.squeeze(-3), proj, upper=False)  # batch x r x d
        mean = (v.squeeze(-3).mT @ t).mT  # batch x d x m
    else:
        t = torch.linalg.solve_triangular(chol, proj.mT.unsqueeze(-1), upper=False)
        mean = (v.mT @ t).squeeze(-1)
    return WeightSpaceSolution(mean, v.mT @ v)


def accumulate_statistics(
    rows: Callable[[int, int], Tensor],
    num_points: int,
    weights: Tensor | None = None,
    chunk: int = STATISTICS_CHUNK,
) -> Tensor:
    """:math:`[\\Phi\\; Y]^\\top W [\\Phi\\; Y]` in float64 (``batch x (r + d) x (r + d)``).

    Args:
        rows: ``rows(start, stop)`` gives the features and the values of points
            ``start:stop`` as rows (``batch x (r + d) x (stop - start)``); it may write them into a
            fresh buffer in place.
        num_points: ``M``.
        weights: per-point :math:`D^{-1/2}` (``batch x M``), or ``None`` for unit weights.
        chunk: points per product, so that the rows of a chunk stay in cache and every point is
            read once.
    """
    total = None
    for start in range(0, num_points, chunk):
        stop = min(start + chunk, num_points)
        buf = rows(start, stop)
        if buf.dtype != torch.float64:
            buf = buf.double()
        if weights is not None:
            buf = buf * weights[..., start:stop].unsqueeze(-2)
        term = buf @ buf.mT
        total = term if total is None else total.add_(term)
    return total


def statistics_solve(stats: Tensor, a: Tensor, num_features: int) -> WeightSpaceSolution:
    """The weight-space solve from sufficient statistics (a noise shared by the outputs, already
    divided into ``stats``): ``stats[..., :r, :r]`` is ``S`` and ``stats[..., :r, r:]`` is
    :math:`\\Phi^\\top D^{-1} Y`. The mean is ``batch x d x m``, the covariance ``batch x m x m``.
    """
    r = num_features
    precision = stats[..., :r, :r].clone()
    precision.diagonal(dim1=-2, dim2=-1).add_(1.0)
    chol = _linalg.cholesky(precision, name="weight-space precision")
    v = torch.linalg.solve_triangular(chol, a.expand(*chol.shape[:-2], *a.shape[-2:]), upper=False)
    t = torch.linalg.solve_triangular(chol, stats[..., :r, r:], upper=False)
    return WeightSpaceSolution((v.mT @ t).mT, v.mT @ v)
