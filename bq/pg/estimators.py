"""Policy-gradient estimators: Bayesian quadrature (Models 1 and 2) and Monte Carlo.

Each is ``estimate(scores, returns) -> GradientPosterior`` on the same sample of paths; Models 1
and 2 are :func:`bq.integrate` with a Fisher kernel and a score measure (seed paper, Table 1).

The Bayesian estimators solve in whichever space is smaller. With ``r`` features (``(n + 1)(n +
2) / 2`` for Model 1, ``n`` for Model 2) and ``M`` paths: weight space, :math:`O(M r^2)`, when
``r < M``; otherwise kernel space, from the ``M x M`` Gram matrix built from
:math:`U G^{-1} U^\\top` (:math:`O(M^2 n)` time, :math:`O(M^2 + M n)` memory, no feature), with
one factorisation (or eigen-decomposition, to fit the noise) shared by all outputs. The Fisher
information is applied only through solves, and may be a structured ``linear_operator``
operator (:mod:`bq._metric`); for such a metric Model 2's covariance stays lazy.
"""

from __future__ import annotations

import abc

import torch
from linear_operator.operators import DiagLinearOperator, LowRankRootLinearOperator
from torch import Tensor

from bq import _linalg
from bq._metric import Metric, MetricLike, metric_at
from bq.embeddings import feature_mean
from bq.exceptions import InputDataError
from bq.fitting import fit_feature_scale
from bq.kernels.fisher import FisherKernel, QuadraticFisherKernel
from bq.measures import ScoreGradientMeasure, ScoreMeasure
from bq.noise import (
    PROFILE_EXPONENTS,
    Heteroscedastic,
    NoiseModel,
    RewardNoise,
    Sandwich,
    Sparse,
    as_noise_model,
    cap_at_prior,
    sandwich_kernel_space,
    sandwich_weight_space,
)
from bq.pg._checks import (
    check_fisher,
    check_noise_value,
    check_paths,
    check_sparsify,
    match_fisher,
    match_noise,
)
from bq.pg.fisher import empirical_fisher
from bq.pg.interface import FisherModelEstimator, GradientEstimator
from bq.pg.monte_carlo import MonteCarlo
from bq.pg.posterior import GradientPosterior
from bq.solve import kernel_space, weight_space
from bq.spectral import (
    feature_spectrum,
    fit_posterior,
    fit_spectrum,
    gram_scale,
    gram_spectrum,
    stats_spectrum,
)
from bq.validation import broadcast_shapes, check_real, spd_defect

__all__ = [
    "PROFILE_EXPONENTS",
    "GradientEstimator",
    "Model1",
    "Model2",
    "MonteCarlo",
    "RewardNoise",
]

SQRT2 = 2.0**0.5

#: paths per chunk of the sufficient statistics (the chunk's rows stay in cache)
STATISTICS_CHUNK = 32768

#: the heteroscedastic profile's floor, relative to its mean over the sample
PROFILE_FLOOR = 1e-2


