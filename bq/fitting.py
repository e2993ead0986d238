"""Type-II maximum likelihood for the kernel hyperparameters and the noise, then integrate."""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import warnings
from dataclasses import dataclass

import gpytorch
import torch
from gpytorch.constraints import GreaterThan, Positive
from gpytorch.kernels import (
    AdditiveKernel,
    Kernel,
    MaternKernel,
    ProductKernel,
    RBFKernel,
    RQKernel,
    ScaleKernel,
)
from linear_operator.utils.errors import NotPSDError
from torch import Tensor

from bq.embeddings.registry import resolve_pair
from bq.exceptions import InputDataError, NumericalError, NumericalWarning
from bq.inputs import check_kernel, check_outputs
from bq.integrate import integrate
from bq.measures import Measure
from bq.measures.base import check_measure
from bq.posterior import IntegralPosterior
from bq.spectral import (
    feature_spectrum,
    fit_spectrum,
    near_best,
    power_of_two,
    rms_of_paths,
    sorted_mean,
    standard_units,
)
from bq.validation import (
    as_tensor,
    broadcast_batch,
    check_finite,
    check_int,
    check_positive,
    check_real,
    on_device,
    rcond_tolerance,
    relative_eigenvalues,
)

__all__ = [
    "FitResult",
    "fit_feature_scale",
    "fit_feature_scale_and_noise",
    "fit_hyperparameters",
    "integrate_fitted",
]


@dataclass(frozen=True)
class FitResult:
    """Fitted hyperparameters.

    Attributes:
        kernel: the fitted kernel: the same object that was passed in, moved to the data's
            dtype and device and fitted in place once the fit has succeeded.
        noise: the fitted (or fixed) noise variance, a 0-d tensor.
        prior_mean: the fitted constant prior mean per output (``d``), or ``None`` for a zero mean.
        log_marginal_likelihood: the exact log marginal likelihood at the optimum (summed over
            outputs), per data point.
    """

    kernel: Kernel
    noise: Tensor
    prior_mean: Tensor | None
    log_marginal_likelihood: float


class _GP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, kernel, mean):
        super().__init__(x, y, likelihood)
        self.mean_module = mean
        self.covar_module = kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _initialise(kernel: Kernel, x: Tensor, y: Tensor, constant_mean: bool) -> None:
    """Data-driven starting values (in standardised units): lengthscales from the spread of x,
    the output scale from the variance of y (its mean square under a zero prior mean)."""
    spread = column_spread(x, centre=True).clamp_min(1e-3)  # D
    level = y.var() if constant_mean and y.numel() > 1 else y.square().mean()
    for module in kernel.modules():
        if isinstance(module, gpytorch.kernels.ScaleKernel):
            module.outputscale = level.clamp_min(1e-6).item()
        if getattr(module, "has_lengthscale", False):
            ell = module.lengthscale
            dims = module.active_dims
            sub = spread if dims is None else spread[dims]
            if ell.shape[-1] == 1:
                sub = sub.mean().reshape(1)
            if sub.shape[-1] == ell.shape[-1]:
                module.lengthscale = sub.expand_as(ell).to(ell)


# kernels whose value depends on x only through (x - x') / lengthscale: rescaling x rescales the
# lengthscale and nothing else
_LENGTHSCALE_KERNELS = (RBFKernel, MaternKernel, RQKernel)
_CONTAINERS = (ScaleKernel, AdditiveKernel, ProductKernel)


def _rms(values: Tensor, dim: int) -> Tensor:
    """Root mean square along ``dim`` (sorted sums), safe from overflow and underflow."""
    unit = power_of_two(values, dim)
    return unit.squeeze(dim) * sorted_mean((values / unit).square(), dim).sqrt()


def column_spread(values: Tensor, *, centre: bool) -> Tensor:
    """Per-column scale of ``M x k`` values, permutation invariant (sorted sums).

    The standard deviation (``centre``) or the root mean square; a column with no spread
    relative to its magnitude falls back on the root mean square, and a zero column on 1.
    """
    rms = _rms(values, 0)
    if centre:
        mean = sorted_mean(values / 2, 0) * 2  # halved: no overflow near the largest float
        std = _rms(values - mean, 0)
        tiny = std <= rcond_tolerance(values.dtype, values.shape[0]) * rms
        scale = torch.where(tiny, rms, std)
    else:
        scale = rms
    return torch.where(scale > 0, scale, torch.ones_like(scale))


def lengthscale_modules(kernel: Kernel) -> list[Kernel] | None:
    """The modules whose lengthscales carry the units of ``x``, or ``None`` when some part of
    the kernel depends on ``x`` otherwise (a linear or a Fisher kernel, a prior, a bounded
    constraint): then ``x`` is not rescaled."""
    found = []
    for module in kernel.modules():
        if not isinstance(module, Kernel):
            continue
        if list(module.named_priors()):
            return None
        if isinstance(module, _LENGTHSCALE_KERNELS):
            if type(module.raw_lengthscale_constraint) is not Positive:
                return None
            found.append(module)
        elif not isinstance(module, _CONTAINERS):
            return None
    return found


