"""Measures built from others: mixtures, point masses, products; their embeddings and errors."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from linear_operator import to_dense
from scipy import integrate as spi

import bq
from bq.embeddings import cross_variance, get_embedding, initial_variance, kernel_mean
from bq.embeddings.empirical import EmpiricalEmbedding
from bq.embeddings.mixture import MixtureEmbedding
from bq.exceptions import InputDataError, UnsupportedError
from bq.measures import (
    EmpiricalMeasure,
    GaussianMeasure,
    Measure,
    MixtureMeasure,
    ProductMeasure,
    UniformMeasure,
)
from tests.bq._kernels import rbf

F64 = torch.float64
FULL = torch.tensor([[1.0, 0.4], [0.4, 0.7]], dtype=F64)
PROPERTY = settings(max_examples=25, deadline=None, derandomize=True)


def gaussian_cross(m1, s1, m2, s2, ell):
    """Independent closed form of the RBF integral between N(m1, S1) and N(m2, S2) (numpy)."""
    lam = np.diag(np.asarray(ell, float) ** 2)
    total = lam + np.atleast_2d(s1) + np.atleast_2d(s2)
    d = np.atleast_1d(np.asarray(m1, float) - np.asarray(m2, float))
    det = np.linalg.det(np.eye(len(d)) + np.linalg.solve(lam, total - lam))
    return det**-0.5 * math.exp(-0.5 * d @ np.linalg.solve(total, d))


def one_d_mixture():
    parts = [GaussianMeasure([-1.0], [0.5]), GaussianMeasure([1.5], [0.8])]
    return MixtureMeasure([0.3, 0.7], parts), [(-1.0, 0.5), (1.5, 0.8)], [0.3, 0.7]


def two_d_mixture():
    means = [torch.tensor([0.0, 0.0], dtype=F64), torch.tensor([1.0, -1.0], dtype=F64)]
    covs = [FULL, torch.diag(torch.tensor([0.3, 0.6], dtype=F64))]
    parts = [GaussianMeasure(means[0], FULL), GaussianMeasure(means[1], [0.3, 0.6])]
    return MixtureMeasure([0.5, 1.5], parts), list(zip(means, covs, strict=True)), [0.5, 1.5]


# --- mixtures of Gaussians under the RBF kernel (the acceptance case) ----------------------------
@pytest.mark.parametrize("case", [one_d_mixture, two_d_mixture], ids=["1d", "2d"])
def test_mixture_of_gaussians_matches_the_sum_of_closed_forms(case):
    mixture, params, weights = case()
    dim = mixture.dim
    ell = [0.6, 1.2][:dim]
    kernel = rbf(ell, 2.0)
    x = torch.linspace(-2, 2, 7 * dim, dtype=F64).reshape(7, dim)
    z = kernel_mean(kernel, mixture, x)
    parts = [kernel_mean(kernel, c, x) for c in mixture.components]
    torch.testing.assert_close(z, weights[0] * parts[0] + weights[1] * parts[1], rtol=1e-14, atol=0)
    z0 = sum(
        w1 * w2 * gaussian_cross(m1, s1, m2, s2, ell)
        for w1, (m1, s1) in zip(weights, params, strict=True)
        for w2, (m2, s2) in zip(weights, params, strict=True)
    )
    assert initial_variance(kernel, mixture).item() == pytest.approx(2.0 * z0, rel=1e-12)
    assert bq.testing.check_embedding(kernel, mixture, num_samples=100_000).passed


def test_integrate_under_a_mixture_of_one_d_gaussians_is_exact_for_many_points():
    mixture, params, weights = one_d_mixture()
    x = torch.linspace(-5, 6, 60, dtype=F64).unsqueeze(-1)
    exact = sum(
        w * math.exp(-v / 2) * math.cos(m) for w, (m, v) in zip(weights, params, strict=True)
    )
    post = bq.integrate(rbf([0.8], 1.0), mixture, x, torch.cos(x[:, 0]), noise=1e-10)
    assert post.mean.item() == pytest.approx(exact, abs=1e-8)
    assert post.stddev.item() < 1e-4


def test_integrate_under_a_mixture_of_two_d_gaussians_is_exact_for_many_points():
    # E[cos(a^T X)] = exp(-a^T S a / 2) cos(a^T m) under N(m, S)
    mixture, params, weights = two_d_mixture()
    a = torch.tensor([1.0, 0.5], dtype=F64)
    exact = sum(
        w * math.exp(-0.5 * float(a @ s @ a)) * math.cos(float(a @ m))
        for w, (m, s) in zip(weights, params, strict=True)
    )
    grid = torch.linspace(-4, 4, 16, dtype=F64)
    x = torch.cartesian_prod(grid, grid)
    post = bq.integrate(rbf([0.8, 0.8], 1.0), mixture, x, torch.cos(x @ a), noise=1e-10)
    assert post.mean.item() == pytest.approx(exact, abs=1e-5)
    assert abs(post.mean.item() - exact) < 3 * post.stddev.item() + 1e-8


@PROPERTY
@given(
    weight=st.floats(0.1, 5.0),
    mean=st.floats(-2.0, 2.0),
    var=st.floats(0.1, 3.0),
    ell=st.floats(0.2, 3.0),
)
def test_a_mixture_of_one_component_is_that_component_times_its_weight(weight, mean, var, ell):
    component = GaussianMeasure([mean], [var])
    mixture = MixtureMeasure([weight], [component])
    kernel, x = rbf([ell]), torch.linspace(-3, 3, 5, dtype=F64).unsqueeze(-1)
    torch.testing.assert_close(
        kernel_mean(kernel, mixture, x), weight * kernel_mean(kernel, component, x)
    )
    torch.testing.assert_close(
        initial_variance(kernel, mixture), weight**2 * initial_variance(kernel, component)
    )
    assert mixture.mass.item() == pytest.approx(weight)
    assert mixture.factorizes([[0]])


def test_mixture_sampling_law_mass_and_weights(generator):
    mixture = MixtureMeasure(
        torch.tensor([1.0, 3.0], dtype=F64),
        [GaussianMeasure([-3.0], [0.25]), UniformMeasure([2.0], [4.0], normalized=True)],
    )
    x = mixture.sample(100_000, generator=generator)
    assert x.shape == (100_000, 1) and x.dtype == F64
    share = (x > 0).double().mean().item()
    assert abs(share - 0.75) < 5 * math.sqrt(0.75 * 0.25 / 100_000)
    assert mixture.mass.item() == 4.0
    torch.testing.assert_close(mixture.weights(x[:5]), torch.full((5,), 4.0, dtype=F64))
    # the components' laws differ; still int g dnu = E_P[g w]
    mean = (x[:, 0] * mixture.weights(x)).mean().item()
    assert abs(mean - mixture.first_moment().item()) < 5 * (x.std() * 4.0).item() / 100_000**0.5
    torch.testing.assert_close(mixture.first_moment(), torch.tensor([-3.0 + 9.0], dtype=F64))


def test_mixture_log_density_is_the_log_of_the_weighted_densities():
    a, b = GaussianMeasure([0.0, 1.0], FULL), GaussianMeasure([1.0, -1.0], [0.3, 0.6])
    mixture = MixtureMeasure([0.5, 1.5], [a, b])
    x = torch.randn(6, 2, dtype=F64, generator=torch.Generator().manual_seed(2))
    ref = torch.log(0.5 * a.log_density(x).exp() + 1.5 * b.log_density(x).exp())
    torch.testing.assert_close(mixture.log_density(x), ref, rtol=1e-12, atol=0)


def test_mixture_batches_marginal_affine_to_and_repr():
    weights = torch.tensor([[1.0, 2.0], [0.5, 0.5], [3.0, 1.0]], dtype=F64)
    box = UniformMeasure([0.0, 0.0], [2.0, 1.0])
    mixture = MixtureMeasure(weights, [GaussianMeasure([0.0, 1.0], FULL), box])
    assert mixture.batch_shape == (3,) and mixture.sample(4).shape == (3, 4, 2)
    torch.testing.assert_close(mixture.mass, weights[:, 0] + 2.0 * weights[:, 1])
    # the marginal is the push-forward: it keeps the mass, so active_dims need no factor
    sub = mixture.marginal([1])
    assert sub.dim == 1 and isinstance(sub.components[1], UniformMeasure)
    torch.testing.assert_close(sub.mass, mixture.mass)
    kernel = rbf([0.7], active_dims=[1])
    x = torch.rand(5, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(
        kernel_mean(kernel, mixture, x), kernel_mean(rbf([0.7]), sub, x[:, 1:])
    )
    assert not mixture.factorizes([[0], [1]])
    moved = mixture.affine(torch.tensor([2.0, 0.5], dtype=F64), torch.tensor([1.0, 0.0], dtype=F64))
    assert type(moved) is MixtureMeasure and type(moved.components[1]) is MixtureMeasure
    torch.testing.assert_close(moved.mass, mixture.mass)
    there = mixture.to(torch.float32)
    assert there.dtype == torch.float32 and isinstance(there.components, tuple)
    assert all(c.dtype == torch.float32 for c in there.components)
    assert mixture.to(F64) is mixture
    assert repr(mixture) == (
        "MixtureMeasure(dim=2, components=[GaussianMeasure, UniformMeasure], batch_shape=(3,))"
    )


def test_mixture_of_a_gaussian_a_box_and_point_masses_under_rbf():
    """Every RBF cross term: Gaussian-box, Gaussian-points, box-points."""
    points = EmpiricalMeasure(
        torch.randn(12, 2, dtype=F64, generator=torch.Generator().manual_seed(3))
    )
    parts = [
        GaussianMeasure([0.5, 0.0], [0.4, 1.0]),
        UniformMeasure([-1.0, -0.5], [1.0, 1.5]),
        points,
    ]
    mixture = MixtureMeasure([1.0, 0.25, 0.5], parts)
    kernel = rbf([0.7, 1.2], 1.3)
    assert bq.testing.check_embedding(kernel, mixture, num_samples=100_000).passed


def test_box_and_gaussian_cross_terms_match_quadrature():
    kernel, ell = rbf([0.6]), 0.6
    box, other = UniformMeasure([0.0], [1.0]), UniformMeasure([0.5], [2.0], normalized=True)
    ref, _ = spi.dblquad(
        lambda y, x: math.exp(-((x - y) ** 2) / (2 * ell**2)), 0.0, 1.0, 0.5, 2.0, epsabs=1e-13
    )
    assert cross_variance(kernel, box, other).item() == pytest.approx(ref / 1.5, rel=1e-10)
    gauss = GaussianMeasure([0.3], [0.5])
    s2 = ell**2 + 0.5
    ref, _ = spi.quad(
        lambda y: math.sqrt(ell**2 / s2) * math.exp(-((y - 0.3) ** 2) / (2 * s2)), 0.0, 1.0
    )
    assert cross_variance(kernel, gauss, box).item() == pytest.approx(ref, rel=1e-10)
    assert cross_variance(kernel, box, gauss).item() == pytest.approx(ref, rel=1e-10)
    # the cross term of a measure with itself is its initial variance
    torch.testing.assert_close(cross_variance(kernel, box, box), initial_variance(kernel, box))


def test_matern_under_a_mixture_of_gaussians_and_its_cross_term():
    kernel = gpytorch.kernels.MaternKernel(nu=1.5).double().requires_grad_(False)
    kernel.lengthscale = 0.9
    a, b = GaussianMeasure([0.0], [0.5]), GaussianMeasure([1.0], [0.3])
    # the difference of independent draws is N(1, 0.8): the cross term is the kernel mean at 0
    moved = GaussianMeasure([1.0], [0.8])
    torch.testing.assert_close(
        cross_variance(kernel, a, b), kernel_mean(kernel, moved, torch.zeros(1, 1, dtype=F64))
    )
    assert bq.testing.check_embedding(
        kernel, MixtureMeasure([1.0, 2.0], [a, b]), num_samples=100_000
    ).passed


def test_composite_kernels_under_a_mixture():
    mixture, _, _ = two_d_mixture()
    additive = rbf([0.8, 1.1], 1.5) + rbf([0.4], 0.7, active_dims=[1])
    assert bq.testing.check_embedding(additive, mixture, num_samples=100_000).passed
    grid = torch.linspace(-2, 2, 4, dtype=F64)
    nystrom = bq.kernels.NystromKernel(rbf([0.9, 0.9], 1.2), torch.cartesian_prod(grid, grid))
    a, b = mixture.components
    za = kernel_mean(nystrom.base_kernel, a, nystrom.inducing_points)
    zb = kernel_mean(nystrom.base_kernel, b, nystrom.inducing_points)
    gram = to_dense(nystrom.base_kernel(nystrom.inducing_points))
    torch.testing.assert_close(cross_variance(nystrom, a, b), za.mT @ torch.linalg.solve(gram, zb))
    assert get_embedding(nystrom, mixture).kernel_type is bq.kernels.NystromKernel
    assert bq.testing.check_embedding(nystrom, mixture, num_samples=100_000).passed


def test_lookup_order_and_both_routes_agree():
    """The kernel's MRO is walked first: a ScaleKernel or a sum keeps its own entry and reaches
    the mixture (or the point masses) through its parts; the measure's entry applied to the whole
    kernel gives the same numbers. A ProductKernel gets the measure's entry."""
    mixture, _, _ = two_d_mixture()
    points = empirical(num=30, seed=2)
    x = torch.randn(5, 2, dtype=F64, generator=torch.Generator().manual_seed(8))
    scaled = rbf([0.8, 1.1], 2.5)
    matern = gpytorch.kernels.MaternKernel(nu=0.5, active_dims=[1]).double()
    additive = (rbf([0.8, 1.1], 2.5) + matern).requires_grad_(False)
    cases = [(scaled, mixture, "ScaleEmbedding", MixtureEmbedding())]
    cases.append((additive, points, "AdditiveEmbedding", EmpiricalEmbedding()))
    for kernel, measure, name, direct in cases:
        assert type(get_embedding(kernel, measure)).__name__ == name
        torch.testing.assert_close(
            kernel_mean(kernel, measure, x), direct.kernel_mean(kernel, measure, x)
        )
        torch.testing.assert_close(
            initial_variance(kernel, measure), direct.initial_variance(kernel, measure)
        )
    product = rbf([0.7], active_dims=[0]) * rbf([0.5], active_dims=[1])
    assert type(get_embedding(product, mixture)).__name__ == "ProductKernelMixtureEmbedding"
    assert type(get_embedding(product, points)).__name__ == "ProductKernelEmpiricalEmbedding"


