"""``bq.integrate(model, measure)`` for a trained GPyTorch ``ExactGP``: the same posterior as
the model's parts, the integral of the model's own predictive mean and covariance (Gauss-Hermite
quadrature), and within a few standard deviations of the exact integral."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch

import bq
from bq.exceptions import InputDataError, UnsupportedError

DT = torch.float64


def integrand(x):
    return torch.exp(-(x**2)) * torch.cos(3 * x)


#: E[exp(-x^2) cos(3x)] for x ~ N(0, 1): exp(-3/2) / sqrt(3)
EXACT = math.exp(-1.5) / math.sqrt(3.0)


class GP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, mean=None, kernel=None):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ConstantMean() if mean is None else mean
        self.covar_module = kernel or gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def trained(model, x, y, iterations=200, rate=0.05):
    """GPyTorch's usual loop: Adam on the exact marginal log-likelihood, then eval mode."""
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=rate)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    for _ in range(iterations):
        optimizer.zero_grad()
        (-mll(model(x), y)).sum().backward()
        optimizer.step()
    return model.eval()


def gauss_hermite(num: int, mean: float = 0.0, var: float = 1.0):
    """Nodes and weights of E[g(X)], X ~ N(mean, var)."""
    nodes, weights = np.polynomial.hermite_e.hermegauss(num)
    x = torch.as_tensor(nodes, dtype=DT) * math.sqrt(var) + mean
    return x, torch.as_tensor(weights, dtype=DT) / math.sqrt(2 * math.pi)


def predictive_quadrature(model, nodes, weights):
    """The integral's mean and variance from the model's predictive law at quadrature nodes."""
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
        law = model(nodes)
        mean = (law.mean * weights).sum(-1)
        var = weights @ law.covariance_matrix @ weights
    return mean, var


@pytest.fixture(scope="module")
def model_1d():
    x = torch.linspace(-3, 3, 30, dtype=DT).unsqueeze(-1)
    y = integrand(x).squeeze(-1)
    return trained(GP(x, y, gpytorch.likelihoods.GaussianLikelihood()).double(), x, y)


@pytest.fixture
def standard():
    return bq.measures.GaussianMeasure(torch.zeros(1, dtype=DT), 1.0)


def test_trained_model_equals_its_parts_and_the_exact_integral(model_1d, standard):
    post = bq.integrate(model_1d, standard)
    x, y = model_1d.train_inputs[0], model_1d.train_targets
    parts = bq.integrate(
        model_1d.covar_module,
        standard,
        x,
        y,
        noise=model_1d.likelihood.noise.item(),
        prior_mean=model_1d.mean_module.constant.item(),
    )
    assert torch.allclose(post.mean, parts.mean, atol=1e-10, rtol=0)
    assert torch.allclose(post.variance, parts.variance, atol=1e-10, rtol=0)
    assert abs(post.mean.item() - EXACT) < 3 * post.stddev.item()
    nodes, weights = gauss_hermite(120)
    mean, var = predictive_quadrature(model_1d, nodes.unsqueeze(-1), weights)
    assert torch.allclose(post.mean, mean, atol=1e-10, rtol=0)
    assert torch.allclose(post.variance, var, atol=1e-10, rtol=1e-6)


@pytest.mark.parametrize("mean", ["zero", "linear"])
def test_zero_and_linear_means_integrate_in_closed_form(mean):
    x = torch.linspace(-2.5, 3.5, 25, dtype=DT).unsqueeze(-1)
    y = 0.7 * x.squeeze(-1) + integrand(x).squeeze(-1)
    module = gpytorch.means.ZeroMean() if mean == "zero" else gpytorch.means.LinearMean(1)
    model = trained(GP(x, y, gpytorch.likelihoods.GaussianLikelihood(), mean=module).double(), x, y)
    for measure, (nodes, weights) in (
        (
            bq.measures.GaussianMeasure(torch.tensor([0.5], dtype=DT), 0.8),
            gauss_hermite(120, 0.5, 0.8),
        ),
        (bq.measures.UniformMeasure([-1.0], [2.0], normalized=True), legendre(120, -1.0, 2.0)),
    ):
        post = bq.integrate(model, measure)
        quad_mean, quad_var = predictive_quadrature(model, nodes.unsqueeze(-1), weights)
        assert torch.allclose(post.mean, quad_mean, atol=1e-9, rtol=0)
        assert torch.allclose(post.variance, quad_var, atol=1e-10, rtol=1e-6)


