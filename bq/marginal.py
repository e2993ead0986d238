r"""Bayesian quadrature with the kernel's hyperparameters integrated out.

:func:`bq.integrate_fitted` plugs in the hyperparameters that maximise the marginal likelihood.
With a handful of points that point estimate is often confidently wrong: a lengthscale sent far
beyond the domain, an output scale fitted to the few values seen. This module treats the
hyperparameters as unknowns instead. The model is

.. math::
    f = \beta + \sigma g, \qquad g \sim \mathcal{GP}(0, k_\ell), \qquad
    p(\beta) \propto 1, \quad p(\sigma^2) \propto \sigma^{-2}, \quad
    \log \ell \sim \mathrm{Uniform}(\log a s, \log b s),

with :math:`k_\ell` the kernel at unit output scale, :math:`s` the standard deviation of the
points per coordinate and :math:`(a, b)` the ``lengthscale_range``. The constant
:math:`\beta` (``constant_mean``) and the scale :math:`\sigma^2` are integrated out in closed
form: given :math:`\ell`, with :math:`K` the kernel matrix, :math:`z` the kernel mean,
:math:`z_0` the initial variance, :math:`\mu` the mass of the measure and :math:`\nu = M - 1`
degrees of freedom,

.. math::
    \hat\beta = \frac{1^\top K^{-1} y}{1^\top K^{-1} 1}, \quad
    S^2 = (y - \hat\beta)^\top K^{-1} (y - \hat\beta), \quad
    p(y \mid \ell) \propto |K|^{-1/2} (1^\top K^{-1} 1)^{-1/2} S^{-\nu},

and the integral is Student-t with :math:`\nu` degrees of freedom, location
:math:`\hat\beta \mu + z^\top K^{-1} (y - \hat\beta)` and squared scale

.. math::
    \frac{S^2}{\nu} \Big(z_0 - z^\top K^{-1} z
      + \frac{(\mu - 1^\top K^{-1} z)^2}{1^\top K^{-1} 1}\Big),

the Bayes-Sard posterior (Karvonen, Oates and Sarkka, 2018) with the scale integrated out
(without the constant mean: :math:`\nu = M` and the last term drops). The lengthscales are
integrated numerically, by importance sampling in two stages: a scrambled Sobol sample of the
prior, then as many points from a Gaussian fitted to the first stage's weighted sample, all
weighted against the even mixture of both proposals. The posterior of the integral is the
weighted mixture of Student-t laws, a :class:`MarginalIntegralPosterior`.
"""

from __future__ import annotations

import copy
import math
import warnings

import gpytorch
import torch
from gpytorch.kernels import Kernel, ScaleKernel
from torch import Tensor

from bq.embeddings import initial_variance, kernel_mean
from bq.embeddings.registry import check_pair
from bq.exceptions import InputDataError, NumericalError, NumericalWarning, UnsupportedError
from bq.fitting import column_spread, constant_outputs, lengthscale_modules
from bq.measures import Measure
from bq.measures.base import check_measure
from bq.posterior import IntegralPosterior
from bq.posteriors import (
    as_sample_shape,
    bisect_quantiles,
    check_level,
    student_t_cdf,
    student_t_draws,
    student_t_quantile,
)
from bq.spectral import CHUNK_ENTRIES
from bq.validation import as_tensor, check_finite, check_generator, check_int, check_real

__all__ = ["MarginalIntegralPosterior", "integrate_marginal"]

#: the scrambled Sobol sequences of both stages are seeded with this, so the result is
#: a deterministic function of the data
SOBOL_SEED = 0