def test_a_cross_term_without_closed_form_names_the_kernel_and_both_measures():
    kernel = gpytorch.kernels.MaternKernel(nu=0.5).double()
    boxes = MixtureMeasure([1.0, 1.0], [UniformMeasure([0.0], [1.0]), UniformMeasure([2.0], [3.0])])
    assert kernel_mean(kernel, boxes, torch.zeros(2, 1, dtype=F64)).shape == (2, 1)
    with pytest.raises(
        UnsupportedError, match="MaternKernel between measures UniformMeasure and Unif"
    ):
        initial_variance(kernel, boxes)
    full = GaussianMeasure([0.0, 0.0], FULL)
    with pytest.raises(
        UnsupportedError, match="RBFKernel between measures GaussianMeasure and Uni"
    ):
        cross_variance(rbf([1.0, 1.0]), full, UniformMeasure([0.0, 0.0], [1.0, 1.0]))
    with pytest.raises(InputDataError, match=r"\(R\^2\), got a measure on R\^1"):
        cross_variance(rbf([1.0]), full, boxes)


def test_mixture_weights_of_components_with_varying_weights_are_unsupported():
    class Signed(GaussianMeasure):
        def weights(self, x):
            return x[..., 0]

    mixture = MixtureMeasure([1.0, 1.0], [Signed([0.0], [1.0]), GaussianMeasure([1.0], [1.0])])
    assert not mixture.has_constant_weights and GaussianMeasure([0.0], [1.0]).has_constant_weights
    with pytest.raises(UnsupportedError, match=r"\['Signed'\] have weights that vary"):
        mixture.weights(torch.zeros(3, 1, dtype=F64))


