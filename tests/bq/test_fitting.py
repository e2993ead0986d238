"""Marginal-likelihood fitting and the one-call fitted integration."""

from __future__ import annotations

import math
import warnings

import gpytorch
import pytest
import torch

import bq
from bq.exceptions import InputDataError

F64 = torch.float64


def sample_gp(x, lengthscale, outputscale, noise, generator):
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()
    kernel.base_kernel.lengthscale = torch.tensor(lengthscale, dtype=F64)
    kernel.outputscale = torch.tensor(outputscale, dtype=F64)
    with torch.no_grad():
        cov = kernel(x).to_dense() + noise * torch.eye(len(x), dtype=F64)
        eps = torch.randn(len(x), dtype=F64, generator=generator)
        return torch.linalg.cholesky(cov) @ eps


def test_recovers_the_hyperparameters_of_a_gp_draw():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(300, 1, dtype=F64, generator=gen) * 40
    y = sample_gp(x, 1.3, 2.0, 0.01, gen)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
    fit = bq.fit_hyperparameters(kernel, x, y)
    assert fit.kernel is kernel and kernel.raw_outputscale.dtype == F64
    assert kernel.base_kernel.lengthscale.item() == pytest.approx(1.3, rel=0.25)
    assert kernel.outputscale.item() == pytest.approx(2.0, rel=0.5)
    assert fit.noise.item() == pytest.approx(0.01, rel=0.5)
    assert math.isfinite(fit.log_marginal_likelihood)


def test_fixed_noise_and_constant_mean():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(50, 2, dtype=F64, generator=gen)
    y = torch.stack([torch.sin(4 * x[:, 0]) + 5.0, torch.cos(3 * x[:, 1]) - 3.0], -1)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2))
    fit = bq.fit_hyperparameters(kernel, x, y, noise=1e-4, constant_mean=True)
    assert fit.noise.item() == pytest.approx(1e-4, rel=1e-6)
    assert fit.prior_mean.shape == (2,)
    assert fit.prior_mean[0] > 2.0 and fit.prior_mean[1] < -1.0


def test_fitted_integration_is_calibrated_on_average():
    """Across seeded repetitions, the truth lies within 2 posterior stds most of the time."""
    measure = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), [1.0, 0.5])
    truth = math.exp(-2 * 0.5) / math.sqrt(2.0)
    covered, errors = 0, []
    for seed in range(8):
        x = measure.sample(40, generator=torch.Generator().manual_seed(seed))
        y = torch.exp(-0.5 * x[:, 0] ** 2) * torch.cos(2 * x[:, 1]) + torch.sin(x.sum(-1))
        post = bq.integrate_fitted(bq.kernels.BayesHermiteKernel(dim=2), measure, x, y)
        z = abs(post.mean.item() - truth) / post.stddev.item()
        covered += z < 2.0
        errors.append(abs(post.mean.item() - truth))
    assert covered >= 6
    assert max(errors) < 0.05  # Monte Carlo with 40 points has a standard error of about 0.1


def test_fit_rejects_bad_inputs():
    kernel = gpytorch.kernels.RBFKernel()
    with pytest.raises(InputDataError, match="at least 2 points"):
        bq.fit_hyperparameters(kernel, torch.zeros(1, 1, dtype=F64), torch.zeros(1, dtype=F64))
    with pytest.raises(InputDataError, match="`y` must be finite"):
        bq.fit_hyperparameters(kernel, torch.zeros(3, 1), torch.tensor([0.0, math.nan, 1.0]))
    with pytest.raises(InputDataError, match=r"`noise` >= 0"):
        bq.fit_hyperparameters(kernel, torch.rand(3, 1), torch.rand(3), noise=-1.0)


@pytest.mark.parametrize(("constant_mean", "value"), [(True, 2.5), (False, 0.0)])
def test_a_constant_y_is_reported_not_passed_off_as_certainty(constant_mean, value):
    measure = bq.measures.UniformMeasure(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64))
    x = torch.linspace(0.1, 0.9, 6, dtype=F64).unsqueeze(-1)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
    y = torch.full((6,), value, dtype=F64)
    with pytest.warns(bq.exceptions.NumericalWarning, match="`y` is constant"):
        post = bq.integrate_fitted(kernel, measure, x, y, constant_mean=constant_mean)
    assert float(post.mean) == pytest.approx(value, abs=1e-9)
    varied = y + torch.tensor([0.0, 0.1, 0.0, 0.0, 0.0, 0.0], dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("error", bq.exceptions.NumericalWarning)
        bq.integrate_fitted(kernel, measure, x, varied, constant_mean=constant_mean)
