"""Bayesian policy-gradient optimisation (journal Algorithm 2), batched over runs.

The loop knows policies and tasks only through a *path sampler*: a callable that takes a
``batch x n`` tensor of parameters, a number of paths and a generator, and returns a
:class:`PathBatch` of scores and returns. The application layer builds samplers from a task and
a policy family.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.pg.batches import PathBatch
from bq.pg.interface import GradientEstimator
from bq.pg.posterior import GradientPosterior
from bq.pg.updates import Conventional, HarmonicSchedule, Natural, Schedule, UpdateRule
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

__all__ = ["AdaptiveSampleSize", "History", "PathBatch", "optimize"]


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
        gradient_mean, gradient_covariance: the posterior of each update's gradient (the
            covariance ``batch x n x n``, or its diagonal ``batch x n`` when
            :func:`optimize` was given ``covariance="diagonal"``).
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


# --- checkpoints ----------------------------------------------------------------------------------
#: the first entry of every checkpoint: what wrote it and in which layout
_CHECKPOINT_FORMAT = "bq.pg.optimize checkpoint, version 2"
_HISTORY_FIELDS = ("theta", "expected_return", "gradient_mean", "gradient_covariance", "num_paths")


class CheckpointNotFoundError(InputDataError, FileNotFoundError):
    """``resume=True`` with no checkpoint file to resume from."""


@dataclass
class _Snapshot:
    """The loop's random state after its last completed update (what a checkpoint resumes)."""

    update: int
    generator: Tensor | None
    torch_rng: Tensor

    @classmethod
    def take(cls, update: int, generator: torch.Generator | None) -> _Snapshot:
        state = None if generator is None else generator.get_state()
        return cls(update, state, torch.get_rng_state())

    def restore(self, generator: torch.Generator | None) -> None:
        if generator is not None and self.generator is not None:
            generator.set_state(self.generator)
        torch.set_rng_state(self.torch_rng)


def _one_line(text: object) -> str:
    lines = str(text).strip().splitlines()
    return lines[0].strip() if lines else ""


