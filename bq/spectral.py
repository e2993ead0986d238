"""Spectral noise fits and posteriors, in weight space or kernel space.

An explicit-feature kernel :math:`\\Phi \\Phi^\\top` (``r`` features) or any kernel matrix
``K`` (``M x M``) is eigen-decomposed once; the marginal likelihood of every candidate noise on a
grid, and then the posterior of the integral at the chosen noise, cost :math:`O(k)` per output
and grid point after that (``k = r`` or ``M``). Weight space is used when ``r < M``, kernel space
otherwise; both see the same standardised data, so they fit the same noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from bq.validation import broadcast_shapes, rcond_tolerance, relative_eigenvalues


def sorted_mean(values: Tensor, dim: int) -> Tensor:
    """Mean along ``dim`` after sorting: exactly invariant to permuting the entries."""
    return values.sort(dim).values.mean(dim)


def power_of_two(values: Tensor, dim: int) -> Tensor:
    """A power of two near ``max |values|`` along ``dim`` (kept; 1 where all are 0): dividing
    by it is exact and keeps squares from overflowing."""
    top = values.abs().amax(dim, keepdim=True)
    _, exponent = torch.frexp(top)
    return torch.where(top > 0, torch.ldexp(torch.ones_like(top), exponent), 1.0)


#: near-ties of a grid search: negative log likelihoods within this fraction of the likelihood's
#: scale (``M d`` plus its largest magnitude) of the best one count as equal
TIE_RTOL = 1e-9


def rms_of_paths(values: Tensor) -> Tensor:
    """Root mean square of ``batch x M x k`` values per problem (``batch``), the same for any
    order of the ``M`` paths: each path's sum of squares is taken in its fixed column order, and
    only the ``M`` path sums are sorted (``k`` times less sorting than sorting every entry)."""
    unit = power_of_two(values.flatten(-2), -1)  # batch x 1
    per_path = (values / unit.unsqueeze(-1)).square().sum(-1)  # batch x M
    return unit.squeeze(-1) * (sorted_mean(per_path, -1) / values.shape[-1]).sqrt()


def standard_units(features: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Root mean squares of the features and of ``y`` per problem (``batch``; 1 where zero),
    the same for any order of the paths."""
    unit_phi = rms_of_paths(features)
    unit_y = rms_of_paths(y)
    one = torch.ones((), dtype=features.dtype, device=features.device)
    return torch.where(unit_phi > 0, unit_phi, one), torch.where(unit_y > 0, unit_y, one)


def near_best(neg_log_lik: Tensor, count: int, *, last: bool) -> Tensor:
    """Index of the best grid point (axis 0), ties within :data:`TIE_RTOL` of the likelihood's
    scale broken towards the first (``last=False``) or the last grid point."""
    best = neg_log_lik.amin(0, keepdim=True)
    tol = TIE_RTOL * (count + neg_log_lik.abs().amax(0, keepdim=True))
    near = (neg_log_lik <= best + tol).to(torch.int8)  # G x batch
    if last:
        return neg_log_lik.shape[0] - 1 - near.flip(0).argmax(0)
    return near.argmax(0)


@dataclass
class Spectrum:
    r"""The eigen-decomposition behind an explicit-feature or kernel-space noise fit.

    On standardised data (features :math:`\Phi_s = \Phi / u_\phi`, observations
    :math:`y_s = y / u_y`), ``eigenvalues`` are those of :math:`\Phi_s^\top \Phi_s` (``r``,
    weight space) or of :math:`K_s = K / u_\phi^2` (``M``, kernel space), zero where numerically
    zero; ``basis`` holds the eigenvectors (``V`` or ``Q``) and ``proj`` the projections of
    :math:`y_s` (:math:`V^\top \Phi_s^\top y_s` or :math:`Q^\top y_s`).
    """

    eigenvalues: Tensor  # batch x k (or broadcastable to it: a shared kernel matrix's)
    kept: Tensor  # batch x k, the numerically nonzero ones (broadcastable, as eigenvalues)
    basis: Tensor  # batch x r x k or batch x M x k (broadcastable, as eigenvalues)
    proj: Tensor  # batch x k x d
    proj2: Tensor  # batch x k: squared projections per eigenvalue (over the outputs)
    rest: Tensor  # batch: the squared norm of y_s outside the span (weight space; else 0)
    total: Tensor  # batch: the squared norm of y_s
    missing: Tensor  # batch: zero eigenvalues of the M x M kernel matrix not in `eigenvalues`
    unit_phi: Tensor  # batch
    unit_y: Tensor  # batch
    num_points: int
    num_outputs: int
    size: int  # the dimension for the relative tolerance: max(M, r)
    weight_space: bool