def _amplitude_modules(kernel: Kernel) -> list[ScaleKernel] | None:
    """Output scales that, multiplied by ``c``, multiply the kernel by ``c`` (``None``: none)."""
    if list(kernel.named_priors()):
        return None
    if isinstance(kernel, ScaleKernel):
        return [kernel] if type(kernel.raw_outputscale_constraint) is Positive else None
    if isinstance(kernel, AdditiveKernel):
        parts = [_amplitude_modules(k) for k in kernel.kernels]
        return None if any(p is None for p in parts) else [m for p in parts for m in p]
    if isinstance(kernel, ProductKernel):
        for k in kernel.kernels:
            part = _amplitude_modules(k)
            if part is not None:
                return part
    return None


@dataclass
class _Standardisation:
    """``x = x' * x_scale`` (per dimension) and ``y = y' * y_scale + y_shift`` (per output)."""

    x_scale: Tensor  # D
    y_scale: Tensor  # 0-d
    y_shift: Tensor  # d
    lengthscales: list[Kernel]
    amplitudes: list[ScaleKernel]

    def lengthscale_factor(self, module: Kernel) -> Tensor:
        dims = module.active_dims
        sub = self.x_scale if dims is None else self.x_scale[dims]
        ell = module.lengthscale
        return sub if ell.shape[-1] == sub.shape[-1] else sub[:1]

    def kernel_to_standard(self) -> None:
        with torch.no_grad():
            for module in self.lengthscales:
                module.lengthscale = module.lengthscale / self.lengthscale_factor(module)
            for module in self.amplitudes:
                module.outputscale = module.outputscale / self.y_scale.square()

    def lengthscales_to_user(self) -> None:
        with torch.no_grad():
            for module in self.lengthscales:
                module.lengthscale = module.lengthscale * self.lengthscale_factor(module)

    def amplitudes_to_user(self) -> None:
        with torch.no_grad():
            for module in self.amplitudes:
                module.outputscale = module.outputscale * self.y_scale * self.y_scale


def _standardisation(kernel: Kernel, x: Tensor, y: Tensor, constant_mean: bool) -> _Standardisation:
    """Centring and scaling of ``x`` (``M x D``) and ``y`` (``M x d``), all permutation invariant.

    ``x`` is scaled (never shifted: the kernels it applies to are stationary) by its standard
    deviation per dimension when every lengthscale is one per dimension, by one common scale
    otherwise. ``y`` is shifted by its mean only under a constant prior mean, and scaled (by its
    standard deviation, or its root mean square under a zero mean) only when the kernel has an
    output scale to absorb it.
    """
    one = torch.ones((), dtype=x.dtype, device=x.device)
    lengthscales = lengthscale_modules(kernel)
    if lengthscales:
        per_dim = column_spread(x, centre=True)
        ard = all(m.lengthscale.shape[-1] > 1 or x.shape[-1] == 1 for m in lengthscales)
        x_scale = per_dim if ard else _rms(per_dim, 0).expand(x.shape[-1])
    else:
        lengthscales, x_scale = [], one.expand(x.shape[-1])
    y_shift = sorted_mean(y, 0) if constant_mean else torch.zeros_like(y[0])
    amplitudes = _amplitude_modules(kernel)
    if amplitudes:
        spread = column_spread(y.reshape(-1, 1) if not constant_mean else y, centre=constant_mean)
        y_scale = _rms(spread, 0)
    else:
        amplitudes, y_scale = [], one
    return _Standardisation(x_scale.clone(), y_scale, y_shift, lengthscales, amplitudes)


def _check_fit_arguments(
    kernel, x, y, noise, min_noise, constant_mean, max_iter, initialize, measure=None
):
    """Validate every argument of :func:`fit_hyperparameters` (and, given a ``measure``, what
    :func:`bq.integrate` checks of the pair) before any work; the kernel is left alone."""
    check_kernel(kernel)
    x, Y = _check_fit_data(x, y, measure)
    if noise is not None:
        noise = check_real(noise, "noise", minimum=0.0)
    min_noise = check_real(min_noise, "min_noise", minimum=0.0)
    max_iter = check_int(max_iter, "max_iter", minimum=1)
    for flag, name in ((constant_mean, "constant_mean"), (initialize, "initialize")):
        if not isinstance(flag, bool):
            raise InputDataError(f"Expected `{name}` to be a bool, got {type(flag).__name__}.")
    _check_fit_kernel(kernel, x, measure)
    return x, Y, noise, min_noise, max_iter


