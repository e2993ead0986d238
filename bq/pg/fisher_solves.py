r"""The posterior of a Fisher-kernel model (Models 1 and 2) under each noise model.

A model (:class:`bq.pg.Model1`, :class:`bq.pg.Model2`) describes a BQ problem: its kernel and
measure (``model.kernel(metric)``, ``model.measure(metric)``), the observed values
(``model.values(scores, returns)``), the kernel's features or its ``M x M`` matrix
(``model.features``, ``model.gram``) and how the integral's pieces become a
:class:`~bq.pg.GradientPosterior` (``model.assemble``). The functions here are the solves that
every such description shares, one per noise model of :mod:`bq.noise`, on the solve layer
(:mod:`bq.solve`, :mod:`bq.spectral`):

* :func:`homoscedastic_posterior`: a fitted, fixed or known reward noise, in weight space when
  the kernel has fewer features than paths, else in kernel space;
* :func:`statistics_posterior`: the same from sufficient statistics, for large samples;
* :func:`heteroscedastic_posterior`: per-path noise growing with the kernel's prior variance;
* :func:`sandwich_posterior`: the homoscedastic mean with a leave-one-out sandwich variance;
* :func:`sparse_posterior` and :func:`dictionary_root_posterior`: Algorithm 1 with an ALD
  dictionary (a Nystrom kernel on the kept paths).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from linear_operator.operators import DiagLinearOperator, LowRankRootLinearOperator
from torch import Tensor

from bq._metric import Metric, metric_at
from bq.embeddings.nystrom import NystromEmbedding
from bq.exceptions import InputDataError
from bq.fitting import fit_feature_scale
from bq.kernels.nystrom import NystromKernel
from bq.noise import cap_at_prior, sandwich_eigen_space, sandwich_weight_space
from bq.pg._checks import match_noise
from bq.pg.lazy_sandwich import lazy_sandwich_posterior
from bq.pg.posterior import GradientPosterior
from bq.solve import (
    STATISTICS_CHUNK,
    accumulate_statistics,
    kernel_space,
    statistics_solve,
    weight_space,
)
from bq.sparsify import ald_dictionary
from bq.spectral import (
    feature_spectrum,
    fit_posterior,
    fit_spectrum,
    gram_scale,
    gram_spectrum,
    gram_unit,
    stats_spectrum,
)
from bq.validation import broadcast_shapes

__all__ = [
    "SolvePieces",
    "dictionary_root_posterior",
    "heteroscedastic_components",
    "heteroscedastic_posterior",
    "homoscedastic_posterior",
    "mixture_posterior",
    "root_posterior",
    "sandwich_posterior",
    "sparse_posterior",
    "statistics",
    "statistics_posterior",
]


@dataclass(frozen=True)
class SolvePieces:
    """What a model's :meth:`assemble` needs besides the integral's mean and covariance part.

    Attributes:
        weight_space: whether the part is a weight-space covariance (else a kernel-space root).
        noise: the noise on the kernel matrix's diagonal, ``batch x d' x M`` (``d'`` is 1 when
            the outputs share it), in the unit-scale prior's units.
        solver: :math:`v \\mapsto (K + \\Sigma)^{-1} v` in kernel space (for Model 2's draws by
            Matheron's rule), else ``None``.
        dictionary_mean: a dictionary's feature mean ``a`` (the exact prior variance's gap is
            :math:`Z_0 - a^\\top a`), else ``None``.
    """

    weight_space: bool
    noise: Tensor
    solver: Callable[[Tensor], Tensor] | None
    dictionary_mean: Tensor | None


#: the heteroscedastic profile's floor, relative to its mean over the sample
PROFILE_FLOOR = 1e-2


def statistics_posterior(model, scores, returns, metric, noise) -> GradientPosterior | None:
    """Weight space from sufficient statistics: the features and the values are written once
    as rows of one ``(r + d) x M`` buffer and reduced by one matrix product, so large samples
    cost a few passes over the scores. ``None`` where the statistics overflow or the fitted
    residual cancels (then :func:`homoscedastic_posterior` takes the direct route). Not under
    autograd: the buffer is written in place."""
    m, n = scores.shape[-2:]
    r = model.num_features(n)
    a = model.feature_mean(metric)
    if scores.dtype != torch.float64:
        a = a.double()
    weights = None if noise is None or noise.dim() == 0 else noise.double().rsqrt()
    stats = statistics(model, scores, returns, metric, weights)
    if noise is None:  # fitted scale and ratio
        spec = stats_spectrum(model.unscale(stats, n), r, m)
        if spec is None:
            return None
        fit = fit_posterior(spec, a, model.floor_noise)
        rho, scale, mean, cov = fit.rho, fit.scale, fit.mean, fit.part.unsqueeze(-3)
        extra = SolvePieces(True, rho[..., None, None].expand(*rho.shape, 1, m), None, None)
    else:  # a fixed noise shared by the outputs: I + Phi^T D^-1 Phi
        if noise.dim() == 0:
            stats = stats / noise.double()
        stats = model.unscale(stats, n)
        if not bool(torch.isfinite(stats).all()):
            return None
        solution = statistics_solve(stats, a, r)
        mean, cov = solution.mean, solution.covariance.unsqueeze(-3)
        scale = torch.ones(mean.shape[:-2], dtype=mean.dtype, device=mean.device)
        diag = noise.unsqueeze(-2) if noise.dim() > 0 else noise.reshape(1, 1).expand(1, m)
        extra = SolvePieces(True, diag, None, None)
    dt = scores.dtype
    mean, cov, scale = mean.to(dt), cov.to(dt), scale.to(dt)
    return model.assemble(mean, cov, scale, metric, scores, extra)


def statistics(model, scores, returns, metric, weights) -> Tensor:
    """:math:`[\\Phi\\; Y]^\\top W [\\Phi\\; Y]` (float64, ``batch x (r + d) x (r + d)``) of the
    model's rows (:func:`bq.solve.accumulate_statistics`, :data:`STATISTICS_CHUNK` paths at a
    time); ``weights`` are per-path ``D^-1/2`` or ``None``."""

    def rows(start: int, stop: int) -> Tensor:
        return model.rows(scores[..., start:stop, :], returns[..., start:stop], metric)

    return accumulate_statistics(rows, scores.shape[-2], weights, STATISTICS_CHUNK)


def heteroscedastic_posterior(model, scores, values, metric) -> GradientPosterior:
    """The fitted heteroscedastic model: one spectral fit per profile exponent, averaged with
    the marginal likelihoods as weights; each with the output scale integrated out."""
    m, n = scores.shape[-2:]
    d = values.shape[-1]
    if m <= 2:
        raise InputDataError(
            f"A heteroscedastic estimator needs at least 3 paths to integrate its output "
            f"scale out (a Student-t with nu = M degrees of freedom has a variance for "
            f"nu > 2); `scores` has {m}."
        )
    r = model.num_features(n)
    weight = r < m
    dt = values.dtype
    ys = values.double()
    if weight:
        phi, a = model.features(scores, metric)
        phi, a = phi.double(), a.double()
        prior = phi.square().sum(-1)  # k(xi_i, xi_i) = |phi_i|^2
    else:
        gram, z = model.gram(scores, metric)
        gram, z = gram.double(), z.double()
        prior = gram.diagonal(dim1=-2, dim2=-1)
    # the profile, geometric mean 1 (then its log-determinant is 0 in the likelihood); a
    # floor keeps paths of (near) zero prior variance, e.g. zero scores under the papers'
    # kernel, from being fitted as noise-free
    floor = PROFILE_FLOOR * prior.mean(-1, keepdim=True).clamp_min(1e-300)
    prior = torch.maximum(prior, floor)
    log_profile = prior.log()
    log_profile = log_profile - log_profile.mean(-1, keepdim=True)
    if model.per_output:  # Model 1: each component its own scale, ratio and weights
        return heteroscedastic_components(model, ys, log_profile, metric, m, n, r, weight,
                                                phi if weight else gram,
                                                a if weight else z, dt)  # fmt: skip
    df = m * d
    inflate = df / (df - 2.0)  # the t's covariance from its scale
    posts, nlls = [], []
    for gamma in model.noise_model.exponents:
        h = (gamma * log_profile).exp()  # batch x M
        root = h.rsqrt()
        yw = ys * root.unsqueeze(-1)
        if weight:
            spec = feature_spectrum(phi * root.unsqueeze(-1), yw)
            embedding = a
        else:
            spec = gram_spectrum(gram * root.unsqueeze(-1) * root.unsqueeze(-2), yw, r)
            embedding = z * root.unsqueeze(-1)
        fit = fit_posterior(spec, embedding, model.floor_noise, evidence=True)
        mean, part, scale, nll = fit.mean, fit.part, fit.scale, fit.neg_log_likelihood
        noise_cols = (fit.rho.unsqueeze(-1) * h).unsqueeze(-2).to(dt)  # batch x 1 x M
        solve = None if weight else _weighted_solve(_spectral_solve(spec, fit.ratio), root)
        extra = SolvePieces(weight, noise_cols, solve, None)
        mean, part, scale = mean.to(dt), part.to(dt).unsqueeze(-3), (scale * inflate).to(dt)
        posts.append(model.assemble(mean, part, scale, metric, scores, extra))
        nlls.append(nll)
    weights = torch.softmax(-torch.stack(nlls), 0).to(dt)  # G x batch
    return mixture_posterior(posts, weights, metric, m, df)


def heteroscedastic_components(
    model, ys, log_profile, metric, m, n, r, weight, basis, embedding, dt
) -> GradientPosterior:
    """:func:`heteroscedastic_posterior` with every output fitted on its own (the outputs become a
    batch dimension): for Model 1, whose components have noise of different sizes, a shared
    scale and ratio would over-cover one component and under-cover another. Each output's
    posterior is a mixture of Student-t's with ``nu = M``; the covariance is diagonal."""
    yb = ys.mT.unsqueeze(-1)  # batch x d x M x 1
    z0 = model.prior_variance_unit(n)
    inflate = m / (m - 2.0)
    means, variances, scales, nlls = [], [], [], []
    for gamma in model.noise_model.exponents:
        root = (-0.5 * gamma * log_profile).exp().unsqueeze(-2)  # batch x 1 x M
        yw = yb * root.unsqueeze(-1)
        if weight:
            phi = basis.unsqueeze(-3) * root.unsqueeze(-1)  # batch x 1 x M x r
            spec = feature_spectrum(phi, yw)
            # a batched feature mean gets the outputs' axis (batch x 1 x r x 1)
            emb = embedding if embedding.dim() == 2 else embedding.unsqueeze(-3)
        else:
            gram = (basis * root.mT * root).unsqueeze(-3)  # batch x 1 x M x M
            spec = gram_spectrum(gram, yw, r)
            emb = embedding.unsqueeze(-3) * root.unsqueeze(-1)
        fit = fit_posterior(spec, emb, model.floor_noise, evidence=True)  # batch x d
        mean, part, scale, nll = fit.mean, fit.part, fit.scale, fit.neg_log_likelihood
        unit = part[..., 0, 0] if weight else z0 - part.square().sum((-2, -1))
        means.append(mean[..., 0, 0])
        variances.append(unit.clamp_min(0.0) * scale * inflate)
        scales.append(scale * inflate)
        nlls.append(nll)
    w = torch.softmax(-torch.stack(nlls), 0)  # G x batch x d
    means, variances = torch.stack(means), torch.stack(variances)
    mean = (w * means).sum(0)
    var = (w * (variances + (means - mean).square())).sum(0)
    prior = (w * torch.stack(scales)).sum(0) * z0
    return GradientPosterior(
        mean.to(dt), DiagLinearOperator(var.to(dt)), metric, m, prior.to(dt), df=float(m)
    )