class _BayesianEstimator(FisherModelEstimator):
    """Shared plumbing of Models 1 and 2: the Fisher matrix, the noise, the checks, the solves.

    Noise: by default (``noise=None``) an output scale and the noise-to-signal ratio are fitted
    per problem by marginal likelihood (:func:`bq.fit_feature_scale_and_noise`, or its
    kernel-space twin on the ``M x M`` Gram: one eigen-decomposition, then :math:`O(M)` per grid
    point); a number or a per-path tensor fixes the noise of a unit-scale prior instead (the
    papers' model). With a :class:`RewardNoise` the known return noise is added to ``noise``
    (:attr:`floor_noise` when ``noise`` is not given) and the prior's output scale is fitted by
    marginal likelihood (:func:`bq.fit_feature_scale`): a unit-scale prior would shrink the
    gradient towards zero.

    Heteroscedastic noise (``noise_model="heteroscedastic"``, fitted noise only): path ``i``
    has noise :math:`s^2 \\rho\\, h_i^\\gamma`, with :math:`h_i = k(\\xi_i, \\xi_i)` the kernel's
    prior variance at the path (divided by its geometric mean over the sample), so the paths
    with large scores, whose returns the kernel's features explain worst, are trusted less.
    For each exponent of :data:`PROFILE_EXPONENTS` (``0`` is the homoscedastic model) the scale
    and the ratio are fitted as above on the reweighted problem; the posteriors are averaged
    with the exponents' marginal likelihoods as weights (Bayesian model averaging, a uniform
    prior on the grid). The output scale is integrated out under the Jeffreys prior
    :math:`p(s^2) \\propto 1 / s^2` instead of plugged in, which makes each posterior a
    Student-t with :math:`\\nu = M` degrees of freedom: the posterior's covariance is the
    mixture's, and :meth:`GradientPosterior.interval` takes t quantiles. Model 1 fits each
    gradient component on its own (its own scale, ratio and exponent weights).
    ``docs/calibration.md`` measures the coverage this buys.

    Sparsification (``sparsify=threshold``, the seed's Algorithm 1 with a dictionary): the
    paths kept by online ALD (:func:`bq.ald_dictionary` with the model's kernel) span the
    kernel's features; every path's kernel is projected on them (a Nystrom kernel, so the
    solve costs :math:`O(M m^2)` for ``m`` kept paths) while the prior variance of the gradient
    stays exact (the deterministic-training-conditional approximation). The posterior reports
    ``dictionary_size``. For a finite-rank kernel and a tiny threshold the dictionary holds at
    most the rank and the posterior equals the full one.

    The fitted noise is well defined on degenerate samples (duplicated paths, fewer distinct
    paths than features, zero scores, zero returns): it is deterministic, the same for any order
    of the paths, and scaling the returns by ``c`` scales the mean by ``c`` and the covariance by
    ``c**2`` (see :func:`bq.fit_feature_scale_and_noise` for the rules; zero returns give the
    point mass at zero). Every argument is checked before any work: a Fisher matrix that is
    singular relative to its scale, given or estimated from fewer distinct paths than
    parameters, is an :class:`~bq.exceptions.InputDataError`.
    """

    #: noise kept under a known reward noise, and the smallest fitted ratio
    floor_noise: float = 1e-8

    #: whether a heteroscedastic fit treats each output on its own (Model 1's components)
    _per_output: bool = False

    def __init__(
        self,
        fisher: MetricLike | None = None,
        noise=None,
        reward_noise: RewardNoise | None = None,
        *,
        sparsify: float | None = None,
        noise_model: str | NoiseModel = "homoscedastic",
    ) -> None:
        noise_model = as_noise_model(noise_model)
        if isinstance(noise_model, RewardNoise) and reward_noise is None:
            reward_noise = noise_model
        if isinstance(noise_model, Sparse) and sparsify is None:
            sparsify = noise_model.threshold
        if reward_noise is not None and not isinstance(reward_noise, RewardNoise):
            raise InputDataError(
                f"Expected `reward_noise` to be a RewardNoise or None, got "
                f"{type(reward_noise).__name__}."
            )
        self.fisher = fisher
        self.noise = check_noise_value(noise)
        self.reward_noise = reward_noise
        self.sparsify = check_sparsify(sparsify)
        self.noise_model = _check_noise_model(noise_model, self.noise, reward_noise, sparsify)

    @property
    def exclusive_noise(self) -> bool:
        """Whether the noise model fits the full posterior's noise itself (heteroscedastic,
        sandwich): then no fixed noise, reward noise or dictionary goes with it."""
        return self.noise_model.exclusive

    # -- the model: kernel pieces ------------------------------------------------------------
    @abc.abstractmethod
    def _num_features(self, n: int) -> int: ...

    @abc.abstractmethod
    def _kernel(self, metric: Metric) -> FisherKernel: ...

    @abc.abstractmethod
    def _measure(self, metric: Metric): ...

    @abc.abstractmethod
    def _values(self, scores: Tensor, returns: Tensor) -> Tensor:
        """The observations, ``batch x M x d``."""

    def _features(self, scores: Tensor, metric: Metric) -> tuple[Tensor, Tensor]:
        """Features ``batch x M x r`` and their mean ``batch x r x m`` (weight space): the
        kernel's features and the registered embedding's feature mean."""
        return self._kernel(metric).features(scores), self._feature_mean_of(metric)

    @abc.abstractmethod
    def _rows(self, scores: Tensor, returns: Tensor, metric: Metric) -> Tensor:
        """The features and the values as rows (``batch x (r + d) x M``)."""

    def _feature_mean_of(self, metric: Metric) -> Tensor:
        """The features' mean (``r x m``) under the model's measure, from the embedding
        registered for the model's kernel and measure (:mod:`bq.embeddings.fisher`)."""
        return feature_mean(self._kernel(metric), self._measure(metric))

    @abc.abstractmethod
    def _unscale(self, stats: Tensor, n: int) -> Tensor:
        """The statistics of the features from those of :meth:`_rows`."""

    @abc.abstractmethod
    def _gram(self, scores: Tensor, metric: Metric) -> tuple[Tensor, Tensor]:
        """The ``batch x M x M`` kernel matrix and the kernel mean ``batch x M x m``."""

    @abc.abstractmethod
    def _reward_variance(self, base: Tensor, scores: Tensor) -> Tensor:
        """The total return noise: ``batch x M`` (shared by the outputs) or ``batch x M x d``."""

    @abc.abstractmethod
    def _posterior(self, mean, cov, scale, metric, scores, extra) -> GradientPosterior:
        """The gradient posterior from the integral's pieces (see :meth:`_solve`)."""

    # -- checks ------------------------------------------------------------------------------
    def _check(
        self, scores, returns, fisher, noise
    ) -> tuple[Tensor, Tensor, Metric, Tensor | None]:
        """Validate every argument of ``estimate`` before any work: scores, returns, the Fisher
        matrix (given, or estimated from the scores), and a fixed noise."""
        scores, returns = check_paths(scores, returns)
        metric = check_fisher(fisher, like=scores) if fisher is not None else self._metric
        if metric is None:
            estimated = empirical_fisher(scores, checked=True)
            m, n = scores.shape[-2:]
            defect = spd_defect(estimated, size=max(m, n))
            if defect is not None:
                raise InputDataError(
                    f"The empirical Fisher information of `scores` ({m} paths, n = {n}) is not "
                    f"positive definite ({defect}); give `fisher=` (for instance "
                    "`bq.pg.damped_empirical_fisher(scores, damping)`), or more distinct paths "
                    "than parameters."
                )
            metric = Metric("dense", (estimated,), estimated)
        metric = match_fisher(metric, scores)
        noise = noise if noise is not None else self.noise
        if noise is not None:
            noise = match_noise(noise, scores)
        return scores, returns, metric, noise

    def estimate_paths(self, scores, returns, *, fisher=None, noise=None) -> GradientPosterior:
        if noise is not None and self.exclusive_noise:
            raise InputDataError(
                f"An estimator with `noise_model={_alias(self.noise_model)!r}` fits its noise; "
                "do not give `noise` to `estimate`."
            )
        scores, returns, metric, noise = self._check(scores, returns, fisher, noise)
        solve = _EXCLUSIVE_SOLVES.get(type(self.noise_model))
        if solve is not None:
            return solve(self, scores, self._values(scores, returns), metric)
        if self.sparsify is not None:
            return self._sparse(scores, self._values(scores, returns), metric, noise)
        m, n = scores.shape[-2:]
        tracked = torch.is_grad_enabled() and (
            scores.requires_grad
            or returns.requires_grad
            or any(p.requires_grad for p in metric.parts)
            or (noise is not None and noise.requires_grad)
        )
        positive = noise is None or bool((noise > 0).all())  # zero noise: kernel space
        if self._num_features(n) < m and self.reward_noise is None and positive and not tracked:
            post = self._statistics_solve(scores, returns, metric, noise)
            if post is not None:
                return post
        return self._solve(scores, self._values(scores, returns), metric, noise)

    def _statistics_solve(self, scores, returns, metric, noise) -> GradientPosterior | None:
        """Weight space from sufficient statistics: the features and the values are written once
        as rows of one ``(r + d) x M`` buffer and reduced by one matrix product, so large samples
        cost a few passes over the scores. ``None`` where the statistics overflow or the fitted
        residual cancels (then :meth:`_solve` takes the direct route). Not under autograd: the
        buffer is written in place."""
        m, n = scores.shape[-2:]
        r = self._num_features(n)
        a = self._feature_mean_of(metric)
        if scores.dtype != torch.float64:
            a = a.double()
        weights = None if noise is None or noise.dim() == 0 else noise.double().rsqrt()
        stats = self._statistics(scores, returns, metric, weights)
        if noise is None:  # fitted scale and ratio
            spec = stats_spectrum(self._unscale(stats, n), r, m)
            if spec is None:
                return None
            fit = fit_posterior(spec, a, self.floor_noise)
            rho, scale, mean, cov = fit.rho, fit.scale, fit.mean, fit.part.unsqueeze(-3)
            extra = (True, rho[..., None, None].expand(*rho.shape, 1, m), None, None)
        else:  # a fixed noise shared by the outputs: I + Phi^T D^-1 Phi
            if noise.dim() == 0:
                stats = stats / noise.double()
            stats = self._unscale(stats, n)
            if not bool(torch.isfinite(stats).all()):
                return None
            precision = stats[..., :r, :r].clone()
            precision.diagonal(dim1=-2, dim2=-1).add_(1.0)
            chol = _linalg.cholesky(precision, name="weight-space precision")
            v = torch.linalg.solve_triangular(
                chol, a.expand(*chol.shape[:-2], *a.shape[-2:]), upper=False
            )
            t = torch.linalg.solve_triangular(chol, stats[..., :r, r:], upper=False)
            mean, cov = (v.mT @ t).mT, (v.mT @ v).unsqueeze(-3)
            scale = torch.ones(mean.shape[:-2], dtype=mean.dtype, device=mean.device)
            diag = noise.unsqueeze(-2) if noise.dim() > 0 else noise.reshape(1, 1).expand(1, m)
            extra = (True, diag, None, None)
        dt = scores.dtype
        mean, cov, scale = mean.to(dt), cov.to(dt), scale.to(dt)
        return self._posterior(mean, cov, scale, metric, scores, extra)

    def _statistics(self, scores, returns, metric, weights) -> Tensor:
        """:math:`[\\Phi\\; Y]^\\top W [\\Phi\\; Y]` (float64, ``batch x (r + d) x (r + d)``),
        accumulated over :data:`STATISTICS_CHUNK` paths at a time, so the rows of a chunk stay in
        cache and the scores are read once; ``weights`` are per-path ``D^-1/2`` or ``None``."""
        m = scores.shape[-2]
        total = None
        for start in range(0, m, STATISTICS_CHUNK):
            stop = min(start + STATISTICS_CHUNK, m)
            buf = self._rows(scores[..., start:stop, :], returns[..., start:stop], metric)
            if buf.dtype != torch.float64:
                buf = buf.double()
            if weights is not None:
                buf = buf * weights[..., start:stop].unsqueeze(-2)
            term = buf @ buf.mT
            total = term if total is None else total.add_(term)
        return total

    # -- heteroscedastic noise ----------------------------------------------------------------
    def _heteroscedastic(self, scores, values, metric) -> GradientPosterior:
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
        r = self._num_features(n)
        weight = r < m
        dt = values.dtype
        ys = values.double()
        if weight:
            phi, a = self._features(scores, metric)
            phi, a = phi.double(), a.double()
            prior = phi.square().sum(-1)  # k(xi_i, xi_i) = |phi_i|^2
        else:
            gram, z = self._gram(scores, metric)
            gram, z = gram.double(), z.double()
            prior = gram.diagonal(dim1=-2, dim2=-1)
        # the profile, geometric mean 1 (then its log-determinant is 0 in the likelihood); a
        # floor keeps paths of (near) zero prior variance, e.g. zero scores under the papers'
        # kernel, from being fitted as noise-free
        floor = PROFILE_FLOOR * prior.mean(-1, keepdim=True).clamp_min(1e-300)
        prior = torch.maximum(prior, floor)
        log_profile = prior.log()
        log_profile = log_profile - log_profile.mean(-1, keepdim=True)
        if self._per_output:  # Model 1: each component its own scale, ratio and weights
            return self._heteroscedastic_components(ys, log_profile, metric, m, n, r, weight,
                                                    phi if weight else gram,
                                                    a if weight else z, dt)  # fmt: skip
        df = m * d
        inflate = df / (df - 2.0)  # the t's covariance from its scale
        posts, nlls = [], []
        for gamma in self.noise_model.exponents:
            h = (gamma * log_profile).exp()  # batch x M
            root = h.rsqrt()
            yw = ys * root.unsqueeze(-1)
            if weight:
                spec = feature_spectrum(phi * root.unsqueeze(-1), yw)
                embedding = a
            else:
                spec = gram_spectrum(gram * root.unsqueeze(-1) * root.unsqueeze(-2), yw, r)
                embedding = z * root.unsqueeze(-1)
            fit = fit_posterior(spec, embedding, self.floor_noise, evidence=True)
            mean, part, scale, nll = fit.mean, fit.part, fit.scale, fit.neg_log_likelihood
            noise_cols = (fit.rho.unsqueeze(-1) * h).unsqueeze(-2).to(dt)  # batch x 1 x M
            solve = None if weight else _weighted_solve(_spectral_solve(spec, fit.ratio), root)
            extra = (weight, noise_cols, solve, None)
            mean, part, scale = mean.to(dt), part.to(dt).unsqueeze(-3), (scale * inflate).to(dt)
            posts.append(self._posterior(mean, part, scale, metric, scores, extra))
            nlls.append(nll)
        weights = torch.softmax(-torch.stack(nlls), 0).to(dt)  # G x batch
        return _mixture(posts, weights, metric, m, df)

    def _heteroscedastic_components(
        self, ys, log_profile, metric, m, n, r, weight, basis, embedding, dt
    ) -> GradientPosterior:
        """:meth:`_heteroscedastic` with every output fitted on its own (the outputs become a
        batch dimension): for Model 1, whose components have noise of different sizes, a shared
        scale and ratio would over-cover one component and under-cover another. Each output's
        posterior is a mixture of Student-t's with ``nu = M``; the covariance is diagonal."""
        yb = ys.mT.unsqueeze(-1)  # batch x d x M x 1
        z0 = self._prior_variance_unit(n)
        inflate = m / (m - 2.0)
        means, variances, scales, nlls = [], [], [], []
        for gamma in self.noise_model.exponents:
            root = (-0.5 * gamma * log_profile).exp().unsqueeze(-2)  # batch x 1 x M
            yw = yb * root.unsqueeze(-1)
            if weight:
                phi = basis.unsqueeze(-3) * root.unsqueeze(-1)  # batch x 1 x M x r
                spec = feature_spectrum(phi, yw)
                emb = embedding.unsqueeze(-3)  # batch x 1 x r x 1: the outputs' axis
            else:
                gram = (basis * root.mT * root).unsqueeze(-3)  # batch x 1 x M x M
                spec = gram_spectrum(gram, yw, r)
                emb = embedding.unsqueeze(-3) * root.unsqueeze(-1)
            fit = fit_posterior(spec, emb, self.floor_noise, evidence=True)  # batch x d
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

    def _sandwich(self, scores, values, metric, weight=None) -> GradientPosterior:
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
        r = self._num_features(n)
        weight = r < m if weight is None else weight  # (kernel space forced by the tests)
        dt = values.dtype
        per = self._per_output
        ys = values.double()
        y = ys.mT.unsqueeze(-1) if per else ys  # batch x d x M x 1, or batch x M x 1
        if weight:
            phi, a = self._features(scores, metric)
            basis, emb = phi.double(), a.double()
            spec = feature_spectrum(basis.unsqueeze(-3) if per else basis, y)
        else:
            gram, z = self._gram(scores, metric)
            basis, emb = gram.double(), z.double()
            spec = gram_spectrum(basis.unsqueeze(-3) if per else basis, y, r)
        if per:
            basis, emb = basis.unsqueeze(-3), emb.unsqueeze(-3)
        rho, scale, _ = fit_spectrum(spec, None)
        lam = rho.clamp_min(self.floor_noise)[..., None, None]
        if weight:
            terms = sandwich_weight_space(basis, emb, y, lam)
        else:
            terms = sandwich_kernel_space(
                basis, emb, self._sandwich_prior(metric, n, basis), y, lam
            )
        w, loo, bias, residual_df = terms.weights, terms.loo, terms.bias, terms.residual_df
        mean = (w.mT @ y)[..., 0]  # ... x k
        # no path is taken as quieter than the fit's noise floor (an exact fit has no residual,
        # and its error is the floor's shrinkage)
        noise = loo.square().clamp_min((self.floor_noise * scale)[..., None, None])
        cov = scale[..., None, None] * bias + w.mT @ (noise * w)
        # intervals: Student-t with the residual degrees of freedom (the fewest of Model 1's
        # components), whose variance is the sandwich's times df / (df - 2)
        if per:
            residual_df = residual_df.amin(-1)
        df = residual_df.clamp_min(self.noise_model.min_df)
        inflate = (df / (df - 2.0))[(...,) + (None,) * (3 if per else 2)]
        cov = 0.5 * (cov + cov.mT) * inflate
        df = df.to(dt)
        df = float(df) if df.dim() == 0 else df
        # a posterior is never wider than its prior: where few paths of high leverage make the
        # sandwich wider (M = 5 for Model 1), it is capped at the prior (in the Loewner order)
        if per:  # Model 1: one variance per component
            prior = scale * self._prior_variance_unit(n)
            var = torch.minimum(cov[..., 0, 0].clamp_min(0.0), prior)
            return GradientPosterior(
                mean[..., 0].to(dt),
                DiagLinearOperator(var.to(dt)),
                metric,
                m,
                prior.to(dt),
                df=df,
            )
        cov = cap_at_prior(cov, scale[..., None, None] * self._sandwich_prior(metric, n, cov))
        prior = scale.unsqueeze(-1) * metric.diagonal()
        return GradientPosterior(mean.to(dt), cov.to(dt), metric, m, prior.to(dt), df=df)

    def _sandwich_prior(self, metric: Metric, n: int, like: Tensor) -> Tensor:
        """The unit-scale prior variance of the integral (``k x k``)."""
        value = float(self._prior_variance_unit(n))
        return torch.full((1, 1), value, dtype=like.dtype, device=like.device)

    def _prior_variance_unit(self, n: int) -> float:
        """The prior variance of one output's integral under the unit-scale prior."""
        return float(1 + n)

    # -- solves ------------------------------------------------------------------------------
    def _solve(self, scores, values, metric, noise, dictionary=None) -> GradientPosterior:
        """Weight space when ``r < M``, else kernel space; fitted, fixed or reward noise.

        ``dictionary`` is ``(phi, a)``, the features of a Nystrom kernel on an ALD dictionary
        and their mean: weight space, and the prior variance's gap restored in the posterior.
        """
        m, n = scores.shape[-2:]
        r = self._num_features(n)
        positive = noise is None or bool((noise > 0).all())  # zero noise needs kernel space
        weight = dictionary is not None or (r < m and positive)
        if dictionary is not None:
            phi, a = dictionary
        elif weight:
            phi, a = self._features(scores, metric)
        else:
            gram, z = self._gram(scores, metric)
        if dictionary is not None and self._lazy_dictionary(metric) and positive:
            return self._dictionary_root_solve(scores, values, metric, noise, phi, a, r)
        gap = None if dictionary is None else a
        batch = broadcast_shapes(scores.shape[:-2], values.shape[:-2])
        if noise is None and self.reward_noise is None:  # fit the scale and the ratio
            # in float64 whatever the data's dtype: the spectrum squares Phi's condition number
            dt = values.dtype
            ys = values.double()
            if weight:  # a dictionary's features stand for the model's r
                spec = feature_spectrum(phi.double(), ys, None if dictionary is None else r)
            else:
                spec = gram_spectrum(gram.double(), ys, r)
            fit = fit_posterior(spec, (a if weight else z).double(), self.floor_noise)
            mean, part, scale = fit.mean, fit.part, fit.scale
            solve = None if weight else _spectral_solve(spec, fit.ratio)
            noise_cols = fit.rho[..., None, None].expand(*fit.rho.shape, 1, m).to(dt)
            extra = (weight, noise_cols, solve, gap)
            mean, part, scale = mean.to(dt), part.to(dt).unsqueeze(-3), scale.to(dt)
            return self._posterior(mean, part, scale, metric, scores, extra)
        fixed = match_noise(self.floor_noise, scores) if noise is None else noise
        if self.reward_noise is None:
            scale = torch.ones(batch, dtype=scores.dtype, device=scores.device)
            diag = fixed.unsqueeze(-2) if fixed.dim() > 0 else fixed.reshape(1, 1).expand(1, m)
        else:  # known return noise: the prior's output scale is fitted by marginal likelihood
            total = self._reward_variance(fixed, scores)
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
            extra = (True, diag, None, gap)
            return self._posterior(solution.mean, solution.covariance, scale, metric, scores, extra)
        solution = kernel_space(gram, z, diag, None, resid)
        extra = (False, diag, solution.solver(), None)
        return self._posterior(solution.mean, solution.root, scale, metric, scores, extra)

    def _lazy_dictionary(self, metric: Metric) -> bool:
        """Whether a dictionary's posterior keeps its covariance as ``s^2 G - B^T B``."""
        return False

    def _dictionary_root_solve(self, scores, values, metric, noise, phi, a, r) -> GradientPosterior:
        """A dictionary's posterior with the covariance as a root: with
        :math:`S = \\Phi^\\top D^{-1} \\Phi = Q \\Sigma Q^\\top` (``k x k``), the exact prior's
        :math:`G - a^\\top a + a^\\top (I + S)^{-1} a = G - B^\\top B`,
        :math:`B = (\\Sigma / (1 + \\Sigma))^{1/2} Q^\\top a`, and the mean is
        :math:`a^\\top (I + S)^{-1} \\Phi^\\top D^{-1} y`. No ``n x n`` matrix is formed."""
        m = scores.shape[-2]
        phi, a, ys = phi.double(), a.double(), values.double()
        if noise is None and self.reward_noise is None:
            spec = feature_spectrum(phi, ys, r)
            rho, scale, _ = fit_spectrum(spec, None)
            diag = rho.clamp_min(self.floor_noise)[..., None].expand(*rho.shape, m)
        else:
            fixed = match_noise(self.floor_noise, scores) if noise is None else noise
            fixed = fixed.double().expand(*scores.shape[:-2], m)
            if self.reward_noise is None:
                scale = torch.ones(scores.shape[:-2], dtype=ys.dtype, device=ys.device)
                diag = fixed
            else:
                total = self._reward_variance(fixed, scores).double()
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
        return self._root_posterior(mean, root, scale, metric, m)

    def _root_posterior(self, mean, root, scale, metric, paths) -> GradientPosterior:
        """The posterior with covariance :math:`s^2 (G - B^\\top B)` kept lazy."""
        scaled = root.mT * scale.sqrt()[..., None, None]  # n x k
        cov = metric.scaled(scale).linear_operator() - LowRankRootLinearOperator(scaled)
        prior = scale.unsqueeze(-1) * metric.diagonal()
        return GradientPosterior(mean, cov, metric, paths, prior, structure=(scale, scaled))

    def _sparse(self, scores, values, metric, noise) -> GradientPosterior:
        """Algorithm 1 with an ALD dictionary, one problem of the batch at a time (dictionaries
        of different problems differ in size)."""
        from bq.embeddings.nystrom import NystromEmbedding
        from bq.kernels.nystrom import NystromKernel
        from bq.sparsify import ald_dictionary

        batch = broadcast_shapes(scores.shape[:-2], values.shape[:-2], metric.batch_shape)
        scores = scores.expand(*batch, *scores.shape[-2:])
        values = values.expand(*batch, *values.shape[-2:])
        means, covs, priors, sizes = [], [], [], []
        for index in _indices(batch):
            sub_metric = metric_at(metric, index)
            u, y = scores[index], values[index]
            kernel = self._kernel(sub_metric)
            kept = ald_dictionary(kernel, u, self.sparsify)
            if kept.numel() == 0:  # zero scores: nothing to project on; the full solve is exact
                post = self._solve(u, y, sub_metric, _noise_at(noise, index))
            else:
                nystrom = NystromKernel(kernel, u[kept])
                features = (nystrom.features(u), NystromEmbedding().feature_mean(
                    nystrom, self._measure(sub_metric)
                ))  # fmt: skip
                post = self._solve(u, y, sub_metric, _noise_at(noise, index), features)
            means.append(post.mean)
            covs.append(post)
            priors.append(post.prior_variance)
            sizes.append(kept.numel())
        size = torch.tensor(sizes, device=scores.device).reshape(batch)
        if all(p._structure is not None for p in covs):  # lazy: pad the roots to one width
            width = max(p._structure[1].shape[-1] for p in covs)
            roots = torch.stack(
                [torch.nn.functional.pad(p._structure[1], (0, width - p._structure[1].shape[-1]))
                 for p in covs]
            )  # fmt: skip
            scales = torch.stack([p._structure[0] for p in covs]).reshape(batch)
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


