"""The protocol every posterior of the project follows."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar

import torch
from linear_operator.operators import LinearOperator
from torch import Tensor

from bq.posteriors.quantiles import check_level, half_width, normal_cdf, student_t_cdf
from bq.posteriors.sampling import as_sample_shape, gaussian_draws, student_t_scale
from bq.validation import as_tensor, check_finite, check_generator

__all__ = ["Posterior"]


class Posterior(ABC):
    r"""A posterior law over a tensor: ``batch_shape`` independent problems, each with an
    ``event_shape`` of entries.

    A subclass gives :attr:`mean`, :attr:`event_shape` and :attr:`covariance_operator`;
    everything else has a default. The default law is the Gaussian with that mean and
    covariance, or, when :attr:`df` is set, the multivariate Student-t with ``df`` degrees of
    freedom and that covariance (its scale matrix is :math:`(\nu - 2) / \nu` times it):

    * :meth:`interval` takes the law's quantiles, :meth:`confidence_interval` is the same method
      under its older name;
    * :meth:`sample` draws Gaussians through :meth:`centred_draws`, times one
      Student-t scale factor per draw when the law is a t;
    * :meth:`cdf` is the marginal distribution function of each entry.

    A law that is neither (the marginal posterior's mixture of Student-t laws) overrides
    :meth:`interval`, :meth:`cdf` and :meth:`sample`.

    Example:
        >>> import torch, gpytorch, bq
        >>> nu = bq.measures.GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)
        >>> x = torch.linspace(-2, 2, 5, dtype=torch.float64).unsqueeze(-1)
        >>> kernel = gpytorch.kernels.RBFKernel().double()
        >>> post = bq.integrate(kernel, nu, x, x[:, 0].square())
        >>> lower, upper = post.interval(0.9)
        >>> bool(torch.isclose(post.cdf(upper) - post.cdf(lower), torch.tensor(0.9).double()))
        True
    """

    #: the probability of :meth:`interval` when none is given
    default_level: ClassVar[float] = 0.95

    #: degrees of freedom of a Student-t law (a number, or one per problem of the batch);
    #: ``None`` for a Gaussian
    df: Tensor | float | None = None

    # --- what a subclass gives ------------------------------------------------------------------
    @property
    @abstractmethod
    def mean(self) -> Tensor:
        """The posterior mean, ``batch_shape + event_shape``."""

    @property
    @abstractmethod
    def event_shape(self) -> torch.Size:
        """The shape of one problem's quantity (``()`` for a scalar)."""

    @property
    @abstractmethod
    def covariance_operator(self) -> LinearOperator:
        """The joint covariance of each problem's flattened entries, ``batch x N x N`` with
        ``N`` the number of entries, as a ``linear_operator`` operator (lazy where the
        structure allows)."""

    # --- shapes ---------------------------------------------------------------------------------
    @property
    def batch_shape(self) -> torch.Size:
        """The shape of the batch of independent problems."""
        return self.mean.shape[: self.mean.dim() - len(self.event_shape)]

    @property
    def dtype(self) -> torch.dtype:
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        return self.mean.device

    # --- moments --------------------------------------------------------------------------------
    @property
    def variance(self) -> Tensor:
        """The variance of each entry, ``batch_shape + event_shape``; never negative."""
        diagonal = self.covariance_operator.diagonal(dim1=-2, dim2=-1).clamp_min(0.0)
        return diagonal.reshape(self.batch_shape + self.event_shape)

    @property
    def stddev(self) -> Tensor:
        """The standard deviation of each entry, ``batch_shape + event_shape``."""
        return self.variance.sqrt()

    @property
    def covariance(self) -> Tensor:
        """The joint covariance as a dense tensor, ``batch_shape + event_shape + event_shape``."""
        dense = self.covariance_operator.to_dense()
        return dense.reshape(self.batch_shape + self.event_shape + self.event_shape)

    # --- the law --------------------------------------------------------------------------------
    def interval(self, level: float | None = None) -> tuple[Tensor, Tensor]:
        """The equal-tailed marginal credible interval of each entry.

        Args:
            level: the probability of the interval, in the open interval (0, 1); ``None`` takes
                :attr:`default_level` (0.95 for an integral, 0.9 for a gradient).

        Returns:
            ``(lower, upper)``, each ``batch_shape + event_shape``: Gaussian quantiles, or
            Student-t ones when the law has :attr:`df`.
        """
        level = check_level(self.default_level if level is None else level)
        half = self.stddev * self._unit_half_width(level)
        return self.mean - half, self.mean + half

    def confidence_interval(self, level: float | None = None) -> tuple[Tensor, Tensor]:
        """The same as :meth:`interval` (its older name)."""
        return self.interval(level)

    def cdf(self, value) -> Tensor:
        """The marginal distribution function of each entry at ``value``.

        Args:
            value: a number or a tensor broadcast against ``batch_shape + event_shape``.

        Returns:
            The probabilities, of the broadcast shape. An entry with no variance is a step at
            its mean.
        """
        value = check_finite(as_tensor(value, "value", like=self.mean), "value")
        scale = self.stddev
        if self.df is not None:  # the t's scale from its standard deviation
            df = torch.as_tensor(self._event_df(), dtype=self.dtype, device=self.device)
            scale = scale * ((df - 2) / df).sqrt()
        diff = value - self.mean
        point = scale == 0
        z = diff / torch.where(point, 1.0, scale)
        probs = normal_cdf(z) if self.df is None else student_t_cdf(self._event_df(), z)
        return torch.where(point, (diff >= 0).to(probs), probs)

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] | int = (),
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Draws of the posterior, ``sample_shape + batch_shape + event_shape``.

        Args:
            sample_shape: the shape of the draws, a sequence of non-negative integers (or one
                integer ``n`` for ``(n,)``).
            generator: random generator.
        """
        sample_shape = as_sample_shape(sample_shape)
        check_generator(generator)
        draws = self.centred_draws(sample_shape, generator)
        if self.df is not None:  # after the Gaussian draws, which stay those of the seed
            scale = student_t_scale(self.df, sample_shape + self.batch_shape, generator, like=draws)
            draws = draws * scale.reshape(scale.shape + (1,) * len(self.event_shape))
        return self.mean + draws

    def centred_draws(
        self, sample_shape: torch.Size, generator: torch.Generator | None = None
    ) -> Tensor:
        """Centred Gaussian draws with the posterior's covariance,
        ``sample_shape + batch_shape + event_shape`` (what :meth:`sample` builds on)."""
        flat = self.mean.reshape(*self.batch_shape, math.prod(self.event_shape))
        draws = gaussian_draws(self.covariance_operator, flat, sample_shape, generator)
        return draws.reshape(sample_shape + self.batch_shape + self.event_shape)

    # --- helpers --------------------------------------------------------------------------------
    def _event_df(self) -> Tensor | float:
        """:attr:`df` broadcastable against ``batch_shape + event_shape``."""
        df = self.df
        if isinstance(df, Tensor) and df.dim():
            return df.reshape(df.shape + (1,) * len(self.event_shape))
        return df

    def _unit_half_width(self, level: float) -> Tensor:
        """:func:`~bq.posteriors.quantiles.half_width` broadcastable against the entries."""
        q = half_width(level, self.df, like=self.mean)
        return q.reshape(q.shape + (1,) * len(self.event_shape)) if q.dim() else q