GAUSS = GaussianMeasure([0.0], [1.0])


@pytest.mark.parametrize(
    ("weights", "components", "error", "match"),
    [
        (
            [1.0],
            GAUSS,
            InputDataError,
            "`components` to be a non-empty sequence of bq Measures, got Gau",
        ),
        ([], [], InputDataError, r"non-empty sequence of bq Measures, got \(\)"),
        (
            [1.0, 1.0],
            [GAUSS, "box"],
            InputDataError,
            r"`components\[1\]` to be a bq Measure, got str",
        ),
        (
            [1.0, 1.0],
            [GAUSS, GaussianMeasure([0.0, 0.0], 1.0)],
            InputDataError,
            r"the dim of `components\[0\]` \(1\), got 2 for `components\[1\]`",
        ),
        (
            [1.0, 1.0],
            [GAUSS, GaussianMeasure(torch.zeros(1), 1.0)],
            InputDataError,
            r"the dtype of `components\[0\]` \(torch.float64\), got torch.float32",
        ),
        (
            [1.0, 2.0, 3.0],
            [GAUSS, GAUSS],
            InputDataError,
            r"`weights` of shape `batch x 2`.*got shape \(3,\)",
        ),
        (
            [1.0, 0.0],
            [GAUSS, GAUSS],
            InputDataError,
            "`weights` > 0 everywhere, got a minimum of 0",
        ),
        ([1.0, math.nan], [GAUSS, GAUSS], InputDataError, "`weights` must be finite"),
        (True, [GAUSS], InputDataError, "`weights` to be a tensor or numbers, got True"),
        ("a", [GAUSS], InputDataError, "`weights` to be a tensor or a number, got str"),
        (
            torch.ones(3, 2, dtype=F64),
            [GAUSS, GaussianMeasure(torch.zeros(4, 1, dtype=F64), 1.0)],
            InputDataError,
            r"Batch shapes do not broadcast: `weights` \(3,\)",
        ),
        (
            [1.0],
            [bq.measures.ScoreGradientMeasure(torch.eye(2, dtype=F64))],
            UnsupportedError,
            r"`components\[0\]` to be a scalar measure \(event_shape \(\)\), got ScoreGradient",
        ),
    ],
)
def test_mixture_rejects_bad_input(weights, components, error, match):
    with pytest.raises(error, match=match):
        MixtureMeasure(weights, components)