def _check_fit_data(x, y, measure: Measure | None) -> tuple[Tensor, Tensor]:
    """``x`` as ``M x D`` (``D`` the measure's dimension, if any) and ``y`` as ``M x d``."""
    given = x
    x = check_finite(as_tensor(x, "x"), "x")
    if x.dim() == 1:
        x = x.unsqueeze(-1)
    if x.dim() != 2 or x.shape[-1] == 0:
        raise InputDataError(
            f"Expected `x` of shape `M x D` (D >= 1; no batch dimensions), got {tuple(x.shape)}."
        )
    if measure is not None and x.shape[-1] != measure.dim:
        raise InputDataError(
            f"Expected `x` of shape `M x {measure.dim}` for a measure on R^{measure.dim}, got "
            f"shape {tuple(torch.as_tensor(given).shape)}."
        )
    y = check_finite(as_tensor(y, "y", dtype=x.dtype, device=x.device), "y")
    Y, _ = check_outputs(y, x)
    if Y.dim() != 2 or Y.shape[-1] == 0:
        raise InputDataError(
            f"Expected `y` of shape `{x.shape[0]}` or `{x.shape[0]} x d` (no batch dimensions), "
            f"got {tuple(y.shape)}."
        )
    if x.shape[-2] < 2:
        raise InputDataError(
            f"Fitting hyperparameters needs at least 2 points in `x`, got {x.shape[-2]}."
        )
    return x, Y


def _check_fit_kernel(kernel: Kernel, x: Tensor, measure: Measure | None) -> None:
    """An unbatched kernel whose lengthscales fit ``x``, with an embedding under ``measure``."""
    batched = [m for m in kernel.modules() if isinstance(m, Kernel) and m.batch_shape]
    if batched:
        raise InputDataError(
            "Hyperparameters are fitted to one problem at a time: expected a `kernel` without "
            f"batch dimensions, got {type(batched[0]).__name__} of batch shape "
            f"{tuple(batched[0].batch_shape)}."
        )
    dim = x.shape[-1]
    if measure is None:
        check_lengthscales(kernel, dim, f"`x` has {_coordinates(dim)}")
        return
    # a pair without a closed form fails here, as in bq.integrate, rather than after the fit
    resolve_pair(kernel, measure.to(dtype=x.dtype, device=x.device))
    check_lengthscales(kernel, dim, f"the measure lives on R^{dim}")


def check_lengthscales(kernel: Kernel, dim: int, where: str, called: bool = True) -> None:
    """Before any work, refuse a lengthscale count other than 1 or the number of coordinates
    each part of the kernel sees (``dim``, or its ``active_dims``), and an ``ard_num_dims``
    other than that number where GPyTorch's ``__call__`` checks it. ``where`` says what ``dim``
    is, for the message (``"the measure lives on R^3"``).

    ``ScaleKernel`` calls its base kernel's ``forward`` (the same coordinates, its
    ``active_dims`` unused); sums and products call their parts. Other kernels built on others
    are left to their own checks.
    """
    active = kernel.active_dims
    if called and active is not None:
        dims = active.tolist()
        if any(not 0 <= d < dim for d in dims):
            raise InputDataError(
                f"Expected the `active_dims` of {type(kernel).__name__} to be coordinates in "
                f"[0, {dim}) ({where}), got {dims}."
            )
        dim, where = len(dims), f"its active_dims {dims} give it {_coordinates(len(dims))}"
    if getattr(kernel, "has_lengthscale", False):
        count = kernel.lengthscale.shape[-1]
        ard = kernel.ard_num_dims
        if count not in (1, dim) or (called and ard is not None and ard != dim):
            num = count if ard is None else ard
            raise InputDataError(
                f"{type(kernel).__name__} has {num} lengthscale{'' if num == 1 else 's'} but "
                f"{where}; set ard_num_dims={dim} (or active_dims) to match."
            )
    if isinstance(kernel, ScaleKernel):
        check_lengthscales(kernel.base_kernel, dim, where, called=False)
    elif isinstance(kernel, AdditiveKernel | ProductKernel):
        for part in kernel.kernels:
            check_lengthscales(part, dim, where)


def _coordinates(num: int) -> str:
    return f"{num} coordinate{'' if num == 1 else 's'}"


def _working_copy(kernel: Kernel, x: Tensor) -> Kernel:
    """A copy of ``kernel`` in ``x``'s dtype and device, to fit: the kernel given is changed
    only by :func:`_adopt`, once the whole fit has succeeded."""
    return copy.deepcopy(kernel).to(dtype=x.dtype, device=x.device)


def _adopt(kernel: Kernel, fitted: Kernel, x: Tensor) -> None:
    """Move ``kernel`` to ``x``'s dtype and device and give it the hyperparameters of its
    fitted copy (in place: the documented effect of a fit)."""
    kernel.to(dtype=x.dtype, device=x.device)
    with torch.no_grad():
        kernel.load_state_dict(fitted.state_dict())


