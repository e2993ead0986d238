"""The interface of every policy-gradient estimator: ``estimate(batch) -> GradientPosterior``.

A batch is a path batch (anything with ``.scores``, ``batch x M x n``, and ``.returns``,
``batch x M``: a :class:`~bq.pg.PathBatch` or the paths of :func:`tasks.rollout`) or a
:class:`~bq.pg.StepBatch` of per-step samples; ``estimate(scores, returns)`` and
``estimate(scores=U, returns=R)`` stay the path form. A concrete estimator implements
:meth:`GradientEstimator.estimate_paths`, :meth:`GradientEstimator.estimate_steps`, or both,
and declares what it needs (:attr:`GradientEstimator.needs_steps`,
:attr:`GradientEstimator.fisher_use`), so that callers such as :func:`bq.pg.optimize` ask the
estimator instead of testing its type.
"""

from __future__ import annotations

import abc
import enum
from typing import ClassVar

from linear_operator import LinearOperator
from torch import Tensor

from bq._metric import Metric
from bq.exceptions import UnsupportedError
from bq.pg._checks import check_fisher
from bq.pg.batches import StepBatch
from bq.pg.posterior import GradientPosterior

__all__ = ["FisherMixin", "FisherModelEstimator", "FisherUse", "GradientEstimator"]


class FisherUse(enum.Enum):
    """What an estimator does with a Fisher information :math:`G`.

    Attributes:
        CARRIED: kept on the posterior only, for natural steps (:class:`~bq.pg.MonteCarlo`):
            a natural update needs one, from the caller or from the estimator's constructor.
        PATHS: part of the model (a Fisher kernel); estimated from the path scores when none
            is given (Models 1 and 2).
        STEPS: part of the model; estimated from the per-step scores when none is given (the
            Bayesian actor-critic).
    """

    CARRIED = "carried"
    PATHS = "paths"
    STEPS = "steps"

    @property
    def in_model(self) -> bool:
        """Whether :math:`G` enters the estimate itself, not only its natural form."""
        return self is not FisherUse.CARRIED


