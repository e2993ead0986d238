r"""Noise models: how the observations' noise enters a BQ posterior, one small class each.

A noise model is an object, not a string: ``bq.integrate(kernel, measure, x, y,
noise=bq.noise.Sandwich())`` gives the sandwich posterior of a noisy integrand, and
``bq.pg.Model1(fisher=G, noise_model=bq.noise.Sandwich())`` the same model of a policy gradient.
The names ``"homoscedastic"``, ``"heteroscedastic"`` and ``"sandwich"`` remain aliases that build
the objects (:func:`as_noise_model`).

=====================  ========================================================================
class                  the observations' noise
=====================  ========================================================================
:class:`Fixed`         a known variance :math:`\sigma^2` (or per sample), unit-scale prior
:class:`Homoscedastic` one variance, fitted with the prior's output scale by marginal likelihood
:class:`Heteroscedastic` per sample, growing with the kernel's prior variance there (BPG models)
:class:`Sandwich`      the fitted model's mean, its variance from leave-one-out residuals
:class:`RewardNoise`   known i.i.d. noise on each of ``horizon`` rewards of a path (BPG models)
:class:`Sparse`        an ALD dictionary: the kernel projected on the points it keeps
=====================  ========================================================================

For a generic integrand (:func:`bq.integrate`) the fitted models work in kernel space through
one eigen-decomposition of the ``M x M`` kernel matrix (:mod:`bq.spectral`); for the policy
gradient models they use the models' features and sufficient statistics as well.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import gpytorch
import torch
from gpytorch.kernels import Kernel
from torch import Tensor

from bq import _linalg
from bq.embeddings.registry import resolve_pair
from bq.exceptions import InputDataError, UnsupportedError
from bq.inputs import check_points, check_values, kernel_like
from bq.measures import Measure
from bq.measures.base import check_measure
from bq.posterior import IntegralPosterior
from bq.spectral import Spectrum, fit_spectrum, gram_spectrum, spectral_posterior
from bq.validation import check_int, check_real

__all__ = [
    "PROFILE_EXPONENTS",
    "Fixed",
    "Heteroscedastic",
    "Homoscedastic",
    "NoiseModel",
    "RewardNoise",
    "Sandwich",
    "SandwichTerms",
    "Sparse",
    "as_noise_model",
    "cap_at_prior",
    "sandwich_eigen_space",
    "sandwich_kernel_space",
    "sandwich_weight_space",
]

#: exponents of the heteroscedastic noise profile :math:`k(x_i, x_i)^\gamma`, averaged with
#: marginal-likelihood weights
PROFILE_EXPONENTS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)

#: the smallest fitted noise-to-signal ratio
FLOOR_NOISE = 1e-8


class NoiseModel:
    """How the noise of the observations is modelled.

    A subclass says whether it fits the noise of the full posterior itself (:attr:`exclusive`)
    and gives the posterior of a generic integrand (:meth:`integral_posterior`); the policy
    gradient models of :mod:`bq.pg` choose their own, faster, solve by its type and read its
    parameters (a fixed variance, a floor, exponents, degrees of freedom, a threshold).

    Noise models are values: two are equal when their classes and parameters are, and a default
    instance is equal to (and hashes like) its alias, so ``Sandwich() == "sandwich"``.
    """

    #: whether the model fits the noise of the full posterior itself: then no fixed noise,
    #: reward noise or dictionary goes with it in the policy-gradient models
    exclusive: ClassVar[bool] = False

    #: the string that names the default instance of the class (see :func:`as_noise_model`)
    alias: ClassVar[str | None] = None

    def __eq__(self, other) -> bool:
        """Equal to a noise model of the same class and parameters, or to its alias."""
        if isinstance(other, str):
            return self.alias == other and self._is_default()
        if type(other) is not type(self):
            return NotImplemented
        return _same_fields(self, other)

    def __hash__(self) -> int:
        if self._is_default():
            return hash(self.alias)  # equal to its alias: the same hash
        return hash((type(self), *(_hashable(v) for v in _field_values(self))))

    def __str__(self) -> str:
        return self.alias if self._is_default() else repr(self)

    def _is_default(self) -> bool:
        """Whether this is its class's default instance (the one its alias names)."""
        if self.alias is None or not dataclasses.is_dataclass(self):
            return False
        return _same_fields(self, type(self)())

    def integral_posterior(
        self, kernel: Kernel, measure: Measure, x: Tensor, y: Tensor
    ) -> IntegralPosterior:
        """The posterior of :math:`\\int f \\, d\\nu` under this noise model (zero prior mean)."""
        raise UnsupportedError(
            f"{type(self).__name__} has no posterior for a generic integrand in bq.integrate; "
            "it applies to the policy-gradient models of bq.pg."
        )