@dataclass
class _StandardFit:
    """A fit done in standardised units; the kernel's lengthscales are back in ``x``'s units,
    its output scales still in standardised units."""

    kernel: Kernel
    std: _Standardisation
    noise: Tensor  # standardised
    prior_mean: Tensor | None  # standardised, d
    log_marginal_likelihood: float  # in y's units


def _likelihood(noise, min_noise: float, y_var: float, std: _Standardisation, x: Tensor):
    """The Gaussian likelihood of the standardised fit: a fixed ``noise`` (in ``y``'s units), or
    a fitted one bounded below by ``min_noise`` times the variance of ``y``."""
    if noise is not None:
        likelihood = gpytorch.likelihoods.GaussianLikelihood(noise_constraint=GreaterThan(0.0))
        likelihood = likelihood.to(x)
        fixed = torch.as_tensor(noise, dtype=x.dtype, device=x.device) / std.y_scale.square()
        likelihood.noise = fixed.clamp_min(1e-300)
        likelihood.raw_noise.requires_grad_(False)
        return likelihood
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=GreaterThan(min_noise * y_var)
    ).to(x)
    likelihood.noise = max(1e-3 * y_var, 2 * min_noise * y_var)
    return likelihood


def _fit_model(kernel, x, Y, noise, min_noise, constant_mean: bool, initialize: bool):
    """The standardisation, the standardised data and the GP of a fit, in training mode."""
    std = _standardisation(kernel, x, Y, constant_mean)
    xs = x / std.x_scale
    train_y = ((Y - std.y_shift) / std.y_scale).mT  # d x M: one batch entry per output
    if initialize:
        _initialise(kernel, xs, train_y, constant_mean)
    else:
        std.kernel_to_standard()
    y_var = float(train_y.var().clamp_min(1e-12)) if train_y.numel() > 1 else 1.0
    likelihood = _likelihood(noise, min_noise, y_var, std, x)
    if constant_mean:
        mean = gpytorch.means.ConstantMean(batch_shape=torch.Size([train_y.shape[0]])).to(x)
        mean.constant.data = sorted_mean(train_y, -1)
    else:
        mean = gpytorch.means.ZeroMean()
    model = _GP(xs, train_y, likelihood, kernel, mean)
    model.train()
    likelihood.train()
    return std, xs, train_y, model


def _fit(kernel, x, Y, *, noise, min_noise, constant_mean, max_iter, initialize) -> _StandardFit:
    """Fit ``kernel`` (a working copy in ``x``'s dtype) to checked ``M x D`` inputs and
    ``M x d`` outputs, in place. Every GPyTorch module of the fit is built on ``x``'s device
    (not built on the default device and moved there); the optimisation runs outside that
    context, which would cost each of its torch calls a dispatch."""
    with on_device(x.device):
        std, xs, train_y, model = _fit_model(
            kernel, x, Y, noise, min_noise, constant_mean, initialize
        )
    likelihood, mean = model.likelihood, model.mean_module
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        with gpytorch.settings.max_cholesky_size(10_000):
            loss = -mll(model(xs), train_y).sum()
        loss.backward()
        return loss

    try:
        with warnings.catch_warnings():
            # the line search may probe hyperparameters whose kernel matrix needs jitter
            warnings.filterwarnings("ignore", message="A not p.d., added jitter")
            if params:
                optimizer.step(closure)
        with torch.no_grad(), gpytorch.settings.max_cholesky_size(10_000):
            value = mll(model(xs), train_y).sum().item()
    except (NotPSDError, RuntimeError) as exc:
        raise NumericalError(
            f"The marginal likelihood could not be evaluated while fitting `kernel` "
            f"({type(kernel).__name__}) to `x` {tuple(x.shape)} and `y`: {exc}"
        ) from exc
    if not math.isfinite(value):
        raise NumericalError(
            "The marginal likelihood is not finite at the fitted hyperparameters of `kernel`."
        )
    std.lengthscales_to_user()
    # log p(y) = log p(y') - M d log(y_scale); GPyTorch's value is per point, summed over outputs
    value -= train_y.shape[0] * math.log(float(std.y_scale))
    fitted_mean = mean.constant.detach().clone() if constant_mean else None
    return _StandardFit(
        kernel, std, likelihood.noise.detach().reshape(()).clone(), fitted_mean, value
    )


