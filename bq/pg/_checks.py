"""Argument checks of the policy-gradient estimators."""

from __future__ import annotations

from torch import Tensor

from bq._validation import as_tensor, check_finite
from bq.exceptions import InputDataError


def check_scores(scores) -> Tensor:
    scores = check_finite(as_tensor(scores, "scores"), "scores")
    if scores.dim() < 2:
        raise InputDataError(
            f"Expected `scores` of shape `batch x M x n`, got {tuple(scores.shape)}."
        )
    if scores.shape[-2] == 0:
        raise InputDataError("`scores` is an empty sample (M = 0); give at least one path.")
    return scores


def check_paths(scores, returns) -> tuple[Tensor, Tensor]:
    """Validate ``batch x M x n`` scores and ``batch x M`` returns."""
    scores = check_scores(scores)
    returns = check_finite(
        as_tensor(returns, "returns", dtype=scores.dtype, device=scores.device), "returns"
    )
    if returns.shape[-1:] != scores.shape[-2:-1] or returns.dim() < 1:
        raise InputDataError(
            f"Expected `returns` of shape `batch x {scores.shape[-2]}` to match `scores` "
            f"{tuple(scores.shape)}, got {tuple(returns.shape)}."
        )
    return scores, returns
