"""Per-step samples of episodes, and the estimators that use them.

Path-level estimators (Models 1 and 2, Monte Carlo) see one score and one return per path. The
Markov estimators, :class:`~bq.pg.BayesianActorCritic` and :class:`~bq.pg.MonteCarloBaseline`,
see every step: its score, reward and observation. :class:`StepBatch` holds them, padded to a
common number of steps with a mask, as tensors only (no policy, no environment).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import Tensor

from bq._metric import MetricLike
from bq.exceptions import InputDataError, UnsupportedError
from bq.pg.estimators import GradientEstimator
from bq.pg.posterior import GradientPosterior
from bq.validation import as_tensor, broadcast_batch, check_finite, check_real

__all__ = ["StepBatch", "StepEstimator", "check_discount"]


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


class StepEstimator(GradientEstimator):
    """A gradient estimator that needs every step of the episodes, not only paths.

    :func:`bq.pg.optimize` calls :meth:`estimate_steps` with the ``steps`` of the sampler's
    :class:`~bq.pg.PathBatch`.
    """

    @abc.abstractmethod
    def estimate_steps(
        self, steps: StepBatch, *, fisher: MetricLike | None = None
    ) -> GradientPosterior:
        """A :class:`StepBatch` -> :class:`~bq.pg.GradientPosterior` of ``batch x n``."""

    def estimate(self, scores: Tensor, returns: Tensor, **kwargs) -> GradientPosterior:
        raise UnsupportedError(
            f"{type(self).__name__} works on per-step samples: call `estimate_steps` with a "
            "bq.pg.StepBatch (or give the sampler's PathBatch its `steps`)."
        )