class MarginalIntegralPosterior(IntegralPosterior):
    r"""The posterior of a scalar integral with the hyperparameters integrated out: a weighted
    mixture of Student-t laws with ``df`` degrees of freedom.

    It follows the :class:`~bq.posteriors.Posterior` protocol with the mixture's law: ``mean``
    and ``variance`` are the mixture's moments (the variance is finite because ``df >= 3``);
    ``interval`` (alias ``confidence_interval``, 95 % by default) gives the mixture's
    equal-tailed quantiles, ``cdf`` its distribution function and ``sample`` draws from it.

    Attributes:
        weights: ``S`` importance weights of the lengthscale samples (they sum to one).
        lengthscales: ``S x L`` lengthscale samples (in the units of ``x``), one column per
            lengthscale of the kernel in the order of ``kernel.modules()``.
        locations: ``S`` Student-t locations, one per sample.
        scales: ``S`` Student-t scales.
        df: the degrees of freedom, ``M - 1`` with a constant mean and ``M`` without.
        log_evidence: ``S`` log marginal likelihoods (up to a constant shared by all samples).
        effective_sample_size: ``1 / sum(weights**2)``.
    """

    def __init__(self, weights, lengthscales, locations, scales, df, log_evidence) -> None:
        self.weights = weights
        self.lengthscales = lengthscales
        self.locations = locations
        self.scales = scales
        self.df = df
        self.log_evidence = log_evidence
        mean = (weights * locations).sum()
        spread = scales.square() * (df / (df - 2)) + (locations - mean).square()
        variance = (weights * spread).sum()
        super().__init__(mean.reshape(1, 1), variance.reshape(1, 1, 1), (), ())

    @property
    def effective_sample_size(self) -> float:
        return float(1.0 / self.weights.square().sum())

    def cdf(self, value) -> Tensor:
        """The mixture's distribution function at ``value`` (a number or a tensor of any
        shape)."""
        value = check_finite(as_tensor(value, "value", like=self.locations), "value")
        live = self.weights > 0
        w, loc, scale = self.weights[live], self.locations[live], self.scales[live]
        diff = value.unsqueeze(-1) - loc
        point = scale == 0  # a component with no spread is a step at its location
        t = torch.where(point, torch.zeros_like(diff), diff / torch.where(point, 1.0, scale))
        probs = student_t_cdf(self.df, t)
        probs = torch.where(point, (diff >= 0).to(probs), probs)
        return (w * probs).sum(-1)

    def interval(self, level: float | None = None) -> tuple[Tensor, Tensor]:
        """Equal-tailed credible interval of the mixture: its ``(1 - level) / 2`` and
        ``(1 + level) / 2`` quantiles, found by bisection between the components' quantiles
        (``level`` 0.95 when ``None``)."""
        value = check_level(self.default_level if level is None else level)
        probs = torch.tensor([0.5 - value / 2, 0.5 + value / 2], dtype=self.dtype)
        live = self.weights > 0
        loc, scale = self.locations[live], self.scales[live]
        quantiles = student_t_quantile(self.df, probs).to(self.dtype)
        component = loc + scale * quantiles.to(loc).unsqueeze(-1)  # 2 x S
        low, high = component.min(-1).values, component.max(-1).values
        ends = bisect_quantiles(self.cdf, probs.to(loc), low, high)
        return ends[0], ends[1]

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] | int = (),
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Draws of the integral, ``sample_shape``: a component by its weight, then a Student-t
        draw from it (by inversion)."""
        sample_shape = as_sample_shape(sample_shape)
        check_generator(generator)
        count = math.prod(sample_shape)
        if count == 0:
            return self.locations.new_empty(sample_shape)
        index = torch.multinomial(self.weights, count, replacement=True, generator=generator)
        t = student_t_draws(self.df, count, generator, like=self.locations)
        draws = self.locations[index] + self.scales[index] * t
        return draws.reshape(sample_shape)

    def __repr__(self) -> str:
        return (
            f"MarginalIntegralPosterior(samples={self.weights.numel()}, df={self.df}, "
            f"effective_sample_size={self.effective_sample_size:.1f})"
        )


def integrate_marginal(
    kernel: Kernel,
    measure: Measure,
    x: Tensor,
    y: Tensor,
    *,
    constant_mean: bool = True,
    num_samples: int = 256,
    lengthscale_range: tuple[float, float] = (0.05, 50.0),
    nugget: float = 1e-8,
) -> MarginalIntegralPosterior:
    r"""The posterior of :math:`\int f \, d\nu` with the lengthscales, the output scale and the
    constant mean integrated out (see the module's docstring for the model).

    Meant for deterministic integrands evaluated at a few points, where the marginal-likelihood
    point estimate of :func:`bq.integrate_fitted` is least reliable. It costs ``num_samples``
    factorisations of an ``M x M`` matrix and embeddings (batched), so it is for small ``M``.

    Args:
        kernel: a kernel whose dependence on ``x`` is through its lengthscales alone, with a
            closed-form embedding under ``measure``: ``RBFKernel`` (one lengthscale or one per
            dimension) or one-dimensional ``MaternKernel`` parts (``active_dims``), in sums and
            products, optionally under one outermost ``ScaleKernel``; no priors or bounded
            lengthscale constraints. Its current hyperparameters are not used (the output
            scale is integrated out) and it is not modified.
        measure: a measure with a closed-form embedding for ``kernel`` and no batch or
            components (a scalar integral).
        x: ``M x D`` points (``M >= 4`` with a constant mean, ``M >= 3`` without).
        y: ``M`` values of the integrand.
        constant_mean: a constant prior mean with a flat prior (integrated out); ``False`` for
            a zero mean.
        num_samples: the number of lengthscale samples (an even integer ``>= 2``); half come
            from the prior, half from the second-stage proposal.
        lengthscale_range: ``(a, b)`` with ``0 < a < b``: the prior of each lengthscale is
            log-uniform between ``a`` and ``b`` times the standard deviation of ``x`` along its
            coordinate (the mean over its coordinates for a lengthscale shared by several).
        nugget: a jitter added to the diagonal of the unit-scale kernel matrix, relative to its
            mean diagonal (``>= 0``).

    Returns:
        A :class:`MarginalIntegralPosterior`, computed and returned in float64 (the kernel
        matrices of long lengthscales are nearly singular; ``nugget`` is raised to at least
        ``M`` times float64's machine epsilon). When ``y`` is constant (affine in nothing: every
        value equal under a constant mean, every value zero without) the data say nothing of
        the output scale; the posterior is then a point mass and a
        :class:`~bq.exceptions.NumericalWarning` says so.

    Raises:
        InputDataError: a bad argument, before any kernel evaluation.
        UnsupportedError: a kernel or measure outside the scope above.
        NumericalError: no lengthscale sample gives a positive definite kernel matrix.

    Example:
        >>> import torch, gpytorch, bq
        >>> nu = bq.measures.UniformMeasure(torch.zeros(1, dtype=torch.float64), torch.ones(1))
        >>> x = torch.linspace(0.05, 0.95, 8, dtype=torch.float64).unsqueeze(-1)
        >>> kernel = gpytorch.kernels.MaternKernel(nu=0.5)
        >>> post = bq.integrate_marginal(kernel, nu, x, torch.exp(x[:, 0]))
        >>> lower, upper = post.confidence_interval(0.9)
        >>> bool(lower < torch.e - 1 < upper)
        True
    """
    x, y, mean_terms, options = _check_arguments(
        kernel, measure, x, y, constant_mean, num_samples, lengthscale_range, nugget
    )
    num_samples, low, high, nugget = options
    # float64 throughout: the kernel matrices of long lengthscales are nearly singular
    x, y = x.to(torch.float64), y.to(torch.float64)
    measure = measure.to(dtype=torch.float64, device=x.device)
    nugget = max(nugget, x.shape[0] * torch.finfo(torch.float64).eps)
    spreads = _lengthscale_spreads(kernel, x)
    log_low = math.log(low) + spreads.log()  # L
    width = math.log(high) - math.log(low)
    constant = bool(constant_outputs(y, constant_mean).all())
    # y in units of order one: the posterior is affine-equivariant, so it is mapped back exactly
    shift = y.mean() if constant_mean else torch.zeros((), dtype=x.dtype, device=x.device)
    unit = column_spread((y - shift).unsqueeze(-1), centre=False).reshape(())
    y_unit = (y - shift) / unit

    def evaluate(theta: Tensor) -> tuple[Tensor, Tensor, Tensor, int]:
        return _components(kernel, measure, x, y_unit, theta.exp(), mean_terms, nugget)

    half, dims = num_samples // 2, spreads.numel()
    first = log_low + width * _sobol(dims, half, SOBOL_SEED, x)
    ev1, loc1, scale1, failed1 = evaluate(first)
    if not torch.isfinite(ev1).any():
        raise NumericalError(
            f"No lengthscale sample in `lengthscale_range` {(low, high)} gave a positive definite "
            f"kernel matrix for `x` {tuple(x.shape)}; raise `nugget` ({nugget:g})."
        )
    centre, root = _second_proposal(first, ev1, width)
    u = _sobol(dims, half, SOBOL_SEED + 1, x).clamp(1e-12, 1 - 1e-12)
    second = centre + math.sqrt(2.0) * torch.erfinv(2 * u - 1) @ root.mT  # Gaussian quantiles
    ev2, loc2, scale2, failed2 = evaluate(second)
    theta, log_ev = torch.cat([first, second]), torch.cat([ev1, ev2])
    weights = _importance_weights(theta, log_ev, log_low, width, centre, root)
    locations = torch.cat([loc1, loc2]) * unit + shift * measure.mass.to(x).reshape(())
    scales = torch.cat([scale1, scale2]) * unit
    df = x.shape[0] - (1 if constant_mean else 0)
    post = MarginalIntegralPosterior(
        weights.detach(), theta.exp(), locations.detach(), scales.detach(), df, log_ev.detach()
    )
    _warn(post, failed1 + failed2, num_samples, nugget, constant_mean if constant else None, unit)
    return post


def _second_proposal(first: Tensor, log_ev: Tensor, width: float) -> tuple[Tensor, Tensor]:
    """The second stage's Gaussian proposal: the centre and the Cholesky root of twice the
    covariance of the first stage's weighted sample, widened by 5 % of the prior's width."""
    w1 = torch.softmax(log_ev, 0)
    centre = (w1.unsqueeze(-1) * first).sum(0)
    dev = first - centre
    cov = 2.0 * (w1[:, None, None] * dev.unsqueeze(-1) * dev.unsqueeze(-2)).sum(0)
    eye = torch.eye(first.shape[-1], dtype=first.dtype, device=first.device)
    cov = cov + (0.05 * width) ** 2 * eye
    return centre, torch.linalg.cholesky(cov)


def _importance_weights(theta, log_ev, log_low, width, centre, root) -> Tensor:
    """Normalised weights of the log-lengthscales ``theta`` against the even mixture of the
    log-uniform prior and the Gaussian proposal; zero outside the prior."""
    dims = theta.shape[-1]
    inside = ((theta >= log_low) & (theta <= log_low + width)).all(-1)
    log_prior = torch.where(inside, -dims * math.log(width), -math.inf)
    gauss = torch.distributions.MultivariateNormal(centre, scale_tril=root).log_prob(theta)
    log_proposal = torch.logaddexp(log_prior, gauss) - math.log(2.0)
    log_w = torch.where(inside, log_ev + log_prior - log_proposal, -math.inf)
    weights = torch.softmax(log_w, 0)
    return torch.where(torch.isfinite(log_w), weights, torch.zeros_like(weights))


def _warn(post, failed: int, num_samples: int, nugget: float, constant: bool | None, unit):
    """The warnings of :func:`integrate_marginal` (``constant`` is ``constant_mean`` when ``y``
    is constant, else ``None``), attributed to its caller."""
    if failed:
        warnings.warn(
            f"{failed} of {num_samples} lengthscale samples gave a kernel matrix that "
            f"could not be factorised (relative nugget {nugget:.3g}); they get no weight, which "
            "cuts the prior down to the others. Raise `nugget` or narrow `lengthscale_range`.",
            NumericalWarning,
            stacklevel=3,
        )
    if constant is not None:
        warnings.warn(
            "`y` is constant"
            + (" (every value equal)" if constant else " (zero)")
            + ": the data carry no information on the output scale, so the posterior of the "
            "integral is a point mass at its mean. It is not a certainty about the integrand "
            "away from `x`.",
            NumericalWarning,
            stacklevel=3,
        )
    elif not (0 < float(post.variance) < math.inf):
        warnings.warn(
            f"The posterior variance of the integral is {float(post.variance):g} in float64 "
            f"(`y` has a scale of {float(unit):.3g}): its square falls outside the range of "
            "floats. The mean, `cdf` and `interval` are still right.",
            NumericalWarning,
            stacklevel=3,
        )


def _check_arguments(kernel, measure, x, y, constant_mean, num_samples, lengthscale_range, nugget):
    """Validate every argument before any kernel evaluation."""
    if not isinstance(kernel, Kernel):
        raise UnsupportedError(
            f"Expected `kernel` to be a GPyTorch Kernel, got {type(kernel).__name__}."
        )
    check_measure(measure)
    if measure.batch_shape != torch.Size() or measure.num_components != 1:
        raise UnsupportedError(
            "Expected a `measure` with no batch shape and one component (a scalar integral), "
            f"got batch shape {tuple(measure.batch_shape)} and {measure.num_components} "
            "components."
        )
    x = check_finite(as_tensor(x, "x"), "x")
    if x.dim() == 1 and measure.dim == 1:
        x = x.unsqueeze(-1)
    if x.dim() != 2 or x.shape[-1] != measure.dim:
        raise InputDataError(
            f"Expected `x` of shape `M x {measure.dim}` for a measure on R^{measure.dim} (no "
            f"batch dimensions), got {tuple(x.shape)}."
        )
    y = check_finite(as_tensor(y, "y", dtype=x.dtype, device=x.device), "y")
    if y.shape != x.shape[:1]:
        raise InputDataError(
            f"Expected `y` of shape `{x.shape[0]}` (one value per point), got {tuple(y.shape)}."
        )
    if not isinstance(constant_mean, bool):
        raise InputDataError(
            f"Expected `constant_mean` to be a bool, got {type(constant_mean).__name__}."
        )
    needed = 4 if constant_mean else 3
    if x.shape[0] < needed:
        raise InputDataError(
            f"Expected at least {needed} points in `x` (the Student-t posterior needs 3 degrees "
            f"of freedom for a finite variance), got {x.shape[0]}."
        )
    num_samples = check_int(num_samples, "num_samples", minimum=2)
    if num_samples % 2:
        raise InputDataError(f"Expected an even `num_samples`, got {num_samples}.")
    if not isinstance(lengthscale_range, tuple | list) or len(lengthscale_range) != 2:
        raise InputDataError(
            f"Expected `lengthscale_range` as a pair (a, b), got {lengthscale_range!r}."
        )
    low = check_real(lengthscale_range[0], "lengthscale_range[0]", minimum=0.0, strict=True)
    high = check_real(lengthscale_range[1], "lengthscale_range[1]", minimum=low, strict=True)
    nugget = check_real(nugget, "nugget", minimum=0.0)
    _check_kernel_scope(kernel)
    check_pair(kernel, measure)
    mass = measure.mass
    return x, y, (constant_mean, mass), (num_samples, low, high, nugget)


def _check_kernel_scope(kernel: Kernel) -> None:
    """Lengthscale kernels in sums and products, with at most one (outermost) ScaleKernel."""
    modules = lengthscale_modules(kernel)
    if not modules:
        raise UnsupportedError(
            f"`integrate_marginal` integrates over lengthscales: expected `kernel` built from "
            f"RBFKernel or MaternKernel (sums, products, one outermost ScaleKernel; no "
            f"priors or bounded constraints), got {type(kernel).__name__} with "
            f"{'no lengthscale' if modules == [] else 'a part that is not of that kind'}."
        )
    inner = kernel.base_kernel if isinstance(kernel, ScaleKernel) else kernel
    if any(isinstance(m, ScaleKernel) for m in inner.modules()):
        raise UnsupportedError(
            "Expected at most one ScaleKernel in `kernel`, outermost: the output scale is "
            "integrated out as one factor, so relative scales inside a sum are not defined."
        )
    if any(m.batch_shape != torch.Size() for m in kernel.modules() if isinstance(m, Kernel)):
        raise UnsupportedError("Expected a `kernel` with no batch shape.")


def _lengthscale_spreads(kernel: Kernel, x: Tensor) -> Tensor:
    """The standard deviation of ``x`` along each lengthscale's coordinates (``L``)."""
    spread = column_spread(x, centre=True)  # D
    parts = []
    for module in lengthscale_modules(kernel):
        dims = module.active_dims
        sub = spread if dims is None else spread[dims]
        count = module.lengthscale.shape[-1]
        parts.append(sub if count == sub.numel() else sub.mean().expand(count))
    return torch.cat(parts)


def _sobol(dims: int, count: int, seed: int, like: Tensor) -> Tensor:
    engine = torch.quasirandom.SobolEngine(dims, scramble=True, seed=seed)
    return engine.draw(count, dtype=torch.float64).to(like)


def _batched(kernel: Kernel, lengthscales: Tensor) -> Kernel:
    """A copy of ``kernel`` without its (outermost) ScaleKernel, with a batch of ``S``
    lengthscale settings."""
    batch = torch.Size([lengthscales.shape[0]])
    base = kernel.base_kernel if isinstance(kernel, ScaleKernel) else kernel
    copied = copy.deepcopy(base).to(lengthscales)
    column = 0
    for module in lengthscale_modules(copied):
        count = module.lengthscale.shape[-1]
        values = lengthscales[:, column : column + count].unsqueeze(-2)
        column += count
        raw = module.raw_lengthscale_constraint.inverse_transform(values)
        module.raw_lengthscale = torch.nn.Parameter(raw.detach().clone(), requires_grad=False)
    for module in copied.modules():
        if isinstance(module, Kernel):
            module._batch_shape = batch
    return copied


def _components(kernel, measure, x, y, lengthscales, mean_terms, nugget):
    """Log evidence, Student-t location and scale for each row of ``lengthscales`` (float64),
    and the number of rows whose kernel matrix could not be factorised."""
    constant_mean, mass = mean_terms
    num = x.shape[0]
    chunk = max(1, CHUNK_ENTRIES // (num * num))
    out = [[], [], []]
    failed = 0
    eye = torch.eye(num, dtype=x.dtype, device=x.device)
    nu = num - 1 if constant_mean else num
    mass = mass.to(x).reshape(())
    for start in range(0, lengthscales.shape[0], chunk):
        part = _batched(kernel, lengthscales[start : start + chunk])
        with torch.no_grad(), gpytorch.settings.lazily_evaluate_kernels(False):
            z = kernel_mean(part, measure, x)[..., 0]  # S x M (checks the pair's shapes first)
            z0 = initial_variance(part, measure).reshape(-1)  # S
            gram = part(x).to_dense()
        level = gram.diagonal(dim1=-2, dim2=-1).mean(-1)
        gram = gram + (nugget * level)[:, None, None] * eye
        chol, info = torch.linalg.cholesky_ex(gram)
        good = info == 0
        chol = torch.where(good[:, None, None], chol, eye)
        # whitened vectors L^-1 [y, z, 1]: every quadratic form below is a sum of squares
        rhs = torch.stack([y.expand_as(z), z, torch.ones_like(z)], -1)  # S x M x 3
        w_y, w_z, w_1 = torch.linalg.solve_triangular(chol, rhs, upper=False).unbind(-1)
        logdet = 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        if constant_mean:
            a = w_1.square().sum(-1)
            beta = (w_1 * w_y).sum(-1) / a
            w_r = w_y - beta[:, None] * w_1
            location = beta * mass + (w_z * w_r).sum(-1)
            gap = mass - (w_1 * w_z).sum(-1)
            var0 = z0 - w_z.square().sum(-1) + gap.square() / a
            log_ev = -0.5 * logdet - 0.5 * a.log()
        else:
            w_r = w_y
            location = (w_z * w_r).sum(-1)
            var0 = z0 - w_z.square().sum(-1)
            log_ev = -0.5 * logdet
        s2 = w_r.square().sum(-1)
        log_ev = log_ev - 0.5 * nu * s2.clamp_min(torch.finfo(x.dtype).tiny).log()
        # a variance below zero beyond rounding is a factorisation that cannot be trusted
        sane = var0 >= -(torch.finfo(x.dtype).eps ** 0.5) * z0.abs()
        failed += int((~good).sum()) + int((good & ~sane).sum())
        good = good & sane & torch.isfinite(log_ev) & torch.isfinite(location)
        scale = (s2 / nu * var0.clamp_min(0.0)).sqrt()
        out[0].append(torch.where(good, log_ev, -math.inf))
        out[1].append(torch.where(good, location, 0.0))
        out[2].append(torch.where(good, scale, 0.0))
    return (*(torch.cat(o) for o in out), failed)