def _check_noise_model(noise_model: NoiseModel, noise, reward_noise, sparsify) -> NoiseModel:
    """An exclusive noise model takes no fixed noise, reward noise or dictionary."""
    if noise_model.exclusive:
        clash = {"noise": noise, "reward_noise": reward_noise, "sparsify": sparsify}
        given = [name for name, value in clash.items() if value is not None]
        if given:
            raise InputDataError(
                f"`noise_model={_alias(noise_model)!r}` fits the noise of the full posterior; it "
                f"does not take `{given[0]}` (got {clash[given[0]]!r})."
            )
    return noise_model


def _alias(noise_model: NoiseModel):
    """The string alias of a default noise model (as users wrote it), else the object."""
    return noise_model.alias if noise_model == noise_model.alias else noise_model


def _mixture(posts, weights: Tensor, metric: Metric, paths: int, df: int) -> GradientPosterior:
    r"""The average of posteriors with ``G x batch`` weights: the mixture's mean and covariance
    :math:`\sum_g w_g (\Sigma_g + m_g m_g^\top) - m m^\top` (Model 2's: dense, or lazy
    with the spread of the means as a low-rank term)."""
    means = torch.stack([p.mean for p in posts])  # G x batch x n
    w = weights.unsqueeze(-1)  # G x batch x 1
    mean = (w * means).sum(0)
    spread = means - mean  # G x batch x n
    prior = (w * torch.stack([p.prior_variance for p in posts])).sum(0)
    if isinstance(posts[0]._covariance, Tensor):
        covs = torch.stack([p._covariance for p in posts])  # G x batch x n x n
        outer = spread.unsqueeze(-1) * spread.unsqueeze(-2)
        cov = (w.unsqueeze(-1) * (covs + outer)).sum(0)
        cov = 0.5 * (cov + cov.mT)
    else:  # s_g^2 G - B_g B_g^T each: (sum w s^2) G - [sqrt(w) B] + the means' spread
        scales = (weights * torch.stack([p._structure[0] for p in posts])).sum(0)
        roots = torch.cat(
            [p._structure[1] * weights[g].sqrt()[..., None, None] for g, p in enumerate(posts)], -1
        )  # batch x n x (G k)
        spread_root = (spread * w.sqrt()).permute(*range(1, spread.dim()), 0)  # batch x n x G
        cov = (
            metric.scaled(scales).linear_operator()
            - LowRankRootLinearOperator(roots)
            + LowRankRootLinearOperator(spread_root)
        )
    return GradientPosterior(mean, cov, metric, paths, prior, df=float(df))