def _to_user_units(fit: _StandardFit, noise: float | None) -> FitResult:
    """Move the output scales into ``y``'s units; say so when they overflow."""
    std = fit.std
    fit.std.amplitudes_to_user()
    if noise is not None:
        user_noise = torch.as_tensor(noise, dtype=fit.noise.dtype, device=fit.noise.device)
    else:
        user_noise = fit.noise * std.y_scale * std.y_scale
    prior_mean = None if fit.prior_mean is None else std.y_shift + std.y_scale * fit.prior_mean
    overflow = not torch.isfinite(user_noise) or any(
        not torch.isfinite(m.outputscale).all() for m in std.amplitudes
    )
    if overflow:
        warnings.warn(
            f"The fitted output scale and noise, in the units of `y` squared, overflow "
            f"{user_noise.dtype} (`y` has a scale of {float(std.y_scale):.3g}): they are inf. "
            "The fit itself is done in standardised units: bq.integrate_fitted still gives a "
            "finite posterior mean.",
            NumericalWarning,
            stacklevel=3,
        )
    return FitResult(fit.kernel, user_noise.clone(), prior_mean, fit.log_marginal_likelihood)


def fit_hyperparameters(
    kernel: Kernel,
    x: Tensor,
    y: Tensor,
    *,
    noise: float | None = None,
    min_noise: float = 1e-6,
    constant_mean: bool = False,
    max_iter: int = 200,
    initialize: bool = True,
) -> FitResult:
    """Fit ``kernel``'s hyperparameters (and the noise) by GPyTorch's exact marginal likelihood.

    The outputs of a multi-output ``y`` share the kernel and the noise. The kernel is fitted in
    place (moved to ``x``'s dtype and device); L-BFGS with a strong-Wolfe line search does the
    work, on a copy, so that the kernel is changed only once the fit has succeeded: a refused
    argument or a failed fit leaves it exactly as it was.

    The optimisation runs on standardised data, so that its result does not depend on the units:
    ``x`` is divided by its standard deviation (per dimension when the lengthscales are, by one
    common scale otherwise) when the kernel's lengthscales carry all of its dependence on ``x``
    (``RBFKernel``, ``MaternKernel``, ``RQKernel`` under ``ScaleKernel``, sums and products), and
    ``y`` is centred (under ``constant_mean``) and divided by its standard deviation (its root
    mean square under a zero mean) when the kernel has an output scale to absorb it. The fitted
    posterior is then equivariant to rescaling: fitting ``c * y`` multiplies the output scale and
    the noise by ``c**2`` and the prior mean by ``c``, fitting ``a * x`` multiplies the
    lengthscales by ``|a|`` (up to round-off in the optimiser's iterates). Kernels with priors or
    bounded constraints are fitted in the units given. The returned hyperparameters are always in
    the units of ``x`` and ``y``.

    Args:
        kernel: a GPyTorch kernel (typically ``ScaleKernel(RBFKernel(ard_num_dims=D))``).
        x: ``M x D`` inputs (``M >= 2``).
        y: ``M`` or ``M x d`` observations.
        noise: a fixed noise variance (``>= 0``, in the units of ``y`` squared); ``None``
            (default) fits it too.
        min_noise: lower bound of a fitted noise (``>= 0``), relative to the variance of ``y``.
        constant_mean: fit a constant prior mean per output instead of a zero mean.
        max_iter: L-BFGS iterations (an integer ``>= 1``).
        initialize: start from data-driven lengthscales and output scale (recommended); ``False``
            starts from the kernel's current values.

    Returns:
        A :class:`FitResult`. When ``|y|`` is so large (beyond about ``1e154`` in float64) that
        the output scale or the noise in the units of ``y`` squared overflows, they are ``inf``
        and a :class:`~bq.exceptions.NumericalWarning` says so.

    Raises:
        InputDataError: a bad argument, before any work: shapes, finite data, the options, a
            kernel with batch dimensions, or a lengthscale count (``ard_num_dims``) other than
            the number of coordinates of ``x`` the kernel sees.
        NumericalError: the marginal likelihood cannot be evaluated (or is not finite); the
            kernel is left unchanged.
    """
    x, Y, noise, min_noise, max_iter = _check_fit_arguments(
        kernel, x, y, noise, min_noise, constant_mean, max_iter, initialize
    )
    work = _working_copy(kernel, x)
    fit = _fit(
        work,
        x,
        Y,
        noise=noise,
        min_noise=min_noise,
        constant_mean=constant_mean,
        max_iter=max_iter,
        initialize=initialize,
    )
    result = _to_user_units(fit, noise)
    _adopt(kernel, work, x)
    return dataclasses.replace(result, kernel=kernel)