@dataclass(frozen=True, eq=False)
class Fixed(NoiseModel):
    """A known noise variance: exactly what is added to the kernel matrix's diagonal.

    Args:
        variance: a number ``>= 0`` (``bq.integrate`` also takes the per-sample layouts of its
            ``noise`` argument as a tensor).
    """

    variance: float | Tensor = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.variance, Tensor):
            object.__setattr__(
                self, "variance", check_real(self.variance, "Fixed.variance", minimum=0.0)
            )


@dataclass(frozen=True, eq=False)
class Homoscedastic(NoiseModel):
    """One noise variance and the prior's output scale, fitted by marginal likelihood.

    The kernel is taken as the prior's shape: the posterior is that of :math:`s^2 k` with noise
    :math:`s^2 \\rho`, both chosen on a grid after one eigen-decomposition (the papers' model
    for Models 1 and 2, :func:`bq.fit_feature_scale_and_noise`).

    Args:
        floor: the smallest fitted ratio :math:`\\rho` (relative to the kernel's scale).
    """

    alias: ClassVar[str] = "homoscedastic"
    floor: float = FLOOR_NOISE

    def __post_init__(self) -> None:
        _check_floor(self)

    def integral_posterior(self, kernel, measure, x, y) -> IntegralPosterior:
        fit = _KernelFit.of(kernel, measure, x, y, self.floor)  # the outputs share the fit
        mean, root = spectral_posterior(
            fit.spectrum, fit.rho / fit.spectrum.unit_phi.square(), fit.z
        )
        return fit.posterior(mean, fit.scale * (fit.z0 - root.mT @ root))


@dataclass(frozen=True, eq=False)
class Heteroscedastic(NoiseModel):
    """Per-sample noise growing with the kernel's prior variance at the sample,
    :math:`s^2 \\rho\\, h_i^\\gamma`, averaged over the exponents ``gamma`` with marginal
    likelihood weights and the output scale integrated out (Student-t laws). For the policy
    gradient models (Models 1 and 2), whose kernels' prior variances differ from path to path.

    Args:
        exponents: the grid of :math:`\\gamma` (``0`` is the homoscedastic model).
        floor: the smallest fitted ratio.
    """

    exclusive: ClassVar[bool] = True
    alias: ClassVar[str] = "heteroscedastic"
    exponents: tuple[float, ...] = PROFILE_EXPONENTS
    floor: float = FLOOR_NOISE

    def __post_init__(self) -> None:
        _check_floor(self)
        try:
            exponents = tuple(float(e) for e in self.exponents)
        except (TypeError, ValueError) as exc:
            raise InputDataError(
                f"Expected `Heteroscedastic.exponents` as a sequence of numbers, got "
                f"{self.exponents!r}."
            ) from exc
        if not exponents or not all(math.isfinite(e) for e in exponents):
            raise InputDataError(
                "Expected `Heteroscedastic.exponents` as a non-empty sequence of finite numbers, "
                f"got {self.exponents!r}."
            )
        object.__setattr__(self, "exponents", exponents)


