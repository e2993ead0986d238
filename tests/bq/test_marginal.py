"""Bayesian quadrature with the hyperparameters integrated out (``bq.integrate_marginal``)."""

from __future__ import annotations

import copy
import math
import warnings

import gpytorch
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import t as student

import bq
from bq.embeddings import initial_variance, kernel_mean
from bq.exceptions import NumericalWarning, UnsupportedError

F64 = torch.float64
BOX = bq.measures.UniformMeasure(torch.tensor([0.0], dtype=F64), torch.tensor([2.0], dtype=F64))


def points(count, dim=1, seed=0, width=2.0):
    return width * torch.rand(count, dim, dtype=F64, generator=torch.Generator().manual_seed(seed))


def matern(nu=1.5, lengthscale=None):
    kernel = gpytorch.kernels.MaternKernel(nu=nu).double().requires_grad_(False)
    if lengthscale is not None:
        kernel.lengthscale = torch.tensor(lengthscale, dtype=F64)
    return kernel


def pinned(x, multiple):
    """A lengthscale range so narrow that every sample is ``multiple`` standard deviations of x."""
    return (multiple, multiple * (1 + 1e-12))


def sard_reference(ell, measure, x, y, nugget, constant_mean):
    """Dense Bayes-Sard posterior with the scale integrated out, at one lengthscale: (location,
    scale, degrees of freedom)."""
    kernel = matern(lengthscale=ell)
    with gpytorch.settings.lazily_evaluate_kernels(False):
        gram = kernel(x).to_dense().numpy()
    gram = gram + nugget * np.eye(len(x))
    z = kernel_mean(kernel, measure, x)[..., 0].numpy()
    z0 = float(initial_variance(kernel, measure))
    mass = float(measure.mass)
    inv = np.linalg.inv(gram)
    y = y.numpy()
    if constant_mean:
        one = np.ones(len(x))
        a = one @ inv @ one
        beta = one @ inv @ y / a
        r = y - beta
        s2 = r @ inv @ r
        var0 = z0 - z @ inv @ z + (mass - one @ inv @ z) ** 2 / a
        return beta * mass + z @ inv @ r, math.sqrt(s2 / (len(x) - 1) * var0), len(x) - 1
    s2 = y @ inv @ y
    return z @ inv @ y, math.sqrt(s2 / len(x) * (z0 - z @ inv @ z)), len(x)


@pytest.mark.parametrize("constant_mean", [True, False])
def test_one_lengthscale_gives_the_bayes_sard_student_t(constant_mean):
    x = points(9)
    y = torch.sin(3 * x[:, 0]) + 0.5
    post = bq.integrate_marginal(
        matern(), BOX, x, y, constant_mean=constant_mean, lengthscale_range=pinned(x, 0.7)
    )
    ell = 0.7 * float(x.std(correction=0))
    loc, scale, df = sard_reference(ell, BOX, x, y, 1e-8, constant_mean)
    assert post.df == df
    torch.testing.assert_close(
        post.locations, torch.full_like(post.locations, loc), rtol=1e-9, atol=0
    )
    torch.testing.assert_close(post.scales, torch.full_like(post.scales, scale), rtol=1e-7, atol=0)
    assert float(post.mean) == pytest.approx(loc, rel=1e-9)
    assert float(post.variance) == pytest.approx(scale**2 * df / (df - 2), rel=1e-7)
    lower, upper = post.confidence_interval(0.9)
    q = student.ppf(0.95, df)
    assert float(lower) == pytest.approx(loc - q * scale, rel=1e-9)
    assert float(upper) == pytest.approx(loc + q * scale, rel=1e-9)


def test_location_at_one_lengthscale_is_bq_integrate_at_the_gls_mean():
    x = points(7, seed=3)
    y = torch.exp(x[:, 0])
    post = bq.integrate_marginal(matern(), BOX, x, y, lengthscale_range=pinned(x, 1.3))
    kernel = matern(lengthscale=1.3 * float(x.std(correction=0)))
    with gpytorch.settings.lazily_evaluate_kernels(False):
        gram = kernel(x).to_dense() + 1e-8 * torch.eye(7, dtype=F64)
    ones = torch.ones(7, dtype=F64)
    beta = ones @ torch.linalg.solve(gram, y) / (ones @ torch.linalg.solve(gram, ones))
    reference = bq.integrate(kernel, BOX, x, y, noise=1e-8, prior_mean=float(beta))
    assert float(post.mean) == pytest.approx(float(reference.mean), rel=1e-10)


