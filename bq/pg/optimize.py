"""Bayesian policy-gradient optimisation (journal Algorithm 2), batched over runs.

The loop knows policies and tasks only through a *path sampler*: a callable that takes a
``batch x n`` tensor of parameters, a number of paths and a generator, and returns a
:class:`PathBatch` of scores and returns. The application layer builds samplers from a task and
a policy family.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from bq._validation import broadcast_batch, check_finite, check_int, check_positive, check_real
from bq.exceptions import InputDataError, UnsupportedError
from bq.pg._checks import check_paths, real_tensor
from bq.pg.estimators import GradientEstimator, MonteCarlo
from bq.pg.posterior import GradientPosterior
from bq.pg.updates import Conventional, HarmonicSchedule, Natural, Schedule, UpdateRule

__all__ = ["AdaptiveSampleSize", "History", "PathBatch", "optimize"]


@dataclass
class PathBatch:
    """Paths sampled at a batch of parameters.

    Attributes:
        scores: ``batch x M x n`` path scores.
        returns: ``batch x M`` path returns.
        extras: anything else a Fisher source may need (e.g. the raw paths).
    """

    scores: Tensor
    returns: Tensor
    extras: object = None

    def __post_init__(self) -> None:
        self.scores, self.returns = check_paths(self.scores, self.returns)

    def cat(self, other: PathBatch) -> PathBatch:
        """Both batches' paths side by side (``extras`` are dropped)."""
        return PathBatch(
            torch.cat([self.scores, other.scores], -2), torch.cat([self.returns, other.returns], -1)
        )


PathSampler = Callable[[Tensor, int, "torch.Generator | None"], PathBatch]
FisherSource = Callable[[Tensor, PathBatch], Tensor]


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


@dataclass
class History:
    """What :func:`optimize` did, update by update (all tensors carry the runs' batch shape).

    Attributes:
        theta: parameters before each update and after the last: ``(N + 1) x batch x n``.
        expected_return: exact expected return at each ``theta`` when an evaluator was given.
        gradient_mean, gradient_covariance: the posterior of each update's gradient.
        num_paths: paths used by each update (``N x batch``).
        completed: number of updates done (less than ``N`` for an interrupted run).
    """

    theta: list[Tensor] = field(default_factory=list)
    expected_return: list[Tensor] = field(default_factory=list)
    gradient_mean: list[Tensor] = field(default_factory=list)
    gradient_covariance: list[Tensor] = field(default_factory=list)
    num_paths: list[Tensor] = field(default_factory=list)
    interrupted: bool = False

    @property
    def completed(self) -> int:
        return len(self.gradient_mean)

    def stacked(self) -> dict[str, Tensor]:
        """The history as stacked tensors."""
        out = {k: torch.stack(v) for k, v in vars(self).items() if isinstance(v, list) and v}
        return out

    def to_dict(self) -> dict:
        """A JSON-ready dictionary of lists."""
        return {k: v.tolist() for k, v in self.stacked().items()} | {
            "completed": self.completed,
            "interrupted": self.interrupted,
        }


def _save(path: Path, j: int, theta: Tensor, history: History, generator) -> None:
    state = {
        "update": j,
        "theta": theta,
        "history": history,
        "generator": None if generator is None else generator.get_state(),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)  # atomic: a kill never leaves a half-written checkpoint


def _check_callable(value, name: str, optional: bool = True) -> None:
    if (value is None and not optional) or (value is not None and not callable(value)):
        raise UnsupportedError(
            f"Expected `{name}` to be a callable{' or None' if optional else ''}, got "
            f"{type(value).__name__}."
        )


