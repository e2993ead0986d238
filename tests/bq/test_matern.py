"""Matern embeddings on an interval, and product Matern on a box, against scipy quadrature."""

from __future__ import annotations

import math

import gpytorch
import pytest
import torch
from scipy import integrate

import bq
from bq.exceptions import UnsupportedError

F64 = torch.float64


def _matern(nu: float, ell: float, s: float) -> float:
    a = abs(s) * math.sqrt(2 * nu) / ell
    return {0.5: 1.0, 1.5: 1 + a, 2.5: 1 + a + a * a / 3}[nu] * math.exp(-a)


def _kernel(nu, ell, **kwargs):
    kernel = gpytorch.kernels.MaternKernel(nu=nu, **kwargs).double()
    kernel.lengthscale = torch.tensor([ell], dtype=F64)
    return kernel


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5])
@pytest.mark.parametrize("normalized", [False, True])
@pytest.mark.parametrize("ell", [0.05, 0.37, 20.0])
def test_interval_embedding_matches_quadrature(nu, normalized, ell):
    lower, upper = -0.3, 1.2
    kernel, measure = _kernel(nu, ell), bq.measures.UniformMeasure([lower], [upper], normalized)
    x = torch.tensor([[-1.0], [-0.3], [0.0], [0.5], [1.2], [2.0]], dtype=F64)
    with torch.no_grad():
        z = bq.embeddings.kernel_mean(kernel, measure, x)[..., 0]
        z0 = bq.embeddings.initial_variance(kernel, measure).reshape(())
    mass = (upper - lower) if normalized else 1.0

    def z_ref(xi):
        kink = [xi] if lower < xi < upper else None
        value = integrate.quad(
            lambda t: _matern(nu, ell, xi - t), lower, upper, points=kink, epsabs=1e-15, limit=200
        )[0]
        return value / mass

    ref = torch.tensor([z_ref(float(xi)) for xi in x[:, 0]], dtype=F64)
    torch.testing.assert_close(z, ref, rtol=1e-10, atol=1e-13)
    ref0 = integrate.quad(lambda s: z_ref(s), lower, upper, epsabs=1e-15, limit=200)[0] / mass
    torch.testing.assert_close(z0, torch.tensor(ref0, dtype=F64), rtol=1e-8, atol=1e-13)


def test_product_matern_on_a_box_is_the_product_of_intervals():
    k1, k2 = _kernel(0.5, 0.3, active_dims=[0]), _kernel(2.5, 0.8, active_dims=[1])
    product = gpytorch.kernels.ProductKernel(k1, k2)
    box = bq.measures.UniformMeasure([0.0, -1.0], [1.0, 2.0])
    x = torch.rand(7, 2, dtype=F64, generator=torch.Generator().manual_seed(0)) * 3 - 1
    with torch.no_grad():
        z = bq.embeddings.kernel_mean(product, box, x)
        z0 = bq.embeddings.initial_variance(product, box)
        one, two = _kernel(0.5, 0.3), _kernel(2.5, 0.8)  # the factors on their own intervals
        z1 = bq.embeddings.kernel_mean(one, bq.measures.UniformMeasure([0.0], [1.0]), x[:, :1])
        z2 = bq.embeddings.kernel_mean(two, bq.measures.UniformMeasure([-1.0], [2.0]), x[:, 1:])
    torch.testing.assert_close(z, z1 * z2)
    # and against Monte Carlo (raises on failure), for Z and Z0
    bq.testing.check_embedding(product, box, generator=torch.Generator().manual_seed(1))
    assert z0.shape[-2:] == (1, 1)