class Model1(_BayesianEstimator):
    r"""BPG Model 1: a vector-valued GP on :math:`f(\xi) = R(\xi) u(\xi)`, quadratic Fisher kernel.

    The ``n`` gradient components are independent GPs with kernel
    :math:`(1 + u^\top G^{-1} u')^2`, integrated against the path law (score measure):
    :math:`Z = 1 + u_i^\top G^{-1} u_i` and :math:`Z_0 = 1 + n`. The posterior covariance is
    diagonal (one variance per component; equal unless the noise differs per component), kept
    as a ``DiagLinearOperator``.

    Args:
        fisher: ``batch x n x n`` Fisher information: a dense tensor or a ``linear_operator``
            operator; when omitted, each call estimates it from its own scores
            (:func:`bq.pg.empirical_fisher`) unless given ``fisher=``.
        noise: ``None`` (default) fits the prior's scale and the noise ratio by marginal
            likelihood; a number or ``batch x M`` tensor fixes the noise of a unit-scale prior.
        reward_noise: a :class:`RewardNoise` for noisy rewards: per component ``j``,
            :math:`T \sigma_r^2 u_{ij}^2` is added to the noise of path ``i``.
        sparsify: an ALD threshold (see :func:`bq.ald_dictionary`) for Algorithm 1 with a
            dictionary, or ``None`` (default) for the full posterior.
        noise_model: ``"homoscedastic"`` (default, the papers' noise), ``"heteroscedastic"``
            (per-path noise growing with the kernel's prior variance at the path, the output
            scale integrated out: a Student-t posterior) or ``"sandwich"`` (the homoscedastic
            mean with a leave-one-out sandwich variance and Student-t intervals: the best
            calibrated, see ``docs/calibration.md``). The last two fit each component on its
            own, so the covariance stays diagonal.
    """

    _per_output = True

    def _num_features(self, n: int) -> int:
        return (n + 1) * (n + 2) // 2

    def _kernel(self, metric):
        return QuadraticFisherKernel(metric)

    def _measure(self, metric):
        return ScoreMeasure(metric)

    def _values(self, scores, returns):
        return returns.unsqueeze(-1) * scores  # batch x M x n: one output per component

    def _rows(self, scores, returns, metric):
        """Rows ``(1, w, w_i^2, w_i w_j (i < j), R u)``: the quadratic features without their
        ``sqrt(2)`` factors, which :meth:`_unscale` puts back into the statistics."""
        m, n = scores.shape[-2:]
        r = self._num_features(n)
        batch = broadcast_shapes(scores.shape[:-2], metric.batch_shape, returns.shape[:-1])
        buf = torch.empty((*batch, r + n, m), dtype=scores.dtype, device=scores.device)
        buf[..., 0, :] = 1.0
        w = metric.whiten_rows(scores.mT.expand(*batch, n, m), out=buf[..., 1 : 1 + n, :])
        torch.mul(w, w, out=buf[..., 1 + n : 1 + 2 * n, :])
        if n > 1:
            rows, cols = torch.triu_indices(n, n, offset=1, device=w.device)
            if n == 2:
                torch.mul(w[..., 0, :], w[..., 1, :], out=buf[..., 1 + 2 * n, :])
            else:
                torch.mul(w[..., rows, :], w[..., cols, :], out=buf[..., 1 + 2 * n : r, :])
        out = buf[..., r:, :]
        torch.mul(scores.mT.expand(out.shape), returns.unsqueeze(-2), out=out)  # R u
        return buf

    def _unscale(self, stats: Tensor, n: int) -> Tensor:
        """Statistics of the true features from those of :meth:`_rows`' unscaled rows."""
        r = self._num_features(n)
        factor = torch.ones(stats.shape[-1], dtype=stats.dtype, device=stats.device)
        factor[1 : 1 + n] = SQRT2
        factor[1 + 2 * n : r] = SQRT2
        return stats * (factor.unsqueeze(-1) * factor)

    def _gram(self, scores, metric):
        inner = metric.gram(scores)  # U G^-1 U^T
        z = (1 + inner.diagonal(dim1=-2, dim2=-1)).unsqueeze(-1)  # 1 + u^T G^-1 u
        return inner.add_(1.0).square_(), z

    def _reward_variance(self, base, scores):
        base = base.unsqueeze(-1) if base.dim() > 0 else base
        return base + self.reward_noise.return_variance * scores.square()  # batch x M x n

    def _posterior(self, mean, part, scale, metric, scores, extra):
        weight, _, _, dictionary = extra
        n = scores.shape[-1]
        z0 = 1 + n
        # weight space: a^T (I + S)^-1 a per noise column (batch x d' x 1 x 1); kernel space:
        # Z0 - B^T B with the root B (batch x d' x M x 1)
        var = part[..., 0, 0] if weight else z0 - part.square().sum(-2)[..., 0]
        if dictionary is not None:  # the exact prior variance's gap: Z0 - a^T a
            var = var + (z0 - dictionary.square().sum((-2, -1))).unsqueeze(-1)
        var = var.clamp_min(0.0) * scale.unsqueeze(-1)  # batch x d'
        var = var.expand(*mean.shape[:-2], n) if var.shape[-1] == 1 else var
        prior = (scale * z0).unsqueeze(-1).expand(*scale.shape, n)
        return GradientPosterior(
            mean[..., 0], DiagLinearOperator(var), metric, scores.shape[-2], prior
        )