# --- empirical measures --------------------------------------------------------------------------
def empirical(num=1000, dim=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    points = torch.randn(num, dim, dtype=F64, generator=gen)
    return EmpiricalMeasure(points, torch.rand(num, dtype=F64, generator=gen))


def test_empirical_embeddings_are_the_weighted_kernel_sums():
    measure = empirical()
    kernel = rbf([0.7, 1.4], 1.8)
    x = torch.randn(7, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
    gram = to_dense(kernel(measure.points))
    w = measure.point_weights
    torch.testing.assert_close(
        kernel_mean(kernel, measure, x)[:, 0],
        to_dense(kernel(x, measure.points)) @ w,
        rtol=1e-12,
        atol=0,
    )
    assert initial_variance(kernel, measure).item() == pytest.approx(
        (w @ gram @ w).item(), rel=1e-12
    )
    gen = torch.Generator().manual_seed(5)
    assert bq.testing.check_embedding(kernel, measure, num_samples=50_000, generator=gen).passed
    draws = measure.sample(100_064, generator=torch.Generator().manual_seed(6))
    assert bq.testing.check_embedding(kernel, measure, samples=draws).passed


def test_integrate_on_the_support_gives_the_weighted_sum():
    measure = empirical()
    kernel = gpytorch.kernels.MaternKernel(nu=0.5, ard_num_dims=2).double().requires_grad_(False)
    kernel.lengthscale = torch.tensor([0.05, 0.05], dtype=F64)
    x = measure.points
    y = torch.sin(x[:, 0]) + x[:, 1] ** 2
    post = bq.integrate(kernel, measure, x, y, noise=1e-10)
    exact = (measure.point_weights * y).sum().item()
    assert post.mean.item() == pytest.approx(exact, rel=1e-9)


@pytest.mark.parametrize("name", ["matern", "periodic", "product"])
def test_other_kernels_under_point_masses(name):
    measure = empirical(num=40, dim=1 if name == "periodic" else 2, seed=3)
    if name == "matern":
        kernel = gpytorch.kernels.MaternKernel(nu=1.5, ard_num_dims=2).double()
        kernel.lengthscale = torch.tensor([0.6, 1.3], dtype=F64)
    elif name == "periodic":
        kernel = gpytorch.kernels.PeriodicKernel().double()
        kernel.period_length, kernel.lengthscale = 1.3, 0.8
    else:
        part = gpytorch.kernels.MaternKernel(nu=2.5, active_dims=[1]).double()
        kernel = rbf([0.5], 1.2, active_dims=[0]) * part
    kernel.requires_grad_(False)
    x = torch.randn(6, measure.dim, dtype=F64, generator=torch.Generator().manual_seed(4))
    w = measure.point_weights
    ref = to_dense(kernel(x, measure.points)) @ w
    torch.testing.assert_close(kernel_mean(kernel, measure, x)[:, 0], ref, rtol=1e-12, atol=0)
    ref0 = w @ to_dense(kernel(measure.points)) @ w
    torch.testing.assert_close(initial_variance(kernel, measure)[0, 0], ref0, rtol=1e-12, atol=0)
    assert bq.testing.check_embedding(kernel, measure, num_samples=50_000).passed


def test_empirical_active_dims_batches_and_cross_terms():
    measure = empirical(num=30, dim=2, seed=1)
    x = torch.randn(5, 2, dtype=F64, generator=torch.Generator().manual_seed(2))
    kernel = rbf([0.8], active_dims=[1])
    torch.testing.assert_close(
        kernel_mean(kernel, measure, x), kernel_mean(rbf([0.8]), measure.marginal([1]), x[:, 1:])
    )
    # a batch of three measures and a batch of points
    batch = EmpiricalMeasure(torch.stack([measure.points, 2 * measure.points, -measure.points]))
    assert batch.batch_shape == (3,) and batch.mass.shape == (3,)
    z = kernel_mean(rbf([0.8, 0.8]), batch, x)
    assert z.shape == (3, 5, 1)
    for b in range(3):
        single = EmpiricalMeasure(batch.points[b])
        torch.testing.assert_close(z[b], kernel_mean(rbf([0.8, 0.8]), single, x))
    assert batch.sample(4, generator=torch.Generator().manual_seed(0)).shape == (3, 4, 2)
    # cross terms: w^T Z'(X) against a Gaussian, w^T K w' against other point masses
    gauss, kernel = GaussianMeasure([0.0, 1.0], FULL), rbf([0.8, 1.1], 2.0)
    ref = measure.point_weights @ kernel_mean(kernel, gauss, measure.points)
    torch.testing.assert_close(cross_variance(kernel, measure, gauss)[0], ref)
    torch.testing.assert_close(cross_variance(kernel, gauss, measure)[:, 0], ref)
    other = empirical(num=10, dim=2, seed=9)
    gram = to_dense(kernel(measure.points, other.points))
    ref = measure.point_weights @ gram @ other.point_weights
    torch.testing.assert_close(cross_variance(kernel, measure, other)[0, 0], ref)


def test_empirical_sampling_moments_and_structure(generator):
    points = torch.tensor([[0.0, 1.0], [2.0, -1.0], [4.0, 0.0]], dtype=F64)
    measure = EmpiricalMeasure(points, [0.5, 0.0, 1.5])
    x = measure.sample(20_000, generator=generator)
    assert set(map(tuple, x.tolist())) == {(0.0, 1.0), (4.0, 0.0)}  # a zero weight is never drawn
    share = (x[:, 0] == 4.0).double().mean().item()
    assert abs(share - 0.75) < 5 * math.sqrt(0.75 * 0.25 / 20_000)
    assert measure.mass.item() == 2.0 and measure.num_points == 3
    torch.testing.assert_close(measure.first_moment(), torch.tensor([6.0, 0.5], dtype=F64))
    torch.testing.assert_close(measure.marginal([1]).points, points[:, 1:])
    assert not measure.factorizes([[0], [1]])
    line = EmpiricalMeasure(torch.tensor([0.0, 1.0, 3.0], dtype=F64))
    assert line.dim == 1 and line.first_moment().item() == pytest.approx(4.0 / 3.0)
    assert repr(measure) == "EmpiricalMeasure(dim=2, num_points=3, batch_shape=())"
    with pytest.raises(UnsupportedError, match="EmpiricalMeasure does not provide a log-density"):
        measure.log_density(points)


@pytest.mark.parametrize(
    ("points", "weights", "match"),
    [
        (True, None, "`points` to be a tensor, got True"),
        (
            torch.zeros(0, 2, dtype=F64),
            None,
            r"`points` of shape `batch x N x D` with N >= 1.*\(0, 2\)",
        ),
        (torch.tensor(1.0, dtype=F64), None, r"N >= 1 and D >= 1, got shape \(\)"),
        (torch.tensor([[math.inf, 0.0]]), None, "`points` must be finite"),
        (
            torch.zeros(3, 2, dtype=F64),
            torch.ones(4, dtype=F64),
            r"`weights` of shape `batch x 3`.*\(4,\)",
        ),
        (
            torch.zeros(3, 2, dtype=F64),
            torch.tensor([1.0, -1.0, 1.0]),
            "`weights` must be non-negative",
        ),
        (torch.zeros(3, 2, dtype=F64), torch.zeros(3, dtype=F64), "a positive sum in every batch"),
        (torch.zeros(3, 2, dtype=F64), True, "`weights` to be a tensor, got True"),
        (
            torch.zeros(2, 3, 2, dtype=F64),
            torch.ones(4, 3, dtype=F64),
            r"Batch shapes do not broadcast: `points` \(2,\), `weights` \(4,\)",
        ),
    ],
)
def test_empirical_rejects_bad_input(points, weights, match):
    with pytest.raises(InputDataError, match=match):
        EmpiricalMeasure(points, weights)


# --- products ------------------------------------------------------------------------------------
def gaussian_times_interval():
    return ProductMeasure([GaussianMeasure([0.3], [0.8]), UniformMeasure([-1.0], [1.0])])


def product_kernel():
    matern = gpytorch.kernels.MaternKernel(nu=2.5, active_dims=[1]).double()
    matern.lengthscale = 0.7
    return (rbf([0.8], 1.5, active_dims=[0]) * matern).requires_grad_(False)


def test_product_kernel_under_a_gaussian_times_an_interval():
    measure, kernel = gaussian_times_interval(), product_kernel()
    gauss, box = measure.factors
    matern = kernel.kernels[1]
    x = measure.sample(6, generator=torch.Generator().manual_seed(0))
    ref = kernel_mean(rbf([0.8], 1.5), gauss, x[:, :1]) * kernel_mean(
        matern_alone(matern), box, x[:, 1:]
    )
    torch.testing.assert_close(kernel_mean(kernel, measure, x), ref, rtol=1e-13, atol=0)
    ref0 = initial_variance(rbf([0.8], 1.5), gauss) * initial_variance(matern_alone(matern), box)
    torch.testing.assert_close(initial_variance(kernel, measure), ref0, rtol=1e-13, atol=0)
    assert bq.testing.check_embedding(kernel, measure, num_samples=100_000).passed
    # integral of cos(x0) x1^2: E[cos X0] * int_{-1}^{1} t^2 dt
    exact = math.exp(-0.4) * math.cos(0.3) * 2 / 3
    grid = torch.cartesian_prod(
        torch.linspace(-3.5, 4.1, 30, dtype=F64), torch.linspace(-1, 1, 30, dtype=F64)
    )
    y = torch.cos(grid[:, 0]) * grid[:, 1] ** 2
    post = bq.integrate(kernel, measure, grid, y, noise=1e-10)
    assert post.mean.item() == pytest.approx(exact, abs=2e-4)


def matern_alone(matern):
    out = gpytorch.kernels.MaternKernel(nu=matern.nu).double().requires_grad_(False)
    out.lengthscale = matern.lengthscale
    return out


def test_one_ard_rbf_under_a_product_equals_the_product_kernel():
    measure = ProductMeasure(
        [GaussianMeasure([0.0, 1.0], FULL), UniformMeasure([-1.0], [1.5], normalized=True)]
    )
    ard = rbf([1.2, 0.6, 0.9], 1.7)
    parts = rbf([1.2, 0.6], 1.7, active_dims=[0, 1]) * rbf([0.9], active_dims=[2])
    x = measure.sample(5, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(
        kernel_mean(ard, measure, x), kernel_mean(parts, measure, x), rtol=1e-12, atol=0
    )
    torch.testing.assert_close(
        initial_variance(ard, measure), initial_variance(parts, measure), rtol=1e-12, atol=0
    )
    assert bq.testing.check_embedding(ard, measure, num_samples=100_000).passed
    nested = ProductMeasure(
        [
            measure.factors[0].marginal([0]),
            ProductMeasure([measure.factors[0].marginal([1]), measure.factors[1]]),
        ]
    )
    diagonal = ProductMeasure([GaussianMeasure([0.0, 1.0], [1.0, 0.7]), measure.factors[1]])
    torch.testing.assert_close(initial_variance(ard, nested), initial_variance(ard, diagonal))


def test_kernels_without_a_product_route_say_what_to_use():
    measure = gaussian_times_interval()
    matern = gpytorch.kernels.MaternKernel(nu=1.5).double()
    with pytest.raises(
        UnsupportedError, match=r"ProductKernel of kernels with active_dims .*\[\[0\], \[1\]\]"
    ):
        initial_variance(matern, measure)
    points = EmpiricalMeasure(torch.tensor([0.0, 0.5, 2.0], dtype=F64))
    mixed = ProductMeasure([points, UniformMeasure([0.0], [1.0])])
    with pytest.raises(
        UnsupportedError, match="the factor EmpiricalMeasure: RBFKernel takes Gaussian, box"
    ):
        initial_variance(rbf([1.0, 1.0]), mixed)
    # ... the product kernel does work there, and the RBF kernel under a mixture factor
    kernel = rbf([0.7], active_dims=[0]) * rbf([0.5], active_dims=[1])
    assert bq.testing.check_embedding(kernel, mixed, num_samples=50_000).passed
    with_mixture = ProductMeasure([one_d_mixture()[0], UniformMeasure([0.0], [1.0])])
    torch.testing.assert_close(
        initial_variance(rbf([0.7, 0.5]), with_mixture), initial_variance(kernel, with_mixture)
    )
    # a product of one factor is that factor
    single = ProductMeasure([UniformMeasure([-1.0], [1.5])])
    matern1 = matern_alone(gpytorch.kernels.MaternKernel(nu=1.5).double())
    torch.testing.assert_close(
        initial_variance(matern1, single), initial_variance(matern1, single.factors[0])
    )


def test_product_measure_structure(generator):
    gauss = GaussianMeasure([0.0, 1.0], FULL)
    box = UniformMeasure([0.0], [2.0])
    points = EmpiricalMeasure(torch.tensor([[0.0], [3.0]], dtype=F64))
    measure = ProductMeasure([gauss, box, points])
    assert measure.dim == 4 and measure.blocks == [[0, 1], [2], [3]]
    assert measure.mass.item() == 2.0 and measure.has_constant_weights
    x = measure.sample(50_000, generator=generator)
    assert x.shape == (50_000, 4)
    assert ((x[:, 2] >= 0) & (x[:, 2] <= 2)).all() and set(x[:, 3].tolist()) == {0.0, 3.0}
    torch.testing.assert_close(measure.weights(x[:3]), torch.full((3,), 2.0, dtype=F64))
    torch.testing.assert_close(
        measure.first_moment(), torch.tensor([0.0, 2.0, 2.0, 3.0], dtype=F64)
    )
    ref = gauss.log_density(x[:4, :2]) + box.log_density(x[:4, 2:3])
    torch.testing.assert_close(ProductMeasure([gauss, box]).log_density(x[:4, :3]), ref)
    # marginals: whole factors, several factors, within one factor
    assert measure.marginal([2]) is box
    assert measure.marginal([0, 1]) is gauss
    pair = measure.marginal([2, 3])
    assert isinstance(pair, ProductMeasure) and pair.factors == (box, points)
    torch.testing.assert_close(measure.marginal([1]).mean, torch.tensor([1.0], dtype=F64))
    swapped = measure.marginal([3, 1, 0])
    assert swapped.factors[0] is points and swapped.factors[1].mean.tolist() == [1.0, 0.0]
    with pytest.raises(
        UnsupportedError, match=r"splits the coordinates of a factor.*\[\[0, 1\], \[2\]"
    ):
        measure.marginal([0, 2, 1])
    # factorisation over whole blocks, and inside a factor only if the factor does
    assert measure.factorizes([[0, 1], [2, 3]]) and measure.factorizes([[2], [0, 1, 3]])
    assert not measure.factorizes([[0], [1]])  # the Gaussian is correlated
    assert ProductMeasure([GaussianMeasure([0.0, 0.0], [1.0, 2.0]), box]).factorizes([[0], [1, 2]])
    assert not measure.factorizes([[0, 1], [0]])
    there = measure.to(torch.float32)
    assert there.dtype == torch.float32 and all(f.dtype == torch.float32 for f in there.factors)
    assert repr(ProductMeasure([gauss, box])) == (
        "ProductMeasure(dim=3, factors=[GaussianMeasure(dim=2), UniformMeasure(dim=1)], "
        "batch_shape=())"
    )


@pytest.mark.parametrize(
    ("factors", "error", "match"),
    [
        (
            GAUSS,
            InputDataError,
            "`factors` to be a non-empty sequence of bq Measures, got Gaussian",
        ),
        ([], InputDataError, r"`factors` to be a non-empty sequence of bq Measures, got \(\)"),
        ([GAUSS, 3.0], InputDataError, r"`factors\[1\]` to be a bq Measure, got float"),
        (
            [GAUSS, UniformMeasure(torch.zeros(1), torch.ones(1))],
            InputDataError,
            r"the dtype of `factors\[0\]` \(torch.float64\), got torch.float32",
        ),
        (
            [
                GaussianMeasure(torch.zeros(2, 1, dtype=F64), 1.0),
                GaussianMeasure(torch.zeros(3, 1, dtype=F64), 1.0),
            ],
            InputDataError,
            r"Batch shapes do not broadcast: `factors\[0\]` \(2,\), `factors\[1\]` \(3,\)",
        ),
    ],
)
def test_product_rejects_bad_input(factors, error, match):
    with pytest.raises(error, match=match):
        ProductMeasure(factors)


# --- affine push-forwards ------------------------------------------------------------------------
def composed_measures() -> list[Measure]:
    return [
        two_d_mixture()[0],
        empirical(num=20, dim=2, seed=4),
        ProductMeasure([GaussianMeasure([0.5], [0.3]), UniformMeasure([-1.0], [2.0])]),
        UniformMeasure([0.0, -1.0], [2.0, 1.0]),
    ]


@PROPERTY
@given(
    scale=st.lists(st.floats(0.1, 4.0), min_size=2, max_size=2),
    shift=st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2),
)
def test_affine_first_moment_is_scale_times_moment_plus_shift_times_mass(scale, shift):
    s, t = torch.tensor(scale, dtype=F64), torch.tensor(shift, dtype=F64)
    for measure in composed_measures():
        moved = measure.affine(s, t)
        torch.testing.assert_close(moved.mass, measure.mass)
        ref = s * measure.first_moment() + t * measure.mass
        torch.testing.assert_close(moved.first_moment(), ref, rtol=1e-12, atol=1e-12)
        with pytest.raises(InputDataError, match="Expected `scale` > 0 everywhere"):
            measure.affine(-s, t)


@PROPERTY
@given(
    scale=st.lists(st.floats(0.2, 3.0), min_size=2, max_size=2),
    shift=st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=2),
)
def test_push_forwards_integrate_the_moved_kernel(scale, shift):
    """With nu' the push-forward of nu under x -> s x + t, the RBF integrals under nu' with
    lengthscales ell are those under nu with ell / s (Z at s x + t likewise): for a box's Lebesgue
    measure (a one-component mixture once moved) and a product with such a factor."""
    s, t = torch.tensor(scale, dtype=F64), torch.tensor(shift, dtype=F64)
    box = UniformMeasure([0.0, -1.0], [2.0, 1.0])
    product = ProductMeasure([GaussianMeasure([0.5], [0.3]), UniformMeasure([-1.0], [1.0])])
    assert isinstance(box.affine(s, t), MixtureMeasure)
    assert not box.affine(s, t).components[0].normalized
    ell = torch.tensor([0.7, 1.3], dtype=F64)
    x = torch.tensor([[0.5, 0.0], [1.5, 0.7]], dtype=F64)
    for measure in (box, product):
        moved = measure.affine(s, t)
        torch.testing.assert_close(
            kernel_mean(rbf(ell), moved, s * x + t),
            kernel_mean(rbf(ell / s), measure, x),
            rtol=1e-10,
            atol=1e-14,
        )
        torch.testing.assert_close(
            initial_variance(rbf(ell), moved),
            initial_variance(rbf(ell / s), measure),
            rtol=1e-10,
            atol=0,
        )


def _rbf_1d(ell):
    return lambda x, y: math.exp(-((x - y) ** 2) / (2 * ell**2))


def test_two_d_cross_terms_of_disjoint_boxes_and_a_gaussian_match_quadrature():
    """An ARD RBF factorises over the coordinates, so each 2-D cross term is the product of two
    1-D double integrals, computed here by SciPy without the library's closed forms."""
    ells, scale = (0.7, 1.3), 1.7
    kernel = rbf(list(ells), outputscale=scale)
    a = UniformMeasure([0.0, -1.0], [1.0, 0.5])  # Lebesgue
    b = UniformMeasure([2.0, 1.0], [3.5, 2.0], normalized=True)  # disjoint from a
    g = GaussianMeasure([0.5, 0.2], [0.4, 1.1])
    boxes = scale
    for d in range(2):
        value, _ = spi.dblquad(
            _rbf_1d(ells[d]), float(a.lower[d]), float(a.upper[d]), float(b.lower[d]),
            float(b.upper[d]), epsabs=1e-14, epsrel=1e-12,
        )  # fmt: skip
        boxes *= value / float(b.upper[d] - b.lower[d])
    mixed = scale
    for d in range(2):
        mean, var = float(g.mean[d]), float(g.covariance[d])
        sd = math.sqrt(var)

        def density(x, mean=mean, var=var):
            return math.exp(-((x - mean) ** 2) / (2 * var)) / math.sqrt(2 * math.pi * var)

        value, _ = spi.dblquad(
            lambda y, x, ell=ells[d], density=density: _rbf_1d(ell)(x, y) * density(x),
            mean - 12 * sd, mean + 12 * sd, float(a.lower[d]), float(a.upper[d]),
            epsabs=1e-14, epsrel=1e-12,
        )  # fmt: skip
        mixed *= value
    assert cross_variance(kernel, a, b).item() == pytest.approx(boxes, rel=1e-9)
    assert cross_variance(kernel, b, a).item() == pytest.approx(boxes, rel=1e-9)
    assert cross_variance(kernel, g, a).item() == pytest.approx(mixed, rel=1e-9)
    assert cross_variance(kernel, a, g).item() == pytest.approx(mixed, rel=1e-9)


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5])
def test_matern_cross_term_of_two_gaussians_matches_quadrature(nu):
    """The difference of independent draws of N(0, 0.5) and N(1, 0.3) is N(-1, 0.8): the cross
    term is the Matern kernel's expectation at it, here by SciPy's quadrature of the closed-form
    kernel."""
    ell = 0.9
    kernel = gpytorch.kernels.MaternKernel(nu=nu).double().requires_grad_(False)
    kernel.lengthscale = torch.tensor(ell, dtype=F64)  # a Python float is set through float32

    def matern(r):
        s = math.sqrt(2 * nu) * abs(r) / ell
        poly = {0.5: 1.0, 1.5: 1 + s, 2.5: 1 + s + s**2 / 3}[nu]
        return poly * math.exp(-s)

    var = 0.8
    ref, _ = spi.quad(
        lambda r: matern(r) * math.exp(-((r + 1) ** 2) / (2 * var)) / math.sqrt(2 * math.pi * var),
        -15, 15, points=[0.0], epsabs=1e-14, epsrel=1e-12, limit=200,
    )  # fmt: skip
    a, b = GaussianMeasure([0.0], [0.5]), GaussianMeasure([1.0], [0.3])
    assert cross_variance(kernel, a, b).item() == pytest.approx(ref, rel=1e-9)
    assert cross_variance(kernel, b, a).item() == pytest.approx(ref, rel=1e-9)


