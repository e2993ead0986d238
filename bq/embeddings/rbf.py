"""RBF (squared-exponential) kernel embeddings: Bayes-Hermite quadrature and boxes.

With :math:`k(x, x') = \\exp(-\\tfrac12 (x - x')^\\top \\Lambda^{-1} (x - x'))`,
:math:`\\Lambda = \\mathrm{diag}(\\ell^2)` (GPyTorch's ``RBFKernel``; wrap it in ``ScaleKernel`` for
an output scale):

* Gaussian :math:`\\mathcal{N}(\\mu, \\Sigma)` (O'Hagan 1991):
  :math:`Z(x) = |I + \\Lambda^{-1}\\Sigma|^{-1/2} \\exp(-\\tfrac12 (x-\\mu)^\\top (\\Lambda +
  \\Sigma)^{-1} (x-\\mu))` and :math:`Z_0 = |I + 2\\Lambda^{-1}\\Sigma|^{-1/2}`.
* Lebesgue on :math:`[a, b]`, per coordinate:
  :math:`\\ell\\sqrt{\\pi/2}\\,[\\mathrm{erf}(\\tfrac{b - x}{\\sqrt2 \\ell}) -
  \\mathrm{erf}(\\tfrac{a - x}{\\sqrt2 \\ell})]` and, with :math:`w = b - a`,
  :math:`\\sqrt{2\\pi}\\,\\ell w\\,\\mathrm{erf}(\\tfrac{w}{\\sqrt2 \\ell}) +
  2\\ell^2(e^{-w^2/2\\ell^2} - 1)`; products over coordinates.
"""

from __future__ import annotations

import math

import torch
from gpytorch.kernels import RBFKernel
from torch import Tensor

from bq.embeddings.registry import Embedding, register_embedding
from bq.exceptions import InputDataError
from bq.measures import GaussianMeasure, UniformMeasure


def squared_lengthscales(kernel: RBFKernel, dim: int, like: Tensor) -> Tensor:
    """The kernel's squared lengthscales as a ``kernel_batch x D`` tensor in ``like``'s dtype."""
    ell = kernel.lengthscale.to(dtype=like.dtype, device=like.device).squeeze(-2)
    if ell.shape[-1] not in (1, dim):
        raise InputDataError(
            f"{type(kernel).__name__} has {ell.shape[-1]} lengthscales but the measure lives on "
            f"R^{dim}; set ard_num_dims={dim} (or active_dims) to match."
        )
    return ell.square().expand(*ell.shape[:-1], dim)


@register_embedding(RBFKernel, GaussianMeasure)
class RBFGaussianEmbedding(Embedding):
    """Bayes-Hermite quadrature: the RBF kernel under a Gaussian measure."""

    def kernel_mean(self, kernel: RBFKernel, measure: GaussianMeasure, x: Tensor) -> Tensor:
        return _gaussian_kernel_mean(squared_lengthscales(kernel, measure.dim, x), measure, x)

    def initial_variance(self, kernel: RBFKernel, measure: GaussianMeasure) -> Tensor:
        lam = squared_lengthscales(kernel, measure.dim, measure.mean)
        return _gaussian_initial_variance(lam, measure)

    def kernel_mean_and_initial_variance(
        self, kernel: RBFKernel, measure: GaussianMeasure, x: Tensor
    ) -> tuple[Tensor, Tensor]:
        # The squared lengthscales once, when the points and the measure share dtype and device.
        if x.dtype != measure.mean.dtype or x.device != measure.mean.device:
            return super().kernel_mean_and_initial_variance(kernel, measure, x)
        lam = squared_lengthscales(kernel, measure.dim, x)
        return _gaussian_kernel_mean(lam, measure, x), _gaussian_initial_variance(lam, measure)

    def examples(self):
        full = torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=torch.float64)
        return [
            (RBFKernel(), GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=2), [0.7, 1.3]),
                GaussianMeasure(torch.tensor([0.2, -0.4], dtype=torch.float64), full),
            ),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=3), [0.5, 1.0, 2.0]),
                GaussianMeasure(torch.zeros(3, dtype=torch.float64), [0.3, 1.0, 2.0]),
            ),
        ]