def test_intervals_cover_at_their_level_under_the_model_itself():
    """Data drawn from the model (lengthscale from its prior, any mean and scale): the posterior
    intervals are exact Bayesian intervals, so they cover at their nominal level, up to the
    importance-sampling error and the Monte Carlo error of 400 draws (s.e. 1.5 points at 90 %)."""
    generator = torch.Generator().manual_seed(11)
    x = points(8, seed=5)
    low, high = 0.05 * float(x.std(correction=0)), 50 * float(x.std(correction=0))
    hits = {0.5: 0, 0.9: 0}
    draws = 400
    for _ in range(draws):
        u = float(torch.rand((), dtype=F64, generator=generator))
        ell = math.exp(math.log(low) + u * math.log(high / low))
        kernel = matern(lengthscale=ell)
        with gpytorch.settings.lazily_evaluate_kernels(False):
            gram = kernel(x).to_dense() + 1e-8 * torch.eye(8, dtype=F64)
        z = kernel_mean(kernel, BOX, x)[..., 0]
        z0 = initial_variance(kernel, BOX).reshape(1, 1)
        joint = torch.cat([torch.cat([gram, z[:, None]], 1), torch.cat([z[None], z0], 1)], 0)
        eps = torch.randn(9, dtype=F64, generator=generator)
        draw = 3.0 * torch.linalg.cholesky(joint + 1e-14 * torch.eye(9, dtype=F64)) @ eps
        y, exact = 2.0 + draw[:8], 2.0 * 2.0 + float(draw[8])  # beta = 2 on a box of mass 2
        post = bq.integrate_marginal(matern(), BOX, x, y, num_samples=64)
        tail = float(post.cdf(exact))  # inside the equal-tailed interval of level p when
        for level in hits:  # (1 - p) / 2 <= cdf(exact) <= (1 + p) / 2
            hits[level] += bool((1 - level) / 2 <= tail <= (1 + level) / 2)
    assert 0.43 <= hits[0.5] / draws <= 0.57
    assert 0.85 <= hits[0.9] / draws <= 0.95


@settings(max_examples=15, deadline=None)
@given(
    scale=st.floats(1e-6, 1e6).flatmap(lambda v: st.sampled_from([v, -v])),
    offset=st.floats(-1e3, 1e3),
)
def test_affine_maps_of_y_map_the_posterior(scale, offset):
    shift = offset * abs(scale)  # a shift that large relative to the scale keeps y's digits
    x = points(8, seed=2)
    y = torch.cos(2 * x[:, 0])
    base = bq.integrate_marginal(matern(), BOX, x, y, num_samples=32)
    moved = bq.integrate_marginal(matern(), BOX, x, scale * y + shift, num_samples=32)
    mass = float(BOX.mass)
    assert float(moved.mean) == pytest.approx(
        scale * float(base.mean) + shift * mass, rel=1e-7, abs=1e-9 * (abs(shift) + abs(scale))
    )
    assert float(moved.stddev) == pytest.approx(abs(scale) * float(base.stddev), rel=1e-7)
    torch.testing.assert_close(moved.weights, base.weights, rtol=1e-6, atol=1e-12)


def test_cdf_interval_and_draws_agree():
    x = points(10, seed=4)
    post = bq.integrate_marginal(matern(0.5), BOX, x, torch.exp(-x[:, 0]))
    lower, upper = post.confidence_interval(0.8)
    torch.testing.assert_close(
        post.cdf(torch.stack([lower, upper])), torch.tensor([0.1, 0.9], dtype=F64)
    )
    draws = post.sample(200_000, generator=torch.Generator().manual_seed(0))
    assert draws.shape == (200_000,)
    se = float(post.stddev) / math.sqrt(200_000)
    assert abs(float(draws.mean()) - float(post.mean)) < 4 * se
    assert float(draws.std()) == pytest.approx(float(post.stddev), rel=0.02)
    assert float((draws <= upper).double().mean()) == pytest.approx(0.9, abs=0.005)
    assert post.sample((2, 3)).shape == (2, 3)
    assert post.sample(0).shape == (0,)


