"""REINFORCE with a learned value baseline: the Monte Carlo estimator users compare against."""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor

from bq._metric import MetricLike
from bq.exceptions import UnsupportedError
from bq.pg.interface import FisherUse
from bq.pg.monte_carlo import MonteCarlo
from bq.pg.posterior import GradientPosterior
from bq.pg.steps import StepBatch, StepEstimator, check_discount
from bq.validation import check_real

__all__ = ["MonteCarloBaseline", "baseline_features"]


def baseline_features(steps: StepBatch) -> Tensor:
    """``batch x M x T x (2 d + 4)`` regressors of the linear value baseline.

    The observation, its square, the time step (in hundreds of steps) to the powers 1 to 3 and a
    constant: the linear feature baseline of Duan et al. (2016). Time enters because episodes
    with a time limit have values that depend on it.
    """
    obs = steps.observations
    t = torch.arange(steps.horizon, dtype=obs.dtype, device=obs.device) / 100.0
    t = t.expand(*obs.shape[:-1]).unsqueeze(-1)
    return torch.cat([obs, obs**2, t, t**2, t**3, torch.ones_like(t)], dim=-1)


def _ridge_solve(matrix: Tensor, rhs: Tensor) -> Tensor:
    """``matrix^-1 rhs`` for symmetric positive semi-definite normal equations: by Cholesky
    factors (the same bits on every call: LAPACK's least squares, ``gelsy``, rounds differently
    with the memory's alignment), and by least squares for the entries of the batch that have
    none (the minimum-norm solution of a singular system, with a zero ridge)."""
    chol, info = torch.linalg.cholesky_ex(matrix)
    solution = torch.cholesky_solve(rhs, chol)
    singular = info != 0
    if bool(singular.any()):  # only those entries: the others keep their bits
        solution[singular] = torch.linalg.lstsq(matrix[singular], rhs[singular]).solution
    return solution


class MonteCarloBaseline(StepEstimator):
    r"""REINFORCE with a learned value baseline, on every step of the episodes.

    .. math::
        \hat g = \frac1M \sum_i \sum_t \gamma^t u_{it} \bigl(G_{it} - b(x_{it}, t)\bigr),

    with :math:`G_{it}` the returns-to-go and :math:`b` a linear value function of
    :func:`baseline_features` fitted by ridge regression to the returns-to-go of the *other*
    episodes (leave one episode out), so that the baseline of an episode does not depend on its
    actions and the estimator stays unbiased. One episode has no other: its baseline is zero.
    The covariance is the sample covariance of the per-episode terms over :math:`M`, as in
    :class:`~bq.pg.MonteCarlo`.

    Args:
        discount: :math:`\gamma \in (0, 1]`; the gradient is that of
            :math:`E[\sum_t \gamma^t r_t]`.
        ridge: the ridge of the baseline's least squares, relative to the mean diagonal of the
            regressors' Gram matrix (or to 1 where that is smaller).
        fisher: optional Fisher information kept on the posterior for natural steps.
    """

    #: the Fisher information is only kept on the posterior, for natural steps
    fisher_use: ClassVar[FisherUse] = FisherUse.CARRIED

    def __init__(
        self, discount: float = 1.0, ridge: float = 1e-6, fisher: MetricLike | None = None
    ) -> None:
        self.discount = check_discount(discount)
        self.ridge = check_real(ridge, "ridge", minimum=0.0)
        self._mc = MonteCarlo(fisher)

    @property
    def fisher(self) -> MetricLike | None:
        return self._mc.fisher

    def baseline(self, steps: StepBatch) -> Tensor:
        """``batch x M x T`` leave-one-episode-out baseline values (0 on padding)."""
        x = baseline_features(steps)
        w = steps.weights
        y = steps.returns_to_go(self.discount)
        xw = x * w.unsqueeze(-1)
        gram = xw.mT @ x  # batch x M x p x p: each episode's normal equations
        rhs = (xw * y.unsqueeze(-1)).sum(-2)  # batch x M x p
        total, total_rhs = gram.sum(-3, keepdim=True), rhs.sum(-2, keepdim=True)
        others, others_rhs = total - gram, total_rhs - rhs
        p = x.shape[-1]
        scale = others.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1.0)
        eye = torch.eye(p, dtype=x.dtype, device=x.device)
        reg = others + (self.ridge * scale)[..., None, None] * eye
        coef = _ridge_solve(reg, others_rhs.unsqueeze(-1)).squeeze(-1)
        if steps.num_paths == 1:
            coef = torch.zeros_like(coef)
        return (x @ coef.unsqueeze(-1)).squeeze(-1) * w

    def estimate_steps(self, steps: StepBatch, *, fisher=None) -> GradientPosterior:
        if not isinstance(steps, StepBatch):
            raise UnsupportedError(
                f"Expected `steps` to be a bq.pg.StepBatch, got {type(steps).__name__}."
            )
        advantage = steps.returns_to_go(self.discount) - self.baseline(steps)
        weight = advantage * steps.discounts(self.discount) * steps.weights
        terms = (steps.scores * weight.unsqueeze(-1)).sum(-2)  # batch x M x n
        ones = torch.ones(terms.shape[:-1], dtype=terms.dtype, device=terms.device)
        posterior = self._mc.estimate_paths(terms, ones, fisher=fisher)
        return posterior.with_step_weights(weight / steps.num_paths)  # the mean over episodes