def _check_arguments(
    sampler,
    estimator,
    theta,
    num_updates,
    sample_size,
    learning_rate,
    schedule,
    update,
    fisher,
    maximize,
    evaluate,
    generator,
    checkpoint_every,
    resume,
    callback,
):
    """Validate the arguments of :func:`optimize` before any work is done.

    Returns ``theta`` (a detached copy), the learning rates expanded to its shape, and the
    checked ``num_updates``, ``sample_size`` and ``checkpoint_every``.
    """
    _check_callable(sampler, "sampler", optional=False)
    if not isinstance(estimator, GradientEstimator):
        raise UnsupportedError(
            f"Expected `estimator` to be a bq.pg.GradientEstimator, got {type(estimator).__name__}."
        )
    theta = _check_theta(theta)
    num_updates = check_int(num_updates, "num_updates", minimum=0)
    if not isinstance(sample_size, AdaptiveSampleSize):
        sample_size = check_int(sample_size, "sample_size", minimum=1)
    rate = check_positive(
        real_tensor(learning_rate, "learning_rate", like=theta), "learning_rate", strict=False
    )
    if broadcast_batch(rate.shape, theta.shape, names=("learning_rate", "theta")) != theta.shape:
        raise InputDataError(
            f"Expected `learning_rate` as a number, an `n` = {theta.shape[-1]} tensor or "
            f"{tuple(theta.shape)} like `theta`, got {tuple(rate.shape)}."
        )
    rate = rate.expand(theta.shape)
    _check_callable(schedule, "schedule", optional=False)
    for j in range(num_updates):  # a schedule is a cheap function of j: check all its values
        try:
            factor = schedule(j)
        except ArithmeticError as exc:
            raise InputDataError(f"`schedule` failed at update {j}: {exc}.") from exc
        check_real(factor, f"schedule({j})", minimum=0.0)
    if not isinstance(update, UpdateRule):
        raise UnsupportedError(
            f"Expected `update` to be a bq.pg.UpdateRule, got {type(update).__name__}."
        )
    _check_callable(fisher, "fisher")
    if (
        isinstance(update, Natural)
        and fisher is None
        and isinstance(estimator, MonteCarlo)
        and estimator.fisher is None
    ):
        raise UnsupportedError(
            "The natural `update` needs a Fisher information: give `fisher=` (a Fisher source) or "
            "a MonteCarlo estimator built with one."
        )
    if not isinstance(maximize, bool):
        raise InputDataError(f"Expected `maximize` to be a bool, got {maximize!r}.")
    _check_callable(evaluate, "evaluate")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise UnsupportedError(
            f"Expected `generator` to be a torch.Generator or None, got {type(generator).__name__}."
        )
    checkpoint_every = check_int(checkpoint_every, "checkpoint_every", minimum=1)
    if not isinstance(resume, bool):
        raise InputDataError(f"Expected `resume` to be a bool, got {resume!r}.")
    _check_callable(callback, "callback")
    return theta, rate, num_updates, sample_size, checkpoint_every


def _check_theta(theta) -> Tensor:
    """``theta`` as a detached ``batch x n`` floating copy with finite entries and ``n >= 1``."""
    theta = check_finite(real_tensor(theta, "theta"), "theta").detach().clone()
    if theta.dim() < 1 or theta.shape[-1] == 0:
        raise InputDataError(
            f"Expected `theta` of shape `batch x n` with n >= 1, got {tuple(theta.shape)}."
        )
    return theta


def optimize(
    sampler: PathSampler,
    estimator: GradientEstimator,
    theta: Tensor,
    *,
    num_updates: int,
    sample_size: int | AdaptiveSampleSize,
    learning_rate,
    schedule: Schedule = HarmonicSchedule(),
    update: UpdateRule = Conventional(),
    fisher: FisherSource | None = None,
    maximize: bool = True,
    evaluate: Callable[[Tensor], Tensor] | None = None,
    generator: torch.Generator | None = None,
    checkpoint: str | Path | None = None,
    checkpoint_every: int = 10,
    resume: bool = False,
    callback: Callable[[int, History], None] | None = None,
) -> History:
    r"""Policy-gradient ascent (or descent) with a gradient estimator: Algorithm 2.

    .. math::
        \theta_{j+1} = \theta_j \pm \beta_0 \, s(j) \odot d(\text{posterior}_j)

    with ``+`` for rewards (``maximize=True``) and ``-`` for costs, ``s`` the schedule and ``d``
    the update rule (conventional, natural, BPG-var, ...).

    Args:
        sampler: ``sampler(theta, num_paths, generator) -> PathBatch``.
        estimator: a :class:`~bq.pg.GradientEstimator` (Model 1, Model 2, Monte Carlo).
        theta: ``batch x n`` initial parameters (one row per independent run).
        num_updates: ``N``.
        sample_size: paths per update, or an :class:`AdaptiveSampleSize`.
        learning_rate: ``beta_0``: a number, an ``n`` tensor (per component) or ``batch x n``.
        schedule: ``beta_j / beta_0``.
        update: the update rule.
        fisher: ``fisher(theta, batch) -> batch x n x n`` Fisher information for the estimator
            (exact, Monte Carlo or model-based); by default the estimator's own.
        maximize: ascend (rewards) or descend (costs).
        evaluate: ``evaluate(theta) -> batch`` exact expected return, recorded in the history.
        generator: the source of all randomness.
        checkpoint: file to save the state to every ``checkpoint_every`` updates (and when the
            run is interrupted); with ``resume=True`` the run continues from it.
        callback: called as ``callback(j, history)`` after update ``j``.

    Returns:
        The :class:`History`. A ``KeyboardInterrupt`` ends the loop early with
        ``history.interrupted = True`` (and a checkpoint), keeping what was done.
    """
    theta, rate, num_updates, sample_size, checkpoint_every = _check_arguments(
        sampler,
        estimator,
        theta,
        num_updates,
        sample_size,
        learning_rate,
        schedule,
        update,
        fisher,
        maximize,
        evaluate,
        generator,
        checkpoint_every,
        resume,
        callback,
    )
    sign = 1.0 if maximize else -1.0
    path = Path(checkpoint) if checkpoint is not None else None
    history, start = History(), 0
    if resume:
        if path is None or not path.exists():
            raise FileNotFoundError(f"No checkpoint to resume from at {path}.")
        state = torch.load(path, weights_only=False)
        start, theta, history = state["update"], state["theta"], state["history"]
        history.interrupted = False
        if generator is not None and state["generator"] is not None:
            generator.set_state(state["generator"])
    elif evaluate is not None:
        history.expected_return.append(evaluate(theta).detach())
    if not history.theta:
        history.theta.append(theta.clone())
    j = start
    try:
        for j in range(start, num_updates):
            posterior, used = _estimate(sampler, estimator, theta, sample_size, fisher, generator)
            step = update.direction(posterior)
            theta = theta + sign * rate * schedule(j) * step
            if not torch.isfinite(theta).all():
                raise FloatingPointError(
                    f"Update {j} produced non-finite parameters; lower the learning rate."
                )
            history.theta.append(theta.clone())
            history.gradient_mean.append(posterior.mean.detach())
            history.gradient_covariance.append(posterior.covariance.detach())
            history.num_paths.append(used)
            if evaluate is not None:
                history.expected_return.append(evaluate(theta).detach())
            if path is not None and (j + 1) % checkpoint_every == 0:
                _save(path, j + 1, theta, history, generator)
            if callback is not None:
                callback(j, history)
    except KeyboardInterrupt:
        history.interrupted = True
        if path is not None:
            _save(path, history.completed, history.theta[-1], history, generator)
    return history