def test_a_constant_y_is_a_point_mass_with_a_warning():
    x = points(8)
    with pytest.warns(NumericalWarning, match="constant"):
        post = bq.integrate_marginal(matern(), BOX, x, torch.full((8,), 3.0, dtype=F64))
    assert float(post.mean) == pytest.approx(6.0, rel=1e-12)
    assert float(post.stddev) < 1e-14 * 6.0  # the mixture of point masses, to rounding
    lower, upper = post.confidence_interval(0.9)
    assert float(lower) == pytest.approx(6.0, rel=1e-12)
    assert float(upper) == pytest.approx(6.0, rel=1e-12)


def test_ard_product_kernels_in_two_dimensions():
    measure = bq.measures.UniformMeasure(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    x = points(16, dim=2, seed=6, width=1.0)
    parts = [gpytorch.kernels.MaternKernel(nu=0.5, active_dims=[d]) for d in range(2)]
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.ProductKernel(*parts))
    before = [p.clone() for p in kernel.parameters()]
    f = lambda v: torch.exp(v.sum(-1))  # noqa: E731
    exact = (math.e - 1) ** 2
    post = bq.integrate_marginal(kernel, measure, x, f(x))
    assert post.lengthscales.shape == (256, 2)
    assert all(torch.equal(a, b) for a, b in zip(before, kernel.parameters(), strict=True))
    lower, upper = post.confidence_interval(0.9)
    assert float(lower) < exact < float(upper)
    assert abs(float(post.mean) - exact) < 0.05 * exact
    rbf = gpytorch.kernels.RBFKernel(ard_num_dims=2)
    post_rbf = bq.integrate_marginal(rbf, measure, x, f(x))
    assert post_rbf.lengthscales.shape == (256, 2)
    assert abs(float(post_rbf.mean) - exact) < 0.01 * exact


def test_more_points_concentrate_the_posterior():
    f = lambda v: torch.sin(3 * v[:, 0]) + v[:, 0]  # noqa: E731
    exact = (1 - math.cos(6.0)) / 3 + 2.0
    widths = []
    for count in (6, 12, 24):
        x = points(count, seed=8)
        post = bq.integrate_marginal(matern(2.5), BOX, x, f(x))
        lower, upper = post.confidence_interval(0.9)
        assert float(lower) <= exact <= float(upper)
        widths.append(float(upper - lower))
        assert 1.0 <= post.effective_sample_size <= 256
    assert widths[0] > widths[1] > widths[2]
    assert widths[2] < 0.01


