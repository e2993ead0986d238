"""Policy-gradient estimators: Bayesian quadrature (Models 1 and 2) and Monte Carlo.

Each is ``estimate(scores, returns) -> GradientPosterior`` on the same sample of paths; Models 1
and 2 are :func:`bq.integrate` with a Fisher kernel and a score measure (seed paper, Table 1).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import Tensor

from bq._validation import check_int, check_real, spd_defect
from bq.exceptions import InputDataError
from bq.fitting import fit_feature_scale, fit_feature_scale_and_noise
from bq.integrate import integrate
from bq.kernels import FisherKernel, QuadraticFisherKernel
from bq.measures import ScoreGradientMeasure, ScoreMeasure
from bq.pg._checks import (
    check_fisher,
    check_noise_value,
    check_paths,
    match_fisher,
    match_noise,
)
from bq.pg.fisher import empirical_fisher
from bq.pg.posterior import GradientPosterior

__all__ = ["GradientEstimator", "Model1", "Model2", "MonteCarlo", "RewardNoise"]


@dataclass(frozen=True)
class RewardNoise:
    r"""I.i.d. Gaussian noise of variance ``variance`` on each of ``horizon`` rewards of a path.

    The return then has variance :math:`T \sigma_r^2`: Model 2 adds :math:`T \sigma_r^2 I` to its
    kernel matrix; Model 1 adds :math:`T \sigma_r^2 \, \mathrm{diag}(u_{ij}^2)_i` for gradient
    component :math:`j` (the noise of :math:`R_i u_{ij}`; journal 6.2.1 and footnote 15).
    """

    variance: float
    horizon: int

    def __post_init__(self):
        variance = check_real(self.variance, "RewardNoise.variance", minimum=0.0)
        horizon = check_int(self.horizon, "RewardNoise.horizon", minimum=1)
        object.__setattr__(self, "variance", variance)
        object.__setattr__(self, "horizon", horizon)

    @property
    def return_variance(self) -> float:
        return self.horizon * self.variance


class GradientEstimator(abc.ABC):
    """Estimates :math:`\\nabla_\\theta \\eta` from path scores and returns."""

    @abc.abstractmethod
    def estimate(self, scores: Tensor, returns: Tensor, **kwargs) -> GradientPosterior:
        """``batch x M x n`` scores and ``batch x M`` returns -> :class:`GradientPosterior`."""


class MonteCarlo(GradientEstimator):
    r"""The likelihood-ratio estimator :math:`\frac1M \sum_i R_i u_i`.

    Its covariance is the sample covariance of :math:`R_i u_i` divided by :math:`M`.

    Args:
        fisher: optional ``batch x n x n`` Fisher information (symmetric positive definite),
            kept on the posterior for natural steps; ``estimate(fisher=...)`` overrides it.
    """

    def __init__(self, fisher: Tensor | None = None) -> None:
        self.fisher = None if fisher is None else check_fisher(fisher)

    def estimate(self, scores, returns, *, fisher: Tensor | None = None) -> GradientPosterior:
        scores, returns = check_paths(scores, returns)
        if fisher is not None:
            fisher = check_fisher(fisher, like=scores)
        fisher = fisher if fisher is not None else self.fisher
        if fisher is not None:
            fisher = match_fisher(fisher, scores)
        m = scores.shape[-2]
        terms = returns.unsqueeze(-1) * scores  # batch x M x n
        mean = terms.mean(-2)
        if m > 1:
            centred = terms - mean.unsqueeze(-2)
            cov = centred.mT @ centred / ((m - 1) * m)
        else:
            cov = torch.full(
                (*mean.shape, mean.shape[-1]), torch.inf, dtype=mean.dtype, device=mean.device
            )
        return GradientPosterior(mean, cov, fisher, m)


class _BayesianEstimator(GradientEstimator):
    """Shared plumbing of Models 1 and 2: the Fisher matrix, the noise, the checks.

    Noise: by default (``noise=None``) an output scale and the noise-to-signal ratio are fitted
    per problem by marginal likelihood (:func:`bq.fit_feature_scale_and_noise`); a number or a
    per-path tensor fixes the noise of a unit-scale prior instead (the papers' model). With a
    :class:`RewardNoise` the known return noise is added to ``noise`` (:attr:`floor_noise` when
    ``noise`` is not given) and the prior's output scale is fitted by marginal likelihood
    (:func:`bq.fit_feature_scale`): a unit-scale prior would shrink the gradient towards zero.

    The fitted noise is well defined on degenerate samples (duplicated paths, fewer distinct
    paths than features, zero scores, zero returns): it is deterministic, the same for any order
    of the paths, and scaling the returns by ``c`` scales the mean by ``c`` and the covariance by
    ``c**2`` (see :func:`bq.fit_feature_scale_and_noise` for the rules; zero returns give the
    point mass at zero). Every argument is checked before any work: a Fisher matrix that is
    singular relative to its scale, given or estimated from fewer distinct paths than
    parameters, is an :class:`~bq.exceptions.InputDataError`.
    """

    #: noise kept under a known reward noise, and the smallest fitted ratio
    floor_noise: float = 1e-8

    def __init__(
        self, fisher: Tensor | None = None, noise=None, reward_noise: RewardNoise | None = None
    ) -> None:
        if reward_noise is not None and not isinstance(reward_noise, RewardNoise):
            raise InputDataError(
                f"Expected `reward_noise` to be a RewardNoise or None, got "
                f"{type(reward_noise).__name__}."
            )
        self.fisher = None if fisher is None else check_fisher(fisher)
        self.noise = check_noise_value(noise)
        self.reward_noise = reward_noise

    def _check(
        self, scores, returns, fisher, noise
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Validate every argument of ``estimate`` before any work: scores, returns, the Fisher
        matrix (given, or estimated from the scores), and a fixed noise."""
        scores, returns = check_paths(scores, returns)
        if fisher is not None:
            fisher = check_fisher(fisher, like=scores)
        fisher = fisher if fisher is not None else self.fisher
        if fisher is None:
            fisher = empirical_fisher(scores)
            m, n = scores.shape[-2:]
            defect = spd_defect(fisher, size=max(m, n))
            if defect is not None:
                raise InputDataError(
                    f"The empirical Fisher information of `scores` ({m} paths, n = {n}) is not "
                    f"positive definite ({defect}); give `fisher=`, or more distinct paths than "
                    "parameters."
                )
        fisher = match_fisher(fisher, scores)
        noise = noise if noise is not None else self.noise
        if noise is not None:
            noise = match_noise(noise, scores)
        return scores, returns, fisher, noise

    def _integrate(self, kernel, measure, scores, values, noise, reward_variance):
        """``bq.integrate`` with the fitted or fixed noise: (mean, covariance, prior scale)."""
        if noise is None and self.reward_noise is None:
            outputs = values if values.dim() == scores.dim() else values.unsqueeze(-1)
            rho, scale = fit_feature_scale_and_noise(kernel.features(scores), outputs)
            rho = rho.clamp_min(self.floor_noise)
            per_path = rho.unsqueeze(-1).expand(*rho.shape, scores.shape[-2])
            post = integrate(kernel, measure, scores, values, noise=per_path)
            return post.mean, post.covariance * scale[..., None, None], scale
        fixed = match_noise(self.floor_noise, scores) if noise is None else noise  # noise: checked
        if reward_variance is None:
            post = integrate(kernel, measure, scores, values, noise=fixed)
            return post.mean, post.covariance, torch.ones(scores.shape[:-2], dtype=scores.dtype)
        # known return noise: the prior's output scale is fitted by marginal likelihood
        total = reward_variance(fixed)
        outputs = values if values.dim() == scores.dim() else values.unsqueeze(-1)
        if total.dim() == scores.dim():  # per path and output: batch x M x d
            diag, scale_shape = total.mT, (..., None, None)
        else:  # per path, shared by the outputs: batch x 1 x M
            total = total.expand(scores.shape[:-1])
            diag, scale_shape = total.unsqueeze(-2), (..., None)
        scale = fit_feature_scale(kernel.features(scores), outputs, diag)
        ratio = total / scale[scale_shape]
        post = integrate(kernel, measure, scores, values, noise=ratio)
        return post.mean, post.covariance * scale[..., None, None], scale


class Model1(_BayesianEstimator):
    r"""BPG Model 1: a vector-valued GP on :math:`f(\xi) = R(\xi) u(\xi)`, quadratic Fisher kernel.

    The ``n`` gradient components are independent GPs with kernel
    :math:`(1 + u^\top G^{-1} u')^2`, integrated against the path law (score measure):
    :math:`Z = 1 + u_i^\top G^{-1} u_i` and :math:`Z_0 = 1 + n`. The posterior covariance is
    diagonal (one variance per component; equal unless the noise differs per component).

    Args:
        fisher: ``batch x n x n`` Fisher information; when omitted, each call estimates it from
            its own scores (:func:`bq.pg.empirical_fisher`) unless given ``fisher=``.
        noise: ``None`` (default) fits the prior's scale and the noise ratio by marginal
            likelihood; a number or ``batch x M`` tensor fixes the noise of a unit-scale prior.
        reward_noise: a :class:`RewardNoise` for noisy rewards: per component ``j``,
            :math:`T \sigma_r^2 u_{ij}^2` is added to the noise of path ``i``.
    """

    def estimate(self, scores, returns, *, fisher=None, noise=None) -> GradientPosterior:
        scores, returns, fisher, noise = self._check(scores, returns, fisher, noise)
        values = returns.unsqueeze(-1) * scores  # batch x M x n: one output per component

        def reward_variance(base: Tensor) -> Tensor:
            base = base.unsqueeze(-1) if base.dim() > 0 else base
            return base + self.reward_noise.return_variance * scores.square()  # batch x M x n

        mean, cov, scale = self._integrate(
            QuadraticFisherKernel(fisher),
            ScoreMeasure(fisher),
            scores,
            values,
            noise,
            reward_variance if self.reward_noise is not None else None,
        )
        n = scores.shape[-1]
        prior = (scale * (1 + n)).unsqueeze(-1).expand(*scale.shape, n)  # Z0 = 1 + n
        return GradientPosterior(mean, cov, fisher, scores.shape[-2], prior)


class Model2(_BayesianEstimator):
    r"""BPG Model 2: a scalar GP on the return :math:`R(\xi)` with the Fisher kernel.

    The return is integrated against the gradient measure :math:`\nabla_\theta \Pr(\xi; \theta)`
    with kernel :math:`u^\top G^{-1} u'`: :math:`Z = U`, :math:`Z_0 = G`, and the posterior
    covariance is :math:`G - U^\top C U` (times the fitted scale).

    Args:
        fisher: ``batch x n x n`` Fisher information (estimated from the scores when omitted).
        noise: ``None`` (default, fitted by marginal likelihood) or a fixed noise, as in
            :class:`Model1`.
        reward_noise: a :class:`RewardNoise`, adding :math:`T \sigma_r^2 I`.
    """

    def estimate(self, scores, returns, *, fisher=None, noise=None) -> GradientPosterior:
        scores, returns, fisher, noise = self._check(scores, returns, fisher, noise)

        def reward_variance(base: Tensor) -> Tensor:
            return base + self.reward_noise.return_variance

        mean, cov, scale = self._integrate(
            FisherKernel(fisher),
            ScoreGradientMeasure(fisher),
            scores,
            returns,
            noise,
            reward_variance if self.reward_noise is not None else None,
        )
        prior = scale.unsqueeze(-1) * fisher.diagonal(dim1=-2, dim2=-1)  # Z0 = G
        return GradientPosterior(mean, cov, fisher, scores.shape[-2], prior)
