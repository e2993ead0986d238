r"""Model 2's sandwich posterior in kernel space without an ``n x n`` matrix.

With ``M`` paths, scores :math:`Z` (``M x n``), the unit-scale kernel matrix :math:`K` and
:math:`C = (K + \lambda I)^{-1}`, the sandwich covariance of :func:`bq.noise.SandwichTerms` is

.. math::
    \Sigma = s^2 G + Z^\top Q Z, \qquad Q = s^2 (C K C - 2 C) + C D C,

with :math:`D` the squared leave-one-out residuals. It is inflated by :math:`\nu / (\nu - 2)` for
its Student-t intervals and capped at the prior :math:`s^2 G` in the Loewner order
(:func:`bq.noise.cap_at_prior`). Whitened by :math:`G`, every term but :math:`s^2 G` lives in the
span of the ``M`` whitened scores, whose Gram matrix is :math:`K_0 = Z G^{-1} Z^\top =
P \Lambda P^\top`: there the capped covariance has eigenvalues :math:`e_k \le 1` (those of an
``M x M`` matrix), and outside it the inflated prior is capped back to the prior. So

.. math::
    \Sigma_{\text{capped}} = s^2 G - B B^\top, \qquad
    B = s\, Z^\top P \Lambda^{-1/2} V \operatorname{diag}(1 - e)^{1/2},

the same lazy form as the homoscedastic Model 2's, with its natural gradient and its draws
(:math:`s (g_0 - T \operatorname{diag}(1 - \sqrt{e}) T^\top G^{-1} g_0)`, :math:`g_0 \sim
\mathcal N(0, G)`, :math:`T = Z^\top P \Lambda^{-1/2} V`) in :math:`O(M n)` memory.
"""

from __future__ import annotations

import torch
from linear_operator.operators import LowRankRootLinearOperator
from torch import Tensor

from bq import _linalg
from bq._metric import Metric
from bq.pg.posterior import GradientPosterior

__all__ = ["lazy_sandwich_posterior"]


def lazy_sandwich_posterior(
    model, metric: Metric, scores: Tensor, gram: Tensor, y: Tensor, lam: Tensor, scale: Tensor
) -> GradientPosterior:
    """Model 2's sandwich posterior (``model.noise_model`` a :class:`~bq.noise.Sandwich`) from
    the unit-scale kernel matrix ``gram`` (``batch x M x M``, float64), the returns ``y``
    (``batch x M x 1``), the fitted ratio ``lam`` (``batch x 1 x 1``) and scale (``batch``)."""
    m = scores.shape[-2]
    dt = scores.dtype
    z = scores.double()
    eye = torch.eye(m, dtype=gram.dtype, device=gram.device)
    inv = torch.cholesky_inverse(_linalg.cholesky(gram + lam * eye, name="sandwich kernel matrix"))
    cy = inv @ y
    inv_diag = inv.diagonal(dim1=-2, dim2=-1)
    loo = cy / inv_diag.unsqueeze(-1)
    df = (lam[..., 0, 0] * inv_diag.sum(-1)).clamp_min(model.noise_model.min_df)
    s2 = scale[..., None, None]
    noise = loo.square().clamp_min(model.floor_noise * s2)  # batch x M x 1
    q = s2 * (inv @ gram @ inv - 2.0 * inv) + inv @ (noise * inv)
    t, shrink = _capped_directions(metric, z, q, s2, df)
    s = scale.sqrt()
    root = (t * (s[..., None, None] * shrink.sqrt().unsqueeze(-2))).to(dt)  # B, batch x n x M
    cov = metric.scaled(scale.to(dt)).linear_operator() - LowRankRootLinearOperator(root)
    keep = (1.0 - (1.0 - shrink).clamp_min(0.0).sqrt()).unsqueeze(-2)  # 1 - sqrt(e)
    sampler = _sampler(metric, t.to(dt), keep.to(dt), s.to(dt))
    prior = scale.to(dt).unsqueeze(-1) * metric.diagonal()
    df = df.to(dt)
    return GradientPosterior(
        (z.mT @ cy)[..., 0].to(dt),
        cov,
        metric,
        m,
        prior,
        sampler=sampler,
        structure=(scale.to(dt), root),
        df=float(df) if df.dim() == 0 else df,
    )


def _capped_directions(
    metric: Metric, z: Tensor, q: Tensor, s2: Tensor, df: Tensor
) -> tuple[Tensor, Tensor]:
    """``T`` (``batch x n x M``, :math:`G^{-1}`-orthonormal columns) and ``1 - e`` (``batch x M``)
    of the capped, inflated covariance relative to the prior."""
    m = z.shape[-2]
    fisher_gram = metric.gram(z.to(metric.dtype)).double()  # K0 = Z G^-1 Z^T
    evals, evecs = torch.linalg.eigh(0.5 * (fisher_gram + fisher_gram.mT))
    tol = evals.amax(-1, keepdim=True).clamp_min(0.0) * m * torch.finfo(torch.float64).eps
    kept = evals > tol  # directions the scores span (the others carry no data: weight 0)
    half = torch.where(kept, evals.clamp_min(0.0).sqrt(), 0.0)  # Lambda^1/2
    inv_half = torch.where(kept, 1.0 / half.clamp_min(torch.finfo(torch.float64).tiny), 0.0)
    r = evecs * half.unsqueeze(-2)  # R^T = P Lambda^1/2
    safe = torch.where(s2 > 0, s2, torch.ones_like(s2))  # a zero scale: the point mass (B = 0)
    eye = torch.eye(m, dtype=q.dtype, device=q.device)
    inflate = (df / (df - 2.0))[..., None, None]
    inner = inflate * (eye + r.mT @ q @ r / safe)
    e, vecs = torch.linalg.eigh(0.5 * (inner + inner.mT))
    t = z.mT @ ((evecs * inv_half.unsqueeze(-2)) @ vecs)
    return t, 1.0 - e.clamp(0.0, 1.0)


def _sampler(metric: Metric, t: Tensor, keep: Tensor, s: Tensor):
    r"""Centred draws :math:`s (g_0 - T \operatorname{diag}(1 - \sqrt e) T^\top G^{-1} g_0)`."""

    def draw(shape: torch.Size, generator: torch.Generator | None) -> Tensor:
        g0 = metric.sample_noise(shape, generator)  # shape x n
        proj = torch.einsum("...nk,...n->...k", t, metric.solve(g0.unsqueeze(-1)).squeeze(-1))
        update = torch.einsum("...nk,...k->...n", t * keep, proj)
        return s.unsqueeze(-1) * (g0 - update)

    return draw
