"""Argument checks of the policy-gradient estimators.

Every check runs before any work is done and raises :class:`~bq.exceptions.InputDataError`
naming the argument.
"""

from __future__ import annotations

import numbers

from torch import Tensor

from bq._validation import (
    as_tensor,
    broadcast_batch,
    check_finite,
    check_positive,
    check_real,
    check_spd,
)
from bq.exceptions import InputDataError


def check_scores(scores) -> Tensor:
    """Validate ``batch x M x n`` scores: finite, at least one path and one parameter."""
    scores = check_finite(as_tensor(scores, "scores"), "scores")
    if scores.dim() < 2:
        raise InputDataError(
            f"Expected `scores` of shape `batch x M x n`, got {tuple(scores.shape)}."
        )
    if scores.shape[-2] == 0:
        raise InputDataError("`scores` is an empty sample (M = 0); give at least one path.")
    if scores.shape[-1] == 0:
        raise InputDataError(
            f"Expected `scores` with at least one parameter (n >= 1), got {tuple(scores.shape)}."
        )
    return scores


def check_paths(scores, returns) -> tuple[Tensor, Tensor]:
    """Validate ``batch x M x n`` scores and ``batch x M`` returns; broadcast their batches."""
    scores = check_scores(scores)
    returns = check_finite(as_tensor(returns, "returns", like=scores), "returns")
    if returns.dim() < 1 or returns.shape[-1:] != scores.shape[-2:-1]:
        raise InputDataError(
            f"Expected `returns` of shape `batch x {scores.shape[-2]}` to match `scores` "
            f"{tuple(scores.shape)}, got {tuple(returns.shape)}."
        )
    batch = broadcast_batch(scores.shape[:-2], returns.shape[:-1], names=("scores", "returns"))
    return scores.expand(*batch, *scores.shape[-2:]), returns.expand(*batch, returns.shape[-1])


def check_fisher(fisher, name: str = "fisher", *, like: Tensor | None = None) -> Tensor:
    """A ``batch x n x n`` symmetric positive definite Fisher matrix (relative singularity test)."""
    fisher = as_tensor(fisher, name, like=like)
    return check_spd(fisher, name)


def match_fisher(fisher: Tensor, scores: Tensor, name: str = "fisher") -> Tensor:
    """Check that ``fisher`` fits ``scores``: ``n x n`` and batch shapes that broadcast."""
    n = scores.shape[-1]
    if fisher.shape[-1] != n:
        raise InputDataError(
            f"Expected a {n} x {n} `{name}` for scores with n = {n}, got {tuple(fisher.shape)}."
        )
    broadcast_batch(scores.shape[:-2], fisher.shape[:-2], names=("scores", name))
    return fisher.to(dtype=scores.dtype, device=scores.device)


def check_noise_value(noise, name: str = "noise"):
    """A fixed noise: ``None``, a real number >= 0, or a tensor (or list) of them."""
    if noise is None:
        return None
    if isinstance(noise, numbers.Real) and not isinstance(noise, bool):
        return check_real(noise, name, minimum=0.0)
    return check_positive(as_tensor(noise, name), name, strict=False)


def match_noise(noise, scores: Tensor, name: str = "noise") -> Tensor:
    """The noise as a tensor like ``scores``: a number or ``batch x M`` per-path variances."""
    noise = check_noise_value(noise, name)
    noise = as_tensor(noise, name, dtype=scores.dtype, device=scores.device)
    m = scores.shape[-2]
    if noise.dim() > 0:
        if noise.shape[-1] != m:
            raise InputDataError(
                f"Expected `{name}` as a number or `batch x {m}` per-path variances, got "
                f"{tuple(noise.shape)}."
            )
        broadcast_batch(scores.shape[:-2], noise.shape[:-1], names=("scores", name))
    return noise
