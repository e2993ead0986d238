"""The options of :func:`bq.pg.optimize`, in one checked configuration object.

:class:`OptimizeConfig` is what ``optimize(...)`` builds from its keywords: every option is
checked in ``__post_init__`` before any work is done (each error names the argument, the
expected and the got), and the checked values replace the given ones (``theta`` a detached
copy, ``learning_rate`` expanded to its shape, ``checkpoint`` a path, ``fingerprint`` its plain
JSON form). :class:`AdaptiveSampleSize` is the option of a data-dependent number of paths.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.pg.batches import PathBatch
from bq.pg.checkpoint import describe, plain_fingerprint
from bq.pg.interface import GradientEstimator
from bq.pg.line_search import LineSearch
from bq.pg.updates import (
    Conventional,
    HarmonicSchedule,
    Natural,
    Schedule,
    TrustRegion,
    UpdateRule,
)
from bq.validation import (
    as_tensor,
    broadcast_batch,
    check_callable,
    check_finite,
    check_generator,
    check_int,
    check_positive,
    check_real,
)

__all__ = ["AdaptiveSampleSize", "FisherSource", "OptimizeConfig", "PathSampler"]

#: ``sampler(theta, num_paths, generator) -> PathBatch``
PathSampler = Callable[[Tensor, int, "torch.Generator | None"], PathBatch]

#: ``fisher(theta, batch) -> batch x n x n`` Fisher information
FisherSource = Callable[[Tensor, PathBatch], Tensor]

#: what the history may keep of each posterior's covariance
COVARIANCES = ("full", "diagonal")


@dataclass(frozen=True)
class AdaptiveSampleSize:
    """Algorithm 1 with a termination condition: draw ``increment`` paths at a time until the
    posterior is confident of the gradient's direction, or ``max_paths`` are used.

    Confident means :meth:`GradientPosterior.direction_confidence` at least ``z``: with the
    default 1.645 the posterior gives at least 95 % to a step along its mean going uphill.

    Raises:
        InputDataError: ``initial``, ``increment`` or ``max_paths`` is not an integer >= 1,
            ``max_paths < initial``, or ``z`` is not a finite number >= 0.
    """

    initial: int = 5
    increment: int = 5
    max_paths: int = 40
    z: float = 1.645

    def __post_init__(self) -> None:
        checked = {
            "initial": check_int(self.initial, "initial", minimum=1),
            "increment": check_int(self.increment, "increment", minimum=1),
            "max_paths": check_int(self.max_paths, "max_paths", minimum=1),
            "z": check_real(self.z, "z", minimum=0.0),
        }
        if checked["max_paths"] < checked["initial"]:
            raise InputDataError(
                f"Expected `max_paths` >= `initial` = {checked['initial']}, got "
                f"{checked['max_paths']}."
            )
        for name, value in checked.items():
            object.__setattr__(self, name, value)


@dataclass(frozen=True, eq=False)
class OptimizeConfig:
    """Every option of :func:`bq.pg.optimize`, checked (see its arguments for their meaning).

    Raises:
        InputDataError: a value is out of range or of the wrong shape (named in the message).
        UnsupportedError: ``estimator`` or ``update`` is not of the expected type, or a natural
            ``update`` has no Fisher information (neither a ``fisher`` source nor one the
            estimator models or was built with).
    """

    sampler: PathSampler
    estimator: GradientEstimator
    theta: Tensor
    num_updates: int
    sample_size: int | AdaptiveSampleSize
    learning_rate: object
    schedule: Schedule = HarmonicSchedule()
    update: UpdateRule = Conventional()
    fisher: FisherSource | None = None
    maximize: bool = True
    evaluate: Callable[[Tensor], Tensor] | None = None
    generator: torch.Generator | None = None
    checkpoint: str | Path | None = None
    checkpoint_every: int = 10
    resume: bool = False
    fingerprint: dict | None = None
    callback: Callable[[int, object], None] | None = None
    covariance: str = "full"
    line_search: LineSearch | None = None
    until: Callable[[object], bool] | None = None

    def __post_init__(self) -> None:
        check_callable(self.sampler, "sampler")
        if not isinstance(self.estimator, GradientEstimator):
            raise UnsupportedError(
                "Expected `estimator` to be a bq.pg.GradientEstimator, got "
                f"{type(self.estimator).__name__}."
            )
        theta = _check_theta(self.theta)
        num_updates = check_int(self.num_updates, "num_updates", minimum=0)
        sample_size = self.sample_size
        if not isinstance(sample_size, AdaptiveSampleSize):
            sample_size = check_int(sample_size, "sample_size", minimum=1)
        rate = _check_rate(self.learning_rate, theta)
        _check_schedule(self.schedule, num_updates)
        _check_update(self.update, self.fisher, self.estimator)
        if not isinstance(self.maximize, bool):
            raise InputDataError(f"Expected `maximize` to be a bool, got {self.maximize!r}.")
        check_callable(self.evaluate, "evaluate", optional=True)
        check_generator(self.generator)
        every = check_int(self.checkpoint_every, "checkpoint_every", minimum=1)
        if not isinstance(self.resume, bool):
            raise InputDataError(f"Expected `resume` to be a bool, got {self.resume!r}.")
        check_callable(self.callback, "callback", optional=True)
        check_callable(self.until, "until", optional=True)
        if self.line_search is not None and not isinstance(self.line_search, LineSearch):
            raise UnsupportedError(
                "Expected `line_search` to be a bq.pg.LineSearch or None, got "
                f"{type(self.line_search).__name__}."
            )
        if self.covariance not in COVARIANCES:
            raise InputDataError(
                f"Expected `covariance` 'full' or 'diagonal', got {self.covariance!r}."
            )
        path = Path(self.checkpoint) if self.checkpoint is not None else None
        checked = {
            "theta": theta,
            "num_updates": num_updates,
            "sample_size": sample_size,
            "learning_rate": rate,
            "checkpoint_every": every,
            "checkpoint": path,
            "fingerprint": plain_fingerprint(self.fingerprint),
        }
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @property
    def sign(self) -> float:
        """``+1`` to ascend (rewards), ``-1`` to descend (costs)."""
        return 1.0 if self.maximize else -1.0

    def checkpoint_fingerprint(self) -> dict:
        """What a checkpoint of this run stores and a resume compares: the caller's
        ``fingerprint`` and the loop's own description of the run."""
        loop = {
            "shape": list(self.theta.shape),
            "initial_theta": self.theta,
            "sampler": self.sampler,
            "estimator": self.estimator,
            "sample_size": self.sample_size,
            "learning_rate": self.learning_rate,
            "schedule": self.schedule,
            "update": self.update,
            "fisher": self.fisher,
            "maximize": self.maximize,
            "evaluate": self.evaluate,
            "generator": self.generator is not None,
        }
        if self.covariance != "full":  # so that checkpoints written before the option resume
            loop["covariance"] = self.covariance
        if self.line_search is not None:  # likewise
            loop["line_search"] = self.line_search
        return {"config": self.fingerprint, "loop": {k: describe(v) for k, v in loop.items()}}