def test_the_marginal_posterior_is_wider_than_the_plug_in_where_the_fit_is_overconfident():
    """Genz's corner peak on 8 points in 2-D: the marginal-likelihood fit is confident and
    wrong; integrating over the lengthscales keeps the short ones in play."""
    f, exact = bq.genz.genz("corner_peak", torch.tensor([4.0, 4.5], dtype=F64), torch.zeros(2))
    measure = bq.measures.UniformMeasure(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    x = points(8, dim=2, seed=1, width=1.0)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plug_in = bq.integrate_fitted(kernel, measure, x, f(x), constant_mean=True)
    post = bq.integrate_marginal(gpytorch.kernels.RBFKernel(ard_num_dims=2), measure, x, f(x))
    assert float(post.stddev) > float(plug_in.stddev)
    lower, upper = post.confidence_interval(0.9)
    assert float(lower) <= exact <= float(upper)


SCOPE = {
    "fisher-kernel": lambda: bq.integrate_marginal(
        bq.kernels.FisherKernel(torch.eye(1, dtype=F64)), BOX, points(5), torch.ones(5)
    ),
    "linear-kernel": lambda: bq.integrate_marginal(
        gpytorch.kernels.LinearKernel(), BOX, points(5), torch.ones(5)
    ),
    "inner-scale": lambda: bq.integrate_marginal(
        gpytorch.kernels.ScaleKernel(matern()) + gpytorch.kernels.ScaleKernel(matern()),
        BOX,
        points(5),
        torch.ones(5),
    ),
    "prior": lambda: bq.integrate_marginal(
        gpytorch.kernels.MaternKernel(lengthscale_prior=gpytorch.priors.GammaPrior(2.0, 1.0)),
        BOX,
        points(5),
        torch.ones(5),
    ),
    "batched-kernel": lambda: bq.integrate_marginal(
        gpytorch.kernels.MaternKernel(batch_shape=torch.Size([2])), BOX, points(5), torch.ones(5)
    ),
    "vector-measure": lambda: bq.integrate_marginal(
        matern(),
        bq.measures.UniformMeasure(torch.zeros(3, 1, dtype=F64), torch.ones(3, 1, dtype=F64)),
        points(5),
        torch.ones(5),
    ),
}


@pytest.mark.parametrize("call", SCOPE.values(), ids=SCOPE.keys())
def test_kernels_and_measures_outside_the_scope_are_refused(call):
    with pytest.raises(UnsupportedError):
        call()


def test_the_mixture_matches_a_dense_grid_over_the_lengthscale():
    """One lengthscale, a log-uniform prior: the importance-sampled mixture against a
    2001-point grid in log(lengthscale), each point's evidence and Student-t from LU solves
    (no Cholesky factor, no whitening)."""
    x = points(9, seed=12)
    y = torch.exp(-x[:, 0]) * torch.sin(4 * x[:, 0])
    post = bq.integrate_marginal(matern(), BOX, x, y)
    spread = float(x.std(correction=0))
    grid = torch.linspace(math.log(0.05 * spread), math.log(50 * spread), 2001, dtype=F64).exp()
    kernel = gpytorch.kernels.MaternKernel(nu=1.5, batch_shape=torch.Size([2001])).double()
    kernel.lengthscale = grid.reshape(-1, 1, 1)
    with torch.no_grad(), gpytorch.settings.lazily_evaluate_kernels(False):
        gram = kernel(x).to_dense() + 1e-8 * torch.eye(9, dtype=F64)
        z = kernel_mean(kernel, BOX, x)[..., 0]
        z0 = initial_variance(kernel, BOX).reshape(-1)
    one = torch.ones(9, dtype=F64)
    solved = torch.linalg.solve(gram, torch.stack([y.expand_as(z), z, one.expand_as(z)], -1))
    ki_y, ki_z, ki_1 = solved.unbind(-1)  # LU solves
    a = ki_1.sum(-1)
    beta = (ki_1 * y).sum(-1) / a
    r = y - beta[:, None]
    ki_r = ki_y - beta[:, None] * ki_1
    s2 = (r * ki_r).sum(-1)
    loc = 2.0 * beta + (z * ki_r).sum(-1)
    var0 = z0 - (z * ki_z).sum(-1) + (2.0 - ki_z.sum(-1)) ** 2 / a
    scale = (s2 / 8 * var0).sqrt()
    log_ev = -0.5 * torch.linalg.slogdet(gram)[1] - 0.5 * a.log() - 4.0 * s2.log()
    w = torch.softmax(log_ev, 0)
    mean = (w * loc).sum()
    sd = (w * (scale.square() * 8 / 6 + (loc - mean).square())).sum().sqrt()
    assert float(post.mean) == pytest.approx(float(mean), abs=0.01 * float(sd))
    assert float(post.stddev) == pytest.approx(float(sd), rel=0.01)
    lower, upper = post.confidence_interval(0.9)
    for end, p in ((lower, 0.05), (upper, 0.95)):
        grid_cdf = float((w * torch.as_tensor(student.cdf(((end - loc) / scale).numpy(), 8))).sum())
        assert grid_cdf == pytest.approx(p, abs=0.003)


def test_gaussian_measures_and_sums_of_kernels():
    """The batched copies of a kernel give, lengthscale by lengthscale, what bq.integrate gives:
    an additive kernel on a box, an ARD RBF kernel under a Gaussian."""
    gauss = bq.measures.GaussianMeasure(
        torch.tensor([0.2, -0.1], dtype=F64), torch.tensor([0.5, 2.0], dtype=F64)
    )
    box = bq.measures.UniformMeasure(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    x = points(10, dim=2, seed=9, width=1.0)
    y = torch.cos(x[:, 0]) + x[:, 1] ** 2
    spread = x.std(0, correction=0)
    cases = {
        "additive-box": (
            gpytorch.kernels.RBFKernel(active_dims=[0])
            + gpytorch.kernels.RBFKernel(active_dims=[1]),
            box,
        ),
        "ard-gaussian": (
            gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)),
            gauss,
        ),
    }
    for name, (kernel, measure) in cases.items():
        post = bq.integrate_marginal(kernel, measure, x, y, lengthscale_range=pinned(x, 0.8))
        fixed = copy_with_lengthscales(kernel, 0.8 * spread)
        with gpytorch.settings.lazily_evaluate_kernels(False):
            gram = fixed(x).to_dense()
        gram = gram + 1e-8 * gram.diagonal().mean() * torch.eye(10, dtype=F64)
        ones = torch.ones(10, dtype=F64)
        beta = ones @ torch.linalg.solve(gram, y) / (ones @ torch.linalg.solve(gram, ones))
        noise = 1e-8 * float(gram.diagonal().mean()) / (1 + 1e-8)
        reference = bq.integrate(fixed, measure, x, y, noise=noise, prior_mean=float(beta))
        assert float(post.mean) == pytest.approx(float(reference.mean), rel=1e-8), name


