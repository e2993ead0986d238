"""Any GPyTorch kernel under an empirical measure :math:`\\nu = \\sum_j w_j \\delta_{x_j}`.

.. math::
    Z(x) = k(x, X)\\, w, \\qquad Z_0 = w^\\top k(X, X)\\, w, \\qquad
    \\iint k \\, d\\nu \\, d\\nu' = w^\\top Z'(X)

(the last, the cross term with any measure :math:`\\nu'` that the kernel has a kernel mean
:math:`Z'` under, is what a mixture with point masses needs). The kernel matrices are evaluated
in blocks of rows (at most about four million entries at a time), so a large sample costs
memory linear in its size. The registry has already restricted the points to the kernel's
``active_dims``, so the kernel is evaluated through ``forward`` (its ``__call__`` would select
them again).
"""

from __future__ import annotations

import torch
from gpytorch.kernels import Kernel, MaternKernel, PeriodicKernel, ProductKernel, RBFKernel
from linear_operator import to_dense
from torch import Tensor

from bq.embeddings.registry import Embedding, get_embedding, register_embedding
from bq.measures import EmpiricalMeasure, Measure

F64 = torch.float64

#: kernel entries evaluated at a time (per batch member)
_BLOCK = 2**22


def _gram(kernel: Kernel, x1: Tensor, x2: Tensor) -> Tensor:
    """The dense kernel matrix of inputs already restricted to the kernel's ``active_dims``:
    ``forward``, since ``__call__`` would select those columns a second time."""
    return to_dense(kernel.forward(x1, x2))


def _row_blocks(rows: int, columns: int) -> list[slice]:
    step = max(1, _BLOCK // max(columns, 1))
    return [slice(start, start + step) for start in range(0, rows, step)] or [slice(0, 0)]


@register_embedding(Kernel, EmpiricalMeasure)
class EmpiricalEmbedding(Embedding):
    """Any kernel under weighted point masses: weighted sums of kernel values."""

    def kernel_mean(self, kernel: Kernel, measure: EmpiricalMeasure, x: Tensor) -> Tensor:
        points = measure.points.to(x)
        weights = measure.point_weights.to(x).unsqueeze(-1)  # wb x N x 1
        batch = torch.broadcast_shapes(x.shape[:-2], points.shape[:-2])
        x = x.expand(*batch, *x.shape[-2:])
        points = points.expand(*batch, *points.shape[-2:])
        parts = []
        for rows in _row_blocks(x.shape[-2], points.shape[-2]):
            parts.append(_gram(kernel, x[..., rows, :], points).to(weights) @ weights)
        return torch.cat(parts, -2)  # ... x M x 1

    def initial_variance(self, kernel: Kernel, measure: EmpiricalMeasure) -> Tensor:
        points, weights = measure.points, measure.point_weights
        total = None
        for rows in _row_blocks(points.shape[-2], points.shape[-2]):
            gram = _gram(kernel, points[..., rows, :], points)  # ... x n x N
            term = weights[..., rows].unsqueeze(-2) @ gram.to(weights) @ weights.unsqueeze(-1)
            total = term if total is None else total + term
        return total  # ... x 1 x 1

    def cross_variance(self, kernel: Kernel, measure: EmpiricalMeasure, other: Measure) -> Tensor:
        """:math:`w^\\top Z'(X)` for any measure ``other`` the kernel has a kernel mean under."""
        z = get_embedding(kernel, other).kernel_mean(kernel, other, measure.points)
        return measure.point_weights.to(z).unsqueeze(-2) @ z  # ... x 1 x m'

    def examples(self):
        gen = torch.Generator().manual_seed(7)
        matern = MaternKernel(nu=2.5, ard_num_dims=2).double()
        matern.lengthscale = torch.tensor([0.7, 1.3], dtype=F64)
        plane = EmpiricalMeasure(
            torch.randn(30, 2, dtype=F64, generator=gen),
            torch.rand(30, dtype=F64, generator=gen) + 0.1,
        )
        periodic = PeriodicKernel().double()
        periodic.period_length, periodic.lengthscale = 1.3, 0.8
        line = EmpiricalMeasure(2 * torch.rand(25, dtype=F64, generator=gen))
        return [(matern, plane), (periodic, line)]


@register_embedding(ProductKernel, EmpiricalMeasure)
class ProductKernelEmpiricalEmbedding(EmpiricalEmbedding):
    """A ``ProductKernel`` under point masses: the kernel sums directly (point masses are no
    product measure, so the factor-by-factor route of ``ProductKernel`` does not apply)."""

    def examples(self):
        gen = torch.Generator().manual_seed(8)
        k1 = RBFKernel(active_dims=[0]).double()
        k2 = MaternKernel(nu=0.5, active_dims=[1]).double()
        k1.lengthscale, k2.lengthscale = 0.6, 0.9
        points = EmpiricalMeasure(torch.randn(20, 2, dtype=F64, generator=gen))
        return [(k1 * k2, points)]