def feature_spectrum(features: Tensor, y: Tensor, num_features: int | None = None) -> Spectrum:
    r"""The spectrum of checked ``batch x M x r`` float64 features and ``batch x M x d`` values.

    ``num_features`` replaces ``r`` in the standardisation (the mean squared feature is
    :math:`\sum_i \|\phi_i\|^2 / (M r)`) and in the tolerance: features that approximate a
    kernel with more of them (a dictionary's Nystrom features) then fit the noise the full
    kernel would.
    """
    batch = broadcast_shapes(features.shape[:-2], y.shape[:-2])
    features = features.expand(*batch, *features.shape[-2:])
    y = y.expand(*batch, *y.shape[-2:])
    m, r, d = features.shape[-2], features.shape[-1], y.shape[-1]
    unit_phi, unit_y = standard_units(features, y)
    if num_features is not None and num_features != r:
        unit_phi = unit_phi * math.sqrt(r / num_features)
        r = max(r, int(num_features))  # for the tolerance only
    phi = features / unit_phi[..., None, None]
    ys = y / unit_y[..., None, None]
    # eigen-decomposition of the r x r Gram matrix: the squared singular values of Phi and the
    # projections of y on its left singular vectors, at a fraction of an SVD's cost
    lam, vecs = torch.linalg.eigh(phi.mT @ phi)  # batch x r
    size = max(m, r)
    kept = ~relative_eigenvalues(lam, size)[1]
    safe = torch.where(kept, lam, 1.0)
    b = vecs.mT @ (phi.mT @ ys)  # batch x r x d
    coef = torch.where(kept.unsqueeze(-1), b / safe.unsqueeze(-1), 0.0)
    resid = ys - phi @ (vecs @ coef)  # outside the span, computed directly (no cancellation)
    total = ys.square().sum((-2, -1))
    rest = resid.square().sum((-2, -1))
    rest = torch.where(rest <= rcond_tolerance(lam.dtype, size) * total, 0.0, rest)
    proj2 = torch.where(kept, b.square().sum(-1) / safe, 0.0)
    missing = (m - kept.sum(-1)).clamp_min(0).to(lam.dtype)  # zero eigenvalues of Phi Phi^T
    return Spectrum(
        torch.where(kept, lam, 0.0), kept, vecs, b, proj2, rest, total, missing,
        unit_phi, unit_y, m, d, size, True,
    )  # fmt: skip


#: the sufficient-statistics spectrum recomputes the residual directly below this fraction of y
CANCELLATION_GUARD = 1e-6


def stats_spectrum(stats: Tensor, r: int, m: int) -> Spectrum | None:
    r""":func:`feature_spectrum` from sufficient statistics, in :math:`O(r^3)` after one pass.

    ``stats`` is :math:`[\Phi \; Y]^\top [\Phi \; Y]` (``batch x (r + d) x (r + d)``, one
    matrix product over the ``m`` points); the residual of ``y`` outside the features' span is
    :math:`\|y\|^2 - b^\top \Lambda^{-1} b`. Where that difference keeps less than
    :data:`CANCELLATION_GUARD` of :math:`\|y\|^2` (cancellation), or the statistics are not
    finite (overflow), ``None`` is returned and the caller takes :func:`feature_spectrum`. The
    units are the same root mean squares, read off the traces: summed in the product's order,
    so the result is the same for any order of the points up to round-off (not bitwise).
    """
    if not bool(torch.isfinite(stats).all()):
        return None
    d = stats.shape[-1] - r
    gram, cross = stats[..., :r, :r], stats[..., :r, r:]
    yy = stats[..., r:, r:].diagonal(dim1=-2, dim2=-1)  # batch x d
    trace_phi = gram.diagonal(dim1=-2, dim2=-1).sum(-1)
    trace_y = yy.sum(-1)
    one = torch.ones((), dtype=stats.dtype, device=stats.device)
    unit_phi = torch.where(trace_phi > 0, (trace_phi / (m * r)).sqrt(), one)
    unit_y = torch.where(trace_y > 0, (trace_y / (m * d)).sqrt(), one)
    lam, vecs = torch.linalg.eigh(gram / unit_phi.square()[..., None, None])
    size = max(m, r)
    kept = ~relative_eigenvalues(lam, size)[1]
    safe = torch.where(kept, lam, 1.0)
    b = vecs.mT @ (cross / (unit_phi * unit_y)[..., None, None])  # batch x r x d
    total = trace_y / unit_y.square()
    proj2 = torch.where(kept, b.square().sum(-1) / safe, 0.0)
    rest = total - proj2.sum(-1)
    if bool((rest < CANCELLATION_GUARD * total).any()):
        return None
    missing = (m - kept.sum(-1)).clamp_min(0).to(lam.dtype)
    return Spectrum(
        torch.where(kept, lam, 0.0), kept, vecs, b, proj2, rest, total, missing,
        unit_phi, unit_y, m, d, size, True,
    )  # fmt: skip


