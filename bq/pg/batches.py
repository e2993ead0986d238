"""Samples of episodes: paths (one score and one return each) and their steps.

Path-level estimators (Models 1 and 2, Monte Carlo) see one score and one return per path: a
:class:`PathBatch`. The Markov estimators, :class:`~bq.pg.BayesianActorCritic` and
:class:`~bq.pg.MonteCarloBaseline`, see every step: its score, reward and observation. A
:class:`StepBatch` holds them, padded to a common number of steps with a mask, as tensors only
(no policy, no environment); a :class:`PathBatch` may carry the :class:`StepBatch` of its paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.pg._checks import check_paths
from bq.validation import as_tensor, broadcast_batch, check_finite, check_real

__all__ = ["PathBatch", "StepBatch", "check_discount"]


def check_discount(discount) -> float:
    """A discount factor in ``(0, 1]``."""
    discount = check_real(discount, "discount")
    if not 0.0 < discount <= 1.0:
        raise InputDataError(f"Expected `discount` in (0, 1], got {discount}.")
    return discount


@dataclass
class StepBatch:
    """Per-step samples of ``batch x M`` episodes, padded to ``T`` steps.

    Attributes:
        scores: ``batch x M x T x n`` per-step scores :math:`u_t = \\nabla_\\theta \\log
            \\mu(a_t \\mid x_t; \\theta)`.
        rewards: ``batch x M x T`` rewards.
        observations: ``batch x M x T x d`` observations before each action (the inputs of a
            state kernel or a value baseline).
        mask: ``batch x M x T`` bool, true for the steps that happened; ``None`` when every
            episode runs all ``T`` steps. Scores and rewards of the other steps are ignored (they
            must still be finite numbers, e.g. zeros).
    """

    scores: Tensor
    rewards: Tensor
    observations: Tensor
    mask: Tensor | None = None

    def __post_init__(self) -> None:
        scores = check_finite(as_tensor(self.scores, "scores"), "scores")
        if scores.dim() < 3 or 0 in scores.shape[-3:]:
            raise InputDataError(
                "Expected `scores` of shape `batch x M x T x n` with M, T, n >= 1, got "
                f"{tuple(scores.shape)}."
            )
        lead = scores.shape[:-1]
        rewards = check_finite(as_tensor(self.rewards, "rewards", like=scores), "rewards")
        obs = check_finite(
            as_tensor(self.observations, "observations", like=scores), "observations"
        )
        if rewards.shape[-2:] != lead[-2:]:
            raise InputDataError(
                f"Expected `rewards` of shape `batch x {lead[-2]} x {lead[-1]}` (as `scores` "
                f"{tuple(scores.shape)}), got {tuple(rewards.shape)}."
            )
        if obs.dim() < 3 or obs.shape[-3:-1] != lead[-2:] or obs.shape[-1] == 0:
            raise InputDataError(
                f"Expected `observations` of shape `batch x {lead[-2]} x {lead[-1]} x d` with "
                f"d >= 1 (as `scores` {tuple(scores.shape)}), got {tuple(obs.shape)}."
            )
        shapes = [scores.shape[:-3], rewards.shape[:-2], obs.shape[:-3]]
        names = ["scores", "rewards", "observations"]
        mask = self.mask
        if mask is not None:
            if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
                got = f"{mask.dtype} tensor" if isinstance(mask, Tensor) else type(mask).__name__
                raise InputDataError(f"Expected `mask` as a bool tensor, got {got}.")
            if mask.shape[-2:] != lead[-2:]:
                raise InputDataError(
                    f"Expected `mask` of shape `batch x {lead[-2]} x {lead[-1]}` (as `scores` "
                    f"{tuple(scores.shape)}), got {tuple(mask.shape)}."
                )
            shapes.append(mask.shape[:-2])
            names.append("mask")
        batch = broadcast_batch(*shapes, names=tuple(names))
        self.scores = scores.expand(*batch, *scores.shape[-3:])
        self.rewards = rewards.expand(*batch, *rewards.shape[-2:])
        self.observations = obs.expand(*batch, *obs.shape[-3:])
        if mask is not None:
            mask = mask.expand(*batch, *mask.shape[-2:])
            if not bool(mask.any(-1).all()):
                raise InputDataError(
                    "`mask` leaves an episode with no steps; every episode needs at least one."
                )
        self.mask = mask

    @property
    def batch_shape(self) -> torch.Size:
        return self.scores.shape[:-3]

    @property
    def num_paths(self) -> int:
        return self.scores.shape[-3]

    @property
    def horizon(self) -> int:
        """``T``, the padded number of steps."""
        return self.scores.shape[-2]

    @property
    def num_parameters(self) -> int:
        return self.scores.shape[-1]

    @property
    def weights(self) -> Tensor:
        """``batch x M x T``: 1 for the steps that happened, 0 for padding."""
        if self.mask is None:
            return torch.ones_like(self.rewards)
        return self.mask.to(self.rewards.dtype)

    @property
    def path_scores(self) -> Tensor:
        """``batch x M x n`` path scores :math:`u(\\xi) = \\sum_t u_t` (journal eq. 5)."""
        return (self.scores * self.weights.unsqueeze(-1)).sum(-2)

    @property
    def returns(self) -> Tensor:
        """``batch x M`` undiscounted path returns."""
        return (self.rewards * self.weights).sum(-1)

    def returns_to_go(self, discount: float = 1.0) -> Tensor:
        """``batch x M x T``: :math:`G_t = \\sum_{k \\ge t} \\gamma^{k - t} r_k` (0 on padding)."""
        discount = check_discount(discount)
        rewards = self.rewards * self.weights
        out = torch.empty_like(rewards)
        running = torch.zeros_like(rewards[..., 0])
        for t in range(self.horizon - 1, -1, -1):
            running = rewards[..., t] + discount * running
            out[..., t] = running
        return out * self.weights

    def discounts(self, discount: float = 1.0) -> Tensor:
        """``T``: :math:`\\gamma^t`, the weight of step ``t`` in the discounted gradient."""
        discount = check_discount(discount)
        t = torch.arange(self.horizon, dtype=self.rewards.dtype, device=self.rewards.device)
        return discount**t

    def cat(self, other: StepBatch) -> StepBatch:
        """Both batches' episodes side by side, padded to the longer horizon."""
        if not isinstance(other, StepBatch):
            raise UnsupportedError(f"Expected a StepBatch, got {type(other).__name__}.")
        return _joined([self, other], torch.cat, (-3, -2, -3, -2))

    @staticmethod
    def stack(batches: list[StepBatch]) -> StepBatch:
        """Batches of the same shape but their horizons, padded to the longest (mask false)
        and stacked on a new leading dimension (e.g. one batch per run)."""
        if not batches or not all(isinstance(b, StepBatch) for b in batches):
            raise UnsupportedError("Expected a non-empty list of StepBatch.")
        return _joined(batches, torch.stack, (0, 0, 0, 0))


