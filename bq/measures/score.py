"""The law of score vectors and its gradient measure, known through two moments.

For a path law :math:`\\Pr(\\xi; \\theta)` with score :math:`u = \\nabla_\\theta \\log \\Pr(\\xi;
\\theta)`, the *score measure* is the law of :math:`u` and the *score-gradient measure* is
:math:`\\nabla_\\theta \\Pr(\\xi; \\theta) = u \\Pr(\\xi; \\theta)` (``n`` components). All the
Fisher-kernel embeddings need is :math:`E[u] = 0` and :math:`E[u u^\\top] = G`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from bq._metric import Metric, MetricLike, as_metric
from bq.exceptions import InputDataError, UnsupportedError
from bq.measures.base import Measure

Sampler = Callable[[int, "torch.Generator | None"], Tensor]


class ScoreMeasure(Measure):
    r"""The law of the score :math:`u`, with :math:`E[u] = 0` and :math:`E[u u^\top] = G`.

    Args:
        fisher: ``batch x n x n`` Fisher information :math:`G` (the second moment of ``u``): a
            dense tensor or a ``linear_operator`` operator (see :class:`bq.kernels.FisherKernel`).
        sampler: optional ``sampler(num_samples, generator) -> batch x num_samples x n`` that
            draws scores (used by Monte Carlo checks); without it :meth:`sample` raises.
    """

    def __init__(self, fisher: MetricLike, sampler: Sampler | None = None) -> None:
        if sampler is not None and not callable(sampler):
            raise InputDataError(
                f"Expected `sampler` to be a callable (num_samples, generator) -> scores or None, "
                f"got {type(sampler).__name__}."
            )
        self.metric = as_metric(fisher, "fisher")
        self.sampler = sampler

    @property
    def fisher(self) -> MetricLike:
        """:math:`G` as given: a dense tensor or a ``linear_operator`` operator."""
        return self.metric.operator

    @property
    def dim(self) -> int:
        return self.metric.n

    @property
    def batch_shape(self) -> torch.Size:
        return self.metric.batch_shape

    @property
    def dtype(self) -> torch.dtype:
        return self.metric.dtype

    @property
    def device(self) -> torch.device:
        return self.metric.device

    def to(self, dtype: torch.dtype | None = None, device=None) -> ScoreMeasure:
        out = super().to(dtype=dtype, device=device)
        metric: Metric = out.metric
        converted = metric.to(dtype=dtype, device=device)
        if out is self and converted is metric:
            return self
        return out._replace(metric=converted)

    @property
    def mass(self) -> Tensor:
        return torch.ones(self.batch_shape, dtype=self.dtype, device=self.device)

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        num_samples = self._check_sample_args(num_samples, generator)
        if self.sampler is None:
            raise UnsupportedError(
                f"{type(self).__name__} is known only through its moments; give it a `sampler` "
                "or pass score samples to bq.testing.check_embedding(samples=...)."
            )
        return self.sampler(num_samples, generator).to(dtype=self.dtype, device=self.device)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self.dim}, batch_shape={tuple(self.batch_shape)})"


class ScoreGradientMeasure(ScoreMeasure):
    r"""The signed vector measure :math:`\nabla_\theta \Pr(\xi;\theta) = u \, \Pr(\xi; \theta)`.

    It has ``n`` components and total mass :math:`E[u] = 0`; integrating a return against it gives
    the policy gradient (Model 2). Its weights with respect to the score law are ``u`` itself.

    Args:
        fisher: ``batch x n x n`` Fisher information :math:`G`.
        sampler: optional score sampler, as for :class:`ScoreMeasure`.
    """

    @property
    def event_shape(self) -> torch.Size:  # type: ignore[override]
        return torch.Size([self.dim])

    @property
    def mass(self) -> Tensor:
        return torch.zeros((*self.batch_shape, self.dim), dtype=self.dtype, device=self.device)

    def weights(self, x: Tensor) -> Tensor:
        self._check_points(x)
        return x


def gaussian_bandit_scores(num_samples: int, generator: torch.Generator | None = None) -> Tensor:
    """Scores ``[a, a^2 - 1]`` of ``a ~ N(0, 1)`` with parameters (mean, std) at (0, 1).

    A non-Gaussian law with ``E[u] = 0`` and ``E[u u^T] = diag(1, 2)``: a sampler for checking
    Fisher-kernel embeddings (``ScoreMeasure(fisher, sampler=gaussian_bandit_scores)``).

    Args:
        num_samples: Number of scores to draw.
        generator: Optional generator for the draws.

    Returns:
        ``num_samples x 2`` float64 scores.
    """
    a = torch.randn(num_samples, 1, dtype=torch.float64, generator=generator)
    return torch.cat([a, a.square() - 1], dim=-1)
