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

from bq import embeddings
from bq._metric import Metric, MetricLike
from bq.exceptions import InputDataError
from bq.kernels.fisher import FisherKernel, QuadraticFisherKernel
from bq.measures import ScoreGradientMeasure, ScoreMeasure
from bq.noise import (
    ALIASES,
    FLOOR_NOISE,
    PROFILE_EXPONENTS,
    Fixed,
    Heteroscedastic,
    Homoscedastic,
    NoiseModel,
    RewardNoise,
    Sandwich,
    Sparse,
    as_noise_model,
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
from bq.pg.fisher_solves import (
    SolvePieces,
    heteroscedastic_posterior,
    homoscedastic_posterior,
    sandwich_posterior,
    sparse_posterior,
    statistics_posterior,
)
from bq.pg.interface import FisherModelEstimator, GradientEstimator
from bq.pg.monte_carlo import MonteCarlo
from bq.pg.posterior import GradientPosterior
from bq.validation import broadcast_shapes, check_real, spd_defect

#: the aliases of the noise models (kept for code that read them here)
NOISE_MODELS = tuple(ALIASES)

#: the noise models that fit the full posterior's noise: they take no `noise`, `reward_noise`
#: or `sparsify`
FITTED_NOISE_MODELS = tuple(name for name, cls in ALIASES.items() if cls.exclusive)

#: the fewest degrees of freedom of a sandwich posterior's Student-t intervals (the default)
SANDWICH_MIN_DF = Sandwich.min_df

__all__ = [
    "PROFILE_EXPONENTS",
    "GradientEstimator",
    "Model1",
    "Model2",
    "MonteCarlo",
    "RewardNoise",
]

SQRT2 = 2.0**0.5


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
    per_output: bool = False

    def __init__(
        self,
        fisher: MetricLike | None = None,
        noise=None,
        reward_noise: RewardNoise | None = None,
        *,
        sparsify: float | None = None,
        noise_model: str | NoiseModel | None = None,
    ) -> None:
        self.default_noise_model = noise_model is None
        noise_model = _default_noise_model(noise, reward_noise, sparsify, noise_model)
        noise, reward_noise, sparsify = _keywords_of(noise_model, noise, reward_noise, sparsify)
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
        floor = getattr(noise_model, "floor", None)  # a fitted noise model's own floor
        if floor is not None and floor != FLOOR_NOISE:
            self.floor_noise = floor

    @property
    def exclusive_noise(self) -> bool:
        """Whether the noise model fits the full posterior's noise itself (heteroscedastic,
        sandwich): then no fixed noise, reward noise or dictionary goes with it."""
        return self.noise_model.exclusive

    # -- the model: kernel pieces ------------------------------------------------------------
    @abc.abstractmethod
    def num_features(self, n: int) -> int: ...

    @abc.abstractmethod
    def kernel(self, metric: Metric) -> FisherKernel: ...

    @abc.abstractmethod
    def measure(self, metric: Metric): ...

    @abc.abstractmethod
    def values(self, scores: Tensor, returns: Tensor) -> Tensor:
        """The observations, ``batch x M x d``."""

    def features(self, scores: Tensor, metric: Metric) -> tuple[Tensor, Tensor]:
        """Features ``batch x M x r`` and their mean ``batch x r x m`` (weight space): the
        kernel's features and the registered embedding's feature mean."""
        kernel, mean = self._described(metric)
        return kernel.features(scores), mean

    @abc.abstractmethod
    def rows(self, scores: Tensor, returns: Tensor, metric: Metric) -> Tensor:
        """The features and the values as rows (``batch x (r + d) x M``)."""

    def feature_mean(self, metric: Metric) -> Tensor:
        """The features' mean (``r x m``) under the model's measure, from the embedding
        registered for the model's kernel and measure (:mod:`bq.embeddings.fisher`)."""
        return self._described(metric)[1]

    def _described(self, metric: Metric) -> tuple[FisherKernel, Tensor]:
        """The kernel and its features' mean for ``metric``, built once per metric: the
        repeated calls of an estimator built with its Fisher information, and the several
        uses within one call, pay for them once."""
        tracked = torch.is_grad_enabled() and any(p.requires_grad for p in metric.parts)
        key = (metric, self.kernel_key())
        cached = self.__dict__.get("_description")
        if tracked or cached is None or cached[0] is not key[0] or cached[1] != key[1]:
            kernel = self.kernel(metric)
            mean = embeddings.feature_mean(kernel, self.measure(metric))
            if tracked:  # a graph of its own for every call
                return kernel, mean
            cached = (*key, kernel, mean)
            self._description = cached
        return cached[2], cached[3]

    def kernel_key(self) -> object:
        """What the kernel depends on besides the metric (Model 2: its constant)."""
        return None

    @abc.abstractmethod
    def unscale(self, stats: Tensor, n: int) -> Tensor:
        """The statistics of the features from those of :meth:`rows`."""

    @abc.abstractmethod
    def gram(self, scores: Tensor, metric: Metric) -> tuple[Tensor, Tensor]:
        """The ``batch x M x M`` kernel matrix and the kernel mean ``batch x M x m``."""

    @abc.abstractmethod
    def reward_variance(self, base: Tensor, scores: Tensor) -> Tensor:
        """The total return noise: ``batch x M`` (shared by the outputs) or ``batch x M x d``."""

    @abc.abstractmethod
    def assemble(self, mean, cov, scale, metric, scores, extra: SolvePieces) -> GradientPosterior:
        """The gradient posterior from the integral's pieces (see :mod:`bq.pg.fisher_solves`)."""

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
            hint = (
                " (the default); build it with `noise_model='homoscedastic'` to give a noise"
                if self.default_noise_model
                else ""
            )
            raise InputDataError(
                f"An estimator with `noise_model={_alias(self.noise_model)!r}`{hint} fits its "
                "noise; do not give `noise` to `estimate`."
            )
        scores, returns, metric, noise = self._check(scores, returns, fisher, noise)
        solve = _EXCLUSIVE_SOLVES.get(type(self.noise_model))
        if solve is sandwich_posterior and self.default_noise_model and scores.shape[-2] < 3:
            solve = None  # no leave-one-out residual from one or two paths: the homoscedastic one
        if solve is not None:
            return solve(self, scores, self.values(scores, returns), metric)
        if self.sparsify is not None:
            return sparse_posterior(self, scores, self.values(scores, returns), metric, noise)
        m, n = scores.shape[-2:]
        tracked = torch.is_grad_enabled() and (
            scores.requires_grad
            or returns.requires_grad
            or any(p.requires_grad for p in metric.parts)
            or (noise is not None and noise.requires_grad)
        )
        positive = noise is None or bool((noise > 0).all())  # zero noise: kernel space
        if self.num_features(n) < m and self.reward_noise is None and positive and not tracked:
            post = statistics_posterior(self, scores, returns, metric, noise)
            if post is not None:
                return post
        return homoscedastic_posterior(self, scores, self.values(scores, returns), metric, noise)

    def sandwich_prior(self, metric: Metric, n: int, like: Tensor) -> Tensor:
        """The unit-scale prior variance of the integral (``k x k``)."""
        value = float(self.prior_variance_unit(n))
        return torch.full((1, 1), value, dtype=like.dtype, device=like.device)

    def prior_variance_unit(self, n: int) -> float:
        """The prior variance of one output's integral under the unit-scale prior."""
        return float(1 + n)

    def lazy_dictionary(self, metric: Metric) -> bool:
        """Whether a dictionary's posterior keeps its covariance as ``s^2 G - B^T B``."""
        return False


def _default_noise_model(noise, reward_noise, sparsify, noise_model) -> NoiseModel:
    """``noise_model`` as an object; ``None`` is :class:`~bq.noise.Sandwich`, or
    :class:`~bq.noise.Homoscedastic` when a fixed ``noise``, a ``reward_noise`` or ``sparsify``
    is given (the papers' model, which those options belong to)."""
    if noise_model is not None:
        return as_noise_model(noise_model)
    if noise is None and reward_noise is None and sparsify is None:
        return Sandwich()
    return Homoscedastic()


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


def _keywords_of(noise_model: NoiseModel, noise, reward_noise, sparsify):
    """``noise``, ``reward_noise`` and ``sparsify`` with what a :class:`~bq.noise.Fixed`,
    :class:`~bq.noise.RewardNoise` or :class:`~bq.noise.Sparse` noise model stands for."""
    if isinstance(noise_model, Fixed):
        noise = _one_of(noise_model, "noise", noise, noise_model.variance)
    elif isinstance(noise_model, RewardNoise):
        reward_noise = _one_of(noise_model, "reward_noise", reward_noise, noise_model)
    elif isinstance(noise_model, Sparse):
        sparsify = _one_of(noise_model, "sparsify", sparsify, noise_model.threshold)
    return noise, reward_noise, sparsify


def _one_of(noise_model: NoiseModel, name: str, given, implied):
    """What ``noise_model`` implies for the keyword ``name``; the keyword given too, and
    differently, is an error."""
    if given is not None and not (given is implied or _equal(given, implied)):
        raise InputDataError(
            f"`noise_model={noise_model!r}` and `{name}={given!r}` say different things; give "
            "one of them."
        )
    return implied


def _equal(a, b) -> bool:
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        return isinstance(a, Tensor) and isinstance(b, Tensor) and torch.equal(a, b)
    return a == b


def _alias(noise_model: NoiseModel):
    """The string alias of a default noise model (as users wrote it), else the object."""
    return noise_model.alias if noise_model == noise_model.alias else noise_model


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
        noise_model: ``None`` (default) is ``"sandwich"``: the fitted GP's mean with a
            leave-one-out sandwich variance and Student-t intervals, the calibrated posterior
            (``docs/calibration.md``); with fewer than 3 paths, which leave no residual to
            estimate it from, the default gives the homoscedastic posterior, and with a fixed
            ``noise``, a ``reward_noise`` or ``sparsify`` it is ``"homoscedastic"``, the
            model those options belong to. ``"homoscedastic"`` is the papers' noise (one fitted
            level for every path), ``"heteroscedastic"`` per-path noise growing with the
            kernel's prior variance at the path, the output scale integrated out (a Student-t
            posterior). The sandwich and the heteroscedastic models fit each component on its
            own, so the covariance stays diagonal. Or a :class:`bq.noise.NoiseModel`: the
            strings are aliases of ``Homoscedastic()``, ``Heteroscedastic()`` and
            ``Sandwich()``, whose parameters (``floor``, ``exponents``, ``min_df``) can be set;
            ``bq.noise.Fixed(v)``, ``RewardNoise(...)`` and ``Sparse(t)`` stand for ``noise=v``,
            ``reward_noise=`` and ``sparsify=t``.
    """

    per_output = True

    def num_features(self, n: int) -> int:
        return (n + 1) * (n + 2) // 2

    def kernel(self, metric):
        return QuadraticFisherKernel(metric)

    def measure(self, metric):
        return ScoreMeasure(metric)

    def values(self, scores, returns):
        return returns.unsqueeze(-1) * scores  # batch x M x n: one output per component

    def rows(self, scores, returns, metric):
        """Rows ``(1, w, w_i^2, w_i w_j (i < j), R u)``: the quadratic features without their
        ``sqrt(2)`` factors, which :meth:`unscale` puts back into the statistics."""
        m, n = scores.shape[-2:]
        r = self.num_features(n)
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

    def unscale(self, stats: Tensor, n: int) -> Tensor:
        """Statistics of the true features from those of :meth:`rows`' unscaled rows."""
        r = self.num_features(n)
        factor = torch.ones(stats.shape[-1], dtype=stats.dtype, device=stats.device)
        factor[1 : 1 + n] = SQRT2
        factor[1 + 2 * n : r] = SQRT2
        return stats * (factor.unsqueeze(-1) * factor)

    def gram(self, scores, metric):
        inner = metric.gram(scores)  # U G^-1 U^T
        z = (1 + inner.diagonal(dim1=-2, dim2=-1)).unsqueeze(-1)  # 1 + u^T G^-1 u
        return inner.add_(1.0).square_(), z

    def reward_variance(self, base, scores):
        base = base.unsqueeze(-1) if base.dim() > 0 else base
        return base + self.reward_noise.return_variance * scores.square()  # batch x M x n

    def assemble(self, mean, part, scale, metric, scores, extra):
        weight, dictionary = extra.weight_space, extra.dictionary_mean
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
        noise_model: ``None`` (default: ``"sandwich"``, or ``"homoscedastic"`` with a fixed
            ``noise``, a ``reward_noise`` or ``sparsify``; the homoscedastic posterior below 3
            paths), ``"homoscedastic"``, ``"heteroscedastic"`` or ``"sandwich"``, as in
            :class:`Model1` (one fit for the whole gradient; in kernel space the sandwich
            covariance is lazy too, :math:`s^2 G - B B^\top`), or a
            :class:`bq.noise.NoiseModel`.
    """

    def __init__(
        self,
        fisher: MetricLike | None = None,
        noise=None,
        reward_noise: RewardNoise | None = None,
        *,
        bias: float | None = None,
        sparsify: float | None = None,
        noise_model: str | NoiseModel | None = None,
    ) -> None:
        super().__init__(fisher, noise, reward_noise, sparsify=sparsify, noise_model=noise_model)
        self.bias = None if bias is None else check_real(bias, "bias", minimum=0.0)

    def kernel_key(self) -> object:
        return self.bias

    def constant(self, n: int) -> float:
        """The kernel's constant :math:`c` for ``n`` parameters (``n`` when ``bias=None``)."""
        return float(n) if self.bias is None else self.bias

    def num_features(self, n: int) -> int:
        return n + (1 if self.constant(n) > 0 else 0)

    def kernel(self, metric):
        return FisherKernel(metric, bias=self.constant(metric.n))

    def measure(self, metric):
        return ScoreGradientMeasure(metric)

    def values(self, scores, returns):
        return returns.unsqueeze(-1)

    def rows(self, scores, returns, metric):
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

    def unscale(self, stats: Tensor, n: int) -> Tensor:
        return stats

    def lazy_dictionary(self, metric: Metric) -> bool:
        return not metric.is_dense

    def sandwich_prior(self, metric: Metric, n: int, like: Tensor) -> Tensor:
        return metric.to_dense().to(like)

    def gram(self, scores, metric):
        gram = metric.gram(scores)
        bias = self.constant(scores.shape[-1])
        return (gram.add_(bias) if bias > 0 else gram), scores

    def reward_variance(self, base, scores):
        return base + self.reward_noise.return_variance

    def assemble(self, mean, part, scale, metric, scores, extra):
        weight, noise, solve = extra.weight_space, extra.noise, extra.solver
        dictionary = extra.dictionary_mean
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
    Heteroscedastic: heteroscedastic_posterior,
    Sandwich: sandwich_posterior,
}