class Model2(_BayesianEstimator):
    r"""BPG Model 2: a scalar GP on the return :math:`R(\xi)` with the Fisher kernel.

    The return is integrated against the gradient measure :math:`\nabla_\theta \Pr(\xi; \theta)`
    with kernel :math:`c + u^\top G^{-1} u'` (``c = n`` by default; ``bias=0`` for the papers'
    kernel): :math:`Z = U`, :math:`Z_0 = G`, and the posterior
    covariance is :math:`G - U^\top C U` (times the fitted scale). In kernel space (``n >= M``)
    it is kept lazy, as :math:`s^2 (G - B^\top B)` with ``B`` of size ``M x n``, and the
    posterior draws samples without forming it.

    Args:
        fisher: ``batch x n x n`` Fisher information: a dense tensor or a ``linear_operator``
            operator (estimated from the scores when omitted).
        noise: ``None`` (default, fitted by marginal likelihood) or a fixed noise, as in
            :class:`Model1`.
        reward_noise: a :class:`RewardNoise`, adding :math:`T \sigma_r^2 I`.
        bias: the kernel's constant :math:`c \ge 0`. It integrates to zero against the gradient
            measure, so it absorbs the mean return like a baseline. ``None`` (default) is
            :math:`c = n`, the mean diagonal :math:`E[u^\top G^{-1} u] = n` of the Fisher part:
            the best worst case on Table 2's bandit and Figure 1's LQR, and it carries over to
            larger policies, where an absolute constant does not (``docs/policy_gradient.md``,
            ``docs/scripts/bias_choice.py``). ``0`` is the papers' kernel.
        sparsify: an ALD threshold for Algorithm 1 with a dictionary, as in :class:`Model1`.
            With a structured Fisher operator the sparsified covariance is kept lazy too.
        noise_model: ``"homoscedastic"`` (default), ``"heteroscedastic"`` or ``"sandwich"``,
            as in :class:`Model1` (one fit for the whole gradient; the sandwich covariance is a
            dense ``n x n`` matrix).
    """

    def __init__(
        self,
        fisher: MetricLike | None = None,
        noise=None,
        reward_noise: RewardNoise | None = None,
        *,
        bias: float | None = None,
        sparsify: float | None = None,
        noise_model: str = "homoscedastic",
    ) -> None:
        super().__init__(fisher, noise, reward_noise, sparsify=sparsify, noise_model=noise_model)
        self.bias = None if bias is None else check_real(bias, "bias", minimum=0.0)

    def constant(self, n: int) -> float:
        """The kernel's constant :math:`c` for ``n`` parameters (``n`` when ``bias=None``)."""
        return float(n) if self.bias is None else self.bias

    def _num_features(self, n: int) -> int:
        return n + (1 if self.constant(n) > 0 else 0)

    def _kernel(self, metric):
        return FisherKernel(metric, bias=self.constant(metric.n))

    def _measure(self, metric):
        return ScoreGradientMeasure(metric)

    def _values(self, scores, returns):
        return returns.unsqueeze(-1)

    def _rows(self, scores, returns, metric):
        m, n = scores.shape[-2:]
        bias = self.constant(n)
        c = 1 if bias > 0 else 0
        batch = broadcast_shapes(scores.shape[:-2], metric.batch_shape, returns.shape[:-1])
        buf = torch.empty((*batch, c + n + 1, m), dtype=scores.dtype, device=scores.device)
        if c:
            buf[..., 0, :] = bias**0.5
        metric.whiten_rows(scores.mT.expand(*batch, n, m), out=buf[..., c : c + n, :])
        buf[..., c + n, :] = returns
        return buf

    def _unscale(self, stats: Tensor, n: int) -> Tensor:
        return stats

    def _lazy_dictionary(self, metric: Metric) -> bool:
        return not metric.is_dense

    def _sandwich_prior(self, metric: Metric, n: int, like: Tensor) -> Tensor:
        return metric.to_dense().to(like)

    def _gram(self, scores, metric):
        gram = metric.gram(scores)
        bias = self.constant(scores.shape[-1])
        return (gram.add_(bias) if bias > 0 else gram), scores

    def _reward_variance(self, base, scores):
        return base + self.reward_noise.return_variance

    def _posterior(self, mean, part, scale, metric, scores, extra):
        weight, noise, solve, dictionary = extra
        mean = mean[..., 0, :]
        prior = scale.unsqueeze(-1) * metric.diagonal()
        paths = scores.shape[-2]
        if weight:  # a^T (I + S)^-1 a: n <= M here, dense
            cov = part[..., 0, :, :]
            if dictionary is not None:  # the exact prior's gap: G - a^T a
                cov = cov + metric.to_dense() - dictionary.mT @ dictionary
            cov = 0.5 * (cov + cov.mT) * scale[..., None, None]
            return GradientPosterior(mean, cov, metric, paths, prior)
        s = scale.sqrt()
        root = part[..., 0, :, :] * s[..., None, None]  # batch x M x n
        cov = metric.scaled(scale).linear_operator() - LowRankRootLinearOperator(root.mT)
        sampler = _matheron(metric, scores, noise, solve, s, self.constant(scores.shape[-1]))
        return GradientPosterior(
            mean, cov, metric, paths, prior, sampler=sampler, structure=(scale, root.mT)
        )