def sandwich_posterior(model, scores, values, metric, weight=None) -> GradientPosterior:
    r"""The GP's posterior mean with the sandwich covariance (``noise_model="sandwich"``).

    The mean is the homoscedastic model's (Model 1's fitted per component),
    :math:`W^\top y` with :math:`W = (K + \rho I)^{-1} Z` (unit-scale kernel, fitted ratio
    :math:`\rho` and scale :math:`s^2`). Its error is
    :math:`(W^\top f(X) - \int f) + W^\top \varepsilon`. The first term's variance under
    the prior is :math:`s^2 (Z_0 - 2 W^\top Z + W^\top K W)`; the second's is estimated
    from the data, path by path, as :math:`\sum_i W_i W_i^\top \hat e_i^2` with
    :math:`\hat e_i` the leave-one-out residual, instead of being read off the model's one
    noise level (a sandwich variance: Muller, 2013). It needs no noise model to be right:
    the heavy-tailed, heteroscedastic returns of a policy gradient are what the data say
    they are. The covariance is dense (``n x n`` for Model 2).
    """
    m, n = scores.shape[-2:]
    if m <= 2:
        raise InputDataError(
            f"A sandwich estimator needs at least 3 paths (a leave-one-out residual per "
            f"path of a fitted model); `scores` has {m}."
        )
    r = model.num_features(n)
    weight = r < m if weight is None else weight  # (kernel space forced by the tests)
    dt = values.dtype
    per = model.per_output
    ys = values.double()
    y = ys.mT.unsqueeze(-1) if per else ys  # batch x d x M x 1, or batch x M x 1
    if weight:
        phi, a = model.features(scores, metric)
        basis, emb = phi.double(), a.double()
        spec = feature_spectrum(basis.unsqueeze(-3) if per else basis, y)
    else:
        gram, z = model.gram(scores, metric)
        basis, emb = gram.double(), z.double()
        spec = gram_spectrum(basis.unsqueeze(-3) if per else basis, y, r)
    if per:
        basis, emb = basis.unsqueeze(-3), emb.unsqueeze(-3)
    rho, scale, _ = fit_spectrum(spec, None)
    lam = rho.clamp_min(model.floor_noise)[..., None, None]
    if not (weight or per):  # Model 2 in kernel space: s^2 G - B B^T, lazy
        return lazy_sandwich_posterior(model, metric, scores, basis, y, lam, scale)
    if weight:
        terms = sandwich_weight_space(basis, emb, y, lam)
    else:  # Model 1's components share the kernel matrix and the spectrum's decomposition of it
        evals = spec.eigenvalues * gram_unit(basis, r).square().unsqueeze(-1)
        prior = model.sandwich_prior(metric, n, basis)
        terms = sandwich_eigen_space(evals, spec.basis, emb, prior, y, lam)
    residual_df = terms.residual_df
    mean = (terms.weights.mT @ y)[..., 0]  # ... x k
    cov = terms.covariance(scale[..., None, None], model.floor_noise)
    # intervals: Student-t with the residual degrees of freedom (the fewest of Model 1's
    # components), whose variance is the sandwich's times df / (df - 2)
    if per:
        residual_df = residual_df.amin(-1)
    df = residual_df.clamp_min(model.noise_model.min_df)
    inflate = (df / (df - 2.0))[(...,) + (None,) * (3 if per else 2)]
    cov = 0.5 * (cov + cov.mT) * inflate
    df = df.to(dt)
    df = float(df) if df.dim() == 0 else df
    # a posterior is never wider than its prior: where few paths of high leverage make the
    # sandwich wider (M = 5 for Model 1), it is capped at the prior (in the Loewner order)
    if per:  # Model 1: one variance per component
        prior = scale * model.prior_variance_unit(n)
        var = torch.minimum(cov[..., 0, 0].clamp_min(0.0), prior)
        return GradientPosterior(
            mean[..., 0].to(dt),
            DiagLinearOperator(var.to(dt)),
            metric,
            m,
            prior.to(dt),
            df=df,
        )
    cov = cap_at_prior(cov, scale[..., None, None] * model.sandwich_prior(metric, n, cov))
    prior = scale.unsqueeze(-1) * metric.diagonal()
    return GradientPosterior(mean.to(dt), cov.to(dt), metric, m, prior.to(dt), df=df)