def _estimate(sampler, estimator, theta, sample_size, fisher, generator):
    """One gradient posterior per run, with a fixed or adaptive number of paths."""
    if not isinstance(sample_size, AdaptiveSampleSize):
        batch = sampler(theta, sample_size, generator)
        post = _posterior(estimator, theta, batch, fisher)
        return post, torch.full(theta.shape[:-1], sample_size)
    rule = sample_size
    batch = sampler(theta, rule.initial, generator)
    post = _posterior(estimator, theta, batch, fisher)
    used = torch.full(theta.shape[:-1], rule.initial)
    done = post.direction_confidence() >= rule.z
    while not bool(done.all()) and batch.scores.shape[-2] < rule.max_paths:
        more = min(rule.increment, rule.max_paths - batch.scores.shape[-2])
        batch = batch.cat(sampler(theta, more, generator))
        new = _posterior(estimator, theta, batch, fisher)
        keep = done.unsqueeze(-1)
        post = GradientPosterior(
            torch.where(keep, post.mean, new.mean),
            torch.where(keep.unsqueeze(-1), post.covariance, new.covariance),
            new.fisher,
            None,
            None
            if new.prior_variance is None
            else torch.where(keep, post.prior_variance, new.prior_variance),
        )
        used = torch.where(done, used, torch.full_like(used, batch.scores.shape[-2]))
        done = done | (new.direction_confidence() >= rule.z)
    return post, used


def _posterior(estimator, theta, batch: PathBatch, fisher) -> GradientPosterior:
    _check_batch(batch, theta)
    if fisher is None:
        return estimator.estimate(batch.scores, batch.returns)
    return estimator.estimate(batch.scores, batch.returns, fisher=fisher(theta, batch))


def _check_batch(batch, theta: Tensor) -> None:
    """What the sampler returned must be a :class:`PathBatch` of ``batch x M x n`` scores for
    the ``batch x n`` parameters: one set of paths per run, one score entry per parameter."""
    if not isinstance(batch, PathBatch):
        raise UnsupportedError(
            f"Expected `sampler` to return a bq.pg.PathBatch, got {type(batch).__name__}."
        )
    if batch.scores.shape[:-2] != theta.shape[:-1] or batch.scores.shape[-1] != theta.shape[-1]:
        raise InputDataError(
            f"`sampler` returned scores of shape {tuple(batch.scores.shape)} for `theta` of shape "
            f"{tuple(theta.shape)}; expected `batch x M x n` = {tuple(theta.shape[:-1])} x M x "
            f"{theta.shape[-1]}."
        )