def test_radial_matern_in_several_dimensions_is_unsupported():
    kernel = gpytorch.kernels.MaternKernel(nu=1.5).double()
    box = bq.measures.UniformMeasure([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(UnsupportedError, match="ProductKernel"):
        bq.embeddings.kernel_mean(kernel, box, torch.zeros(3, 2, dtype=F64))
    ard = gpytorch.kernels.MaternKernel(nu=1.5, ard_num_dims=2).double()
    interval = bq.measures.UniformMeasure([0.0], [1.0])
    with pytest.raises(UnsupportedError, match="2 lengthscales"):
        bq.embeddings.kernel_mean(ard, interval, torch.zeros(3, 1, dtype=F64))


def test_long_lengthscales_keep_their_precision_in_float32():
    kernel = gpytorch.kernels.MaternKernel(nu=1.5)
    kernel.lengthscale = torch.tensor([300.0])
    interval = bq.measures.UniformMeasure(torch.tensor([0.0]), torch.tensor([1.0]))
    with torch.no_grad():
        z0 = bq.embeddings.initial_variance(kernel, interval)
    assert z0.dtype == torch.float32 and 0.9999 < float(z0) <= 1.0


def test_fitted_product_matern_integrates_a_kinked_function():
    f, exact = bq.genz.genz("continuous", [3.0, 2.0], [0.4, 0.6])
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(40, 2, dtype=F64, generator=gen)
    parts = [gpytorch.kernels.MaternKernel(nu=0.5, active_dims=[d]) for d in range(2)]
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.ProductKernel(*parts))
    box = bq.measures.UniformMeasure([0.0, 0.0], [1.0, 1.0])
    post = bq.integrate_fitted(kernel, box, x, f(x), constant_mean=True)
    assert abs(float(post.mean) - exact) < 3 * float(post.stddev)
    assert abs(float(post.mean) - exact) < 0.02 * exact


# --- under a Gaussian ----------------------------------------------------------------------------
def _gaussian_reference(nu, ell, mean, var, xi):
    sd = math.sqrt(var)

    def density(t):
        return math.exp(-0.5 * ((t - mean) / sd) ** 2) / (sd * math.sqrt(2 * math.pi))

    pieces = [(-math.inf, xi), (xi, math.inf)]  # the kink at t = xi
    return sum(
        integrate.quad(lambda t: _matern(nu, ell, xi - t) * density(t), a, b, epsabs=1e-15)[0]
        for a, b in pieces
    )


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5])
@pytest.mark.parametrize("ell", [0.05, 0.37, 20.0])
@pytest.mark.parametrize(("mean", "var"), [(0.0, 1.0), (1.5, 0.3), (-2.0, 4.0)])
def test_gaussian_embedding_matches_quadrature(nu, ell, mean, var):
    kernel, measure = _kernel(nu, ell), bq.measures.GaussianMeasure([mean], [var])
    x = torch.tensor([[-4.0], [-1.0], [0.0], [0.7], [1.5], [5.0]], dtype=F64)
    with torch.no_grad():
        z = bq.embeddings.kernel_mean(kernel, measure, x)[..., 0]
        z0 = bq.embeddings.initial_variance(kernel, measure).reshape(())
    ref = torch.tensor(
        [_gaussian_reference(nu, ell, mean, var, float(v)) for v in x[:, 0]], dtype=F64
    )
    torch.testing.assert_close(z, ref, rtol=1e-9, atol=1e-14)
    # Z0 = E k(|D|), D = X - X' ~ N(0, 2 var): an independent one-dimensional integral
    ref0 = _gaussian_reference(nu, ell, 0.0, 2 * var, 0.0)
    torch.testing.assert_close(z0, torch.tensor(ref0, dtype=F64), rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5])
