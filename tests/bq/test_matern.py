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