def copy_with_lengthscales(kernel, per_dim):
    fixed = copy.deepcopy(kernel).double().requires_grad_(False)
    if isinstance(fixed, gpytorch.kernels.ScaleKernel):
        fixed.outputscale = torch.tensor(1.0, dtype=F64)
    for module in fixed.modules():
        if isinstance(module, gpytorch.kernels.RBFKernel):
            dims = module.active_dims
            values = per_dim if dims is None else per_dim[dims]
            module.lengthscale = values.reshape(module.lengthscale.shape)
    return fixed


def test_float32_inputs_bounded_output_scales_and_a_zero_nugget():
    x = points(9, seed=13)
    y = torch.sin(2 * x[:, 0])
    reference = bq.integrate_marginal(matern(), BOX, x.float().double(), y.float().double())
    single = bq.integrate_marginal(matern(), BOX, x.float(), y.float())
    assert single.dtype == F64  # computed and returned in float64
    assert float(single.mean) == float(reference.mean)
    bounded = gpytorch.kernels.ScaleKernel(
        matern(), outputscale_constraint=gpytorch.constraints.Interval(0.1, 0.5)
    )
    scaled = bq.integrate_marginal(bounded, BOX, x, y)
    plain = bq.integrate_marginal(matern(), BOX, x, y)
    assert float(scaled.mean) == float(plain.mean)
    assert float(scaled.stddev) == float(plain.stddev)
    floored = bq.integrate_marginal(matern(), BOX, x, y, nugget=0.0)  # raised to M * eps
    assert torch.isfinite(floored.mean) and float(floored.stddev) > 0
    assert float(floored.mean) == pytest.approx(float(plain.mean), rel=1e-5)


def test_samples_that_cannot_be_factorised_get_no_weight_and_are_reported(monkeypatch):
    original = torch.linalg.cholesky_ex

    def every_other_fails(matrix, **kwargs):
        chol, info = original(matrix, **kwargs)
        info = info.clone()
        info[::2] = 1
        return chol, info

    monkeypatch.setattr(torch.linalg, "cholesky_ex", every_other_fails)
    x = points(8, seed=14)
    with pytest.warns(NumericalWarning, match="128 of 256 lengthscale samples"):
        post = bq.integrate_marginal(matern(), BOX, x, torch.cos(x[:, 0]))
    assert torch.isfinite(post.mean) and float(post.stddev) > 0
    assert float(post.weights[0::2].sum()) == 0.0  # the first stage's failures
