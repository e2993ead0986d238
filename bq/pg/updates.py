"""Update rules and learning-rate schedules of policy-gradient ascent (journal Algorithm 2).

An update rule turns a :class:`~bq.pg.GradientPosterior` into a step direction; the optimiser
multiplies it by the per-component learning rate of the schedule. Every rule is batched.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.pg.posterior import GradientPosterior
from bq.validation import check_int, check_real

__all__ = [
    "ConstantSchedule",
    "Conventional",
    "HarmonicSchedule",
    "Natural",
    "Schedule",
    "SignalToNoise",
    "UpdateRule",
    "VarianceScaled",
]


class Schedule(abc.ABC):
    """The factor ``beta_j / beta_0`` of update ``j`` (a finite number >= 0, for ``j >= 0``)."""

    @abc.abstractmethod
    def __call__(self, j: int) -> float: ...


@dataclass(frozen=True)
class HarmonicSchedule(Schedule):
    """``beta_j = beta_0 * offset / (offset + j)`` (the journal's, with ``offset = 20``).

    Args:
        offset: a finite number > 0, so that the denominator never vanishes for ``j >= 0``.

    Raises:
        InputDataError: ``offset`` is not a finite number > 0; at a call, ``j`` is not an
            integer >= 0.
    """

    offset: float = 20.0

    def __post_init__(self) -> None:
        offset = check_real(self.offset, "offset", minimum=0, strict=True)
        object.__setattr__(self, "offset", offset)

    def __call__(self, j: int) -> float:
        j = check_int(j, "j", minimum=0)
        return self.offset / (self.offset + j)


@dataclass(frozen=True)
class ConstantSchedule(Schedule):
    """``beta_j = beta_0``."""

    def __call__(self, j: int) -> float:
        check_int(j, "j", minimum=0)
        return 1.0


def _check_posterior(posterior) -> GradientPosterior:
    if not isinstance(posterior, GradientPosterior):
        raise UnsupportedError(
            f"Expected `posterior` to be a bq.pg.GradientPosterior, got {type(posterior).__name__}."
        )
    return posterior


class UpdateRule(abc.ABC):
    """Maps a gradient posterior to a step direction (``batch x n``).

    Raises (every rule):
        UnsupportedError: ``posterior`` is not a :class:`~bq.pg.GradientPosterior`.
    """

    @abc.abstractmethod
    def direction(self, posterior: GradientPosterior) -> Tensor: ...


@dataclass(frozen=True)
class Conventional(UpdateRule):
    """The posterior mean of the gradient (BPG, and MCPG with the Monte Carlo estimator)."""

    def direction(self, posterior: GradientPosterior) -> Tensor:
        return _check_posterior(posterior).mean


@dataclass(frozen=True)
class Natural(UpdateRule):
    """The natural gradient :math:`G^{-1} E[\\nabla\\eta]` (BPNG).

    Args:
        scale_by_determinant: multiply by :math:`\\det G`, as the journal's BPNG does with its
            fixed learning rate.
    """

    scale_by_determinant: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.scale_by_determinant, bool):
            raise InputDataError(
                f"Expected `scale_by_determinant` to be a bool, got "
                f"{type(self.scale_by_determinant).__name__} {self.scale_by_determinant!r}."
            )

    def direction(self, posterior: GradientPosterior) -> Tensor:
        step = _check_posterior(posterior).natural.mean
        if self.scale_by_determinant:
            step = step * posterior.fisher_metric().logdet().exp().unsqueeze(-1)
        return step


@dataclass(frozen=True)
class VarianceScaled(UpdateRule):
    """BPG-var (journal 6.2.2): the mean times :math:`[(1 + n) I - \\mathrm{Cov}] / (1 + n)`.

    :math:`1 + n` is Model 1's prior variance :math:`Z_0` for a unit-scale prior; with a fitted
    output scale the same rule reads :math:`I - \\mathrm{Cov} / \\mathrm{Cov}_0`, the posterior
    covariance relative to the prior's, which is what this rule uses (``prior_variance`` of the
    posterior), so small steps follow large posterior uncertainty whatever the prior's scale.
    """

    def direction(self, posterior: GradientPosterior) -> Tensor:
        n = _check_posterior(posterior).mean.shape[-1]
        prior = posterior.prior_variance
        if prior is None:
            prior = torch.full(posterior.mean.shape, 1.0 + n, dtype=posterior.mean.dtype)
        root = prior.sqrt()
        eye = torch.eye(n, dtype=posterior.mean.dtype, device=posterior.mean.device)
        shrink = eye - posterior.covariance / (root.unsqueeze(-1) * root.unsqueeze(-2))
        return (shrink @ posterior.mean.unsqueeze(-1)).squeeze(-1)


@dataclass(frozen=True)
class SignalToNoise(UpdateRule):
    """Shrink each component by its posterior signal-to-noise ratio: :math:`m_i^3 / (m_i^2 +
    v_i)`.

    It is the mean times the factor :math:`m_i^2 / (m_i^2 + v_i)`: a component whose sign the
    posterior is unsure of moves little, a well-determined one moves as in BPG. A beyond-the-paper
    use of the posterior covariance, in the spirit of uncertainty-aware policy gradient.
    """

    def direction(self, posterior: GradientPosterior) -> Tensor:
        m2 = _check_posterior(posterior).mean.square()
        return posterior.mean * m2 / (m2 + posterior.variance).clamp_min(1e-300)
