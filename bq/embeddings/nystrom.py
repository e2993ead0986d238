"""Embeddings of the Nystrom kernel, derived from its base kernel's under the same measure.

With :math:`K_{ZZ} = L L^\\top` on the inducing points :math:`Z`, features
:math:`\\phi(x) = L^{-1} k(Z, x)` and the base kernel's kernel mean at the inducing points
:math:`z_Z = \\int k(Z, x) \\, d\\nu(x)` (``m x c`` for a measure of ``c`` components):

.. math::
    a = L^{-1} z_Z, \\qquad Z(x) = \\phi(x)^\\top a = k(x, Z) K_{ZZ}^{-1} z_Z, \\qquad
    Z_0 = a^\\top a = z_Z^\\top K_{ZZ}^{-1} z_Z,

and ``a`` is the feature mean, so ``bq.integrate`` works in the ``m``-dimensional weight space.
One registration covers every measure: the pair is supported exactly when the base kernel has an
embedding under the measure (Gaussian, uniform, score and score-gradient measures, mixtures, point
masses and products, composites such as ``ScaleKernel(RBFKernel())``), and fails before any work
otherwise. Between two measures the cross term is :math:`a^\\top a'`, so a mixture under a Nystrom
kernel needs no cross term of the base kernel.

GPyTorch's ``InducingPointKernel`` is the SGPR kernel: it adds its own diagonal correction in
training mode and is meant for ``SGPR``'s likelihood hooks. It is registered as unsupported, with
a pointer to :class:`~bq.kernels.NystromKernel` built from its base kernel and inducing points.
"""

from __future__ import annotations

import torch
from gpytorch.kernels import InducingPointKernel, RBFKernel, ScaleKernel
from torch import Tensor

from bq.embeddings.registry import (
    Embedding,
    check_pair,
    kernel_mean,
    register_embedding,
    register_unsupported,
)
from bq.exceptions import InputDataError, UnsupportedError
from bq.kernels.fisher import FisherKernel, QuadraticFisherKernel
from bq.kernels.nystrom import NystromKernel
from bq.measures import GaussianMeasure, Measure, UniformMeasure
from bq.measures.score import ScoreGradientMeasure, ScoreMeasure, gaussian_bandit_scores

F64 = torch.float64


@register_embedding(NystromKernel, Measure)
class NystromEmbedding(Embedding):
    """``NystromKernel(base, Z)`` under any measure the base kernel has an embedding for."""

    def check(self, kernel: NystromKernel, measure: Measure) -> None:
        if kernel.inducing_points.shape[-1] != measure.dim:
            raise InputDataError(
                f"Expected the NystromKernel's `inducing_points` of shape `m x {measure.dim}` for "
                f"a measure on R^{measure.dim}, got {tuple(kernel.inducing_points.shape)}."
            )
        try:
            check_pair(kernel.base_kernel, measure)
        except UnsupportedError as exc:
            raise UnsupportedError(
                f"No closed-form embedding for kernel NystromKernel (base kernel "
                f"{type(kernel.base_kernel).__name__}) under measure {type(measure).__name__}: "
                f"the base kernel has none. {exc}"
            ) from exc

    def feature_mean(self, kernel: NystromKernel, measure: Measure) -> Tensor:
        like = torch.empty(0, dtype=measure.dtype, device=measure.device)
        z = kernel.inducing_points.to(like)
        zz = kernel_mean(kernel.base_kernel, measure, z)  # batch x m x c
        chol = kernel.cholesky(like=like)
        return torch.linalg.solve_triangular(chol, zz, upper=False)

    def kernel_mean(self, kernel: NystromKernel, measure: Measure, x: Tensor) -> Tensor:
        return kernel.features(x) @ self.feature_mean(kernel, measure).to(x)

    def initial_variance(self, kernel: NystromKernel, measure: Measure) -> Tensor:
        a = self.feature_mean(kernel, measure)
        return a.mT @ a

    def cross_variance(self, kernel: NystromKernel, measure: Measure, other: Measure) -> Tensor:
        """:math:`a^\\top a'`, the feature means under the two measures (each needs the base
        kernel's kernel mean only, never a cross term of the base kernel)."""
        self.check(kernel, measure)
        self.check(kernel, other)
        mean = self.feature_mean(kernel, measure)
        return mean.mT @ self.feature_mean(kernel, other).to(mean)

    def examples(self):
        scaled = ScaleKernel(RBFKernel(ard_num_dims=2)).double()
        scaled.outputscale = 1.8
        scaled.base_kernel.lengthscale = torch.tensor([0.9, 1.4], dtype=F64)
        grid = torch.tensor([-1.5, 0.0, 1.5], dtype=F64)
        plane = torch.cartesian_prod(grid, grid)
        rbf = RBFKernel().double()
        rbf.lengthscale = 0.6
        box = torch.linspace(-0.8, 1.8, 5, dtype=F64).unsqueeze(-1)
        fisher = torch.diag(torch.tensor([1.0, 2.0], dtype=F64))
        scores = torch.tensor([[1.0, 0.5], [-0.5, 1.0], [0.3, -1.5], [-1.0, -0.4]], dtype=F64)
        return [
            (
                NystromKernel(scaled, plane),
                GaussianMeasure(torch.tensor([0.2, -0.3], dtype=F64), [0.8, 1.2]),
            ),
            (NystromKernel(rbf, box), UniformMeasure([-1.0], [2.0])),
            (
                NystromKernel(QuadraticFisherKernel(fisher), scores),
                ScoreMeasure(fisher, sampler=gaussian_bandit_scores),
            ),
            (
                NystromKernel(FisherKernel(fisher), scores[:2]),
                ScoreGradientMeasure(fisher, sampler=gaussian_bandit_scores),
            ),
        ]


register_unsupported(
    InducingPointKernel,
    Measure,
    "it is SGPR's kernel, tied to its likelihood; use "
    "bq.kernels.NystromKernel(kernel.base_kernel, kernel.inducing_points) for the same "
    "low-rank approximation with an embedding.",
)
