"""Type-II maximum likelihood for the kernel hyperparameters and the noise, then integrate."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel
from torch import Tensor

from bq._validation import as_tensor, check_finite
from bq.exceptions import InputDataError
from bq.integrate import _kernel_like, _outputs, integrate
from bq.measures import Measure
from bq.posterior import IntegralPosterior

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
        kernel: the fitted kernel (the same object that was passed in, moved to the data's dtype).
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


def _initialise(kernel: Kernel, x: Tensor, y: Tensor) -> None:
    """Data-driven starting values: lengthscales from the spread of x, output scale from y."""
    spread = x.std(-2).clamp_min(1e-3)  # D
    for module in kernel.modules():
        if isinstance(module, gpytorch.kernels.ScaleKernel):
            module.outputscale = y.var().clamp_min(1e-6).item()
        if getattr(module, "has_lengthscale", False):
            ell = module.lengthscale
            dims = module.active_dims
            sub = spread if dims is None else spread[dims]
            if ell.shape[-1] == 1:
                sub = sub.mean().reshape(1)
            if sub.shape[-1] == ell.shape[-1]:
                module.lengthscale = sub.expand_as(ell).to(ell)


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
    place (moved to ``x``'s dtype first); L-BFGS with a strong-Wolfe line search does the work.

    Args:
        kernel: a GPyTorch kernel (typically ``ScaleKernel(RBFKernel(ard_num_dims=D))``).
        x: ``M x D`` inputs.
        y: ``M`` or ``M x d`` observations.
        noise: a fixed noise variance; ``None`` (default) fits it too.
        min_noise: lower bound of a fitted noise, relative to the variance of ``y``.
        constant_mean: fit a constant prior mean per output instead of a zero mean.
        max_iter: L-BFGS iterations.
        initialize: start from data-driven lengthscales and output scale (recommended); ``False``
            starts from the kernel's current values.

    Returns:
        A :class:`FitResult`.
    """
    x = check_finite(as_tensor(x, "x"), "x")
    if x.dim() == 1:
        x = x.unsqueeze(-1)
    if x.dim() != 2:
        raise InputDataError(f"Expected `x` of shape `M x D`, got {tuple(x.shape)}.")
    y = check_finite(as_tensor(y, "y", dtype=x.dtype, device=x.device), "y")
    Y, _ = _outputs(y, x)
    if x.shape[-2] < 2:
        raise InputDataError(f"Fitting hyperparameters needs at least 2 points, got {x.shape[-2]}.")
    if _kernel_like(kernel, x, warn=False) is not kernel:
        kernel.to(dtype=x.dtype, device=x.device)
    train_y = Y.mT  # d x M: one batch entry per output, all sharing the kernel
    y_var = float(train_y.var().clamp_min(1e-12))
    if initialize:
        _initialise(kernel, x, train_y)

    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=GreaterThan(min_noise * y_var)
    ).to(x)
    if noise is not None:
        noise_t = torch.as_tensor(noise, dtype=x.dtype, device=x.device)
        if noise_t < 0:
            raise InputDataError(f"`noise` must be non-negative, got {float(noise_t)}.")
        likelihood = gpytorch.likelihoods.GaussianLikelihood(noise_constraint=GreaterThan(0.0)).to(
            x
        )
        likelihood.noise = noise_t.clamp_min(1e-300)
        likelihood.raw_noise.requires_grad_(False)
    else:
        likelihood.noise = max(1e-3 * y_var, 2 * min_noise * y_var)
    if constant_mean:
        mean = gpytorch.means.ConstantMean(batch_shape=torch.Size([train_y.shape[0]])).to(x)
        mean.constant.data = train_y.mean(-1)
    else:
        mean = gpytorch.means.ZeroMean()
    model = _GP(x, train_y, likelihood, kernel, mean)
    model.train()
    likelihood.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        with gpytorch.settings.max_cholesky_size(10_000):
            loss = -mll(model(x), train_y).sum()
        loss.backward()
        return loss

    with warnings.catch_warnings():
        # the line search may probe hyperparameters whose kernel matrix needs jitter
        warnings.filterwarnings("ignore", message="A not p.d., added jitter")
        optimizer.step(closure)
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10_000):
        value = mll(model(x), train_y).sum().item()
    if not math.isfinite(value):
        raise InputDataError("The marginal likelihood is not finite at the fitted hyperparameters.")
    fitted_mean = mean.constant.detach().clone() if constant_mean else None
    fitted_noise = noise_t if noise is not None else likelihood.noise.detach().reshape(())
    return FitResult(kernel, fitted_noise.clone(), fitted_mean, value)


