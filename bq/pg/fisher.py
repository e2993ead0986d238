"""Estimates of the Fisher information of the path law from sampled paths (journal 4.3)."""

from __future__ import annotations

import math

import torch
from linear_operator.operators import (
    DiagLinearOperator,
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
)
from torch import Tensor

from bq.exceptions import InputDataError
from bq.pg._checks import check_fisher, check_scores, match_fisher
from bq.validation import as_tensor, check_finite, check_real


def empirical_fisher(scores: Tensor, *, checked: bool = False) -> Tensor:
    """:math:`\\hat G = \\frac1M \\sum_i u_i u_i^\\top` for ``batch x M x n`` path scores.

    It is singular unless there are more distinct paths than parameters; for ``n >= M`` use
    :func:`damped_empirical_fisher`. ``checked=True`` skips the checks of ``scores``.
    """
    scores = scores if checked else check_scores(scores)
    return scores.mT @ scores / scores.shape[-2]


def damped_empirical_fisher(scores: Tensor, damping: float) -> LowRankRootAddedDiagLinearOperator:
    r""":math:`\hat G = U^\top U / M + \lambda I` as a low-rank-plus-diagonal operator.

    Positive definite for any number of paths. Its solves go through the Woodbury identity with
    one ``M x M`` factorisation, so a Fisher kernel on it costs :math:`O(M^2 n)` and the ``n x n``
    matrix is never formed: give it as ``fisher=`` to :class:`~bq.pg.Model1`,
    :class:`~bq.pg.Model2` or :class:`~bq.pg.MonteCarlo`.

    Args:
        scores: ``batch x M x n`` path scores.
        damping: :math:`\lambda > 0`, in the units of :math:`G` (a fraction of its mean
            diagonal :math:`\mathrm{tr}(U^\top U) / (M n)` is a natural choice).

    Example:
        >>> import torch
        >>> u = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, 1.0]], dtype=torch.float64)
        >>> g = damped_empirical_fisher(u, 0.1)
        >>> torch.allclose(g.to_dense(), u.T @ u / 2 + 0.1 * torch.eye(3, dtype=torch.float64))
        True
    """
    scores = check_scores(scores)
    damping = check_real(damping, "damping", minimum=0.0, strict=True)
    root = scores.mT / math.sqrt(scores.shape[-2])  # batch x n x M
    diag = torch.full(root.shape[:-1], damping, dtype=scores.dtype, device=scores.device)
    return LowRankRootAddedDiagLinearOperator(
        LowRankRootLinearOperator(root), DiagLinearOperator(diag)
    )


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
        ).to_dense()
    for i in range(m):
        u = scores[..., i, :].unsqueeze(-1)  # batch x n x 1
        z = step_sizes[i]
        hu = inv @ u
        denom = (1 - z) + z * (u.mT @ hu)
        inv = (inv - z * (hu @ hu.mT) / denom) / (1 - z)
    return 0.5 * (inv + inv.mT)


def damped_step_fisher(steps, damping: float = 1e-3, discount: float = 1.0):
    r"""The damped empirical Fisher information of per-step scores, ``batch x n x n``.

    .. math::
        \hat G = \frac1M \sum_i \sum_t \gamma^t u_{it} u_{it}^\top + \lambda I, \qquad
        \lambda = \mathrm{damping} \cdot \mathrm{tr}(\hat G_0) / n,

    over the steps that happened of a :class:`~bq.pg.StepBatch` (with :math:`\gamma = 1` the
    path law's Fisher information in expectation; with :math:`\gamma < 1` the discounted
    occupancy's, journal Algorithm 3). A low-rank-plus-diagonal operator (root ``n x`` the most
    steps of a batch entry, padded with zero columns) when the steps are fewer than the
    parameters, a dense matrix otherwise (its Woodbury solves would cost more than the ``n x n``
    factorisation).

    Raises:
        InputDataError: ``damping`` is not positive, or a batch entry's scores are all zero.
    """
    damping = check_real(damping, "damping", minimum=0.0, strict=True)
    weights = steps.weights * steps.discounts(discount)
    flat = (steps.scores * weights.sqrt().unsqueeze(-1)).flatten(-3, -2)  # batch x (M T) x n
    m, n = steps.num_paths, steps.num_parameters
    trace = flat.square().sum((-2, -1)) / m
    if not bool((trace > 0).all()):
        raise InputDataError(
            "The per-step `scores` are all zero (or underflow): their empirical Fisher "
            "information is zero (give the Fisher information, or steps where the policy "
            "depends on its parameters)."
        )
    lam = damping * trace / n
    if steps.mask is not None:  # the steps that happened only: padding rows moved to the end
        rows = steps.mask.flatten(-2, -1)
        width = int(rows.sum(-1).max())
        order = torch.argsort((~rows).to(torch.int8), dim=-1, stable=True)[..., :width]
        flat = flat.gather(-2, order.unsqueeze(-1).expand(*order.shape, n))
    if flat.shape[-2] < n:
        root = flat.mT / math.sqrt(m)
        diag = lam.unsqueeze(-1).expand(*root.shape[:-1]).clone()
        return LowRankRootAddedDiagLinearOperator(
            LowRankRootLinearOperator(root), DiagLinearOperator(diag)
        )
    eye = torch.eye(n, dtype=flat.dtype, device=flat.device)
    return flat.mT @ flat / m + lam[..., None, None] * eye