def homoscedastic_posterior(
    model, scores, values, metric, noise, dictionary=None
) -> GradientPosterior:
    """Weight space when ``r < M``, else kernel space; fitted, fixed or reward noise.

    ``dictionary`` is ``(phi, a)``, the features of a Nystrom kernel on an ALD dictionary
    and their mean: weight space, and the prior variance's gap restored in the posterior.
    """
    m, n = scores.shape[-2:]
    r = model.num_features(n)
    positive = noise is None or bool((noise > 0).all())  # zero noise needs kernel space
    weight = dictionary is not None or (r < m and positive)
    if dictionary is not None:
        phi, a = dictionary
    elif weight:
        phi, a = model.features(scores, metric)
    else:
        gram, z = model.gram(scores, metric)
    if dictionary is not None and model.lazy_dictionary(metric) and positive:
        return dictionary_root_posterior(model, scores, values, metric, noise, phi, a, r)
    gap = None if dictionary is None else a
    batch = broadcast_shapes(scores.shape[:-2], values.shape[:-2])
    if noise is None and model.reward_noise is None:  # fit the scale and the ratio
        # in float64 whatever the data's dtype: the spectrum squares Phi's condition number
        dt = values.dtype
        ys = values.double()
        if weight:  # a dictionary's features stand for the model's r
            spec = feature_spectrum(phi.double(), ys, None if dictionary is None else r)
        else:
            spec = gram_spectrum(gram.double(), ys, r)
        fit = fit_posterior(spec, (a if weight else z).double(), model.floor_noise)
        mean, part, scale = fit.mean, fit.part, fit.scale
        solve = None if weight else _spectral_solve(spec, fit.ratio)
        noise_cols = fit.rho[..., None, None].expand(*fit.rho.shape, 1, m).to(dt)
        extra = SolvePieces(weight, noise_cols, solve, gap)
        mean, part, scale = mean.to(dt), part.to(dt).unsqueeze(-3), scale.to(dt)
        return model.assemble(mean, part, scale, metric, scores, extra)
    fixed = match_noise(model.floor_noise, scores) if noise is None else noise
    if model.reward_noise is None:
        scale = torch.ones(batch, dtype=scores.dtype, device=scores.device)
        diag = fixed.unsqueeze(-2) if fixed.dim() > 0 else fixed.reshape(1, 1).expand(1, m)
    else:  # known return noise: the prior's output scale is fitted by marginal likelihood
        total = model.reward_variance(fixed, scores)
        if total.dim() == scores.dim():  # per path and output: batch x d x M
            noise_cols = total.mT
        else:  # per path, shared by the outputs: batch x 1 x M
            noise_cols = total.expand(*total.shape[:-1], m).unsqueeze(-2)
        if weight and dictionary is not None:  # standardise as the model's r features
            scale = fit_feature_scale(phi, values, noise_cols, num_features=r)
        elif weight:
            scale = fit_feature_scale(phi, values, noise_cols)
        else:
            scale = gram_scale(gram, values, noise_cols, r)
        diag = noise_cols / scale[..., None, None]
    resid = values.mT.unsqueeze(-1)  # batch x d x M x 1
    if weight:
        solution = weight_space(phi, a, diag, resid)
        extra = SolvePieces(True, diag, None, gap)
        return model.assemble(solution.mean, solution.covariance, scale, metric, scores, extra)
    solution = kernel_space(gram, z, diag, None, resid)
    extra = SolvePieces(False, diag, solution.solver(), None)
    return model.assemble(solution.mean, solution.root, scale, metric, scores, extra)


