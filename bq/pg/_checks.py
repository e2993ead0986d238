"""Argument checks of the policy-gradient estimators.

Every check runs before any work is done and raises :class:`~bq.exceptions.InputDataError`
naming the argument.
"""

from __future__ import annotations

import numbers

from torch import Tensor

from bq._metric import Metric, as_metric, check_metric
from bq.exceptions import InputDataError
from bq.sparsify import check_threshold
from bq.validation import (
    as_tensor,
    broadcast_batch,
    check_finite,
    check_positive,
    check_real,
)


def check_scores(scores, *, finite: bool = True) -> Tensor:
    """Validate ``batch x M x n`` scores: finite, at least one path and one parameter."""
    scores = as_tensor(scores, "scores")
    if finite:
        check_finite(scores, "scores")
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


def check_paths(scores, returns, *, finite: bool = True) -> tuple[Tensor, Tensor]:
    """Validate ``batch x M x n`` scores and ``batch x M`` returns; broadcast their batches.

    With ``finite=False`` the (full-size) finiteness test is left to the caller, which checks
    its small results instead and calls this again to name the culprit.
    """
    scores = check_scores(scores, finite=finite)
    returns = as_tensor(returns, "returns", like=scores)
    if finite:
        check_finite(returns, "returns")
    if returns.dim() < 1 or returns.shape[-1:] != scores.shape[-2:-1]:
        raise InputDataError(
            f"Expected `returns` of shape `batch x {scores.shape[-2]}` to match `scores` "
            f"{tuple(scores.shape)}, got {tuple(returns.shape)}."
        )
    batch = broadcast_batch(scores.shape[:-2], returns.shape[:-1], names=("scores", "returns"))
    return scores.expand(*batch, *scores.shape[-2:]), returns.expand(*batch, returns.shape[-1])


def check_fisher(fisher, name: str = "fisher", *, like: Tensor | None = None) -> Metric:
    """A ``batch x n x n`` symmetric positive definite Fisher information (a tensor or a
    ``linear_operator`` operator; relative singularity test), as a :class:`~bq._metric.Metric`."""
    return as_metric(fisher, name, like=like)


def match_fisher(fisher: Metric, scores: Tensor, name: str = "fisher") -> Metric:
    """Check that ``fisher`` fits ``scores``: ``n x n`` and batch shapes that broadcast."""
    n = scores.shape[-1]
    if fisher.n != n:
        raise InputDataError(
            f"Expected a {n} x {n} `{name}` for scores with n = {n}, got {tuple(fisher.shape)}."
        )
    broadcast_batch(scores.shape[:-2], fisher.batch_shape, names=("scores", name))
    converted = fisher.to(dtype=scores.dtype, device=scores.device)
    if converted is not fisher and scores.dtype != fisher.dtype:
        converted = check_metric(converted, name)  # singular in the scores' precision?
    return converted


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


def check_sparsify(sparsify) -> float | None:
    """An ALD threshold in ``[0, 1)`` (relative to each sample's prior variance), or ``None``."""
    return None if sparsify is None else check_threshold(sparsify, "sparsify")