def _plain(fingerprint: dict | None) -> dict:
    """The caller's configuration as plain JSON values (tuples become lists)."""
    if fingerprint is None:
        return {}
    if not isinstance(fingerprint, dict):
        raise InputDataError(
            f"Expected `fingerprint` to be a dict, got {type(fingerprint).__name__}."
        )
    try:
        return json.loads(json.dumps(fingerprint, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InputDataError(
            f"Expected `fingerprint` to hold plain JSON values, got {fingerprint!r}."
        ) from exc


def _describe(obj: object) -> object:
    """A stable description: a dataclass by its fields, a function by its name, a tensor by its
    values (or hash), anything else by its type (never by an address that changes per process)."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, Tensor):
        return _digest(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = ", ".join(
            f"{f.name}={_describe(getattr(obj, f.name))}" for f in dataclasses.fields(obj)
        )
        return f"{type(obj).__qualname__}({fields})"
    if callable(obj) and hasattr(obj, "__qualname__"):
        return obj.__qualname__
    return type(obj).__qualname__


def _digest(tensor: Tensor) -> object:
    """A small tensor's values, or a large one's shape and hash."""
    tensor = tensor.detach().cpu().contiguous()
    if tensor.numel() <= 8:
        return tensor.tolist()
    digest = hashlib.sha256(tensor.numpy().tobytes()).hexdigest()[:16]
    return f"{tuple(tensor.shape)} tensor, sha256 {digest}"


def _loop_fingerprint(**parts: object) -> dict:
    return {name: _describe(value) for name, value in parts.items()}


def _mismatches(stored: dict, current: dict) -> list[str]:
    return [
        f"{key}={stored.get(key, '(unset)')}, not {current.get(key, '(unset)')}"
        for key in dict.fromkeys([*current, *stored])
        if stored.get(key) != current.get(key)
    ]


def _save(path: Path, snapshot: _Snapshot, history: History, fingerprint: dict) -> None:
    """Write the state after update ``snapshot.update`` atomically (temporary file, then
    ``os.replace``): a kill during the write leaves the previous checkpoint whole."""
    state = {
        "format": _CHECKPOINT_FORMAT,
        "update": snapshot.update,
        "history": {name: list(getattr(history, name)) for name in _HISTORY_FIELDS},
        "generator": snapshot.generator,
        "torch_rng": snapshot.torch_rng,
        "fingerprint": fingerprint,
    }
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as file:
            torch.save(state, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _load(path: Path | None, fingerprint: dict, num_updates: int) -> tuple[_Snapshot, History]:
    """The checkpoint at ``path``, checked against this run's configuration."""
    if path is None:
        raise CheckpointNotFoundError(
            "No checkpoint to resume from: `resume=True` needs a `checkpoint` path."
        )
    if not path.is_file():
        raise CheckpointNotFoundError(f"No checkpoint to resume from at {path}.")
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # truncated, corrupted or not a torch file at all
        reason = _one_line(exc).split(". ")[0][:120]
        raise InputDataError(
            f"Checkpoint {path} cannot be read (truncated or corrupted): {reason}"
        ) from exc
    if not isinstance(state, dict) or state.get("format") != _CHECKPOINT_FORMAT:
        raise InputDataError(f"{path} is not a checkpoint written by `bq.pg.optimize`.")
    try:
        stored, done = state["fingerprint"], state["update"]
        history = History(**{name: list(state["history"][name]) for name in _HISTORY_FIELDS})
        snapshot = _Snapshot(done, state["generator"], state["torch_rng"])
        consistent = isinstance(stored, dict) and history.completed == done
        consistent = consistent and len(history.theta) == done + 1
    except (KeyError, TypeError, AttributeError):
        consistent = False
    if not consistent:
        raise InputDataError(f"Checkpoint {path} is incomplete or inconsistent (corrupted).")
    for group in ("config", "loop"):  # the caller's names first: they say it best
        wrong = _mismatches(stored.get(group, {}), fingerprint[group])
        if wrong:
            raise InputDataError(f"Checkpoint {path} was written by a run with {'; '.join(wrong)}.")
    if done > num_updates:
        raise InputDataError(
            f"Checkpoint {path} holds {done} completed updates, more than "
            f"`num_updates` = {num_updates}."
        )
    return snapshot, history


def _truncate(history: History, done: int) -> None:
    """Drop what an interrupted update had recorded, keeping ``done`` completed updates."""
    del history.theta[done + 1 :]
    del history.expected_return[done + 1 :]
    for name in ("gradient_mean", "gradient_covariance", "num_paths"):
        del getattr(history, name)[done:]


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
    check_callable(sampler, "sampler")
    if not isinstance(estimator, GradientEstimator):
        raise UnsupportedError(
            f"Expected `estimator` to be a bq.pg.GradientEstimator, got {type(estimator).__name__}."
        )
    theta = _check_theta(theta)
    num_updates = check_int(num_updates, "num_updates", minimum=0)
    if not isinstance(sample_size, AdaptiveSampleSize):
        sample_size = check_int(sample_size, "sample_size", minimum=1)
    rate = check_positive(
        as_tensor(learning_rate, "learning_rate", like=theta), "learning_rate", strict=False
    )
    if broadcast_batch(rate.shape, theta.shape, names=("learning_rate", "theta")) != theta.shape:
        raise InputDataError(
            f"Expected `learning_rate` as a number, an `n` = {theta.shape[-1]} tensor or "
            f"{tuple(theta.shape)} like `theta`, got {tuple(rate.shape)}."
        )
    rate = rate.expand(theta.shape)
    check_callable(schedule, "schedule")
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
    check_callable(fisher, "fisher", optional=True)
    if isinstance(update, Natural) and fisher is None and estimator.needs_fisher_for_natural:
        raise UnsupportedError(
            "The natural `update` needs a Fisher information: give `fisher=` (a Fisher source) or "
            f"a {type(estimator).__name__} estimator built with one."
        )
    if not isinstance(maximize, bool):
        raise InputDataError(f"Expected `maximize` to be a bool, got {maximize!r}.")
    check_callable(evaluate, "evaluate", optional=True)
    check_generator(generator)
    checkpoint_every = check_int(checkpoint_every, "checkpoint_every", minimum=1)
    if not isinstance(resume, bool):
        raise InputDataError(f"Expected `resume` to be a bool, got {resume!r}.")
    check_callable(callback, "callback", optional=True)
    return theta, rate, num_updates, sample_size, checkpoint_every


def _check_theta(theta) -> Tensor:
    """``theta`` as a detached ``batch x n`` floating copy with finite entries and ``n >= 1``."""
    theta = check_finite(as_tensor(theta, "theta"), "theta").detach().clone()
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
    fingerprint: dict | None = None,
    callback: Callable[[int, History], None] | None = None,
    covariance: str = "full",
) -> History:
    r"""Policy-gradient ascent (or descent) with a gradient estimator: Algorithm 2.

    .. math::
        \theta_{j+1} = \theta_j \pm \beta_0 \, s(j) \odot d(\text{posterior}_j)

    with ``+`` for rewards (``maximize=True``) and ``-`` for costs, ``s`` the schedule and ``d``
    the update rule (conventional, natural, BPG-var, ...).

    Args:
        sampler: ``sampler(theta, num_paths, generator) -> PathBatch``.
        estimator: a :class:`~bq.pg.GradientEstimator` (Model 1, Model 2, Monte Carlo), or a
            :class:`~bq.pg.StepEstimator` (the actor-critic, Monte Carlo with a baseline), which
            reads the batch's per-step ``steps``.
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
            larger ``num_updates``).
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

    Returns:
        The :class:`History`. A ``KeyboardInterrupt`` ends the loop early with
        ``history.interrupted = True``, keeping the updates that were completed, and writes a
        checkpoint of the state after the last of them (every random state included), so that
        resuming gives exactly the uninterrupted result.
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
    if covariance not in ("full", "diagonal"):
        raise InputDataError(f"Expected `covariance` 'full' or 'diagonal', got {covariance!r}.")
    sign = 1.0 if maximize else -1.0
    path = Path(checkpoint) if checkpoint is not None else None
    fingerprint = {
        "config": _plain(fingerprint),
        "loop": _loop_fingerprint(
            shape=list(theta.shape),
            initial_theta=theta,
            sampler=sampler,
            estimator=estimator,
            sample_size=sample_size,
            learning_rate=rate,
            schedule=schedule,
            update=update,
            fisher=fisher,
            maximize=maximize,
            evaluate=evaluate,
            generator=generator is not None,
            # only when not the default, so that checkpoints written before the option resume
            **({} if covariance == "full" else {"covariance": covariance}),
        ),
    }
    if resume:
        snapshot, history = _load(path, fingerprint, num_updates)
        snapshot.restore(generator)
        theta = history.theta[-1].clone()
    else:
        history = History()
        history.theta.append(theta.clone())
        if evaluate is not None:
            history.expected_return.append(evaluate(theta).detach())
        snapshot = _Snapshot.take(0, generator)
    try:
        for j in range(snapshot.update, num_updates):
            posterior, used = _estimate(sampler, estimator, theta, sample_size, fisher, generator)
            step = update.direction(posterior)
            theta = theta + sign * rate * schedule(j) * step
            if not torch.isfinite(theta).all():
                raise FloatingPointError(
                    f"Update {j} produced non-finite parameters; lower the learning rate."
                )
            history.theta.append(theta.clone())
            history.gradient_mean.append(posterior.mean.detach())
            kept = posterior.covariance if covariance == "full" else posterior.variance
            history.gradient_covariance.append(kept.detach())
            history.num_paths.append(used)
            if evaluate is not None:
                history.expected_return.append(evaluate(theta).detach())
            snapshot = _Snapshot.take(j + 1, generator)  # update j is complete
            if path is not None and (j + 1) % checkpoint_every == 0:
                _save(path, snapshot, history, fingerprint)
            if callback is not None:
                callback(j, history)
        if path is not None and num_updates % checkpoint_every != 0:
            _save(path, snapshot, history, fingerprint)  # the end, for a longer resumed run
    except KeyboardInterrupt:
        _truncate(history, snapshot.update)  # an update cut short leaves no trace
        history.interrupted = True
        if path is not None:
            _save(path, snapshot, history, fingerprint)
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
            df=_merged_df(post.df, new.df, done),
        )
        used = torch.where(done, used, torch.full_like(used, batch.scores.shape[-2]))
        done = done | (new.direction_confidence() >= rule.z)
    return post, used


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