def dictionary_root_posterior(model, scores, values, metric, noise, phi, a, r) -> GradientPosterior:
    """A dictionary's posterior with the covariance as a root: with
    :math:`S = \\Phi^\\top D^{-1} \\Phi = Q \\Sigma Q^\\top` (``k x k``), the exact prior's
    :math:`G - a^\\top a + a^\\top (I + S)^{-1} a = G - B^\\top B`,
    :math:`B = (\\Sigma / (1 + \\Sigma))^{1/2} Q^\\top a`, and the mean is
    :math:`a^\\top (I + S)^{-1} \\Phi^\\top D^{-1} y`. No ``n x n`` matrix is formed."""
    m = scores.shape[-2]
    phi, a, ys = phi.double(), a.double(), values.double()
    if noise is None and model.reward_noise is None:
        spec = feature_spectrum(phi, ys, r)
        rho, scale, _ = fit_spectrum(spec, None)
        diag = rho.clamp_min(model.floor_noise)[..., None].expand(*rho.shape, m)
    else:
        fixed = match_noise(model.floor_noise, scores) if noise is None else noise
        fixed = fixed.double().expand(*scores.shape[:-2], m)
        if model.reward_noise is None:
            scale = torch.ones(scores.shape[:-2], dtype=ys.dtype, device=ys.device)
            diag = fixed
        else:
            total = model.reward_variance(fixed, scores).double()
            total = total.expand(*scores.shape[:-2], m)
            scale = fit_feature_scale(phi, ys, total.unsqueeze(-2), num_features=r)
            diag = total / scale[..., None]
    weighted = phi / diag.unsqueeze(-1)  # D^-1 Phi
    sigma, q = torch.linalg.eigh(phi.mT @ weighted)  # S = Q diag(sigma) Q^T
    sigma = sigma.clamp_min(0.0)
    qa = q.mT @ a  # k x n
    proj = q.mT @ (weighted.mT @ ys)  # k x 1
    mean = (qa.mT @ (proj / (1 + sigma).unsqueeze(-1))).squeeze(-1)  # n
    root = (sigma / (1 + sigma)).sqrt().unsqueeze(-1) * qa  # k x n
    dt = scores.dtype
    mean, root, scale = mean.to(dt), root.to(dt), scale.to(dt)
    return root_posterior(model, mean, root, scale, metric, m)