@dataclass(frozen=True, eq=False)
class Sandwich(NoiseModel):
    r"""The fitted homoscedastic model's posterior mean with a sandwich variance.

    The mean is :math:`W^\top y` with :math:`W = (K + \rho I)^{-1} Z` (unit-scale kernel, fitted
    ratio :math:`\rho` and scale :math:`s^2`). Its error is
    :math:`(W^\top f(X) - \int f) + W^\top \varepsilon`: the first term's variance under the
    prior is :math:`s^2 (Z_0 - 2 W^\top Z + W^\top K W)`, the second's is estimated sample by
    sample as :math:`\sum_i W_i W_i^\top \hat e_i^2` from the leave-one-out residuals
    :math:`\hat e_i`, instead of being read off the model's one noise level. Intervals are
    Student-t on the residual degrees of freedom :math:`M - \mathrm{tr}\, K (K + \rho I)^{-1}`
    (at least ``min_df``), and the variance is never above the prior's.

    Args:
        min_df: the fewest degrees of freedom of the intervals (``> 2``).
        floor: the smallest fitted ratio; no sample counts as quieter than it.
    """

    exclusive: ClassVar[bool] = True
    alias: ClassVar[str] = "sandwich"
    min_df: float = 3.0
    floor: float = FLOOR_NOISE

    def __post_init__(self) -> None:
        _check_floor(self)
        object.__setattr__(
            self, "min_df", check_real(self.min_df, "Sandwich.min_df", minimum=2.0, strict=True)
        )

    def integral_posterior(self, kernel, measure, x, y) -> IntegralPosterior:
        fit = _KernelFit.of(kernel, measure, x, y, self.floor)
        if fit.num_points <= 2:
            raise InputDataError(
                f"A sandwich posterior needs at least 3 points (a leave-one-out residual per "
                f"point of a fitted model); `x` has {fit.num_points}."
            )
        # each output on its own (its ratio, scale and residuals), as Model 1's components
        fits = [fit.column(j) for j in range(fit.y.shape[-1])]
        terms = [sandwich_kernel_space(f.gram, f.z, f.z0, f.y, f.rho.reshape(1, 1)) for f in fits]
        df = min(float(t.residual_df.clamp_min(self.min_df)) for t in terms)  # the fewest
        means, covs = [], []
        for f, t in zip(fits, terms, strict=True):
            cov = t.covariance(f.scale, self.floor)
            cov = 0.5 * (cov + cov.mT) * (df / (df - 2.0))
            means.append((t.weights.mT @ f.y).mT)  # 1 x m
            covs.append(cap_at_prior(cov, f.scale * f.z0))
        return fit.posterior(torch.cat(means), torch.stack(covs), df=df)


@dataclass(frozen=True, eq=False)
class RewardNoise(NoiseModel):
    r"""I.i.d. Gaussian noise of variance ``variance`` on each of ``horizon`` rewards of a path.

    The return then has variance :math:`T \sigma_r^2`: Model 2 adds :math:`T \sigma_r^2 I` to its
    kernel matrix; Model 1 adds :math:`T \sigma_r^2 \, \mathrm{diag}(u_{ij}^2)_i` for gradient
    component :math:`j` (the noise of :math:`R_i u_{ij}`; journal 6.2.1 and footnote 15). The
    prior's output scale is fitted by marginal likelihood under that known noise.
    """

    variance: float
    horizon: int

    def __post_init__(self):
        variance = check_real(self.variance, "RewardNoise.variance", minimum=0.0)
        horizon = check_int(self.horizon, "RewardNoise.horizon", minimum=1)
        object.__setattr__(self, "variance", variance)
        object.__setattr__(self, "horizon", horizon)

    @property
    def return_variance(self) -> float:
        """The variance of a path's return, :math:`T \\sigma_r^2`."""
        return self.horizon * self.variance


@dataclass(frozen=True, eq=False)
class Sparse(NoiseModel):
    """Algorithm 1 with a dictionary: the kernel projected on the samples kept by online ALD
    (:func:`bq.ald_dictionary` with ``threshold``), the prior variance kept exact. For the
    policy-gradient models, under a fixed or fitted homoscedastic noise.

    Args:
        threshold: the ALD threshold (``> 0``).
    """

    threshold: float

    def __post_init__(self) -> None:
        value = check_real(self.threshold, "Sparse.threshold", minimum=0.0, strict=True)
        object.__setattr__(self, "threshold", value)


