"""The estimators that need every step of the episodes, not only paths.

Path-level estimators (Models 1 and 2, Monte Carlo) see one score and one return per path. The
Markov estimators, :class:`~bq.pg.BayesianActorCritic` and :class:`~bq.pg.MonteCarloBaseline`,
see every step: its score, reward and observation, held by a :class:`~bq.pg.StepBatch`
(defined in :mod:`bq.pg.batches`, re-exported here).
"""

from __future__ import annotations

import abc
from typing import ClassVar

from bq._metric import MetricLike
from bq.pg.batches import StepBatch, check_discount
from bq.pg.interface import GradientEstimator
from bq.pg.posterior import GradientPosterior

__all__ = ["StepBatch", "StepEstimator", "check_discount"]


class StepEstimator(GradientEstimator):
    """A gradient estimator that needs every step of the episodes, not only paths.

    ``estimate(steps)`` (a :class:`~bq.pg.StepBatch`, or a :class:`~bq.pg.PathBatch` that
    carries its ``steps``) calls :meth:`estimate_steps`; given paths only it raises
    :class:`~bq.exceptions.UnsupportedError`. :func:`bq.pg.optimize` gives it the ``steps`` of
    the sampler's :class:`~bq.pg.PathBatch`.
    """

    needs_steps: ClassVar[bool] = True

    @abc.abstractmethod
    def estimate_steps(
        self, steps: StepBatch, *, fisher: MetricLike | None = None
    ) -> GradientPosterior:
        """A :class:`StepBatch` -> :class:`~bq.pg.GradientPosterior` of ``batch x n``."""