def test_short_lengthscales_far_from_the_mean_neither_overflow_nor_underflow(nu):
    # c sigma = sqrt(2 nu) * 1e4: e^{c^2 sigma^2 / 2} alone would overflow
    kernel, measure = _kernel(nu, 1e-4), bq.measures.GaussianMeasure([0.0], [1.0])
    x = torch.tensor([[0.0], [3.0], [-8.0], [30.0]], dtype=F64)
    with torch.no_grad():
        z = bq.embeddings.kernel_mean(kernel, measure, x)[..., 0]
        z0 = bq.embeddings.initial_variance(kernel, measure)
    assert torch.isfinite(z).all() and torch.isfinite(z0).all() and (z >= 0).all()
    # a short kernel integrates to about its area times the density at x
    area = {0.5: 2.0, 1.5: 4.0, 2.5: 16.0 / 3.0}[nu] * 1e-4 / math.sqrt(2 * nu)
    density = torch.exp(-0.5 * x[:, 0].square()) / math.sqrt(2 * math.pi)
    torch.testing.assert_close(z[:3], area * density[:3], rtol=1e-6, atol=0.0)
    assert 0 <= float(z[3]) < 1e-190


def test_product_matern_under_a_diagonal_gaussian_is_the_product_of_its_marginals():
    k1, k2 = _kernel(1.5, 0.6, active_dims=[0]), _kernel(0.5, 1.1, active_dims=[1])
    product = gpytorch.kernels.ProductKernel(k1, k2)
    gauss = bq.measures.GaussianMeasure([0.5, -1.0], [0.8, 2.0])
    x = torch.randn(6, 2, dtype=F64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        z = bq.embeddings.kernel_mean(product, gauss, x)
        z1 = bq.embeddings.kernel_mean(
            _kernel(1.5, 0.6), bq.measures.GaussianMeasure([0.5], [0.8]), x[:, :1]
        )
        z2 = bq.embeddings.kernel_mean(
            _kernel(0.5, 1.1), bq.measures.GaussianMeasure([-1.0], [2.0]), x[:, 1:]
        )
    torch.testing.assert_close(z, z1 * z2)
    bq.testing.check_embedding(product, gauss, generator=torch.Generator().manual_seed(4))
    correlated = bq.measures.GaussianMeasure(torch.zeros(2), [[1.0, 0.5], [0.5, 1.0]])
    with pytest.raises(UnsupportedError):
        bq.embeddings.kernel_mean(product, correlated, x)


def test_gaussian_embedding_follows_batches_of_measures_and_kernels():
    measure = bq.measures.GaussianMeasure([[0.0], [1.0]], [[1.0], [0.5]])  # batch of 2
    kernel = gpytorch.kernels.MaternKernel(nu=2.5, batch_shape=torch.Size([2])).double()
    kernel.lengthscale = torch.tensor([[[0.3]], [[2.0]]], dtype=F64)
    x = torch.linspace(-2, 2, 5, dtype=F64).reshape(5, 1)
    with torch.no_grad():
        z = bq.embeddings.kernel_mean(kernel, measure, x)
        z0 = bq.embeddings.initial_variance(kernel, measure)
    assert z.shape == (2, 5, 1) and z0.shape == (2, 1, 1)
    for b, (ell, mean, var) in enumerate(((0.3, 0.0, 1.0), (2.0, 1.0, 0.5))):
        one = _kernel(2.5, ell)
        single = bq.measures.GaussianMeasure([mean], [var])
        with torch.no_grad():
            torch.testing.assert_close(z[b], bq.embeddings.kernel_mean(one, single, x))
            torch.testing.assert_close(z0[b], bq.embeddings.initial_variance(one, single))


def test_fitted_matern_integrates_a_kinked_function_under_a_gaussian():
    gen = torch.Generator().manual_seed(5)
    measure = bq.measures.GaussianMeasure([0.0], [1.0])
    x = measure.sample(30, generator=gen)
    y = x[:, 0].abs()  # E|X| = sqrt(2 / pi)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=1.5))
    post = bq.integrate_fitted(kernel, measure, x, y, constant_mean=True)
    exact = math.sqrt(2 / math.pi)
    assert abs(float(post.mean) - exact) < 3 * float(post.stddev)
    assert abs(float(post.mean) - exact) < 0.02
