"""Line searches of :func:`bq.pg.optimize`: a step shortened after the estimate, per run.

A :class:`LineSearch` sees the parameters, the full step the update rule and the learning rate
gave, and the batch the estimate came from, and returns the fraction of the step to take, one
per run. :class:`KLBacktracking` is TRPO's: halve the step until the policy it leads to is
within a KL radius of the current one on the batch's own states.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from bq.exceptions import InputDataError, NumericalError
from bq.pg.batches import PathBatch
from bq.validation import check_callable, check_int, check_real

__all__ = ["KLBacktracking", "LineSearch", "PolicyDivergence", "per_run"]

#: ``kl(theta, new_theta, batch) -> batch``: a divergence of the policy at ``new_theta`` from
#: the one at ``theta`` (``batch x n`` each), estimated on the paths of ``batch``
PolicyDivergence = Callable[[Tensor, Tensor, PathBatch], Tensor]


def per_run(value, theta: Tensor, name: str, what: str) -> Tensor:
    """``value`` as a tensor of one ``what`` per run of ``theta`` (``batch x n``), else an
    :class:`~bq.exceptions.InputDataError` naming ``name``, what returned it."""
    value = torch.as_tensor(value)
    if value.shape != theta.shape[:-1]:
        raise InputDataError(
            f"Expected {name} to return one {what} per run, of shape {tuple(theta.shape[:-1])}, "
            f"got {tuple(value.shape)}."
        )
    return value


class LineSearch(abc.ABC):
    """``factor(theta, step, batch) -> batch``: the fraction in ``[0, 1]`` of ``step`` (``batch x
    n``, learning rate and schedule included) that each run takes."""

    @abc.abstractmethod
    def factor(self, theta: Tensor, step: Tensor, batch: PathBatch) -> Tensor: ...


@dataclass(frozen=True)
class KLBacktracking(LineSearch):
    r"""Halve the step until the policy's divergence on the batch is at most ``max_kl``.

    The fractions tried are :math:`1, \rho, \rho^2, \dots, \rho^k` (``shrink`` :math:`\rho`,
    ``max_halvings`` :math:`k`); each run keeps the first within the radius (and, with
    ``surrogate``, whose surrogate improvement is positive: TRPO's rule), or takes no step when
    none is. ``kl`` estimates the
    divergence, for example the mean over the batch's steps of Schulman's estimator
    :math:`(r - 1) - \log r`, :math:`r = \pi_{\text{new}}(a \mid x) / \pi(a \mid x)`, which is
    unbiased for :math:`\mathrm{KL}(\pi \,\|\, \pi_{\text{new}})` on actions drawn from
    :math:`\pi` and never negative.

    Args:
        kl: a :data:`PolicyDivergence`.
        max_kl: the radius, a finite number > 0.
        surrogate: ``surrogate(theta, new_theta, batch) -> batch``, the importance-weighted
            estimate of the return's change from ``theta`` to ``new_theta`` on the batch's
            steps (e.g. :math:`\frac1N \sum_t (r_t - 1) A_t`), or ``None`` for no check.
        shrink: :math:`\rho \in (0, 1)`.
        max_halvings: :math:`k`, an integer >= 0.

    Raises:
        InputDataError: a bad argument; at a call, a divergence of the wrong shape.
        NumericalError: a divergence that is not a number.
    """

    kl: PolicyDivergence
    max_kl: float = 0.01
    shrink: float = 0.5
    max_halvings: int = 10
    surrogate: PolicyDivergence | None = None

    def __post_init__(self) -> None:
        check_callable(self.kl, "kl")
        check_callable(self.surrogate, "surrogate", optional=True)
        object.__setattr__(
            self, "max_kl", check_real(self.max_kl, "max_kl", minimum=0.0, strict=True)
        )
        shrink = check_real(self.shrink, "shrink", minimum=0.0, strict=True)
        if shrink >= 1.0:
            raise InputDataError(f"Expected `shrink` in (0, 1), got {shrink!r}.")
        object.__setattr__(self, "shrink", shrink)
        object.__setattr__(
            self, "max_halvings", check_int(self.max_halvings, "max_halvings", minimum=0)
        )

    def factor(self, theta: Tensor, step: Tensor, batch: PathBatch) -> Tensor:
        fraction = torch.ones(theta.shape[:-1], dtype=theta.dtype, device=theta.device)
        accepted = torch.zeros(theta.shape[:-1], dtype=torch.bool, device=theta.device)
        for _ in range(self.max_halvings + 1):
            trial = theta + fraction.unsqueeze(-1) * step
            within = self._divergence(theta, trial, batch) <= self.max_kl
            if self.surrogate is not None:
                within = within & (self._improvement(theta, trial, batch) > 0)
            accepted = accepted | within
            if bool(accepted.all()):
                break
            fraction = torch.where(accepted, fraction, fraction * self.shrink)
        return torch.where(accepted, fraction, torch.zeros_like(fraction))

    def _improvement(self, theta: Tensor, trial: Tensor, batch: PathBatch) -> Tensor:
        value = per_run(self.surrogate(theta, trial, batch), theta, "`surrogate`", "improvement")
        if not bool(torch.isfinite(value).all()):
            raise NumericalError("The line search's surrogate improvement is not finite.")
        return value

    def _divergence(self, theta: Tensor, trial: Tensor, batch: PathBatch) -> Tensor:
        value = per_run(self.kl(theta, trial, batch), theta, "`kl`", "divergence")
        if not bool(torch.isfinite(value).all()):
            raise NumericalError("The line search's policy divergence `kl` is not finite.")
        return value