def integrate_fitted(
    kernel: Kernel,
    measure: Measure,
    x: Tensor,
    y: Tensor,
    **fit_kwargs,
) -> IntegralPosterior:
    """Fit the hyperparameters by marginal likelihood, then :func:`bq.integrate` in one call.

    ``fit_kwargs`` go to :func:`fit_hyperparameters`. The fitted noise is passed to
    :func:`bq.integrate` as ``noise`` and a fitted constant mean as ``prior_mean``. The integral
    is computed on the standardised outputs and scaled back, so ``integrate_fitted(c * y)`` has
    mean ``c`` times and standard deviation ``|c|`` times those of ``integrate_fitted(y)``, even
    where ``c * y`` is too large for its square (the variance then overflows to ``inf``, with a
    :class:`~bq.exceptions.NumericalWarning`; the mean stays right).

    As with :func:`fit_hyperparameters`, the kernel is fitted in place (moved to ``x``'s dtype
    and device, its hyperparameters in the units of ``x`` and ``y``) once the fit and the
    integral have succeeded. Everything :func:`bq.integrate` checks is checked before the fit:
    the measure, an embedding for the (kernel, measure) pair, ``x`` against the measure's
    dimension, ``y``, the lengthscale count against that dimension, and the fit's options; a
    refused call or a failed fit leaves the kernel exactly as it was.

    Raises:
        InputDataError: a bad argument (see :func:`fit_hyperparameters`), ``x`` not on the
            measure's space, or a kernel whose lengthscales do not match it.
        UnsupportedError: the pair has no registered embedding (as in :func:`bq.integrate`).
        NumericalError: the fit or the integral failed.

    Example:
        >>> import torch, gpytorch, bq
        >>> nu = bq.measures.GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)
        >>> x = nu.sample(30, generator=torch.Generator().manual_seed(0))
        >>> kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
        >>> post = bq.integrate_fitted(kernel, nu, x, torch.sin(x[:, 0]) + x[:, 0] ** 2)
        >>> abs(float(post.mean) - 1.0) < 3 * float(post.stddev) + 1e-3
        True
    """
    defaults = _fit_defaults()
    unknown = set(fit_kwargs) - set(defaults)
    if unknown:
        named = ", ".join(f"`{name}`" for name in sorted(unknown))
        raise InputDataError(
            f"Unknown keyword argument(s) {named} of `integrate_fitted`; expected some of "
            f"{', '.join(sorted(defaults))} (passed to `fit_hyperparameters`)."
        )
    check_measure(measure)
    options = {**defaults, **fit_kwargs}
    x, Y, noise, min_noise, max_iter = _check_fit_arguments(
        kernel, x, y, **options, measure=measure
    )
    checked = {"noise": noise, "min_noise": min_noise, "max_iter": max_iter}
    work = _working_copy(kernel, x)
    fit = _fit(work, x, Y, **{**options, **checked})
    std = fit.std
    y_t = as_tensor(y, "y", dtype=x.dtype, device=x.device)
    with torch.no_grad():
        prior_mean = None
        if fit.prior_mean is not None:
            prior_mean = fit.prior_mean + std.y_shift / std.y_scale
            if y_t.dim() == 1:
                prior_mean = prior_mean.reshape(())
        post = integrate(
            work, measure, x, y_t / std.y_scale, noise=fit.noise, prior_mean=prior_mean
        )
        mean = post._mean * std.y_scale
        cov = post._cov * std.y_scale * std.y_scale
    _to_user_units(fit, noise)
    _adopt(kernel, work, x)
    _warn_if_constant(y_t, options["constant_mean"])
    if not torch.isfinite(cov).all():
        warnings.warn(
            f"The posterior variance of the integral overflows {cov.dtype} (`y` has a scale of "
            f"{float(std.y_scale):.3g}): it is inf; the posterior mean is finite.",
            NumericalWarning,
            stacklevel=2,
        )
    return IntegralPosterior(mean, cov, post.output_shape, post.component_shape)


def constant_outputs(y: Tensor, constant_mean: bool) -> Tensor:
    """Which outputs of ``M`` or ``M x d`` values carry no information on the output scale:
    every value equal under a constant mean, every value zero under a zero mean."""
    Y = y.reshape(y.shape[0], -1)
    return (Y[:1] == Y).all(0) if constant_mean else (Y == 0).all(0)


def _warn_if_constant(y: Tensor, constant_mean: bool) -> None:
    """Say so when an output of ``y`` carries no information on the output scale."""
    Y = y.reshape(y.shape[0], -1)
    flat = constant_outputs(Y, constant_mean)
    if bool(flat.any()):
        which = "every value equal" if constant_mean else "every value zero"
        warnings.warn(
            f"`y` is constant ({which}) for {int(flat.sum())} of {Y.shape[-1]} output(s): "
            "its output scale fits to the lower bound, so the posterior variance of the "
            "integral is near zero. It is not a certainty about the integrand away from `x`.",
            NumericalWarning,
            stacklevel=3,
        )


def _fit_defaults() -> dict:
    """The keyword options of :func:`fit_hyperparameters` with their defaults."""
    return {
        name: p.default
        for name, p in inspect.signature(fit_hyperparameters).parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    }