def integrate_fitted(
    kernel: Kernel,
    measure: Measure,
    x: Tensor,
    y: Tensor,
    **fit_kwargs,
) -> IntegralPosterior:
    """Fit the hyperparameters by marginal likelihood, then :func:`bq.integrate` in one call.

    ``fit_kwargs`` go to :func:`fit_hyperparameters`. The fitted noise is passed to
    :func:`bq.integrate` as ``noise`` and a fitted constant mean as ``prior_mean``.

    Example:
        >>> import torch, gpytorch, bq
        >>> nu = bq.measures.GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)
        >>> x = nu.sample(30, generator=torch.Generator().manual_seed(0))
        >>> kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
        >>> post = bq.integrate_fitted(kernel, nu, x, torch.sin(x[:, 0]) + x[:, 0] ** 2)
        >>> abs(float(post.mean) - 1.0) < 3 * float(post.stddev) + 1e-3
        True
    """
    fit = fit_hyperparameters(kernel, x, y, **fit_kwargs)
    with torch.no_grad():
        return integrate(fit.kernel, measure, x, y, noise=fit.noise, prior_mean=fit.prior_mean)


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

    Args:
        features: ``batch x M x r`` features :math:`\Phi`.
        y: ``batch x M x d`` observations (the ``d`` outputs share the hyperparameters).
        ratios: grid of candidate :math:`\rho` (default: 61 values from 1e-8 to 1e4).

    Returns:
        ``(rho, scale)``: the fitted ratio and output scale :math:`s^2`, each ``batch``-shaped.
    """
    if features.dtype != torch.float64:  # the Gram matrix squares Phi's condition number
        rho, scale = fit_feature_scale_and_noise(features.double(), y.double(), ratios=ratios)
        return rho.to(features.dtype), scale.to(features.dtype)
    if ratios is None:
        ratios = torch.logspace(-8, 4, 61, dtype=features.dtype, device=features.device)
    ratios = ratios.to(features)
    m, d = y.shape[-2], y.shape[-1]
    # eigen-decomposition of the r x r Gram matrix: the squared singular values of Phi and the
    # projections of y on its left singular vectors, at a fraction of an SVD's cost
    lam, vecs = torch.linalg.eigh(features.mT @ features)  # batch x r
    b = vecs.mT @ (features.mT @ y)  # batch x r x d
    tol = lam.amax(-1, keepdim=True) * (features.shape[-2] * torch.finfo(lam.dtype).eps)
    kept = lam > tol
    proj2 = torch.where(kept, b.square().sum(-1) / torch.where(kept, lam, 1.0), 0.0)
    lam = torch.where(kept, lam, 0.0)
    rest = (y.square().sum((-2, -1)) - proj2.sum(-1)).clamp_min(0.0)  # outside the span
    rank_deficit = m - lam.shape[-1]  # zero eigenvalues make up for it when M < r
    rho = ratios.reshape(-1, *([1] * lam.dim()))  # G x 1 ... x 1
    denom = lam.unsqueeze(0) + rho  # G x batch x r
    quad = (proj2 / denom).sum(-1) + rest / rho[..., 0]  # G x batch
    scale = (quad / (m * d)).clamp_min(torch.finfo(features.dtype).tiny)
    log_det = d * (denom.log().sum(-1) + rank_deficit * rho[..., 0].log())
    neg_log_lik = 0.5 * (m * d * scale.log() + log_det)
    best = neg_log_lik.argmin(0, keepdim=True)  # 1 x batch
    return ratios[best[0]], scale.gather(0, best)[0]


def fit_feature_scale(
    features: Tensor,
    y: Tensor,
    noise: Tensor,
    *,
    scales: Tensor | None = None,
) -> Tensor:
    r"""Empirical Bayes output scale of an explicit-feature kernel under a known diagonal noise.

    For :math:`y_j = \Phi w_j + \varepsilon_j`, :math:`w_j \sim \mathcal{N}(0, s^2 I)`,
    :math:`\varepsilon_j \sim \mathcal{N}(0, D_j)` with known :math:`D_j`, the marginal likelihood
    is maximised over :math:`s^2` on a log grid, through one eigen-decomposition of
    :math:`\Phi^\top D_j^{-1} \Phi` per output.

    Args:
        features: ``batch x M x r`` features :math:`\Phi`.
        y: ``batch x M x d`` observations.
        noise: ``batch x d' x M`` positive variances (``d'`` is 1 or ``d``).
        scales: candidate :math:`s^2` (default: 81 values from 1e-6 to 1e10).

    Returns:
        The fitted :math:`s^2`, ``batch``-shaped.
    """
    if features.dtype != torch.float64:
        return fit_feature_scale(features.double(), y.double(), noise.double(), scales=scales).to(
            features.dtype
        )
    if scales is None:
        scales = torch.logspace(-6, 10, 81, dtype=features.dtype, device=features.device)
    scales = scales.to(features)
    yt = y.mT.unsqueeze(-1)  # batch x d x M x 1
    inv = 1.0 / noise.unsqueeze(-1)  # batch x d' x M x 1
    phi = features.unsqueeze(-3)  # batch x 1 x M x r
    precision = phi.mT @ (inv * phi)  # batch x d' x r x r
    lam, vecs = torch.linalg.eigh(precision)
    lam = lam.clamp_min(0.0)
    b = vecs.mT @ (phi.mT @ (inv * yt))  # batch x d x r x 1
    b2 = b.squeeze(-1).square()  # batch x d x r
    base = (yt.square() * inv).sum((-2, -1))  # batch x d
    s = scales.reshape(-1, *([1] * lam.dim()))  # G x 1 ... x 1 (broadcasts with lam)
    log_det = torch.log1p(s * lam).sum(-1)  # G x batch x d'
    quad = base - (s[..., 0] * (b2 / (1 + s * lam)).sum(-1))  # G x batch x d
    neg_log_lik = 0.5 * (log_det.expand_as(quad) + quad).sum(-1)  # G x batch
    return scales[neg_log_lik.argmin(0)]
