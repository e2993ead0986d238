"""bq: Bayesian quadrature on GPyTorch.

The integral :math:`\\rho = \\int f \\, d\\nu` gets a Gaussian posterior from a GP prior on ``f``
and the closed-form kernel embeddings of ``(kernel, measure)`` (see ``docs/mathematics.md``).

>>> import torch, gpytorch, bq
>>> nu = bq.measures.GaussianMeasure(torch.zeros(2, dtype=torch.float64), torch.eye(2))
>>> kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2))
>>> x = nu.sample(20, generator=torch.Generator().manual_seed(0))
>>> post = bq.integrate(kernel.double(), nu, x, x.square().sum(-1), noise=1e-8)
>>> post.mean.shape, post.variance.shape
(torch.Size([]), torch.Size([]))
"""

from bq import (
    embeddings,
    exceptions,
    genz,
    kernels,
    measures,
    models,
    noise,
    pg,
    solve,
    spectral,
    testing,
)
from bq.design import AdaptiveResult, adaptive_integrate, integral_variance, select_points
from bq.fitting import (
    FitResult,
    fit_feature_scale,
    fit_feature_scale_and_noise,
    fit_hyperparameters,
    integrate_fitted,
)
from bq.integrate import integrate
from bq.marginal import MarginalIntegralPosterior, integrate_marginal
from bq.posterior import IntegralPosterior
from bq.sparsify import ald_dictionary, inducing_points
from bq.wsabi import WarpedIntegralPosterior, wsabi_adaptive, wsabi_integrate

__version__ = "0.1.0"

__all__ = [
    "AdaptiveResult",
    "FitResult",
    "IntegralPosterior",
    "MarginalIntegralPosterior",
    "WarpedIntegralPosterior",
    "adaptive_integrate",
    "ald_dictionary",
    "embeddings",
    "exceptions",
    "fit_feature_scale",
    "fit_feature_scale_and_noise",
    "fit_hyperparameters",
    "genz",
    "inducing_points",
    "integral_variance",
    "integrate",
    "integrate_fitted",
    "integrate_marginal",
    "kernels",
    "measures",
    "models",
    "noise",
    "pg",
    "select_points",
    "solve",
    "spectral",
    "testing",
    "wsabi_adaptive",
    "wsabi_integrate",
]