def _gaussian_kernel_mean(lam: Tensor, measure: GaussianMeasure, x: Tensor) -> Tensor:
    """Bayes-Hermite :math:`Z(x)` for squared lengthscales ``lam`` (``kernel_batch x D``)."""
    mu = measure.mean.to(x).unsqueeze(-2)  # mb x 1 x D
    diff = x - mu  # ... x M x D
    if measure.is_diagonal:
        s = lam + measure.covariance.to(x)  # b x D
        quad = (diff.square() / s.unsqueeze(-2)).sum(-1)
        log_det = (s.log() - lam.log()).sum(-1)
    else:
        s = measure.covariance.to(x) + torch.diag_embed(lam)  # b x D x D
        chol = torch.linalg.cholesky(s)
        sol = torch.linalg.solve_triangular(chol, diff.mT, upper=False)  # ... x D x M
        quad = sol.square().sum(-2)
        log_det = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1) - lam.log().sum(-1)
    return torch.exp(-0.5 * quad - 0.5 * log_det.unsqueeze(-1)).unsqueeze(-1)


def _gaussian_initial_variance(lam: Tensor, measure: GaussianMeasure) -> Tensor:
    """Bayes-Hermite :math:`Z_0` for squared lengthscales ``lam``."""
    if measure.is_diagonal:
        log_det = torch.log1p(2 * measure.covariance / lam).sum(-1)
    else:
        s = 2 * measure.covariance + torch.diag_embed(lam)
        log_det = torch.linalg.slogdet(s)[1] - lam.log().sum(-1)
    return torch.exp(-0.5 * log_det)[..., None, None]


def _erf_mass(x: Tensor, lower: Tensor, upper: Tensor, ell: Tensor) -> Tensor:
    """Per-coordinate integral of exp(-(x - t)^2 / (2 l^2)) over t in [lower, upper]."""
    r2 = math.sqrt(2.0)
    return (
        ell
        * math.sqrt(math.pi / 2)
        * (torch.erf((upper - x) / (r2 * ell)) - torch.erf((lower - x) / (r2 * ell)))
    )


@register_embedding(RBFKernel, UniformMeasure)
class RBFUniformEmbedding(Embedding):
    """The RBF kernel under Lebesgue measure (or the uniform law) on a box."""

    def kernel_mean(self, kernel: RBFKernel, measure: UniformMeasure, x: Tensor) -> Tensor:
        ell = squared_lengthscales(kernel, measure.dim, x).sqrt().unsqueeze(-2)
        lower, upper = measure.lower.to(x).unsqueeze(-2), measure.upper.to(x).unsqueeze(-2)
        z = _erf_mass(x, lower, upper, ell).prod(-1)
        if measure.normalized:
            z = z / measure.volume.to(x).unsqueeze(-1)
        return z.unsqueeze(-1)

    def initial_variance(self, kernel: RBFKernel, measure: UniformMeasure) -> Tensor:
        ell = squared_lengthscales(kernel, measure.dim, measure.lower).sqrt()
        w = measure.upper - measure.lower
        per_dim = math.sqrt(2 * math.pi) * ell * w * torch.erf(w / (math.sqrt(2.0) * ell))
        per_dim = per_dim + 2 * ell.square() * torch.expm1(-0.5 * (w / ell).square())
        z0 = per_dim.prod(-1)
        if measure.normalized:
            z0 = z0 / measure.volume.square()
        return z0[..., None, None]

    def examples(self):
        return [
            (
                _with_lengthscale(RBFKernel(), [0.4]),
                UniformMeasure([-1.0], [2.0]),
            ),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=2), [0.3, 1.5]),
                UniformMeasure([0.0, -1.0], [1.0, 1.0], normalized=True),
            ),
        ]


def _with_lengthscale(kernel, values):
    kernel.lengthscale = torch.tensor(values, dtype=torch.float64)
    return kernel.double()
