"""Fisher-kernel embeddings under the score measure and its gradient measure.

With the kernel's metric :math:`G_k = L L^\\top`, whitened scores :math:`w = L^{-1} u`, and the
measure's second moment :math:`G_\\nu = E[u u^\\top]` (:math:`P = L^{-1} G_\\nu L^{-\\top}`; in
Bayesian policy gradient :math:`G_k = G_\\nu = G` and :math:`P = I`):

* quadratic Fisher kernel, score law (Model 1; journal Proposition 3):
  :math:`Z(u) = 1 + w^\\top P w`, :math:`Z_0 = 1 + \\|P\\|_F^2` (:math:`1 + u^\\top G^{-1} u` and
  :math:`1 + n`);
* Fisher kernel, score-gradient measure (Model 2; journal Proposition 4):
  :math:`Z(u) = u^\\top G_k^{-1} G_\\nu`, :math:`Z_0 = G_\\nu G_k^{-1} G_\\nu` (:math:`u^\\top` and
  :math:`G`);
* Fisher kernel, score law: :math:`Z = 0`, :math:`Z_0 = 0` (:math:`E[u] = 0`).

The quadratic Fisher kernel under the gradient measure needs third moments of the scores and is
registered as unsupported.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from bq.embeddings.registry import Embedding, register_embedding, register_unsupported
from bq.exceptions import InputDataError
from bq.kernels.fisher import FisherKernel, QuadraticFisherKernel
from bq.measures.score import ScoreGradientMeasure, ScoreMeasure


def _whitened_moment(kernel: FisherKernel, measure: ScoreMeasure, like: Tensor) -> Tensor:
    """:math:`P = L^{-1} G_\\nu L^{-T}`, the second moment of whitened scores."""
    chol = kernel.fisher_cholesky.to(like)
    half = torch.linalg.solve_triangular(chol, measure.fisher.to(like), upper=False)
    return torch.linalg.solve_triangular(chol, half.mT, upper=False)


def _check_dims(kernel: FisherKernel, measure: ScoreMeasure) -> None:
    if kernel.num_parameters != measure.dim:
        raise InputDataError(
            f"The kernel's Fisher matrix is {kernel.num_parameters} x {kernel.num_parameters} but "
            f"the measure's is {measure.dim} x {measure.dim}."
        )


def _bandit_examples(kernel_cls, measure_cls):
    from bq.testing import gaussian_bandit_scores  # examples only: keeps the import lazy

    fisher = torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))
    other = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    return [
        (kernel_cls(fisher), measure_cls(fisher, sampler=gaussian_bandit_scores)),
        (kernel_cls(other), measure_cls(fisher, sampler=gaussian_bandit_scores)),
    ]


@register_embedding(QuadraticFisherKernel, ScoreMeasure)
class QuadraticFisherScoreEmbedding(Embedding):
    """Model 1: the quadratic Fisher kernel under the law of the scores."""

    def kernel_mean(self, kernel, measure, x):
        _check_dims(kernel, measure)
        w = kernel.whiten(x)
        p = _whitened_moment(kernel, measure, x)
        return (1 + ((w @ p) * w).sum(-1)).unsqueeze(-1)

    def initial_variance(self, kernel, measure):
        _check_dims(kernel, measure)
        p = _whitened_moment(kernel, measure, measure.fisher)
        return (1 + p.square().sum((-2, -1)))[..., None, None]

    def feature_mean(self, kernel, measure):
        _check_dims(kernel, measure)
        p = _whitened_moment(kernel, measure, measure.fisher)
        n = p.shape[-1]
        rows, cols = torch.triu_indices(n, n, offset=1, device=p.device)
        parts = [
            torch.ones_like(p[..., 0, :1]),
            torch.zeros_like(p[..., 0, :]),
            p.diagonal(dim1=-2, dim2=-1),
            math.sqrt(2.0) * p[..., rows, cols],
        ]
        return torch.cat(parts, dim=-1).unsqueeze(-1)

    def examples(self):
        return _bandit_examples(QuadraticFisherKernel, ScoreMeasure)


@register_embedding(FisherKernel, ScoreGradientMeasure)
class FisherScoreGradientEmbedding(Embedding):
    """Model 2: the Fisher kernel under the gradient of the path law."""

    def kernel_mean(self, kernel, measure, x):
        _check_dims(kernel, measure)
        return kernel.whiten(x) @ self.feature_mean(kernel, measure).to(x)

    def initial_variance(self, kernel, measure):
        a = self.feature_mean(kernel, measure)
        return a.mT @ a

    def feature_mean(self, kernel, measure):
        _check_dims(kernel, measure)
        chol = kernel.fisher_cholesky.to(measure.fisher)
        return torch.linalg.solve_triangular(chol, measure.fisher, upper=False)  # L^-1 G_nu

    def examples(self):
        return _bandit_examples(FisherKernel, ScoreGradientMeasure)


@register_embedding(FisherKernel, ScoreMeasure)
class FisherScoreEmbedding(Embedding):
    """The Fisher kernel under the score law: every integral vanishes since ``E[u] = 0``."""

    def kernel_mean(self, kernel, measure, x):
        _check_dims(kernel, measure)
        return torch.zeros((*x.shape[:-1], 1), dtype=x.dtype, device=x.device)

    def initial_variance(self, kernel, measure):
        return torch.zeros((*measure.batch_shape, 1, 1), dtype=measure.dtype, device=measure.device)

    def feature_mean(self, kernel, measure):
        _check_dims(kernel, measure)
        return torch.zeros(
            (*measure.batch_shape, measure.dim, 1), dtype=measure.dtype, device=measure.device
        )

    def examples(self):
        return _bandit_examples(FisherKernel, ScoreMeasure)


register_unsupported(
    QuadraticFisherKernel,
    ScoreGradientMeasure,
    "it needs the third moments of the scores, which the score measure does not know; use "
    "FisherKernel with ScoreGradientMeasure (Model 2) or QuadraticFisherKernel with ScoreMeasure "
    "(Model 1).",
)
