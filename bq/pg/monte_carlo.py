"""The likelihood-ratio (Monte Carlo) policy-gradient estimator on a sample of paths."""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from linear_operator.operators import LowRankRootLinearOperator

from bq._metric import MetricLike
from bq.exceptions import InputDataError
from bq.pg._checks import check_fisher, check_paths, match_fisher
from bq.pg.interface import FisherMixin, FisherUse, GradientEstimator
from bq.pg.posterior import GradientPosterior
from bq.validation import broadcast_shapes

__all__ = ["MonteCarlo"]

#: paths whose mean shifts Monte Carlo's one-product sums
PILOT = 64


class MonteCarlo(FisherMixin, GradientEstimator):
    r"""The likelihood-ratio estimator :math:`\frac1M \sum_i R_i u_i`.

    Its covariance is the sample covariance of :math:`R_i u_i` divided by :math:`M`, computed
    as :math:`(U^\top \mathrm{diag}(R^2) U - M \bar g \bar g^\top) / ((M - 1) M)` from one
    matrix product, and the finiteness of the inputs is read off the (small) results. With more
    parameters than paths it is kept lazy, as the root ``(R u - g)^T / sqrt(M (M - 1))``.

    Args:
        fisher: optional ``batch x n x n`` Fisher information (symmetric positive definite; a
            tensor or an operator), kept on the posterior for natural steps;
            ``estimate(..., fisher=...)`` overrides it.
    """

    fisher_use: ClassVar[FisherUse] = FisherUse.CARRIED

    def __init__(self, fisher: MetricLike | None = None) -> None:
        self.fisher = fisher

    def estimate_paths(self, scores, returns, *, fisher=None) -> GradientPosterior:
        scores, returns = check_paths(scores, returns, finite=False)
        metric = check_fisher(fisher, like=scores) if fisher is not None else self._metric
        if metric is not None:
            metric = match_fisher(metric, scores)
        m, n = scores.shape[-2:]
        if n > m and m > 1:  # many parameters: the covariance as a lazy root, no n x n matrix
            terms = returns.unsqueeze(-1) * scores  # batch x M x n
            mean = terms.mean(-2)
            root = (terms - mean.unsqueeze(-2)).mT / math.sqrt((m - 1) * m)  # batch x n x M
            cov = LowRankRootLinearOperator(root)
            finite = bool(torch.isfinite(root).all() and torch.isfinite(mean).all())
        else:
            # [R u - t; 1] as rows: one product gives the shifted sums and M; the shift t, a
            # pilot mean of the first paths, keeps the second moment from cancelling
            batch = broadcast_shapes(scores.shape[:-2], returns.shape[:-1])
            buf = torch.empty((*batch, n + 1, m), dtype=scores.dtype, device=scores.device)
            terms = torch.mul(scores.mT, returns.unsqueeze(-2), out=buf[..., :n, :])
            shift = terms[..., :PILOT].mean(-1, keepdim=True)  # batch x n x 1
            terms.sub_(shift)
            buf[..., n, :] = 1.0
            stats = buf @ buf.mT
            offset = stats[..., :n, n] / m  # batch x n: the mean minus the shift
            mean = shift.squeeze(-1) + offset
            if m > 1:
                outer = offset.unsqueeze(-1) * offset.unsqueeze(-2)
                cov = (stats[..., :n, :n] - m * outer) / ((m - 1) * m)
                cov = 0.5 * (cov + cov.mT)
            else:
                cov = torch.full((*mean.shape, n), torch.inf, dtype=mean.dtype, device=mean.device)
            finite = bool(
                torch.isfinite(mean).all() and torch.isfinite(cov if m > 1 else mean).all()
            )
        if not finite:
            check_paths(scores, returns)  # names the non-finite input, or:
            raise InputDataError(
                "The Monte Carlo estimate overflowed: `returns` times `scores` exceed the "
                "floating-point range."
            )
        return GradientPosterior(mean, cov, metric, m)