def _check_features(features, y, grid, grid_name: str) -> tuple[Tensor, Tensor, Tensor | None]:
    """Validate ``batch x M x r`` features, ``batch x M x d`` observations and a grid."""
    features = check_finite(as_tensor(features, "features"), "features")
    if features.dim() < 2 or features.shape[-2] == 0 or features.shape[-1] == 0:
        raise InputDataError(
            "Expected `features` of shape `batch x M x r` with M, r >= 1, got "
            f"{tuple(features.shape)}."
        )
    y = check_finite(as_tensor(y, "y", like=features), "y")
    if y.dim() < 2 or y.shape[-2] != features.shape[-2] or y.shape[-1] == 0:
        raise InputDataError(
            f"Expected `y` of shape `batch x {features.shape[-2]} x d` (d >= 1) to match "
            f"`features` {tuple(features.shape)}, got {tuple(y.shape)}."
        )
    broadcast_batch(features.shape[:-2], y.shape[:-2], names=("features", "y"))
    if grid is not None:
        grid = check_positive(as_tensor(grid, grid_name, like=features), grid_name)
        if grid.dim() != 1 or grid.numel() == 0:
            raise InputDataError(
                f"Expected `{grid_name}` as a non-empty 1-d grid, got shape {tuple(grid.shape)}."
            )
    return features, y, grid