def root_posterior(model, mean, root, scale, metric, paths) -> GradientPosterior:
    """The posterior with covariance :math:`s^2 (G - B^\\top B)` kept lazy."""
    scaled = root.mT * scale.sqrt()[..., None, None]  # n x k
    cov = metric.scaled(scale).linear_operator() - LowRankRootLinearOperator(scaled)
    prior = scale.unsqueeze(-1) * metric.diagonal()
    return GradientPosterior(mean, cov, metric, paths, prior, structure=(scale, scaled))


def sparse_posterior(model, scores, values, metric, noise) -> GradientPosterior:
    """Algorithm 1 with an ALD dictionary, one problem of the batch at a time (dictionaries
    of different problems differ in size)."""
    batch = broadcast_shapes(scores.shape[:-2], values.shape[:-2], metric.batch_shape)
    scores = scores.expand(*batch, *scores.shape[-2:])
    values = values.expand(*batch, *values.shape[-2:])
    means, covs, priors, sizes = [], [], [], []
    for index in _indices(batch):
        sub_metric = metric_at(metric, index)
        u, y = scores[index], values[index]
        kernel = model.kernel(sub_metric)
        kept = ald_dictionary(kernel, u, model.sparsify)
        if kept.numel() == 0:  # zero scores: nothing to project on; the full solve is exact
            post = homoscedastic_posterior(model, u, y, sub_metric, _noise_at(noise, index))
        else:
            nystrom = NystromKernel(kernel, u[kept])
            features = (nystrom.features(u), NystromEmbedding().feature_mean(
                nystrom, model.measure(sub_metric)
            ))  # fmt: skip
            post = homoscedastic_posterior(
                model, u, y, sub_metric, _noise_at(noise, index), features
            )
        means.append(post.mean)
        covs.append(post)
        priors.append(post.prior_variance)
        sizes.append(kept.numel())
    size = torch.tensor(sizes, device=scores.device).reshape(batch)
    if all(p.structure is not None for p in covs):  # lazy: pad the roots to one width
        width = max(p.structure[1].shape[-1] for p in covs)
        roots = torch.stack(
            [torch.nn.functional.pad(p.structure[1], (0, width - p.structure[1].shape[-1]))
             for p in covs]
        )  # fmt: skip
        scales = torch.stack([p.structure[0] for p in covs]).reshape(batch)
        roots = roots.reshape(*batch, *roots.shape[-2:])
        cov = metric.scaled(scales).linear_operator() - LowRankRootLinearOperator(roots)
        return GradientPosterior(
            torch.stack(means).reshape(*batch, -1),
            cov,
            metric,
            scores.shape[-2],
            torch.stack(priors).reshape(*batch, -1),
            dictionary_size=size,
            structure=(scales, roots),
        )
    covs = [p.covariance for p in covs]
    return GradientPosterior(
        torch.stack(means).reshape(*batch, -1),
        torch.stack(covs).reshape(*batch, *covs[0].shape[-2:]),
        metric,
        scores.shape[-2],
        torch.stack(priors).reshape(*batch, -1),
        dictionary_size=size,
    )