def legendre(num: int, lower: float, upper: float):
    """Nodes and weights of the uniform law's expectation on [lower, upper]."""
    nodes, weights = np.polynomial.legendre.leggauss(num)
    x = torch.as_tensor(nodes, dtype=DT) * (upper - lower) / 2 + (upper + lower) / 2
    return x, torch.as_tensor(weights, dtype=DT) / 2


def test_fixed_noise_likelihood_gives_per_point_noise(standard):
    x = torch.linspace(-3, 3, 20, dtype=DT).unsqueeze(-1)
    noise = torch.linspace(1e-4, 1e-2, 20, dtype=DT)
    y = integrand(x).squeeze(-1) + noise.sqrt() * torch.randn(20, dtype=DT, generator=seeded(3))
    likelihood = gpytorch.likelihoods.FixedNoiseGaussianLikelihood(noise)
    model = trained(GP(x, y, likelihood).double(), x, y, iterations=100)
    post = bq.integrate(model, standard)
    parts = bq.integrate(
        model.covar_module,
        standard,
        x,
        y,
        noise=noise,
        prior_mean=model.mean_module.constant.item(),
    )
    assert torch.allclose(post.mean, parts.mean, atol=1e-10, rtol=0)
    assert torch.allclose(post.variance, parts.variance, atol=1e-10, rtol=0)


def seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_batch_model_gives_one_integral_per_batch_entry(standard):
    batch = torch.Size([2])
    x = torch.linspace(-3, 3, 20, dtype=DT).unsqueeze(-1).expand(2, 20, 1)
    y = torch.stack([integrand(x[0]).squeeze(-1), x[1].squeeze(-1) ** 2])
    kernel = gpytorch.kernels.ScaleKernel(
        gpytorch.kernels.RBFKernel(batch_shape=batch), batch_shape=batch
    )
    likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch)
    mean = gpytorch.means.ConstantMean(batch_shape=batch)
    model = trained(GP(x, y, likelihood, mean=mean, kernel=kernel).double(), x, y, iterations=100)
    post = bq.integrate(model, standard)
    assert post.mean.shape == batch
    nodes, weights = gauss_hermite(120)
    quad_mean, quad_var = predictive_quadrature(
        model, nodes.unsqueeze(-1).expand(2, -1, 1), weights
    )
    assert torch.allclose(post.mean, quad_mean, atol=1e-9, rtol=0)
    assert torch.allclose(post.variance, quad_var, atol=1e-10, rtol=1e-6)


def test_model_must_be_in_eval_mode(model_1d, standard):
    model_1d.train()
    try:
        with pytest.raises(InputDataError, match="eval mode"):
            bq.integrate(model_1d, standard)
    finally:
        model_1d.eval()


def test_model_brings_its_own_data(model_1d, standard):
    x = model_1d.train_inputs[0]
    with pytest.raises(InputDataError, match="got x, y"):
        bq.integrate(model_1d, standard, x, model_1d.train_targets)
    with pytest.raises(InputDataError, match="got noise"):
        bq.integrate(model_1d, standard, noise=0.1)
    with pytest.raises(InputDataError, match="Expected `x` and `y` with a kernel"):
        bq.integrate(model_1d.covar_module, standard)


class _Quadratic(gpytorch.means.Mean):
    def forward(self, x):
        return (x**2).sum(-1)


class _Scaled(GP):
    def forward(self, x):
        law = super().forward(x)
        return gpytorch.distributions.MultivariateNormal(law.mean, 2.0 * law.lazy_covariance_matrix)


def test_unsupported_parts_are_named(standard):
    x = torch.linspace(-3, 3, 10, dtype=DT).unsqueeze(-1)
    y = integrand(x).squeeze(-1)
    gaussian = gpytorch.likelihoods.GaussianLikelihood
    with pytest.raises(UnsupportedError, match="_Quadratic has no closed-form integral"):
        bq.integrate(GP(x, y, gaussian(), mean=_Quadratic()).double().eval(), standard)
    multitask = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=2)
    with pytest.raises(
        UnsupportedError, match="MultitaskGaussianLikelihood is not Gaussian noise on one"
    ):
        bq.integrate(GP(x, y, multitask).double().eval(), standard)
    with pytest.raises(InputDataError, match="is not MultivariateNormal"):
        bq.integrate(_Scaled(x, y, gaussian()).double().eval(), standard)
    with pytest.raises(InputDataError, match=r"Expected `model` to be a gpytorch\.models\.ExactGP"):
        bq.models.model_parts(gpytorch.kernels.RBFKernel(), standard)