def _one_d(mean, var):
    return GaussianMeasure(torch.tensor([mean], dtype=F64), torch.tensor([var], dtype=F64))


def _ard_and_product_rbf(ells):
    ard = rbf(list(ells))
    parts = [rbf([ell], active_dims=[d]) for d, ell in enumerate(ells)]
    return ard, gpytorch.kernels.ProductKernel(*parts)


@pytest.mark.parametrize("case", ["pushed-forward box factor", "mixture of products"])
def test_ard_rbf_under_products_with_mixtures_inside(case):
    """The cross terms that a mixture's Z0 needs between products, and between a product and a
    Gaussian or a box, are taken block by block: what an affine push-forward of a product with a
    Lebesgue box factor (BoTorch's Normalize) asks for."""
    g1, g2 = _one_d(0.2, 0.5), _one_d(1.0, 0.3)
    box = UniformMeasure(torch.tensor([-1.0], dtype=F64), torch.tensor([1.5], dtype=F64))
    if case == "pushed-forward box factor":
        product = ProductMeasure([MixtureMeasure([0.4, 0.6], [g1, box]), g2])
        measure = product.affine(
            torch.tensor([2.0, 0.5], dtype=F64), torch.tensor([0.1, -0.3], dtype=F64)
        )
    else:
        measure = MixtureMeasure([0.3, 0.7], [ProductMeasure([g1, box]), ProductMeasure([g2, g1])])
    ard, product_kernel = _ard_and_product_rbf((0.8, 0.6))
    torch.testing.assert_close(
        initial_variance(ard, measure),
        initial_variance(product_kernel, measure),
        rtol=1e-12,
        atol=0,
    )
    assert bq.testing.check_embedding(ard, measure, num_samples=100_000).passed