def _indices(batch: torch.Size):
    """Every index of a batch shape, in row-major order (one empty index for no batch)."""
    if not batch:
        return [()]
    grids = torch.meshgrid(*(torch.arange(b) for b in batch), indexing="ij")
    flat = [g.reshape(-1).tolist() for g in grids]
    return [tuple(ix) for ix in zip(*flat, strict=True)]


def _noise_at(noise: Tensor | None, index: tuple) -> Tensor | None:
    """One problem's fixed noise (a number, or ``batch x M``)."""
    if noise is None or noise.dim() <= 1:
        return noise
    batch = noise.shape[:-1]
    tail = index[len(index) - len(batch) :]
    return noise[tuple(0 if size == 1 else i for size, i in zip(batch, tail, strict=True))]


def _spectral_solve(spec, ratio):
    """:math:`v \\mapsto (K + \\rho I)^{-1} v` from a kernel-space spectrum."""
    scale = spec.unit_phi.square()[..., None]
    factor = 1.0 / ((spec.eigenvalues + ratio.unsqueeze(-1)) * scale)  # batch x M
    q = spec.basis

    def solve(v: Tensor) -> Tensor:  # v: ... x batch x M
        w = v.to(q.dtype).unsqueeze(-1)
        return (q @ (factor * (q.mT @ w).squeeze(-1)).unsqueeze(-1)).squeeze(-1).to(v.dtype)

    return solve