def _check_floor(model: NoiseModel) -> None:
    """A noise model's ``floor``: a finite number ``>= 0``."""
    name = f"{type(model).__name__}.floor"
    object.__setattr__(model, "floor", check_real(model.floor, name, minimum=0.0))


def _field_values(model: NoiseModel) -> tuple:
    return tuple(getattr(model, f.name) for f in dataclasses.fields(model))


def _same_fields(a: NoiseModel, b: NoiseModel) -> bool:
    """Field by field (tensors by value), without copying."""
    if not dataclasses.is_dataclass(a):
        return a is b
    for x, y in zip(_field_values(a), _field_values(b), strict=True):
        if isinstance(x, Tensor) or isinstance(y, Tensor):
            if not (isinstance(x, Tensor) and isinstance(y, Tensor) and torch.equal(x, y)):
                return False
        elif x != y:
            return False
    return True


def _hashable(value):
    if isinstance(value, Tensor):
        return ("tensor", tuple(value.shape), value.sum().item())
    return value


def cap_at_prior(cov: Tensor, prior: Tensor) -> Tensor:
    """``cov`` with its eigenvalues relative to ``prior`` (SPD) capped at 1: the largest matrix
    below both in the Loewner order that shares ``cov``'s generalised eigenvectors. A posterior
    is never wider than its prior, even where a sandwich estimate of few samples would be. Where
    the prior is zero (an output scale fitted to zero values), the posterior is the point mass."""
    degenerate = ~(prior.diagonal(dim1=-2, dim2=-1) > 0).all(-1)  # batch
    if bool(degenerate.any()):
        eye = torch.eye(prior.shape[-1], dtype=prior.dtype, device=prior.device)
        safe = torch.where(degenerate[..., None, None], eye, prior)
        capped = cap_at_prior(torch.where(degenerate[..., None, None], 0.0, cov), safe)
        return torch.where(degenerate[..., None, None], 0.0, capped)
    chol = torch.linalg.cholesky(prior)
    inner = torch.linalg.solve_triangular(chol, cov, upper=False)
    inner = torch.linalg.solve_triangular(chol, inner.mT, upper=False)  # L^-1 Cov L^-T
    evals, evecs = torch.linalg.eigh(0.5 * (inner + inner.mT))
    if not bool((evals > 1.0).any()):
        return cov
    root = chol @ evecs
    return (root * evals.clamp(0.0, 1.0).unsqueeze(-2)) @ root.mT


@dataclass(frozen=True)
class SandwichTerms:
    r"""The pieces of a sandwich posterior (unit-scale prior, noise ratio ``lam``).

    Attributes:
        weights: ``W`` (``... x M x m``): the posterior mean is :math:`W^\top y`.
        loo: the leave-one-out residuals (``... x M x d``).
        bias: :math:`Z_0 - 2 W^\top Z + W^\top K W`, the prior variance of the interpolation
            error (``... x m x m``).
        residual_df: :math:`M - \mathrm{tr}\, H` with ``H`` the hat matrix (``...``).
    """

    weights: Tensor
    loo: Tensor
    bias: Tensor
    residual_df: Tensor

    def covariance(self, scale: Tensor, floor: float) -> Tensor:
        r"""The sandwich covariance before its Student-t inflation,
        :math:`s^2\, \mathrm{bias} + \sum_i W_i W_i^	op \hat e_i^2`, no sample quieter than
        ``floor`` times :math:`s^2` (an exact fit has no residual: its error is the floor's
        shrinkage); ``scale`` broadcasts against ``... x 1 x 1``."""
        noise = self.loo.square().clamp_min(floor * scale)
        return scale * self.bias + self.weights.mT @ (noise * self.weights)