def gram_spectrum(gram: Tensor, y: Tensor, num_features: int | None = None) -> Spectrum:
    """The spectrum of a ``batch x M x M`` kernel matrix (kernel space: one eigen-decomposition).

    The standardisation matches :func:`feature_spectrum` for a kernel with ``num_features``
    explicit features (the mean squared feature is ``mean(diag K) / r``), so both spaces fit the
    same ratio; without ``num_features``, ``r = M``. A kernel matrix shared by several problems
    (a batch dimension of size 1 against ``y``'s) is decomposed once: the spectrum's
    ``eigenvalues``, ``kept`` and ``basis`` then keep ``gram``'s batch shape and broadcast.
    """
    batch = broadcast_shapes(gram.shape[:-2], y.shape[:-2])
    y = y.expand(*batch, *y.shape[-2:])
    m, d = y.shape[-2], y.shape[-1]
    r = m if num_features is None else int(num_features)
    # A matrix that several problems share (Model 1's components) is decomposed once: its
    # eigenvalues and eigenvectors keep the matrix's batch shape and broadcast against the rest.
    unit_phi = gram_unit(gram, r)
    lam, vecs = torch.linalg.eigh(gram / unit_phi.square()[..., None, None])  # ... x M
    unit_phi = unit_phi.expand(batch)
    unit_y = standard_units(y, y)[1]
    ys = y / unit_y[..., None, None]
    size = max(m, r)
    kept = ~relative_eigenvalues(lam, size)[1]
    b = torch.einsum("...ji,...jd->...id", vecs, ys)  # batch x M x d (one product when shared)
    total = ys.square().sum((-2, -1))
    b2 = b.square().sum(-1)
    proj2 = torch.where(kept, b2, 0.0)
    rest = torch.where(kept, 0.0, b2).sum(-1)
    rest = torch.where(rest <= rcond_tolerance(lam.dtype, size) * total, 0.0, rest)
    zero = torch.zeros_like(total)
    return Spectrum(
        torch.where(kept, lam, 0.0), kept, vecs, b, proj2, rest, total, zero,
        unit_phi, unit_y, m, d, size, False,
    )  # fmt: skip


def fit_spectrum(
    spec: Spectrum, ratios: Tensor | None, *, evidence: bool = False
) -> tuple[Tensor, ...]:
    """The grid search of :func:`fit_feature_scale_and_noise` on a spectrum: ``(rho, scale)`` in
    the user's units and the standardised ratio; with ``evidence=True`` also the negative log
    marginal likelihood at the fit (``batch``, in the units of the data the spectrum was built
    from, up to the constant :math:`\\frac{Md}{2}(1 + \\log 2\\pi)`), maximised over the
    grid of ratios: it compares fits of reweighted observations whose reweighting has a zero
    log-Jacobian."""
    lam = spec.eigenvalues
    if ratios is None:
        ratios = torch.logspace(-8, 4, 61, dtype=lam.dtype, device=lam.device)
    grid = ratios.to(lam).sort().values
    m, d = spec.num_points, spec.num_outputs
    rho = grid.reshape(-1, *([1] * lam.dim()))  # G x 1 ... x 1
    denom = lam.unsqueeze(0) + rho  # G x batch x k
    quad = (spec.proj2 / denom).sum(-1) + spec.rest / rho[..., 0]  # G x batch
    if spec.weight_space:  # the M - r eigenvalues of Phi Phi^T not in the spectrum are zero
        log_det = (
            torch.where(spec.kept, denom.log(), 0.0).sum(-1) + spec.missing * rho[..., 0].log()
        )
    else:  # the numerically zero eigenvalues of K count as zero
        log_det = denom.log().sum(-1)
    zero_y = spec.total == 0
    scale = quad / (m * d)
    safe_scale = torch.where(zero_y, 1.0, scale)
    neg_log_lik = 0.5 * (m * d * safe_scale.log() + d * log_det)
    best = near_best(neg_log_lik, m * d, last=False)  # batch
    best = torch.where(zero_y, 0, best)
    fitted = torch.where(zero_y, 0.0, scale.gather(0, best.unsqueeze(0))[0])
    ratio = grid[best]
    unit_phi, unit_y = spec.unit_phi, spec.unit_y
    rho, scale = ratio * unit_phi.square(), fitted * (unit_y / unit_phi).square()
    if not evidence:
        return rho, scale, ratio
    # the standardisation y_s = y / u_y adds M d log u_y to the likelihood of y
    best_nll = neg_log_lik.gather(0, best.unsqueeze(0))[0] + m * d * unit_y.log()
    return rho, scale, ratio, best_nll