def _matheron(metric: Metric, scores: Tensor, noise: Tensor, solve, s: Tensor, bias: float):
    r"""Centred draws of Model 2's kernel-space posterior without its ``n x n`` covariance.

    Jointly with the gradient :math:`g_0 \sim \mathcal N(0, G)`, the prior values at the paths
    are :math:`f_0 = U G^{-1} g_0 + \sqrt{c}\, e` (Cov :math:`(f_0, g_0) = U`, Var :math:`f_0 =
    K`), and :math:`g_0 - U^\top (K + \Sigma)^{-1} (f_0 + \varepsilon)` has the posterior
    covariance :math:`G - U^\top (K + \Sigma)^{-1} U` (Matheron's rule).
    """

    def draw(shape: torch.Size, generator: torch.Generator | None) -> Tensor:
        kw = {"dtype": scores.dtype, "device": scores.device, "generator": generator}
        g0 = metric.sample_noise(shape, generator)  # shape x n
        # einsum, not a broadcast matmul: that copies the M x n scores once per draw
        f0 = torch.einsum("...mn,...n->...m", scores, metric.solve(g0.unsqueeze(-1)).squeeze(-1))
        if bias > 0:
            f0 = f0 + bias**0.5 * torch.randn((*shape, 1), **kw)
        f0 = f0 + noise.squeeze(-2).sqrt() * torch.randn((*shape, scores.shape[-2]), **kw)
        update = torch.einsum("...m,...mn->...n", solve(f0), scores)  # U^T (K + Sigma)^-1 f0
        return s.unsqueeze(-1) * (g0 - update)

    return draw


#: the solves of the noise models that fit the full posterior's noise, by type
_EXCLUSIVE_SOLVES = {
    Heteroscedastic: _BayesianEstimator._heteroscedastic,
    Sandwich: _BayesianEstimator._sandwich,
}