def sandwich_weight_space(phi: Tensor, a: Tensor, y: Tensor, lam: Tensor) -> SandwichTerms:
    r""":class:`SandwichTerms` of features ``phi`` (``... x M x r``) with mean ``a`` (``... x r x
    m``): :math:`W = \Phi (\Phi^\top \Phi + \lambda I)^{-1} a`, leverages from the same
    factor. ``lam`` is ``... x 1 x 1``."""
    eye = torch.eye(phi.shape[-1], dtype=phi.dtype, device=phi.device)
    chol = _linalg.cholesky(phi.mT @ phi + lam * eye, name="sandwich precision")
    w = phi @ torch.cholesky_solve(a, chol)  # ... x M x m
    beta = torch.cholesky_solve(phi.mT @ y, chol)
    leverage = (phi * torch.cholesky_solve(phi.mT, chol).mT).sum(-1)
    loo = (y - phi @ beta) / (1.0 - leverage).clamp_min(1e-12).unsqueeze(-1)
    gap = a - phi.mT @ w
    return SandwichTerms(w, loo, gap.mT @ gap, phi.shape[-2] - leverage.sum(-1))


def sandwich_kernel_space(
    gram: Tensor, z: Tensor, z0: Tensor, y: Tensor, lam: Tensor
) -> SandwichTerms:
    r""":class:`SandwichTerms` of a kernel matrix ``gram`` (``... x M x M``), its mean ``z`` and
    initial variance ``z0``: :math:`W = (K + \lambda I)^{-1} Z`, leave-one-out residuals
    :math:`[C y]_i / C_{ii}`. ``lam`` is ``... x 1 x 1``."""
    eye = torch.eye(gram.shape[-1], dtype=gram.dtype, device=gram.device)
    chol = _linalg.cholesky(gram + lam * eye, name="sandwich kernel matrix")
    w = torch.cholesky_solve(z, chol)
    inv_diag = torch.cholesky_inverse(chol).diagonal(dim1=-2, dim2=-1)
    loo = torch.cholesky_solve(y, chol) / inv_diag.unsqueeze(-1)
    residual_df = lam[..., 0, 0] * inv_diag.sum(-1)  # M - tr(K (K + lam I)^-1)
    cross = w.mT @ z
    return SandwichTerms(w, loo, z0 - cross - cross.mT + w.mT @ gram @ w, residual_df)


def sandwich_eigen_space(
    evals: Tensor, vecs: Tensor, z: Tensor, z0: Tensor, y: Tensor, lam: Tensor
) -> SandwichTerms:
    r""":func:`sandwich_kernel_space`'s terms for ``d`` outputs that share their kernel matrix but
    have ratios of their own, from its eigen-decomposition :math:`K = V \operatorname{diag}(e)
    V^\top`: :math:`(K + \lambda_j I)^{-1} = V \operatorname{diag}(1 / (e + \lambda_j)) V^\top`,
    so the outputs cost one decomposition and a few matrix products, not ``d`` factorisations.

    Shapes: ``evals`` ``... x 1 x M``, ``vecs`` ``... x 1 x M x M``, ``z`` ``... x 1 x M x m``,
    ``z0`` ``... x m x m``, ``y`` ``... x d x M x 1`` and ``lam`` ``... x d x 1 x 1``.
    """
    evals, vecs, z = evals.clamp_min(0.0)[..., 0, :], vecs[..., 0, :, :], z[..., 0, :, :]
    inv = 1.0 / (evals.unsqueeze(-1) + lam[..., 0, 0].unsqueeze(-2))  # ... x M x d
    d, k = inv.shape[-1], z.shape[-1]
    yh = vecs.mT @ y[..., 0].mT  # ... x M x d: every output in one product
    inv_diag = vecs.square() @ inv  # the diagonals of (K + lam_j I)^-1, ... x M x d
    loo = (vecs @ (inv * yh)) / inv_diag
    zh = vecs.mT @ z  # ... x M x m
    scaled = (inv.unsqueeze(-1) * zh.unsqueeze(-2)).flatten(-2)  # ... x M x (d m)
    w = (vecs @ scaled).unflatten(-1, (d, k)).movedim(-2, -3)  # ... x d x M x m
    cross = torch.einsum("...ia,...ij,...ib->...jab", zh, inv, zh)
    fit = torch.einsum("...ia,...ij,...ib->...jab", zh, inv.square() * evals.unsqueeze(-1), zh)
    residual_df = lam[..., 0, 0] * inv.sum(-2)  # M - tr(K (K + lam I)^-1), ... x d
    return SandwichTerms(w, loo.mT.unsqueeze(-1), z0.unsqueeze(-3) - 2.0 * cross + fit, residual_df)