def _joined(batches: list[StepBatch], join, dims: tuple[int, ...]) -> StepBatch:
    """``join`` (``torch.cat`` or ``torch.stack``) of the fields of ``batches`` along ``dims``,
    each padded to the longest horizon."""
    horizon = max(b.horizon for b in batches)
    fields = zip(*(_padded(b, horizon) for b in batches), strict=True)
    return StepBatch(*(join(list(f), dim=d) for f, d in zip(fields, dims, strict=True)))


def _padded(batch: StepBatch, horizon: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    extra = horizon - batch.horizon
    mask = (
        batch.mask if batch.mask is not None else torch.ones_like(batch.rewards, dtype=torch.bool)
    )
    if extra == 0:
        return batch.scores, batch.rewards, batch.observations, mask
    pad = torch.nn.functional.pad
    obs = torch.cat(
        [
            batch.observations,
            batch.observations[..., -1:, :].expand(*batch.observations.shape[:-2], extra, -1),
        ],
        dim=-2,
    )
    return (
        pad(batch.scores, (0, 0, 0, extra)),
        pad(batch.rewards, (0, extra)),
        obs,
        pad(mask, (0, extra), value=False),
    )


@dataclass
class PathBatch:
    """Paths sampled at a batch of parameters.

    Attributes:
        scores: ``batch x M x n`` path scores.
        returns: ``batch x M`` path returns.
        extras: anything else a Fisher source may need (e.g. the raw paths).
        steps: the per-step samples of the same paths, a :class:`~bq.pg.StepBatch`, for the
            estimators that need them (``estimator.needs_steps``).
    """

    scores: Tensor
    returns: Tensor
    extras: object = None
    steps: StepBatch | None = None

    def __post_init__(self) -> None:
        self.scores, self.returns = check_paths(self.scores, self.returns)
        if self.steps is not None:
            if not isinstance(self.steps, StepBatch):
                raise InputDataError(
                    f"Expected `steps` to be a bq.pg.StepBatch, got {type(self.steps).__name__}."
                )
            steps, lead = self.steps.scores.shape, self.scores.shape
            if steps[:-3] != lead[:-2] or steps[-3] != lead[-2] or steps[-1] != lead[-1]:
                raise InputDataError(
                    f"Expected `steps` of the same `batch x M` = {tuple(lead[:-1])} paths and "
                    f"n = {lead[-1]} parameters as `scores`, got per-step scores of shape "
                    f"{tuple(steps)}."
                )

    @classmethod
    def from_steps(cls, steps: StepBatch, extras: object = None) -> PathBatch:
        """Path scores and returns summed from ``steps``, which the batch keeps."""
        return cls(steps.path_scores, steps.returns, extras, steps)

    def cat(self, other: PathBatch) -> PathBatch:
        """Both batches' paths side by side (``extras`` are dropped)."""
        if (self.steps is None) != (other.steps is None):
            raise InputDataError(
                "Expected both batches to carry per-step `steps`, or neither; got one with them."
            )
        steps = None if self.steps is None else self.steps.cat(other.steps)
        return PathBatch(
            torch.cat([self.scores, other.scores], -2),
            torch.cat([self.returns, other.returns], -1),
            steps=steps,
        )