def gram_unit(gram: Tensor, r: int) -> Tensor:
    """Root mean square feature of a kernel with ``r`` features, from ``diag K`` (``batch``; 1
    where zero), as :func:`standard_units` computes it from the features."""
    diag = gram.diagonal(dim1=-2, dim2=-1).clamp_min(0.0)
    unit = power_of_two(diag, -1).squeeze(-1)
    mean_sq = unit * sorted_mean(diag / unit.unsqueeze(-1), -1) / r
    return torch.where(mean_sq > 0, mean_sq.sqrt(), 1.0)


def spectral_posterior(spec: Spectrum, ratio: Tensor, embedding: Tensor) -> tuple[Tensor, Tensor]:
    r"""The integral's posterior under the unit-scale prior at the standardised noise ``ratio``.

    Args:
        spec: from :func:`feature_spectrum` or :func:`gram_spectrum`.
        ratio: ``batch`` standardised noise :math:`\rho / u_\phi^2` (from :func:`fit_spectrum`).
        embedding: the feature mean ``a`` (``batch x r x m``, weight space) or the kernel mean
            ``Z`` (``batch x M x m``, kernel space).

    Returns:
        ``(mean, part)``: the mean (``batch x d x m``) and, in weight space, the covariance
        :math:`a^\top (I + \Phi^\top \Phi / \rho)^{-1} a` (``batch x m x m``); in kernel space the
        root ``B`` (``batch x M x m``) of the covariance :math:`Z_0 - B^\top B`.
    """
    lam = spec.eigenvalues
    factor = 1.0 / (lam + ratio.unsqueeze(-1))  # batch x k
    projected = spec.basis.mT @ embedding.to(lam)  # batch x k x m
    unit_phi, unit_y = spec.unit_phi[..., None, None], spec.unit_y[..., None, None]
    weighted = projected * factor.unsqueeze(-1)
    if spec.weight_space:
        mean = (spec.proj.mT @ weighted) * (unit_y / unit_phi)  # batch x d x m
        cov = projected.mT @ (weighted * ratio[..., None, None])
        return mean, cov
    mean = (spec.proj.mT @ weighted) * (unit_y / unit_phi.square())
    root = projected * (factor.sqrt().unsqueeze(-1) / unit_phi)
    return mean, root


#: per-output matrices are decomposed this many entries at a time (``d' M^2`` in all)
CHUNK_ENTRIES = 2**25  # also bq.solve's


