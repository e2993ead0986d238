"""Warped Bayesian quadrature (WSABI-L and WSABI-M) for non-negative integrands."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate

import bq
from bq.wsabi import warped_embeddings

F64 = torch.float64


def rbf(outputscale=1.7, lengthscale=(0.6,)):
    kernel = gpytorch.kernels.ScaleKernel(
        gpytorch.kernels.RBFKernel(ard_num_dims=len(lengthscale))
    ).double()
    kernel.outputscale = torch.tensor(outputscale, dtype=F64)
    kernel.base_kernel.lengthscale = torch.tensor(lengthscale, dtype=F64)
    return kernel.requires_grad_(False)


def gaussian_1d(mean=0.3, var=0.8):
    return bq.measures.GaussianMeasure(torch.tensor([mean], dtype=F64), var)


def test_pair_and_triple_embeddings_match_quadrature_in_one_dimension():
    kernel, (mu, var) = rbf(), (0.3, 0.8)
    measure = gaussian_1d(mu, var)
    x = torch.tensor([[-0.5], [0.2], [1.4]], dtype=F64)
    psi, triple, q = warped_embeddings(kernel, measure, x)
    s, ell = kernel.outputscale.item(), kernel.base_kernel.lengthscale.item()

    def k(a, b):
        return s * np.exp(-0.5 * (a - b) ** 2 / ell**2)

    def pi(z):
        return np.exp(-0.5 * (z - mu) ** 2 / var) / np.sqrt(2 * np.pi * var)

    pts = x[:, 0].tolist()
    tol = {"epsabs": 1e-14, "epsrel": 1e-12}
    for i, xi in enumerate(pts):
        for j, xj in enumerate(pts):
            ref = integrate.quad(lambda z, xi=xi, xj=xj: k(xi, z) * k(z, xj) * pi(z), -12, 12)[0]
            assert psi[i, j].item() == pytest.approx(ref, rel=1e-10)
            ref_t = integrate.dblquad(
                lambda b, a, xi=xi, xj=xj: k(xi, a) * k(a, b) * k(b, xj) * pi(a) * pi(b),
                -12,
                12,
                -12,
                12,
                **tol,
            )[0]
            assert triple[i, j].item() == pytest.approx(ref_t, rel=1e-10)
    ref_q = integrate.dblquad(lambda b, a: k(a, b) ** 2 * pi(a) * pi(b), -12, 12, -12, 12, **tol)
    assert q.item() == pytest.approx(ref_q[0], rel=1e-10)


def test_embeddings_factorise_over_the_coordinates_of_a_diagonal_gaussian():
    kernel = rbf(1.3, (0.6, 1.1))
    measure = bq.measures.GaussianMeasure(torch.tensor([0.2, -0.4], dtype=F64), [0.7, 1.5])
    x = measure.sample(5, generator=torch.Generator().manual_seed(0))
    psi, triple, q = warped_embeddings(kernel, measure, x)
    parts = []
    for d, (ell, var) in enumerate([(0.6, 0.7), (1.1, 1.5)]):
        mean = measure.mean[d].item()
        scale = 1.3 if d == 0 else 1.0  # the output scale enters once
        parts.append(warped_embeddings(rbf(scale, (ell,)), gaussian_1d(mean, var), x[:, d : d + 1]))
    for full, a, b in zip((psi, triple, q), *parts, strict=True):
        torch.testing.assert_close(full, a * b, rtol=1e-12, atol=0)


@settings(max_examples=25, deadline=None)
@given(
    angle=st.floats(0.0, math.pi),
    variances=st.tuples(st.floats(0.2, 3.0), st.floats(0.2, 3.0)),
    ell=st.floats(0.3, 2.0),
    seed=st.integers(0, 2**16),
)
def test_embeddings_are_invariant_under_rotations_for_an_isotropic_kernel(
    angle, variances, ell, seed
):
    """A full covariance: rotating the points and the measure about its mean changes nothing."""
    kernel = rbf(0.9, (ell,))
    mean = torch.tensor([0.5, -1.0], dtype=F64)
    diagonal = bq.measures.GaussianMeasure(mean, list(variances))
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=F64)
    rotated = bq.measures.GaussianMeasure(
        mean, rot @ torch.diag(torch.tensor(variances, dtype=F64)) @ rot.T
    )
    x = diagonal.sample(4, generator=torch.Generator().manual_seed(seed))
    x_rot = mean + (x - mean) @ rot.T
    for a, b in zip(
        warped_embeddings(kernel, diagonal, x),
        warped_embeddings(kernel, rotated, x_rot),
        strict=True,
    ):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-300)


def gauss_hermite(dim, nodes):
    """Nodes and weights of the product Gauss-Hermite rule for N(0, I) on R^dim."""
    z, w = np.polynomial.hermite_e.hermegauss(nodes)
    grid = np.stack(np.meshgrid(*[z] * dim, indexing="ij"), -1).reshape(-1, dim)
    weights = np.prod(np.stack(np.meshgrid(*[w] * dim, indexing="ij"), -1), -1).reshape(-1)
    return torch.tensor(grid, dtype=F64), torch.tensor(weights / (2 * math.pi) ** (dim / 2))


def brute_force_moments(post, dim=1, nodes=120):
    """The WSABI-L/M moments under N(0, I) by Gauss-Hermite quadrature of m and C themselves."""
    grid, weights = gauss_hermite(dim, nodes)
    kernel, x = post.kernel, post.x
    with torch.no_grad():
        gram = kernel(x, x).to_dense() + post.noise * torch.eye(x.shape[0], dtype=F64)
        cross = kernel(grid, x).to_dense()
        m = cross @ torch.linalg.solve(gram, post.g)
        cov = kernel(grid, grid).to_dense() - cross @ torch.linalg.solve(gram, cross.T)
    mean = post.alpha + 0.5 * (weights * m.square()).sum()
    wm = weights * m
    var = wm @ cov @ wm
    if post.method == "M":
        mean = mean + 0.5 * (weights * cov.diagonal()).sum()
        var = var + 0.5 * weights @ cov.square() @ weights
    return mean, var


@pytest.mark.parametrize("method", ["L", "M"])
def test_posterior_moments_match_quadrature_of_the_warped_gp(method):
    measure = gaussian_1d(0.0, 1.0)
    x = torch.linspace(-2.5, 2.5, 9, dtype=F64).unsqueeze(-1)
    f = torch.exp(-2 * (x[:, 0] - 0.5) ** 2) + 0.05
    post = bq.wsabi_integrate(rbf(0.5, (0.8,)), measure, x, f, method=method, fit=False, noise=1e-4)
    mean, var = brute_force_moments(post)
    assert post.mean.item() == pytest.approx(mean.item(), rel=1e-10)
    assert post.variance.item() == pytest.approx(var.item(), rel=1e-8)
    assert post.alpha.item() == pytest.approx(0.8 * f.min().item())


@pytest.mark.parametrize("method", ["L", "M"])
def test_fitted_wsabi_recovers_a_gaussian_evidence(method):
    """The likelihood exp(-2 (x - 0.5)^2) under a N(0, 1) prior: its integral is known."""
    measure = gaussian_1d(0.0, 1.0)
    x = torch.linspace(-3, 3, 12, dtype=F64).unsqueeze(-1)
    f = torch.exp(-2 * (x[:, 0] - 0.5) ** 2)
    exact = math.sqrt(0.2) * math.exp(-0.1)
    post = bq.wsabi_integrate(
        gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()), measure, x, f, method=method
    )
    assert abs(post.mean.item() - exact) < 3 * post.stddev.item() + 1e-6
    assert abs(post.mean.item() - exact) < 1e-3
    low, high = post.confidence_interval(0.95)
    assert low.item() < post.mean.item() < high.item()


def test_moment_matching_adds_the_variance_of_g_to_the_mean():
    measure = gaussian_1d(0.0, 1.0)
    x = torch.linspace(-2, 2, 6, dtype=F64).unsqueeze(-1)
    f = torch.exp(-(x[:, 0] ** 2))
    kwargs = {"fit": False, "noise": 1e-6}
    lin = bq.wsabi_integrate(rbf(0.5, (0.7,)), measure, x, f, method="L", **kwargs)
    mom = bq.wsabi_integrate(rbf(0.5, (0.7,)), measure, x, f, method="M", **kwargs)
    assert mom.mean.item() > lin.mean.item()
    assert mom.variance.item() > lin.variance.item()


def test_predict_integrates_to_the_posterior_mean():
    measure = gaussian_1d(0.0, 1.0)
    x = torch.linspace(-2.5, 2.5, 8, dtype=F64).unsqueeze(-1)
    f = 1.0 / (1.0 + x[:, 0] ** 2)
    grid, weights = gauss_hermite(1, 120)
    moments = {}
    for method in "LM":
        post = bq.wsabi_integrate(
            rbf(0.4, (0.9,)), measure, x, f, method=method, fit=False, noise=1e-5
        )
        mean, var = post.predict(grid)
        assert (var >= 0).all()
        assert (weights * mean).sum().item() == pytest.approx(post.mean.item(), rel=1e-10)
        at_data, _ = post.predict(x)
        assert (at_data - f).abs().max().item() < 1e-3  # up to the noise
        moments[method] = post.predict(grid)
    # WSABI-M adds C / 2 to the mean and C^2 / 2 to the variance of WSABI-L
    half_c = moments["M"][0] - moments["L"][0]
    assert (half_c >= 0).all()
    torch.testing.assert_close(moments["M"][1] - moments["L"][1], 2 * half_c.square())


def test_a_batch_without_fitting_equals_separate_calls():
    measure = gaussian_1d(0.0, 1.0)
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(3, 7, 1, dtype=F64, generator=gen)
    f = torch.exp(-((x[..., 0] - 0.3) ** 2))
    batched = bq.wsabi_integrate(rbf(0.6, (0.8,)), measure, x, f, method="M", fit=False, noise=1e-6)
    assert batched.mean.shape == (3,) and batched.variance.shape == (3,)
    for b in range(3):
        one = bq.wsabi_integrate(
            rbf(0.6, (0.8,)), measure, x[b], f[b], method="M", fit=False, noise=1e-6
        )
        assert one.mean.item() == pytest.approx(batched.mean[b].item(), rel=1e-12)
        assert one.variance.item() == pytest.approx(batched.variance[b].item(), rel=1e-10)


def gaussian_likelihood_2d():
    """exp(-|x - b|^2_S / 2) under N(0, I) in 2-D, whose integral is known."""
    b = torch.tensor([0.8, -0.5], dtype=F64)
    s = torch.tensor([0.15, 0.3], dtype=F64)

    def f(x):
        return torch.exp(-0.5 * ((x - b).square() / s).sum(-1))

    exact = torch.exp(-0.5 * (b.square() / (1 + s)).sum()) * torch.sqrt(s / (1 + s)).prod()
    return f, exact.item()


def test_active_wsabi_finds_the_peak_and_the_evidence():
    f, exact = gaussian_likelihood_2d()
    measure = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), 1.0)
    seen = []
    result = bq.wsabi_adaptive(
        f,
        gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)),
        measure,
        num_initial=6,
        budget=30,
        batch_size=4,
        generator=torch.Generator().manual_seed(0),
        callback=lambda n, post: seen.append(n),
    )
    assert seen == [6, 10, 14, 18, 22, 26, 30]
    assert [h["num_evaluations"] for h in result.history] == seen
    assert result.x.shape == (30, 2) and result.y.shape == (30,)
    torch.testing.assert_close(result.y, f(result.x))
    post = result.posterior
    assert isinstance(post, bq.WarpedIntegralPosterior)
    assert abs(post.mean.item() - exact) < 3 * post.stddev.item() + 1e-4
    assert abs(post.mean.item() / exact - 1) < 0.01
    # the chosen points gather where the likelihood is: above the initial draws of the prior
    assert f(result.x[6:]).median() > 10 * f(result.x[:6]).median()
    assert torch.cdist(result.x, result.x).add(torch.eye(30, dtype=F64)).min() > 1e-6


def test_active_wsabi_stops_at_the_target():
    f, _ = gaussian_likelihood_2d()
    measure = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), 1.0)
    result = bq.wsabi_adaptive(
        f,
        gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)),
        measure,
        method="M",
        num_initial=6,
        budget=60,
        target_std=1e-2,
        batch_size=2,
        generator=torch.Generator().manual_seed(1),
    )
    assert result.converged and result.x.shape[0] < 60
    assert result.posterior.stddev.item() <= 1e-2 < result.history[-2]["std"]
    assert result.posterior.method == "M"


def test_embeddings_match_seeded_monte_carlo_under_a_full_covariance_in_three_dimensions():
    kernel = rbf(0.8, (0.7, 1.2, 0.9))
    cov = torch.tensor([[1.0, 0.4, -0.2], [0.4, 0.8, 0.1], [-0.2, 0.1, 0.6]], dtype=F64)
    measure = bq.measures.GaussianMeasure(torch.tensor([0.3, -0.2, 0.5], dtype=F64), cov)
    x = measure.sample(4, generator=torch.Generator().manual_seed(0))
    psi, triple, q = warped_embeddings(kernel, measure, x)
    n = 200_000
    a = measure.sample(n, generator=torch.Generator().manual_seed(1))
    b = measure.sample(n, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ka, kb = kernel(x, a).to_dense(), kernel(x, b).to_dense()  # 4 x n
        kab = kernel(a, b, diag=True)  # n
    samples = {
        "Psi": ka.unsqueeze(1) * ka.unsqueeze(0),  # 4 x 4 x n
        "T": ka.unsqueeze(1) * kab * kb.unsqueeze(0),
        "Q": kab.square().unsqueeze(0).unsqueeze(0),
    }
    for name, exact in (("Psi", psi), ("T", triple), ("Q", q.reshape(1, 1))):
        draws = samples[name]
        mean, se = draws.mean(-1), draws.std(-1) / math.sqrt(n)
        z = ((mean - exact) / se).abs().max().item()
        assert z < 4.5, f"{name}: {z:.1f} standard errors off"


@pytest.mark.parametrize("method", ["L", "M"])
def test_posterior_moments_match_quadrature_in_two_dimensions(method):
    measure = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), 1.0)
    x = measure.sample(10, generator=torch.Generator().manual_seed(4))
    f = torch.exp(-((x - 0.3) ** 2).sum(-1))
    kernel = rbf(0.6, (0.9, 1.3))
    post = bq.wsabi_integrate(kernel, measure, x, f, method=method, fit=False, noise=1e-3)
    mean, var = brute_force_moments(post, dim=2, nodes=50)  # the grid's error: about 1e-11
    assert post.mean.item() == pytest.approx(mean.item(), rel=1e-10)
    assert post.variance.item() == pytest.approx(var.item(), rel=1e-9)


@pytest.mark.parametrize("factor", [1e-150, 1e-40, 1e40, 1e150])
def test_the_posterior_scales_with_the_integrand(factor):
    """Likelihoods of 1e-150 are ordinary: the mean scales exactly, the standard deviation too."""
    measure = gaussian_1d(0.0, 1.0)
    x = torch.linspace(-3, 3, 12, dtype=F64).unsqueeze(-1)
    f = torch.exp(-2 * (x[:, 0] - 0.5) ** 2)
    kwargs = {"method": "M", "fit": False}
    base = bq.wsabi_integrate(rbf(0.3, (0.7,)), measure, x, f, noise=1e-6, **kwargs)
    scaled = bq.wsabi_integrate(
        rbf(0.3 * factor, (0.7,)), measure, x, factor * f, noise=1e-6 * factor, **kwargs
    )
    assert scaled.mean.item() == pytest.approx(factor * base.mean.item(), rel=1e-10)
    assert scaled.stddev.item() == pytest.approx(factor * base.stddev.item(), rel=1e-8)
    grid = torch.linspace(-2, 2, 5, dtype=F64).unsqueeze(-1)
    (mean, var), (mean_1, var_1) = scaled.predict(grid), base.predict(grid)
    torch.testing.assert_close(mean, factor * mean_1, rtol=1e-10, atol=0)
    assert torch.isfinite(var).all()
    if 1e-100 < factor < 1e100:  # the variance itself is representable
        torch.testing.assert_close(var.sqrt(), factor * var_1.sqrt(), rtol=1e-8, atol=0)


def test_a_variance_below_float64_is_reported():
    measure = gaussian_1d(0.0, 1.0)
    x = torch.linspace(-3, 3, 12, dtype=F64).unsqueeze(-1)
    f = 1e-160 * torch.exp(-2 * (x[:, 0] - 0.5) ** 2)
    with pytest.warns(bq.exceptions.NumericalWarning, match="not representable"):
        post = bq.wsabi_integrate(rbf(1e-160, (0.7,)), measure, x, f, fit=False, noise=1e-166)
    assert post.mean.item() > 0


def test_short_lengthscales_give_no_spurious_mass():
    """Exponents are sums of squares: with tiny lengthscales nothing grows above its bound."""
    for dtype, ell in ((F64, 1e-6), (torch.float32, 1e-4)):
        kernel = rbf(1.0, (ell,))
        measure = bq.measures.GaussianMeasure(torch.zeros(1, dtype=dtype), 1.0)
        x = torch.tensor([[-3.0], [0.0], [1e-3], [3.0]], dtype=dtype)
        psi, triple, q = warped_embeddings(kernel, measure, x)
        assert psi.dtype == dtype and torch.isfinite(psi).all() and torch.isfinite(triple).all()
        torch.testing.assert_close(triple, triple.mT)
        # |k| <= s: each embedding is at most the measure's mass times s^2 (or s^3)
        assert psi.max() <= 1.0 and triple.max() <= 1.0 and q <= 1.0
        # the closed forms stay accurate: Psi_ii for an isolated point, in float64
        if dtype == F64:
            u = x[:, 0]
            exact = torch.exp(-u.square() / (2 * (ell**2 / 2 + 1))) / math.sqrt(1 + 2 / ell**2)
            torch.testing.assert_close(psi.diagonal(), exact, rtol=1e-9, atol=0)


def test_float32_inputs_are_computed_in_float64():
    measure32 = bq.measures.GaussianMeasure(torch.zeros(1), 1.0)
    measure64 = gaussian_1d(0.0, 1.0)
    x = torch.linspace(-3, 3, 12, dtype=F64).unsqueeze(-1)
    f = torch.exp(-2 * (x[:, 0] - 0.5) ** 2)
    kernel = rbf(0.3, (0.7,))
    post64 = bq.wsabi_integrate(kernel, measure64, x, f, fit=False, noise=1e-8)
    post32 = bq.wsabi_integrate(
        kernel.float(), measure32, x.float(), f.float(), fit=False, noise=1e-8
    )
    assert post32.mean.dtype == torch.float32
    assert post32.stddev.item() > 0
    assert post32.stddev.item() == pytest.approx(post64.stddev.item(), rel=1e-2)


def test_batched_measures_and_kernels_broadcast_against_one_design():
    x = torch.linspace(-2, 2, 7, dtype=F64).unsqueeze(-1)
    f = torch.exp(-((x[:, 0] - 0.3) ** 2))
    means = torch.tensor([[0.0], [0.5], [-0.4]], dtype=F64)
    batched = bq.measures.GaussianMeasure(means, torch.tensor([[1.0], [0.5], [2.0]], dtype=F64))
    kernel = gpytorch.kernels.ScaleKernel(
        gpytorch.kernels.RBFKernel(batch_shape=torch.Size([2, 1])), batch_shape=torch.Size([2, 1])
    ).double()
    kernel.outputscale = torch.tensor([[0.4], [0.9]], dtype=F64)
    kernel.base_kernel.lengthscale = torch.tensor([0.6, 1.1], dtype=F64).reshape(2, 1, 1, 1)
    kernel.requires_grad_(False)
    post = bq.wsabi_integrate(kernel, batched, x, f, method="M", fit=False, noise=1e-6)
    assert post.mean.shape == (2, 3) and post.alpha.shape == (2, 3)
    for i, (scale, ell) in enumerate(((0.4, 0.6), (0.9, 1.1))):
        for j in range(3):
            one = bq.measures.GaussianMeasure(means[j], batched.covariance[j])
            single = bq.wsabi_integrate(
                rbf(scale, (ell,)), one, x, f, method="M", fit=False, noise=1e-6
            )
            assert post.mean[i, j].item() == pytest.approx(single.mean.item(), rel=1e-10)
            assert post.variance[i, j].item() == pytest.approx(single.variance.item(), rel=1e-8)
    mean, var = post.predict(x)
    assert mean.shape == var.shape == (2, 3, 7)