#: the string aliases of the fitted noise models
ALIASES: dict[str, type[NoiseModel]] = {
    "homoscedastic": Homoscedastic,
    "heteroscedastic": Heteroscedastic,
    "sandwich": Sandwich,
}


def as_noise_model(value, name: str = "noise_model") -> NoiseModel:
    """A :class:`NoiseModel` from itself or from an alias in :data:`ALIASES`."""
    if isinstance(value, NoiseModel):
        return value
    if isinstance(value, str) and value in ALIASES:
        return ALIASES[value]()
    raise InputDataError(
        f"Expected `{name}` to be a bq.noise.NoiseModel or one of {tuple(ALIASES)}, got {value!r}."
    )


@dataclass(frozen=True)
class _KernelFit:
    """A generic integrand's kernel-space pieces with the homoscedastic noise fitted (float64):
    the ``M x M`` kernel matrix, ``Z`` (``M x m``), ``Z0``, the values (``M x d``) and the
    fitted ratio and scale."""

    gram: Tensor
    z: Tensor
    z0: Tensor
    y: Tensor
    rho: Tensor
    scale: Tensor
    spectrum: Spectrum
    floor: float
    output_shape: torch.Size
    component_shape: torch.Size
    dtype: torch.dtype

    @classmethod
    def of(cls, kernel, measure, x, y, floor: float) -> _KernelFit:
        check_measure(measure)
        x = check_points(x, measure)
        Y, output_shape = check_values(y, x)
        if x.dim() > 2 or Y.dim() > 2 or measure.batch_shape or kernel.batch_shape:
            raise UnsupportedError(
                "A fitted noise model in bq.integrate takes one problem (x of shape `M x D`, no "
                f"batch dimensions), got x {tuple(x.shape)} and y {tuple(Y.shape)}."
            )
        pair = resolve_pair(kernel, measure.to(dtype=x.dtype, device=x.device))
        kernel = kernel_like(kernel, x)
        with torch.no_grad(), gpytorch.settings.lazily_evaluate_kernels(False):
            gram = kernel(x).to_dense().double()
            z, z0 = (t.double() for t in pair.kernel_mean_and_initial_variance(kernel, x))
        ys = Y.double()
        event = measure.event_shape
        return cls(gram, z, z0, ys, *_fitted(gram, ys, floor), floor, output_shape, event, x.dtype)

    def column(self, j: int) -> _KernelFit:
        """The fit of output ``j`` alone (itself when there is one output)."""
        if self.y.shape[-1] == 1:
            return self
        y = self.y[:, j : j + 1]
        rho, scale, spec = _fitted(self.gram, y, self.floor)
        return dataclasses.replace(self, y=y, rho=rho, scale=scale, spectrum=spec)

    @property
    def num_points(self) -> int:
        return self.gram.shape[-1]

    def posterior(self, mean: Tensor, cov: Tensor, df: float | None = None) -> IntegralPosterior:
        """The :class:`IntegralPosterior` of ``d x m`` means and ``d' x m x m`` covariances."""
        cov = cov if cov.dim() == 3 else cov.unsqueeze(0)
        mean, cov = mean.to(self.dtype), cov.expand(mean.shape[0], *cov.shape[-2:]).to(self.dtype)
        post = IntegralPosterior(mean, cov, self.output_shape, self.component_shape)
        post.df = df  # Student-t intervals where the law is a t
        return post


def _fitted(gram: Tensor, y: Tensor, floor: float) -> tuple[Tensor, Tensor, Spectrum]:
    """The homoscedastic fit of ``y`` under the kernel matrix: the ratio (at least ``floor``),
    the scale and the spectrum they came from."""
    spec = gram_spectrum(gram, y)
    rho, scale, _ = fit_spectrum(spec, None)
    return rho.clamp_min(floor), scale, spec
