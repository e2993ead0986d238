"""Marginal-likelihood fitting and the one-call fitted integration."""

from __future__ import annotations

import math
import warnings

import gpytorch
import pytest
import torch

import bq
from bq.exceptions import InputDataError, UnsupportedError
from tests._fits import kernel_state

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


# --- checks before any fit; the kernel is changed only by a fit that succeeds ----------------
class CountingPeriodic(gpytorch.kernels.PeriodicKernel):
    """A periodic kernel (no embedding is registered for it) that counts its evaluations."""

    calls = 0

    def forward(self, x1, x2, diag=False, **params):
        CountingPeriodic.calls += 1
        return super().forward(x1, x2, diag=diag, **params)


class FailingRBF(gpytorch.kernels.RBFKernel):
    """An RBF kernel whose evaluations fail from the ``fail_at``-th on (a fit that breaks down
    half way, after the starting values and some L-BFGS steps)."""

    def __init__(self, fail_at, **kwargs):
        super().__init__(**kwargs)
        self.fail_at, self.calls = fail_at, 0

    def forward(self, x1, x2, diag=False, **params):
        self.calls += 1
        if self.calls >= self.fail_at:
            raise RuntimeError("this evaluation fails")
        return super().forward(x1, x2, diag=diag, **params)


def assert_same_bits(kernel, before):
    after = kernel.state_dict()
    assert after.keys() == before.keys()
    for name, value in before.items():
        assert after[name].dtype == value.dtype and torch.equal(after[name], value), name


def gaussian_problem(dim, num=40, seed=0):
    measure = bq.measures.GaussianMeasure(torch.zeros(dim, dtype=F64), 1.0)
    x = measure.sample(num, generator=torch.Generator().manual_seed(seed))
    return measure, x, torch.sin(x).sum(-1)


def test_integrate_fitted_refuses_a_pair_without_an_embedding_before_any_fit(no_fit):
    """A periodic kernel has no embedding: refused at once, as by bq.integrate, not after a fit
    that has moved its period."""
    measure, x, y = gaussian_problem(2, num=400)
    kernel = CountingPeriodic()  # float32, as GPyTorch makes it
    before = kernel_state(kernel)
    CountingPeriodic.calls = 0
    with pytest.raises(UnsupportedError, match="kernel CountingPeriodic under measure Gaussian"):
        bq.integrate(kernel, measure, x, y)
    with pytest.raises(UnsupportedError, match="kernel CountingPeriodic under measure Gaussian"):
        bq.integrate_fitted(kernel, measure, x, y)
    assert CountingPeriodic.calls == 0
    assert_same_bits(kernel, before)


@pytest.mark.parametrize(
    "make",
    [
        lambda: gpytorch.kernels.RBFKernel(ard_num_dims=2),
        lambda: gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)),
        lambda: gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=4)),
    ],
    ids=["rbf", "scaled-rbf", "scaled-rbf-too-many"],
)
def test_a_lengthscale_count_that_does_not_match_the_data_is_refused_before_any_fit(make, no_fit):
    measure, x, y = gaussian_problem(3)
    kernel = make()
    before = kernel_state(kernel)
    with pytest.raises(InputDataError, match=r"has \d lengthscales but the measure lives on R\^3"):
        bq.integrate_fitted(kernel, measure, x, y)
    with pytest.raises(InputDataError, match=r"has \d lengthscales but `x` has 3 coordinates"):
        bq.fit_hyperparameters(kernel, x, y)
    assert_same_bits(kernel, before)


def test_the_integrate_fitted_message_is_that_of_bq_integrate():
    measure, x, y = gaussian_problem(3)
    kernel = gpytorch.kernels.RBFKernel(ard_num_dims=2).double()
    with pytest.raises(InputDataError) as plain:
        bq.integrate(kernel, measure, x, y)
    with pytest.raises(InputDataError) as fitted:
        bq.integrate_fitted(kernel, measure, x, y)
    assert str(fitted.value) == str(plain.value)


def test_parts_are_checked_on_the_coordinates_they_see(no_fit):
    x = torch.rand(10, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    y = x.sum(-1)
    part = gpytorch.kernels.RBFKernel(ard_num_dims=3, active_dims=[0, 2])
    kernel = gpytorch.kernels.AdditiveKernel(part, gpytorch.kernels.MaternKernel(active_dims=[1]))
    with pytest.raises(InputDataError, match=r"3 lengthscales but its active_dims \[0, 2\] give"):
        bq.fit_hyperparameters(kernel, x, y)
    outside = gpytorch.kernels.RBFKernel(active_dims=[0, 3])
    with pytest.raises(InputDataError, match=r"`active_dims` of RBFKernel.*, got \[0, 3\]"):
        bq.fit_hyperparameters(outside, x, y)
    batched = gpytorch.kernels.RBFKernel(batch_shape=torch.Size([2]))
    with pytest.raises(InputDataError, match=r"`kernel` without batch dimensions.*\(2,\)"):
        bq.fit_hyperparameters(batched, x, y)


def test_kernels_whose_parts_see_their_own_coordinates_are_accepted():
    """Products and sums over active_dims, one shared lengthscale, ARD: no false refusal."""
    measure = bq.measures.UniformMeasure(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    x = torch.rand(20, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    y = torch.sin(3 * x).sum(-1)
    parts = [gpytorch.kernels.MaternKernel(nu=0.5, active_dims=[d]) for d in range(3)]
    for kernel in (
        gpytorch.kernels.ScaleKernel(gpytorch.kernels.ProductKernel(*parts)),
        gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()),
        gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=3)),
    ):
        post = bq.integrate_fitted(kernel, measure, x, y, max_iter=5)
        assert torch.isfinite(post.mean).all()


@pytest.mark.parametrize("entry", ["fit_hyperparameters", "integrate_fitted"])
def test_a_fit_that_fails_half_way_leaves_the_kernel_as_it_was(entry):
    measure, x, y = gaussian_problem(2)
    kernel = gpytorch.kernels.ScaleKernel(FailingRBF(fail_at=6, ard_num_dims=2))
    before = kernel_state(kernel)
    with pytest.raises(bq.exceptions.NumericalError, match="this evaluation fails"):
        if entry == "fit_hyperparameters":
            bq.fit_hyperparameters(kernel, x, y)
        else:
            bq.integrate_fitted(kernel, measure, x, y)
    assert kernel.base_kernel.calls == 0  # the fit evaluated a copy
    assert_same_bits(kernel, before)


def test_integrate_fitted_fits_the_kernel_in_place_as_documented():
    """The documented effect of a successful fit: the kernel passed in carries the fitted
    hyperparameters (in x's dtype), the same bits as fit_hyperparameters gives."""
    measure, x, y = gaussian_problem(2)
    fitted = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2))
    alone = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2))
    bq.integrate_fitted(fitted, measure, x, y, max_iter=10)
    fit = bq.fit_hyperparameters(alone, x, y, max_iter=10)
    assert fit.kernel is alone
    assert fitted.raw_outputscale.dtype == F64
    assert_same_bits(fitted, kernel_state(alone))