def gram_scale(
    gram: Tensor, y: Tensor, noise: Tensor, num_features: int, scales: Tensor | None = None
) -> Tensor:
    r"""Kernel-space twin of :func:`bq.fit_feature_scale`: the output scale :math:`s^2` of a
    kernel with ``num_features`` features under the known noise, from its ``M x M`` matrix.

    Per noise column ``j`` the eigenvalues of :math:`D_j^{-1/2} K D_j^{-1/2}` are those of the
    weight-space precision :math:`\Phi^\top D_j^{-1} \Phi`, and the squared projections
    :math:`b_k^2 = \mu_k (q_k^\top D_j^{-1/2} y)^2`, so both spaces give the same likelihood.
    Columns are decomposed a few at a time (:data:`CHUNK_ENTRIES`).

    Args:
        gram: ``batch x M x M`` checked kernel matrix (float64).
        y: ``batch x M x d`` observations.
        noise: ``batch x d' x M`` positive variances (``d'`` is 1 or ``d``).
        num_features: ``r`` of the kernel (for the standardisation and the tolerance).
        scales: the grid, as for :func:`bq.fit_feature_scale`.

    Returns:
        ``batch`` fitted scales.
    """
    if scales is None:
        scales = torch.logspace(-6, 10, 81, dtype=gram.dtype, device=gram.device)
    grid = scales.to(gram).sort().values
    batch = broadcast_shapes(gram.shape[:-2], y.shape[:-2], noise.shape[:-2])
    gram = gram.expand(*batch, *gram.shape[-2:])
    y = y.expand(*batch, *y.shape[-2:])
    noise = noise.expand(*batch, *noise.shape[-2:])
    m, d, cols = y.shape[-2], y.shape[-1], noise.shape[-2]
    unit_phi = gram_unit(gram, num_features)
    unit_y = standard_units(y, y)[1]
    zero_y = y.eq(0).all(-1).all(-1)
    unit_y = torch.where(zero_y, rms_of_paths(noise.sqrt().mT), unit_y)
    yt = (y / unit_y[..., None, None]).mT  # batch x d x M
    inv_sqrt = unit_y[..., None, None] / noise.sqrt()  # batch x d' x M
    ks = gram / unit_phi.square()[..., None, None]
    s = grid.reshape(-1, *([1] * (len(batch) + 2)))  # G x 1 ... x 1 (batch, column, path)
    neg_log_lik = torch.zeros((grid.numel(), *batch), dtype=gram.dtype, device=gram.device)
    step = cols if cols == 1 else max(1, CHUNK_ENTRIES // (m * m))
    for start in range(0, cols, step):
        width = min(step, cols - start)
        w = inv_sqrt.narrow(-2, start, width)  # batch x c x M
        mu, q = torch.linalg.eigh(w.unsqueeze(-1) * ks.unsqueeze(-3) * w.unsqueeze(-2))
        mu = torch.where(relative_eigenvalues(mu, max(m, num_features))[1], 0.0, mu)
        outs = yt if cols == 1 else yt.narrow(-2, start, width)  # batch x d_c x M
        wy = (w * outs).unsqueeze(-1)  # batch x d_c x M x 1
        b2 = mu * (q.mT @ wy).squeeze(-1).square()  # batch x d_c x M
        base = wy.square().sum((-2, -1))  # batch x d_c
        log_det = torch.log1p(s * mu).sum(-1)  # G x batch x c
        quad = base - s[..., 0] * (b2 / (1 + s * mu)).sum(-1)  # G x batch x d_c
        neg_log_lik += 0.5 * (log_det.expand_as(quad) + quad).sum(-1)
    best = near_best(neg_log_lik, m * d, last=True)
    return grid[best] * (unit_y / unit_phi).square()


@dataclass(frozen=True)
class SpectralFit:
    r"""The homoscedastic noise fitted on a spectrum and the unit-scale posterior at it.

    Attributes:
        rho: ``batch`` fitted noise in the user's units, at least the floor.
        scale: ``batch`` fitted output scale :math:`s^2`.
        ratio: ``batch`` standardised noise :math:`\rho / u_\phi^2`.
        mean: ``batch x d x m`` posterior mean (unit-scale prior).
        part: the weight-space covariance or the kernel-space root (:func:`spectral_posterior`).
        neg_log_likelihood: ``batch`` negative log marginal likelihood at the fit (with
            ``evidence=True``), else ``None``.
    """

    rho: Tensor
    scale: Tensor
    ratio: Tensor
    mean: Tensor
    part: Tensor
    neg_log_likelihood: Tensor | None = None


def fit_posterior(
    spec: Spectrum, embedding: Tensor, floor: float, *, evidence: bool = False
) -> SpectralFit:
    """:func:`fit_spectrum` on the default grid, the noise raised to ``floor``, then
    :func:`spectral_posterior` at it: the fitted-noise solve of Models 1 and 2 in one call."""
    fit = fit_spectrum(spec, None, evidence=evidence)
    rho = fit[0].clamp_min(floor)
    ratio = rho / spec.unit_phi.square()
    mean, part = spectral_posterior(spec, ratio, embedding)
    return SpectralFit(rho, fit[1], ratio, mean, part, fit[3] if evidence else None)
