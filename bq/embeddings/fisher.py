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
* Fisher kernel, score law: :math:`Z = c`, :math:`Z_0 = c` for the kernel's constant ``c``
  (:math:`E[u] = 0`).

The Fisher kernel's constant ``c`` (``FisherKernel(bias=c)``) integrates to zero under the gradient
measure, whose mass is :math:`E[u] = 0`. When the kernel and the measure share their metric, the
embeddings need no ``n x n`` work: ``Z = U``, ``1 + u^T G^{-1} u`` and ``1 + n``.

The quadratic Fisher kernel under the gradient measure needs third moments of the scores and is
registered as unsupported.
"""

from __future__ import annotations

import math

import torch
from linear_operator.operators import DiagLinearOperator
from torch import Tensor

from bq.embeddings.registry import Embedding, register_embedding, register_unsupported
from bq.exceptions import InputDataError
from bq.kernels.fisher import FisherKernel, QuadraticFisherKernel
from bq.measures.score import ScoreGradientMeasure, ScoreMeasure, gaussian_bandit_scores


def _metrics(kernel: FisherKernel, measure: ScoreMeasure, like: Tensor):
    """The kernel's and the measure's metrics in ``like``'s dtype and device, and whether they are
    the same matrix (then :math:`P = I` and every embedding is free of ``n x n`` work). A metric
    that requires gradients takes the general formulas, which differentiate in both."""
    gk = kernel.metric.to(like.dtype, like.device)
    gn = measure.metric.to(like.dtype, like.device)
    tracked = torch.is_grad_enabled() and any(p.requires_grad for p in (*gk.parts, *gn.parts))
    return gk, gn, not tracked and gk.same_as(gn)


def _whitened_moment(gk, gn) -> Tensor:
    """:math:`P = L^{-1} G_\\nu L^{-T}` (dense ``n x n``), with ``L`` the kernel's whitening."""
    return gk.whiten(gk.whiten(gn.to_dense()).mT).mT


def _check_dims(kernel: FisherKernel, measure: ScoreMeasure) -> None:
    if kernel.num_parameters != measure.dim:
        raise InputDataError(
            f"The kernel's Fisher matrix is {kernel.num_parameters} x {kernel.num_parameters} but "
            f"the measure's is {measure.dim} x {measure.dim}."
        )


def _bandit_examples(kernel_cls, measure_cls):
    fisher = torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))
    other = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    return [
        (kernel_cls(fisher), measure_cls(fisher, sampler=gaussian_bandit_scores)),
        (kernel_cls(other), measure_cls(fisher, sampler=gaussian_bandit_scores)),
        (
            kernel_cls(DiagLinearOperator(fisher.diagonal())),
            measure_cls(fisher, sampler=gaussian_bandit_scores),
        ),
        *(
            [(kernel_cls(fisher, bias=0.5), measure_cls(fisher, sampler=gaussian_bandit_scores))]
            if kernel_cls is FisherKernel
            else []
        ),
    ]


@register_embedding(QuadraticFisherKernel, ScoreMeasure)
class QuadraticFisherScoreEmbedding(Embedding):
    """Model 1: the quadratic Fisher kernel under the law of the scores."""

    def kernel_mean(self, kernel, measure, x):
        _check_dims(kernel, measure)
        gk, gn, same = _metrics(kernel, measure, x)
        if same:  # 1 + u^T G^-1 u
            return (1 + gk.inv_quad(x)).unsqueeze(-1)
        t = gk.solve(x.mT)  # G_k^-1 u: n x M
        return (1 + (t * gn.matmul(t)).sum(-2)).unsqueeze(-1)

    def initial_variance(self, kernel, measure):
        _check_dims(kernel, measure)
        gk, gn, same = _metrics(kernel, measure, measure.metric.parts[0])
        if same:  # 1 + n
            n = torch.full(measure.batch_shape, float(gk.n), dtype=gk.dtype, device=gk.device)
            return (1 + n)[..., None, None]
        p = _whitened_moment(gk, gn)
        return (1 + p.square().sum((-2, -1)))[..., None, None]

    def feature_mean(self, kernel, measure):
        _check_dims(kernel, measure)
        gk, gn, same = _metrics(kernel, measure, measure.metric.parts[0])
        # P = I for the same metric: one constant vector for the whole batch (it broadcasts)
        p = torch.eye(gk.n, dtype=gk.dtype, device=gk.device) if same else _whitened_moment(gk, gn)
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
        gk, gn, same = _metrics(kernel, measure, x)
        if same:  # Z = U
            return x
        return gn.matmul(gk.solve(x.mT)).mT  # U G_k^-1 G_nu

    def initial_variance(self, kernel, measure):
        _check_dims(kernel, measure)
        gk, gn, same = _metrics(kernel, measure, measure.metric.parts[0])
        if same:  # Z0 = G
            return gn.to_dense()
        return gn.matmul(gk.solve(gn.to_dense()))

    def feature_mean(self, kernel, measure):
        _check_dims(kernel, measure)
        gk, gn, _ = _metrics(kernel, measure, measure.metric.parts[0])
        a = gk.whiten(gn.to_dense()).mT  # L^-1 G_nu (n x n)
        if kernel.bias > 0:  # the constant feature integrates to zero
            a = torch.cat([torch.zeros_like(a[..., :1, :]), a], dim=-2)
        return a

    def examples(self):
        return _bandit_examples(FisherKernel, ScoreGradientMeasure)


@register_embedding(FisherKernel, ScoreMeasure)
class FisherScoreEmbedding(Embedding):
    """The Fisher kernel under the score law: every integral vanishes since ``E[u] = 0``."""

    def kernel_mean(self, kernel, measure, x):
        _check_dims(kernel, measure)
        return torch.full((*x.shape[:-1], 1), kernel.bias, dtype=x.dtype, device=x.device)

    def initial_variance(self, kernel, measure):
        return torch.full(
            (*measure.batch_shape, 1, 1), kernel.bias, dtype=measure.dtype, device=measure.device
        )

    def feature_mean(self, kernel, measure):
        _check_dims(kernel, measure)
        a = torch.zeros(
            (*measure.batch_shape, kernel.num_features, 1),
            dtype=measure.dtype,
            device=measure.device,
        )
        if kernel.bias > 0:
            a[..., 0, 0] = math.sqrt(kernel.bias)
        return a

    def examples(self):
        return _bandit_examples(FisherKernel, ScoreMeasure)


register_unsupported(
    QuadraticFisherKernel,
    ScoreGradientMeasure,
    "it needs the third moments of the scores, which the score measure does not know; use "
    "FisherKernel with ScoreGradientMeasure (Model 2) or QuadraticFisherKernel with ScoreMeasure "
    "(Model 1).",
)