def fit_feature_scale_and_noise(
    features: Tensor,
    y: Tensor,
    *,
    ratios: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    r"""Empirical Bayes for a kernel with explicit features: output scale and noise-to-signal ratio.

    For :math:`y_j = \Phi w_j + \varepsilon_j`, :math:`w_j \sim \mathcal{N}(0, s^2 I)`,
    :math:`\varepsilon_j \sim \mathcal{N}(0, s^2 \rho I)` (the kernel :math:`s^2 \Phi \Phi^\top`,
    noise :math:`s^2 \rho`), the marginal likelihood is maximised over :math:`\rho` on a log grid,
    with :math:`s^2` profiled out in closed form. Everything goes through one eigen-decomposition
    of the ``r x r`` matrix :math:`\Phi^\top \Phi`, so thousands of independent problems are
    fitted at once.

    The posterior mean of an integral depends on :math:`\rho` only, so pass ``noise=rho`` to
    :func:`bq.integrate` with the unit-scale kernel and multiply the covariance by :math:`s^2`.

    The fit does not depend on units, and its answer is well defined on degenerate data:

    * ``y`` and the features are divided by their root mean squares (per problem) first, and the
      grid is relative to the features' mean square :math:`\bar\phi^2`: scaling ``y`` by ``c``
      leaves :math:`\rho` unchanged and multiplies :math:`s^2` by ``c**2``; scaling the features
      by ``a`` multiplies :math:`\rho` by ``a**2`` and divides :math:`s^2` by ``a**2``.
    * Eigenvalues of :math:`\Phi^\top \Phi` below :func:`bq.validation.rcond_tolerance` of the
      largest are exactly zero (fewer distinct paths than features, zero features), and so is a
      residual of ``y`` outside the features' span below that fraction of :math:`\|y\|^2`.
    * Grid points whose likelihoods agree to :data:`TIE_RTOL` of its scale are ties, broken
      towards the smallest :math:`\rho` (the largest prior scale: the least confident posterior).
      Zero features, for instance, leave the likelihood flat in :math:`\rho`.
    * When ``y`` is identically zero, the likelihood is maximised by :math:`s^2 = 0`: the fit
      returns ``scale = 0`` and the smallest :math:`\rho` (the posterior is the point mass at
      zero, the limit of ``c * y`` as ``c -> 0``).

    The result is deterministic and the same for any order of the paths.

    Args:
        features: ``batch x M x r`` features :math:`\Phi`.
        y: ``batch x M x d`` observations (the ``d`` outputs share the hyperparameters).
        ratios: grid of candidate :math:`\rho / \bar\phi^2`, positive (default: 61 values from
            1e-8 to 1e4).

    Returns:
        ``(rho, scale)``: the fitted ratio and output scale :math:`s^2`, each ``batch``-shaped.
    """
    features, y, ratios = _check_features(features, y, ratios, "ratios")
    if features.dtype != torch.float64:  # the Gram matrix squares Phi's condition number
        rho, scale = fit_feature_scale_and_noise(features.double(), y.double(), ratios=ratios)
        return rho.to(features.dtype), scale.to(features.dtype)
    rho, scale, _ = fit_spectrum(feature_spectrum(features, y), ratios)
    return rho, scale


def fit_feature_scale(
    features: Tensor,
    y: Tensor,
    noise: Tensor,
    *,
    scales: Tensor | None = None,
    num_features: int | None = None,
) -> Tensor:
    r"""Empirical Bayes output scale of an explicit-feature kernel under a known diagonal noise.

    For :math:`y_j = \Phi w_j + \varepsilon_j`, :math:`w_j \sim \mathcal{N}(0, s^2 I)`,
    :math:`\varepsilon_j \sim \mathcal{N}(0, D_j)` with known :math:`D_j`, the marginal likelihood
    is maximised over :math:`s^2` on a log grid, through one eigen-decomposition of
    :math:`\Phi^\top D_j^{-1} \Phi` per output.

    As in :func:`fit_feature_scale_and_noise`, the fit is done on standardised data (``y`` and
    the noise's square root divided by the root mean square of ``y``, the features by theirs;
    the grid is relative to :math:`\overline{y^2} / \bar\phi^2`), so scaling ``y`` by ``c`` and
    the noise by ``c**2`` multiplies :math:`s^2` by ``c**2``; eigenvalues below a relative
    threshold are zero; near-ties go to the largest :math:`s^2` (the least confident posterior).
    When ``y`` is identically zero, the scale of the noise takes the place of ``y``'s.

    Args:
        features: ``batch x M x r`` features :math:`\Phi`.
        y: ``batch x M x d`` observations.
        noise: ``batch x d' x M`` positive variances (``d'`` is 1 or ``d``).
        scales: candidate :math:`s^2 \bar\phi^2 / \overline{y^2}`, positive (default: 81
            values from 1e-6 to 1e10).

        num_features: the number of features of the kernel that ``features`` stand for, when
            they approximate one with more (a Nystrom dictionary's features): the mean squared
            feature and the tolerance then use it instead of ``r``, so the fit is the full
            kernel's (default ``r``).

    Returns:
        The fitted :math:`s^2`, ``batch``-shaped.
    """
    features, y, scales = _check_features(features, y, scales, "scales")
    noise = check_positive(as_tensor(noise, "noise", like=features), "noise")
    m, d = features.shape[-2], y.shape[-1]
    if noise.dim() < 2 or noise.shape[-1] != m or noise.shape[-2] not in (1, d):
        raise InputDataError(
            f"Expected `noise` of shape `batch x 1 x {m}` or `batch x {d} x {m}` (variances per "
            f"path, shared by the outputs or per output), got {tuple(noise.shape)}."
        )
    broadcast_batch(
        features.shape[:-2], y.shape[:-2], noise.shape[:-2], names=("features", "y", "noise")
    )
    if num_features is not None:
        num_features = check_int(num_features, "num_features", minimum=1)
    if features.dtype != torch.float64:
        return fit_feature_scale(
            features.double(), y.double(), noise.double(), scales=scales, num_features=num_features
        ).to(features.dtype)
    if scales is None:
        scales = torch.logspace(-6, 10, 81, dtype=features.dtype, device=features.device)
    grid = scales.to(features).sort().values
    batch = torch.broadcast_shapes(features.shape[:-2], y.shape[:-2], noise.shape[:-2])
    features = features.expand(*batch, *features.shape[-2:])
    y = y.expand(*batch, *y.shape[-2:])
    noise = noise.expand(*batch, *noise.shape[-2:])
    unit_phi, unit_y = standard_units(features, y)
    r = features.shape[-1]
    if num_features is not None:
        unit_phi = unit_phi * math.sqrt(r / num_features)
        r = max(r, num_features)
    zero_y = y.eq(0).all(-1).all(-1)
    noise_unit = rms_of_paths(noise.sqrt().mT)  # noise is positive: never zero
    unit_y = torch.where(zero_y, noise_unit, unit_y)
    yt = (y / unit_y[..., None, None]).mT.unsqueeze(-1)  # batch x d x M x 1
    inv = (unit_y.square()[..., None, None] / noise).unsqueeze(-1)  # batch x d' x M x 1
    phi = (features / unit_phi[..., None, None]).unsqueeze(-3)  # batch x 1 x M x r
    precision = phi.mT @ (inv * phi)  # batch x d' x r x r
    lam, vecs = torch.linalg.eigh(precision)
    lam = torch.where(relative_eigenvalues(lam, max(m, r))[1], 0.0, lam)
    b = vecs.mT @ (phi.mT @ (inv * yt))  # batch x d x r x 1
    b2 = b.squeeze(-1).square()  # batch x d x r
    base = (yt.square() * inv).sum((-2, -1))  # batch x d
    s = grid.reshape(-1, *([1] * lam.dim()))  # G x 1 ... x 1 (broadcasts with lam)
    log_det = torch.log1p(s * lam).sum(-1)  # G x batch x d'
    quad = base - (s[..., 0] * (b2 / (1 + s * lam)).sum(-1))  # G x batch x d
    neg_log_lik = 0.5 * (log_det.expand_as(quad) + quad).sum(-1)  # G x batch
    best = near_best(neg_log_lik, m * d, last=True)
    return grid[best] * (unit_y / unit_phi).square()
