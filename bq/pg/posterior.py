"""The posterior of a policy gradient, with a lazy covariance."""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch
from linear_operator.operators import (
    DenseLinearOperator,
    DiagLinearOperator,
    LinearOperator,
    LowRankRootLinearOperator,
)
from torch import Tensor

from bq._metric import Metric, MetricLike, as_metric
from bq.exceptions import InputDataError, NumericalError
from bq.posteriors import Posterior, check_level, gaussian_draws

#: ``draw(sample_shape, generator) -> sample_shape x batch x n`` centred draws of the posterior
Sampler = Callable[[torch.Size, "torch.Generator | None"], Tensor]

#: gradients of at most this many parameters are sampled from a dense eigen-decomposition
DENSE_SAMPLING_LIMIT = 2048


class GradientPosterior(Posterior):
    r"""Gaussian (or Student-t) belief about the gradient :math:`\nabla_\theta \eta(\theta)`.

    It follows the :class:`~bq.posteriors.Posterior` protocol (``interval`` at 90 % by default,
    ``confidence_interval`` the same, ``cdf``, ``sample``), with the natural gradient on top.

    The covariance may be lazy (a ``linear_operator`` operator): Model 2 with a structured Fisher
    information keeps :math:`s^2 (G - B^\top B)` as an operator, so :attr:`variance`, the natural
    gradient, :meth:`direction_confidence` and :meth:`sample` never form an ``n x n`` matrix;
    :attr:`covariance` does, when asked.

    Args:
        mean: ``batch x n`` posterior mean.
        covariance: ``batch x n x n`` posterior covariance: a tensor or a ``LinearOperator``.
        fisher: ``batch x n x n`` Fisher information used for the natural gradient, if known (a
            tensor or an operator).
        num_paths: the number of paths the estimate used.
        prior_variance: ``batch x n`` prior variance of each gradient component (the scale the
            posterior covariance shrinks from), when the estimator has a prior.
        dictionary_size: ``batch`` number of paths in the sparsified estimator's dictionary.
        sampler: centred draws ``sample_shape x batch x n`` of the posterior without forming the
            covariance (given by the estimators; otherwise :meth:`sample` factorises it).
        variance: the diagonal of the covariance, when known in closed form.
        structure: ``(s2, B)`` when the covariance is :math:`s^2 G - B B^\top` (``B`` of size
            ``batch x n x k``, ``G`` the Fisher information), which the natural gradient keeps.
        df: degrees of freedom of a Student-t posterior (the output scale integrated out), a
            number or ``batch``; ``None`` for a Gaussian. The covariance is then the t's
            covariance, :math:`\nu / (\nu - 2)` times its scale matrix; :meth:`interval`
            takes the t's quantiles and :meth:`sample` draws the t (a Gaussian scale mixture).
    """

    default_level = 0.9

    def __init__(
        self,
        mean: Tensor,
        covariance: Tensor | LinearOperator,
        fisher: MetricLike | Metric | None = None,
        num_paths: int | None = None,
        prior_variance: Tensor | None = None,
        *,
        dictionary_size: Tensor | None = None,
        sampler: Sampler | None = None,
        variance: Tensor | None = None,
        structure: tuple[Tensor, Tensor] | None = None,
        df: Tensor | float | None = None,
    ) -> None:
        self._mean = mean
        self.df = _check_df(df)
        self._covariance = covariance
        self._metric = fisher if isinstance(fisher, Metric) else None
        self.fisher = fisher.operator if isinstance(fisher, Metric) else fisher
        self.num_paths = num_paths
        self.prior_variance = prior_variance
        self.dictionary_size = dictionary_size
        self._sampler = sampler
        self._variance = variance
        self._structure = structure  # (s^2, B): the covariance is s^2 G - B B^T
        #: ``batch x M x T`` weights of the steps whose scores the mean sums, or ``None``
        #: (:meth:`with_step_weights`)
        self.step_weights: Tensor | None = None

    @property
    def mean(self) -> Tensor:
        """The ``batch x n`` posterior mean."""
        return self._mean

    def with_mean(self, mean: Tensor) -> GradientPosterior:
        """This posterior with another ``batch x n`` mean: the same covariance, Fisher
        information and the rest (an update rule that adjusts the mean hands it on so)."""
        if not isinstance(mean, Tensor) or mean.shape != self._mean.shape:
            got = tuple(mean.shape) if isinstance(mean, Tensor) else type(mean).__name__
            raise InputDataError(
                f"Expected a mean of shape {tuple(self._mean.shape)} (this posterior's), got {got}."
            )
        other = copy.copy(self)
        other._mean = mean
        other.step_weights = None  # they gave the old mean
        return other

    def with_step_weights(self, weights: Tensor) -> GradientPosterior:
        r"""This posterior, saying that its mean is :math:`\sum_{m, t} w_{mt} u_{mt}` over the
        per-step scores of the batch it was estimated from (``weights``: ``batch x M x T``,
        zero on padding; :attr:`step_weights`). Estimators whose mean is such a linear
        functional of the steps' scores (the actor-critic, REINFORCE with a baseline) give it,
        so that an update rule can re-weight the same steps at other parameters (a surrogate,
        :class:`~bq.pg.BatchUpdateRule`)."""
        if not isinstance(weights, Tensor) or weights.shape[:-2] != self._mean.shape[:-1]:
            got = tuple(weights.shape) if isinstance(weights, Tensor) else type(weights).__name__
            raise InputDataError(
                f"Expected step weights of shape `{tuple(self._mean.shape[:-1])} x M x T`, got "
                f"{got}."
            )
        other = copy.copy(self)
        other.step_weights = weights
        return other

    @property
    def batch_shape(self) -> torch.Size:
        return self._mean.shape[:-1]

    @property
    def event_shape(self) -> torch.Size:
        return self._mean.shape[-1:]

    @property
    def structure(self) -> tuple[Tensor, Tensor] | None:
        r"""``(s2, B)`` when the covariance is :math:`s^2 G - B B^\top` (``s2`` of size ``batch``,
        ``B`` of size ``batch x n x k``, ``G`` the Fisher information), else ``None``."""
        return self._structure

    @property
    def stored_covariance(self) -> Tensor | LinearOperator:
        """The covariance in the form it is held: the tensor or operator the estimator gave, or
        the dense tensor once :attr:`covariance` has formed it."""
        return self._covariance

    @property
    def covariance(self) -> Tensor:
        """The ``batch x n x n`` covariance as a dense tensor (formed on first use)."""
        if isinstance(self._covariance, LinearOperator):
            self._covariance = self._covariance.to_dense()
        return self._covariance

    @property
    def covariance_operator(self) -> LinearOperator:
        """The covariance as a ``linear_operator`` operator (lazy where the estimator kept it)."""
        cov = self._covariance
        return cov if isinstance(cov, LinearOperator) else DenseLinearOperator(cov)

    @property
    def variance(self) -> Tensor:
        if self._variance is not None:
            return self._variance.clamp_min(0.0)
        return self._covariance.diagonal(dim1=-2, dim2=-1).clamp_min(0.0)

    @property
    def stddev(self) -> Tensor:
        return self.variance.sqrt()

    def quantile_factor(self, level: float = 0.9) -> Tensor:
        """Half-width of the central ``level`` interval in standard deviations (``batch x 1`` for
        a per-problem ``df``, else a 0-d tensor): 1.645 for a Gaussian at 90 %; wider for a t."""
        return self._unit_half_width(check_level(level))

    def fisher_metric(self) -> Metric:
        """The Fisher information as a checked :class:`bq._metric.Metric` (for solves)."""
        if self.fisher is None:
            raise InputDataError(
                "This gradient `posterior` has no Fisher information (`fisher`) for a natural "
                "step; give the estimator `fisher=` (or a Fisher source to `bq.pg.optimize`)."
            )
        if self._metric is None:
            n = self.mean.shape[-1]
            shape = tuple(self.fisher.shape)
            if len(shape) < 2 or shape[-2:] != (n, n):
                raise InputDataError(
                    f"Expected the posterior's `fisher` of shape `batch x {n} x {n}`, got {shape}."
                )
            try:
                self._metric = as_metric(self.fisher, "fisher", like=self.mean)
            except InputDataError as exc:
                raise NumericalError(
                    f"Cannot take the natural gradient: the Fisher information `fisher` is not "
                    f"usable ({exc})."
                ) from exc
        return self._metric.to(self.mean.dtype, self.mean.device)

    @property
    def natural(self) -> GradientPosterior:
        r"""The natural gradient :math:`G^{-1} g`, with covariance :math:`G^{-1} \Sigma G^{-1}`.

        Everything goes through solves with :math:`G`; the covariance stays lazy when it was.
        """
        metric = self.fisher_metric()
        mean = metric.solve(self.mean.unsqueeze(-1)).squeeze(-1)
        cov, variance, structure = self._covariance, None, None
        if self._structure is not None:  # s^2 G - B B^T  ->  s^2 G^-1 - (G^-1 B)(G^-1 B)^T
            scale, root = self._structure
            cov = metric.scaled(1.0 / scale).inverse_operator() - LowRankRootLinearOperator(
                metric.solve(root)
            )
        elif isinstance(cov, LowRankRootLinearOperator):  # R R^T  ->  (G^-1 R)(G^-1 R)^T
            cov = LowRankRootLinearOperator(metric.solve(cov.root.to_dense()))
        elif isinstance(cov, Tensor):  # dense stays dense, through two solves
            half = metric.solve(cov)
            cov = metric.solve(half.mT)
            cov = 0.5 * (cov + cov.mT)
        else:
            if isinstance(cov, DiagLinearOperator):  # the diagonal in closed form
                variance = metric.inverse_sandwich_diagonal(cov.diagonal(dim1=-2, dim2=-1))
            inverse = metric.inverse_operator()
            cov = inverse @ self.covariance_operator @ inverse
        sampler = None
        if self._sampler is not None:
            draw = self._sampler

            def sampler(shape, generator):
                return metric.solve(draw(shape, generator).unsqueeze(-1)).squeeze(-1)

        return GradientPosterior(
            mean,
            cov,
            metric,
            self.num_paths,
            dictionary_size=self.dictionary_size,
            sampler=sampler,
            variance=variance,
            structure=structure,
            df=self.df,
        )

    def direction_confidence(self) -> Tensor:
        r"""How sure the posterior is of the gradient's direction (``batch``).

        :math:`z = \|m\|^2 / \sqrt{m^\top \Sigma m}` standardises the inner product of the
        true gradient with the mean :math:`m`; :math:`\Phi(z)` is the posterior probability that
        a step along the mean goes uphill.
        """
        m = self.mean.unsqueeze(-1)
        spread = (m.mT @ (self._covariance @ m))[..., 0, 0].clamp_min(1e-300).sqrt()
        return self.mean.square().sum(-1) / spread

    def centred_draws(
        self, sample_shape: torch.Size, generator: torch.Generator | None = None
    ) -> Tensor:
        """Centred Gaussian draws of the covariance, ``sample_shape x batch x n``: from the
        estimator's sampler when it gave one, else from the covariance's root (its own for a
        low-rank root, entrywise for a diagonal, an eigen-decomposition otherwise)."""
        if self._sampler is not None:
            return self._sampler(sample_shape + self.batch_shape, generator)
        cov = self._covariance
        n = self._mean.shape[-1]
        structured = isinstance(cov, LowRankRootLinearOperator | DiagLinearOperator)
        if isinstance(cov, LinearOperator) and not structured:
            if n > DENSE_SAMPLING_LIMIT:
                raise NumericalError(
                    f"Sampling this lazy {n} x {n} covariance needs its factorisation; the "
                    "estimator gave no sampler. Use `posterior.covariance` explicitly if it fits "
                    "in memory."
                )
            cov = self.covariance
        return gaussian_draws(cov, self._mean, sample_shape, generator)

    def __repr__(self) -> str:
        return f"GradientPosterior(batch_shape={tuple(self.batch_shape)}, n={self.mean.shape[-1]})"


def _check_df(df):
    """``None``, or degrees of freedom above 2 (a number or a tensor), for a t with a variance."""
    if df is None:
        return None
    device = df.device if isinstance(df, Tensor) else "cpu"  # a number is checked on the CPU
    values = torch.as_tensor(df, dtype=torch.float64, device=device)
    if not bool(torch.isfinite(values).all()) or not bool((values > 2).all()):
        raise InputDataError(
            f"Expected `df` above 2 and finite (a Student-t with a variance), got {df!r}."
        )
    return df