def _weighted_solve(solve, root: Tensor):
    r""":math:`v \mapsto (K + \rho D)^{-1} v = D^{-1/2} (K_w + \rho I)^{-1} D^{-1/2} v` from the
    reweighted problem's solve, with ``root`` :math:`= D^{-1/2}` (``batch x M``)."""

    def weighted(v: Tensor) -> Tensor:
        w = root.to(v.dtype)
        return w * solve(w * v)

    return weighted


def mixture_posterior(
    posts, weights: Tensor, metric: Metric, paths: int, df: int
) -> GradientPosterior:
    r"""The average of posteriors with ``G x batch`` weights: the mixture's mean and covariance
    :math:`\sum_g w_g (\Sigma_g + m_g m_g^\top) - m m^\top` (Model 2's: dense, or lazy
    with the spread of the means as a low-rank term)."""
    means = torch.stack([p.mean for p in posts])  # G x batch x n
    w = weights.unsqueeze(-1)  # G x batch x 1
    mean = (w * means).sum(0)
    spread = means - mean  # G x batch x n
    prior = (w * torch.stack([p.prior_variance for p in posts])).sum(0)
    if isinstance(posts[0].stored_covariance, Tensor):
        covs = torch.stack([p.stored_covariance for p in posts])  # G x batch x n x n
        outer = spread.unsqueeze(-1) * spread.unsqueeze(-2)
        cov = (w.unsqueeze(-1) * (covs + outer)).sum(0)
        cov = 0.5 * (cov + cov.mT)
    else:  # s_g^2 G - B_g B_g^T each: (sum w s^2) G - [sqrt(w) B] + the means' spread
        scales = (weights * torch.stack([p.structure[0] for p in posts])).sum(0)
        roots = torch.cat(
            [p.structure[1] * weights[g].sqrt()[..., None, None] for g, p in enumerate(posts)], -1
        )  # batch x n x (G k)
        spread_root = (spread * w.sqrt()).permute(*range(1, spread.dim()), 0)  # batch x n x G
        cov = (
            metric.scaled(scales).linear_operator()
            - LowRankRootLinearOperator(roots)
            + LowRankRootLinearOperator(spread_root)
        )
    return GradientPosterior(mean, cov, metric, paths, prior, df=float(df))