class GradientEstimator(abc.ABC):  # noqa: B024 (either hook may be the one implemented)
    """Estimates :math:`\\nabla_\\theta \\eta` from a batch of paths or of steps.

    Subclasses implement :meth:`estimate_paths` (path scores and returns) and/or
    :meth:`estimate_steps` (a :class:`~bq.pg.StepBatch`), and set :attr:`needs_steps` and
    :attr:`fisher_use`. :meth:`estimate` sends each kind of batch to the right one: a path
    estimator given steps uses their path scores and returns; a step estimator given paths
    raises :class:`~bq.exceptions.UnsupportedError` (unless the path batch carries its
    ``steps``).
    """

    #: whether the estimator needs per-step samples (a :class:`~bq.pg.StepBatch`)
    needs_steps: ClassVar[bool] = False

    #: what the estimator does with a Fisher information
    fisher_use: ClassVar[FisherUse] = FisherUse.CARRIED

    def __init_subclass__(
        cls, *, needs_steps: bool | None = None, fisher_use: FisherUse | None = None, **kwargs
    ) -> None:
        """``class E(GradientEstimator, needs_steps=..., fisher_use=...)`` sets the declarations
        in the class line (as the class attributes would)."""
        super().__init_subclass__(**kwargs)
        if needs_steps is not None:
            if not isinstance(needs_steps, bool):
                raise TypeError(f"Expected `needs_steps` to be a bool, got {needs_steps!r}.")
            cls.needs_steps = needs_steps
        if fisher_use is not None:
            if not isinstance(fisher_use, FisherUse):
                raise TypeError(f"Expected `fisher_use` to be a FisherUse, got {fisher_use!r}.")
            cls.fisher_use = fisher_use

    @property
    def fisher(self) -> Tensor | LinearOperator | None:
        """The Fisher information the estimator was built with, or ``None``."""
        return None

    @property
    def needs_fisher_for_natural(self) -> bool:
        """Whether a natural update with this estimator needs a Fisher information from the
        caller: the estimator neither models one nor was built with one."""
        return not self.fisher_use.in_model and self.fisher is None

    def estimate(
        self,
        batch: object = None,
        returns: object = None,
        *,
        scores: object = None,
        fisher: Tensor | LinearOperator | None = None,
        **options,
    ) -> GradientPosterior:
        """The gradient posterior of a batch.

        Args:
            batch: a path batch (with ``.scores`` and ``.returns``), a
                :class:`~bq.pg.StepBatch`, or (the positional path form) the ``batch x M x n``
                scores, followed by ``returns``.
            returns: ``batch x M`` path returns, with the scores as ``batch`` or ``scores``.
            scores: ``batch x M x n`` path scores (the keyword path form).
            fisher: a ``batch x n x n`` Fisher information (a tensor or an operator) that
                overrides the estimator's own.
            **options: estimator-specific options (e.g. ``noise`` of Models 1 and 2).

        Returns:
            A :class:`~bq.pg.GradientPosterior` of batch shape ``batch``.

        Raises:
            UnsupportedError: ``batch`` is none of the above, or a step estimator is given
                paths only.
            InputDataError: the scores are given twice, or any input is malformed.
        """
        if scores is not None or returns is not None or isinstance(batch, Tensor):
            if scores is not None and batch is not None:
                raise UnsupportedError(
                    "Expected the path scores once, as the first argument or as `scores=`, "
                    "got both."
                )
            scores = batch if scores is None else scores
            return self.estimate_paths(scores, returns, fisher=fisher, **options)
        if isinstance(batch, StepBatch):
            if self.needs_steps:
                return self.estimate_steps(batch, fisher=fisher, **options)
            return self.estimate_paths(batch.path_scores, batch.returns, fisher=fisher, **options)
        if not (hasattr(batch, "scores") and hasattr(batch, "returns")):
            got = "nothing" if batch is None else type(batch).__name__
            raise UnsupportedError(
                "Expected `batch` to be a path batch (with `.scores` and `.returns`, e.g. a "
                "bq.pg.PathBatch), a bq.pg.StepBatch, or path scores followed by returns; got "
                f"{got}."
            )
        steps = getattr(batch, "steps", None)
        if self.needs_steps and isinstance(steps, StepBatch):
            return self.estimate_steps(steps, fisher=fisher, **options)
        return self.estimate_paths(batch.scores, batch.returns, fisher=fisher, **options)

    def estimate_paths(
        self, scores: Tensor, returns: Tensor, *, fisher=None, **options
    ) -> GradientPosterior:
        """``batch x M x n`` path scores and ``batch x M`` returns -> the gradient posterior.

        Raises:
            UnsupportedError: the estimator needs per-step samples (this default).
        """
        if self.needs_steps:
            raise UnsupportedError(
                f"{type(self).__name__} needs per-step samples: give `estimate` a "
                "bq.pg.StepBatch, or a bq.pg.PathBatch that carries its `steps`, or call "
                "`estimate_steps`; got path scores and returns only."
            )
        raise UnsupportedError(
            f"{type(self).__name__} implements neither `estimate_paths` nor `estimate_steps`."
        )

    def estimate_steps(self, steps: StepBatch, *, fisher=None) -> GradientPosterior:
        """A :class:`~bq.pg.StepBatch` -> the gradient posterior of ``batch x n``.

        This default, for path estimators, estimates from the steps' path scores and returns.

        Raises:
            UnsupportedError: ``steps`` is not a :class:`~bq.pg.StepBatch`.
        """
        if not isinstance(steps, StepBatch):
            raise UnsupportedError(
                f"Expected `steps` to be a bq.pg.StepBatch, got {type(steps).__name__}."
            )
        return self.estimate_paths(steps.path_scores, steps.returns, fisher=fisher)


class FisherMixin:
    """A checked, optional Fisher information given at construction: ``fisher`` reads back
    what was given (a tensor or an operator), ``_metric`` holds its checked form."""

    _metric: Metric | None = None

    @property
    def fisher(self) -> Tensor | LinearOperator | None:
        """The Fisher information the estimator was built with, or ``None``."""
        return None if self._metric is None else self._metric.operator

    @fisher.setter
    def fisher(self, value: Tensor | LinearOperator | None) -> None:
        self._metric = None if value is None else check_fisher(value)


class FisherModelEstimator(FisherMixin, GradientEstimator):
    """A path estimator whose model holds the Fisher information (a Fisher kernel): given at
    construction or to :meth:`~GradientEstimator.estimate`, else estimated from the path scores
    (Models 1 and 2)."""

    fisher_use: ClassVar[FisherUse] = FisherUse.PATHS
