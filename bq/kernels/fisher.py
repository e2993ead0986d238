"""Fisher kernels on score vectors, as low-rank roots (seed paper, Table 1)."""

from __future__ import annotations

import math

import torch
from gpytorch.kernels import Kernel
from linear_operator.operators import LowRankRootLinearOperator, MatmulLinearOperator
from torch import Tensor

from bq._validation import as_tensor, check_spd
from bq.exceptions import InputDataError


class FisherKernel(Kernel):
    r"""The Fisher kernel :math:`k(u, u') = u^\top G^{-1} u'` on score vectors (Model 2).

    The kernel matrix is returned lazily as the low-rank root :math:`W W^\top` of the whitened
    scores :math:`W = U L^{-\top}`, :math:`G = L L^\top`, so a posterior costs :math:`O(M n^2)`.

    Args:
        fisher: the ``batch x n x n`` symmetric positive definite metric :math:`G` (the Fisher
            information of the path law).
        **kwargs: passed to ``gpytorch.kernels.Kernel``.

    Example:
        >>> import torch
        >>> kernel = FisherKernel(torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64)))
        >>> u = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
        >>> torch.allclose(kernel(u).to_dense(), torch.tensor([[1.0, 0.0], [0.0, 2.0]]).double())
        True
    """

    is_stationary = False

    def __init__(self, fisher: Tensor, **kwargs) -> None:
        fisher = check_spd(as_tensor(fisher, "fisher"), "fisher")
        kwargs.setdefault("batch_shape", fisher.shape[:-2])
        super().__init__(**kwargs)
        self.register_buffer("fisher", 0.5 * (fisher + fisher.mT))

    @property
    def num_parameters(self) -> int:
        """``n``, the dimension of the score vectors."""
        return self.fisher.shape[-1]

    @property
    def fisher_cholesky(self) -> Tensor:
        return torch.linalg.cholesky(self.fisher)

    def whiten(self, scores: Tensor) -> Tensor:
        """:math:`W = U L^{-\\top}` for ``... x M x n`` scores, so that ``W W^T = U G^-1 U^T``."""
        if scores.shape[-1] != self.num_parameters:
            raise InputDataError(
                f"Expected scores of shape `... x M x {self.num_parameters}` to match the "
                f"{self.num_parameters} x {self.num_parameters} Fisher matrix, got "
                f"{tuple(scores.shape)}."
            )
        chol = self.fisher_cholesky.to(scores)
        return torch.linalg.solve_triangular(chol, scores.mT, upper=False).mT

    def features(self, scores: Tensor) -> Tensor:
        """Explicit features :math:`\\phi(u)` with :math:`k(u, u') = \\phi(u)^\\top \\phi(u')`."""
        return self.whiten(scores)

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params):
        f1 = self.features(x1)
        if diag:
            return (f1 * self.features(x2)).sum(-1)
        if x1.shape == x2.shape and torch.equal(x1, x2):
            return LowRankRootLinearOperator(f1)
        return MatmulLinearOperator(f1, self.features(x2).mT)


class QuadraticFisherKernel(FisherKernel):
    r"""The quadratic Fisher kernel :math:`k(u, u') = (1 + u^\top G^{-1} u')^2` (Model 1).

    Its explicit features have dimension :math:`(n + 1)(n + 2) / 2`: with whitened scores
    :math:`w`, :math:`\phi(w) = (1, \sqrt2 w_i, w_i^2, \sqrt2 w_i w_j)_{i < j}`.

    Args:
        fisher: the ``batch x n x n`` metric :math:`G`.

    Example:
        >>> import torch
        >>> kernel = QuadraticFisherKernel(torch.eye(2, dtype=torch.float64))
        >>> u = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
        >>> kernel(u, u, diag=True)
        tensor([36.], dtype=torch.float64)
    """

    @property
    def num_features(self) -> int:
        n = self.num_parameters
        return (n + 1) * (n + 2) // 2

    def features(self, scores: Tensor) -> Tensor:
        return quadratic_features(self.whiten(scores))


def quadratic_features(w: Tensor) -> Tensor:
    """``(1, sqrt2 w_i, w_i^2, sqrt2 w_i w_j (i < j))`` for ``... x n`` vectors ``w``."""
    n = w.shape[-1]
    rows, cols = torch.triu_indices(n, n, offset=1, device=w.device)
    return torch.cat(
        [
            torch.ones_like(w[..., :1]),
            math.sqrt(2.0) * w,
            w.square(),
            math.sqrt(2.0) * w[..., rows] * w[..., cols],
        ],
        dim=-1,
    )