def _check_theta(theta) -> Tensor:
    """``theta`` as a detached ``batch x n`` floating copy with finite entries and ``n >= 1``."""
    theta = check_finite(as_tensor(theta, "theta"), "theta").detach().clone()
    if theta.dim() < 1 or theta.shape[-1] == 0:
        raise InputDataError(
            f"Expected `theta` of shape `batch x n` with n >= 1, got {tuple(theta.shape)}."
        )
    return theta


def _check_rate(learning_rate, theta: Tensor) -> Tensor:
    """The learning rates (>= 0) expanded to the shape of ``theta``."""
    rate = check_positive(
        as_tensor(learning_rate, "learning_rate", like=theta), "learning_rate", strict=False
    )
    if broadcast_batch(rate.shape, theta.shape, names=("learning_rate", "theta")) != theta.shape:
        raise InputDataError(
            f"Expected `learning_rate` as a number, an `n` = {theta.shape[-1]} tensor or "
            f"{tuple(theta.shape)} like `theta`, got {tuple(rate.shape)}."
        )
    return rate.expand(theta.shape)


def _check_schedule(schedule, num_updates: int) -> None:
    """A callable schedule with a finite factor >= 0 at every update."""
    check_callable(schedule, "schedule")
    for j in range(num_updates):  # a schedule is a cheap function of j: check all its values
        try:
            factor = schedule(j)
        except ArithmeticError as exc:
            raise InputDataError(f"`schedule` failed at update {j}: {exc}.") from exc
        check_real(factor, f"schedule({j})", minimum=0.0)


def _check_update(update, fisher, estimator: GradientEstimator) -> None:
    """An update rule, an optional Fisher source, and a Fisher information for natural steps."""
    if not isinstance(update, UpdateRule):
        raise UnsupportedError(
            f"Expected `update` to be a bq.pg.UpdateRule, got {type(update).__name__}."
        )
    check_callable(fisher, "fisher", optional=True)
    natural = isinstance(update, Natural | TrustRegion)
    if natural and fisher is None and estimator.needs_fisher_for_natural:
        raise UnsupportedError(
            "The natural `update` needs a Fisher information: give `fisher=` (a Fisher source) or "
            f"a {type(estimator).__name__} estimator built with one."
        )
