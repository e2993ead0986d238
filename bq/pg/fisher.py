"""Estimates of the Fisher information of the path law from sampled paths (journal 4.3)."""

from __future__ import annotations

import torch
from torch import Tensor

from bq._validation import as_tensor, check_finite
from bq.exceptions import InputDataError
from bq.pg._checks import check_fisher, check_scores, match_fisher


def empirical_fisher(scores: Tensor) -> Tensor:
    """:math:`\\hat G = \\frac1M \\sum_i u_i u_i^\\top` for ``batch x M x n`` path scores."""
    scores = check_scores(scores)
    return scores.mT @ scores / scores.shape[-2]


def stepwise_fisher(step_scores: Tensor) -> Tensor:
    """:math:`\\hat G = \\frac1M \\sum_i \\sum_t u_{it} u_{it}^\\top` from per-step scores.

    ``step_scores`` has shape ``batch x M x T x n``.

    The cross terms :math:`u_{it} u_{is}^\\top` (:math:`s \\ne t`) of :math:`u_i u_i^\\top` have
    zero mean, so dropping them leaves an unbiased estimate of lower variance.
    """
    step_scores = check_finite(as_tensor(step_scores, "step_scores"), "step_scores")
    if step_scores.dim() < 3 or 0 in step_scores.shape[-3:]:
        raise InputDataError(
            "Expected `step_scores` of shape `batch x M x T x n` with M, T, n >= 1, got "
            f"{tuple(step_scores.shape)}."
        )
    flat = step_scores.flatten(-3, -2)  # batch x (M T) x n
    return flat.mT @ flat / step_scores.shape[-3]


def sherman_morrison_inverse(
    scores: Tensor,
    step_sizes: Tensor | None = None,
    initial_inverse: Tensor | None = None,
) -> Tensor:
    r"""Recursive estimate of :math:`G^{-1}` by the Sherman-Morrison lemma (journal 4.3).

    With :math:`\hat G_{i+1} = (1 - \zeta_i) \hat G_i + \zeta_i u_i u_i^\top`:

    .. math::
        \hat G^{-1}_{i+1} = \frac{1}{1 - \zeta_i}\left[\hat G^{-1}_i - \frac{\zeta_i \hat G^{-1}_i
        u_i (\hat G^{-1}_i u_i)^\top}{1 - \zeta_i + \zeta_i u_i^\top \hat G^{-1}_i u_i}\right].

    Args:
        scores: ``batch x M x n`` path scores, consumed in order.
        step_sizes: ``M`` step sizes :math:`\zeta_i` in (0, 1); by default ``1 / (i + 2)``, which
            with ``initial_inverse = I`` averages the identity and the outer products.
        initial_inverse: ``batch x n x n`` starting :math:`\hat G^{-1}_0` (identity by default).

    Returns:
        ``batch x n x n`` estimate of :math:`G^{-1}`.
    """
    scores = check_scores(scores)
    m, n = scores.shape[-2:]
    if step_sizes is None:
        step_sizes = 1.0 / torch.arange(2, m + 2, dtype=scores.dtype, device=scores.device)
    step_sizes = as_tensor(step_sizes, "step_sizes", like=scores)
    if step_sizes.shape != (m,):
        raise InputDataError(
            f"Expected {m} `step_sizes` (one per path), got shape {tuple(step_sizes.shape)}."
        )
    if not ((step_sizes > 0) & (step_sizes < 1)).all():  # rejects NaN too
        raise InputDataError(f"Expected `step_sizes` in (0, 1), got {step_sizes.tolist()}.")
    if initial_inverse is None:
        inv = torch.eye(n, dtype=scores.dtype, device=scores.device).expand(
            *scores.shape[:-2], n, n
        )
    else:
        inv = match_fisher(
            check_fisher(initial_inverse, "initial_inverse", like=scores),
            scores,
            "initial_inverse",
        )
    for i in range(m):
        u = scores[..., i, :].unsqueeze(-1)  # batch x n x 1
        z = step_sizes[i]
        hu = inv @ u
        denom = (1 - z) + z * (u.mT @ hu)
        inv = (inv - z * (hu @ hu.mT) / denom) / (1 - z)
    return 0.5 * (inv + inv.mT)
