"""Bayesian policy-gradient optimisation (journal Algorithm 2), batched over runs.

The loop knows policies and tasks only through a *path sampler*: a callable that takes a
``batch x n`` tensor of parameters, a number of paths and a generator, and returns a
:class:`PathBatch` of scores and returns. The application layer builds samplers from a task and
a policy family. The options are checked by :class:`~bq.pg.config.OptimizeConfig`, the
checkpoints are written and resumed by :mod:`bq.pg.checkpoint`; this module holds the loop.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.pg.batches import PathBatch
from bq.pg.checkpoint import Checkpoint, CheckpointNotFoundError, Snapshot, stateful
from bq.pg.config import AdaptiveSampleSize, FisherSource, OptimizeConfig, PathSampler
from bq.pg.history import History
from bq.pg.interface import GradientEstimator
from bq.pg.line_search import LineSearch, per_run
from bq.pg.posterior import GradientPosterior
from bq.pg.updates import BatchUpdateRule, Conventional, HarmonicSchedule, Schedule, UpdateRule

__all__ = [
    "AdaptiveSampleSize",
    "CheckpointNotFoundError",
    "History",
    "OptimizeConfig",
    "PathBatch",
    "optimize",
    "run",
]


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
    fingerprint: dict | None = None,
    callback: Callable[[int, History], None] | None = None,
    covariance: str = "full",
    line_search: LineSearch | None = None,
    until: Callable[[History], bool] | None = None,
) -> History:
    r"""Policy-gradient ascent (or descent) with a gradient estimator: Algorithm 2.

    .. math::
        \theta_{j+1} = \theta_j \pm \beta_0 \, s(j) \odot d(\text{posterior}_j)

    with ``+`` for rewards (``maximize=True``) and ``-`` for costs, ``s`` the schedule and ``d``
    the update rule (conventional, natural, BPG-var, ...).

    Args:
        sampler: ``sampler(theta, num_paths, generator) -> PathBatch``.
        estimator: a :class:`~bq.pg.GradientEstimator`: Model 1, Model 2, Monte Carlo, or one
            that ``needs_steps`` (the actor-critic, Monte Carlo with a baseline), which reads
            the batch's per-step ``steps``.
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
        checkpoint: file to save the state to every ``checkpoint_every`` updates, after the
            last update and when the run is interrupted, atomically; with ``resume=True`` the
            run continues from it to exactly the result of an uninterrupted run (also to a
            larger ``num_updates``). A sampler, estimator, ``evaluate`` or update rule that keeps
            a state between updates (a call counter, a warm start, an optimiser's moments) and
            has torch's ``state_dict()`` and
            ``load_state_dict()`` has it saved and restored with the rest
            (:func:`bq.pg.checkpoint.stateful`).
        resume: continue from ``checkpoint``; a missing, unreadable or foreign checkpoint (one
            written with another configuration) raises :class:`~bq.exceptions.InputDataError`
            naming the file and what differs.
        fingerprint: the caller's description of the run (a dict of plain JSON values, e.g.
            the seed and the names of the options), stored in the checkpoint and compared on
            resume together with the loop's own (parameters' shape and initial values, sample
            size, learning rates, schedule, update rule, estimator and Fisher source types).
        callback: called as ``callback(j, history)`` after update ``j``.
        covariance: what the history keeps of each posterior's covariance: ``"full"`` (the
            ``n x n`` matrix) or ``"diagonal"`` (the variances; the matrix is then never
            formed, which spares a large policy ``n^2`` memory and time per update).
        line_search: shortens each run's step after the estimate (a
            :class:`~bq.pg.LineSearch`, e.g. :class:`~bq.pg.KLBacktracking` with a trust-region
            step), seeing the parameters, the step and the batch of the estimate.
        until: ``until(history) -> bool``, asked before every update (a resumed run asks it
            first on the restored history): the loop ends early once it answers ``True`` (a
            budget of environment steps, a target return); ``num_updates`` is then the most
            it runs.
            The condition is not part of the checkpoint's fingerprint: a resumed run may end
            at another one.

    The keywords are checked, all before any work, by the :class:`~bq.pg.config.OptimizeConfig`
    they build; :func:`run` is the loop.

    Returns:
        The :class:`History`. A ``KeyboardInterrupt`` ends the loop early with
        ``history.interrupted = True``, keeping the updates that were completed, and writes a
        checkpoint of the state after the last of them (every random state included), so that
        resuming gives exactly the uninterrupted result.
    """
    config = OptimizeConfig(
        sampler=sampler,
        estimator=estimator,
        theta=theta,
        num_updates=num_updates,
        sample_size=sample_size,
        learning_rate=learning_rate,
        schedule=schedule,
        update=update,
        fisher=fisher,
        maximize=maximize,
        evaluate=evaluate,
        generator=generator,
        checkpoint=checkpoint,
        checkpoint_every=checkpoint_every,
        resume=resume,
        fingerprint=fingerprint,
        callback=callback,
        covariance=covariance,
        line_search=line_search,
        until=until,
    )
    return run(config)


def run(config: OptimizeConfig) -> History:
    """The loop of :func:`optimize` on a checked configuration (see :func:`optimize`)."""
    if not isinstance(config, OptimizeConfig):
        raise UnsupportedError(
            f"Expected `config` to be a bq.pg.OptimizeConfig, got {type(config).__name__}."
        )
    checkpoint = Checkpoint(
        config.checkpoint, config.checkpoint_every, config.checkpoint_fingerprint()
    )
    parts = stateful(
        {
            "sampler": config.sampler,
            "estimator": config.estimator,
            "evaluate": config.evaluate,
            "update": config.update,
        }
    )
    if config.resume:
        snapshot, history = checkpoint.load(config.num_updates, tuple(parts))
        snapshot.restore(config.generator, parts)
        theta = history.theta[-1].clone()
    else:
        theta = config.theta
        history = History()
        history.theta.append(theta.clone())
        if config.evaluate is not None:
            history.expected_return.append(config.evaluate(theta).detach())
        snapshot = Snapshot.take(0, config.generator, parts)
    try:
        for j in range(snapshot.update, config.num_updates):
            if config.until is not None and config.until(history):
                break
            theta = _update(config, j, theta, history)
            snapshot = Snapshot.take(j + 1, config.generator, parts)  # update j is complete
            checkpoint.after_update(snapshot, history)
            if config.callback is not None:
                config.callback(j, history)
        checkpoint.at_end(snapshot, history)
    except KeyboardInterrupt:
        history.truncate(snapshot.update)  # an update cut short leaves no trace
        history.interrupted = True
        checkpoint.save(snapshot, history)
    return history


def _update(config: OptimizeConfig, j: int, theta: Tensor, history: History) -> Tensor:
    """Update ``j``: estimate, step, record; the new parameters."""
    posterior, used, batch = _estimate(
        config.sampler, config.estimator, theta, config.sample_size, config.fisher, config.generator
    )
    if isinstance(config.update, BatchUpdateRule):
        direction = config.update.step(theta, posterior, batch)
    else:
        direction = config.update.direction(posterior)
    step = config.sign * config.learning_rate * config.schedule(j) * direction
    if config.line_search is not None:
        step = _line_search_factor(config.line_search, theta, step, batch).unsqueeze(-1) * step
    theta = theta + step
    if not torch.isfinite(theta).all():
        raise FloatingPointError(
            f"Update {j} produced non-finite parameters; lower the learning rate."
        )
    history.theta.append(theta.clone())
    history.gradient_mean.append(posterior.mean.detach())
    kept = posterior.covariance if config.covariance == "full" else posterior.variance
    history.gradient_covariance.append(kept.detach())
    history.num_paths.append(used)
    if config.evaluate is not None:
        history.expected_return.append(config.evaluate(theta).detach())
    return theta


def _line_search_factor(search, theta: Tensor, step: Tensor, batch: PathBatch) -> Tensor:
    """The fractions of ``search``, checked: one per run, each in ``[0, 1]``."""
    factor = per_run(search.factor(theta, step, batch), theta, "`line_search.factor`", "fraction")
    if not bool(((factor >= 0) & (factor <= 1)).all()):
        raise InputDataError(
            f"Expected `line_search.factor` to return fractions in [0, 1], got values from "
            f"{factor.min().item():g} to {factor.max().item():g}."
        )
    return factor.to(step.dtype)


def _estimate(sampler, estimator, theta, sample_size, fisher, generator):
    """One gradient posterior per run, with a fixed or adaptive number of paths."""
    if not isinstance(sample_size, AdaptiveSampleSize):
        batch = sampler(theta, sample_size, generator)
        post = _posterior(estimator, theta, batch, fisher)
        return post, torch.full(theta.shape[:-1], sample_size), batch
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
            df=_merged_df(post.df, new.df, done),
        )
        used = torch.where(done, used, torch.full_like(used, batch.scores.shape[-2]))
        done = done | (new.direction_confidence() >= rule.z)
    return post, used, batch


def _merged_df(old, new, done: Tensor):
    """The degrees of freedom of an adaptive merge: per problem, those of the kept posterior."""
    if old is None or new is None:
        return None
    old, new = (torch.as_tensor(v, dtype=torch.float64).expand(done.shape) for v in (old, new))
    return torch.where(done.cpu(), old, new)


def _posterior(estimator, theta, batch: PathBatch, fisher) -> GradientPosterior:
    _check_batch(batch, theta)
    if estimator.needs_steps and batch.steps is None:
        raise UnsupportedError(
            f"{type(estimator).__name__} needs per-step samples: the sampler's PathBatch "
            "has no `steps` (build it with PathBatch.from_steps)."
        )
    return estimator.estimate(batch, fisher=None if fisher is None else fisher(theta, batch))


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
