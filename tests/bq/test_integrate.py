"""bq.integrate: against a dense reference, exactness, layouts of y and noise, batches, errors."""

from __future__ import annotations

import math
import warnings

import gpytorch
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import bq
from bq import _linalg
from bq.embeddings import Embedding, initial_variance, kernel_mean, register_embedding
from bq.exceptions import InputDataError, NumericalError, NumericalWarning
from bq.measures import GaussianMeasure, Measure, UniformMeasure
from tests.bq import reference

F64 = torch.float64


def rbf(lengthscale, outputscale=1.0, dtype=F64):
    ell = torch.tensor(np.asarray(lengthscale, float), dtype=dtype).reshape(-1)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=ell.numel()))
    kernel = kernel.to(dtype).requires_grad_(False)
    kernel.base_kernel.lengthscale = ell
    kernel.outputscale = torch.as_tensor(outputscale, dtype=dtype)
    return kernel


def design(n, d, seed=0, scale=1.5):
    return torch.randn(n, d, dtype=F64, generator=torch.Generator().manual_seed(seed)) * scale


def test_value_of_the_doc_example():
    measure = GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    x = torch.linspace(-4, 4, 25, dtype=F64).unsqueeze(-1)
    post = bq.integrate(rbf([1.0]), measure, x, x.squeeze(-1) ** 2, noise=1e-10)
    assert post.mean.item() == pytest.approx(1.0, abs=1e-3)


# --- the posterior against an independent dense implementation --------------------------------
GAUSSIAN = {
    "isotropic": (np.zeros(2), 0.8 * np.eye(2), [1.0, 1.0], 1.0),
    "diagonal": (np.array([0.3, -0.2]), np.diag([0.5, 2.0]), [0.6, 1.4], 2.0),
    "full": (np.array([0.1, 0.4]), np.array([[1.0, 0.6], [0.6, 0.8]]), [0.9, 0.5], 0.5),
    "full-3d": (
        np.array([0.0, 1.0, 0.0]),
        np.array([[1, 0.2, 0.1], [0.2, 0.5, 0], [0.1, 0, 2.0]]),
        [1.0, 0.7, 1.5],
        3.0,
    ),
}


@pytest.mark.parametrize("case", GAUSSIAN.values(), ids=GAUSSIAN.keys())
def test_gaussian_posterior_matches_dense_reference(case):
    mean, cov, ell, scale = case
    x = design(30, len(mean))
    y = torch.sin(x).sum(-1) + 0.3 * x[:, 0] ** 2
    noise = 1e-6
    measure = GaussianMeasure(torch.tensor(mean), torch.tensor(cov))
    post = bq.integrate(rbf(ell, scale), measure, x, y, noise=noise)
    xn = x.numpy()
    z, z0 = reference.gaussian_embedding(xn, mean, cov, ell, scale)
    gram = reference.rbf(xn, xn, ell, scale)
    ref_mean, ref_var = reference.posterior(gram, noise * np.eye(30), z, z0, y.numpy())
    assert post.mean.item() == pytest.approx(ref_mean, rel=1e-6)
    assert post.variance.item() == pytest.approx(ref_var, rel=1e-6)


@pytest.mark.parametrize(
    ("lower", "upper", "ell", "scale"),
    [([-1.0], [2.0], [0.5], 1.3), ([0.0, -1.0], [1.0, 1.0], [0.4, 0.8], 0.7)],
    ids=["1d", "2d"],
)
def test_box_posterior_matches_dense_reference_with_quadrature(lower, upper, ell, scale):
    measure = UniformMeasure(lower, upper)
    x = measure.sample(12, generator=torch.Generator().manual_seed(3))
    y = torch.cos(3 * x).prod(-1)
    noise = 1e-4
    post = bq.integrate(rbf(ell, scale), measure, x, y, noise=noise)
    z, z0 = reference.box_embedding_quad(x.numpy(), lower, upper, ell, scale)
    gram = reference.rbf(x.numpy(), x.numpy(), ell, scale)
    ref_mean, ref_var = reference.posterior(gram, noise * np.eye(12), z, z0, y.numpy())
    assert post.mean.item() == pytest.approx(ref_mean, rel=1e-6)
    assert post.variance.item() == pytest.approx(ref_var, rel=1e-6)


def test_mean_is_exact_in_the_span_of_the_kernel():
    measure = UniformMeasure([0.0, 0.0], [1.0, 2.0])
    kernel = rbf([0.3, 0.5])
    x = measure.sample(15, generator=torch.Generator().manual_seed(0))
    gram = kernel(x).to_dense()
    z = kernel_mean(kernel, measure, x).squeeze(-1)
    for j in (0, 7):
        post = bq.integrate(kernel, measure, x, gram[:, j])
        assert post.mean.item() == pytest.approx(z[j].item(), rel=1e-8)
    alpha = torch.randn(15, dtype=F64, generator=torch.Generator().manual_seed(1))
    post = bq.integrate(kernel, measure, x, gram @ alpha)
    assert post.mean.item() == pytest.approx((alpha @ z).item(), rel=1e-7)


def test_converges_to_the_true_integral():
    measure = GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    x = torch.linspace(-5, 5, 40, dtype=F64).unsqueeze(-1)
    post = bq.integrate(rbf([0.8]), measure, x, torch.cos(x.squeeze(-1)), noise=1e-12)
    assert post.mean.item() == pytest.approx(math.exp(-0.5), abs=1e-6)


# --- outputs, noise layouts and prior means ----------------------------------------------------
def setup_multi(d=3, n=10, seed=0):
    measure = GaussianMeasure(torch.zeros(2, dtype=F64), [1.0, 0.5])
    x = design(n, 2, seed)
    y = torch.stack([torch.sin(x[:, 0] * (j + 1)) + x[:, 1] * j for j in range(d)], -1)
    return rbf([0.8, 1.1], 1.5), measure, x, y


def test_multi_output_equals_separate_integrals():
    kernel, measure, x, y = setup_multi()
    post = bq.integrate(kernel, measure, x, y, noise=1e-3)
    assert post.mean.shape == (3,) and post.covariance.shape == (3, 3)
    for j in range(3):
        single = bq.integrate(kernel, measure, x, y[:, j], noise=1e-3)
        assert post.mean[j].item() == pytest.approx(single.mean.item(), rel=1e-10)
        assert post.variance[j].item() == pytest.approx(single.variance.item(), rel=1e-10)
    off = post.covariance - torch.diag_embed(post.variance)
    assert (off == 0).all()


def test_per_output_noise_equals_separate_integrals():
    kernel, measure, x, y = setup_multi()
    noise = torch.rand(10, 3, dtype=F64, generator=torch.Generator().manual_seed(5)) * 0.1
    post = bq.integrate(kernel, measure, x, y, noise=noise)
    full = torch.diag_embed(noise.mT)  # 3 x M x M
    post_full = bq.integrate(kernel, measure, x, y, noise=full)
    for j in range(3):
        single = bq.integrate(kernel, measure, x, y[:, j], noise=noise[:, j])
        assert post.mean[j].item() == pytest.approx(single.mean.item(), rel=1e-10)
        assert post.variance[j].item() == pytest.approx(single.variance.item(), rel=1e-10)
    torch.testing.assert_close(post_full.mean, post.mean)
    torch.testing.assert_close(post_full.variance, post.variance)


def test_scalar_per_sample_and_matrix_noise_agree():
    kernel, measure, x, y = setup_multi(d=1)
    y = y[:, 0]
    a = bq.integrate(kernel, measure, x, y, noise=0.01)
    b = bq.integrate(kernel, measure, x, y, noise=torch.full((10,), 0.01, dtype=F64))
    c = bq.integrate(kernel, measure, x, y, noise=0.01 * torch.eye(10, dtype=F64))
    for other in (b, c):
        torch.testing.assert_close(other.mean, a.mean)
        torch.testing.assert_close(other.variance, a.variance)


def test_per_sample_noise_of_a_batch_as_large_as_the_sample():
    """A `batch x M` noise with batch == M is read as variances, not as an M x M matrix."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(6, 6, 2, dtype=F64, generator=gen)
    y = torch.sin(x).sum(-1)
    noise = torch.rand(6, 6, dtype=F64, generator=gen) * 0.1
    kernel, measure = rbf([0.8, 1.1]), GaussianMeasure(torch.zeros(2, dtype=F64), 1.0)
    post = bq.integrate(kernel, measure, x, y, noise=noise)
    for b in range(6):
        single = bq.integrate(kernel, measure, x[b], y[b], noise=noise[b])
        assert post.mean[b].item() == pytest.approx(single.mean.item(), rel=1e-10)
    multi = bq.integrate(kernel, measure, x, torch.stack([y, y], -1), noise=noise)
    torch.testing.assert_close(multi.mean[:, 0], post.mean)


def test_correlated_noise_matrix_matches_dense_reference():
    kernel, measure, x, y = setup_multi(d=1)
    y = y[:, 0]
    a = torch.randn(10, 10, dtype=F64, generator=torch.Generator().manual_seed(2))
    noise = 0.01 * (a @ a.T) / 10
    post = bq.integrate(kernel, measure, x, y, noise=noise)
    z = kernel_mean(kernel, measure, x).squeeze(-1).numpy()
    z0 = initial_variance(kernel, measure).item()
    gram = kernel(x).to_dense().numpy()
    ref_mean, ref_var = reference.posterior(gram, noise.numpy(), z, z0, y.numpy())
    assert post.mean.item() == pytest.approx(ref_mean, rel=1e-8)
    assert post.variance.item() == pytest.approx(ref_var, rel=1e-8)


def test_constant_prior_mean_shifts_by_its_integral():
    kernel = rbf([0.5])
    box = UniformMeasure([0.0], [3.0])
    x = box.sample(8, generator=torch.Generator().manual_seed(0))
    y = torch.sin(3 * x[:, 0]) + 2.0
    shifted = bq.integrate(kernel, box, x, y, noise=1e-6, prior_mean=2.0)
    plain = bq.integrate(kernel, box, x, y - 2.0, noise=1e-6)
    assert shifted.mean.item() == pytest.approx(plain.mean.item() + 2.0 * 3.0, rel=1e-10)
    pair = bq.integrate(
        kernel,
        box,
        x,
        y,
        noise=1e-6,
        prior_mean=(torch.full((8,), 2.0, dtype=F64), torch.tensor(6.0)),
    )
    assert pair.mean.item() == pytest.approx(shifted.mean.item(), rel=1e-12)


def test_per_output_constant_prior_means():
    kernel, measure, x, y = setup_multi()
    consts = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    post = bq.integrate(kernel, measure, x, y, noise=1e-4, prior_mean=consts)
    plain = bq.integrate(kernel, measure, x, y - consts, noise=1e-4)
    torch.testing.assert_close(post.mean, plain.mean + consts)


# --- a measure with several components ---------------------------------------------------------
class GaussianPair(Measure):
    """Test measure with m = 2 components: (N(mu_a, S), N(mu_b, S)), sampled as a 50/50 mixture."""

    event_shape = torch.Size([2])

    def __init__(self, mean_a, mean_b, cov):
        self.a, self.b = GaussianMeasure(mean_a, cov), GaussianMeasure(mean_b, cov)

    dim = property(lambda self: self.a.dim)
    batch_shape = property(lambda self: torch.Size())
    dtype = property(lambda self: self.a.dtype)
    device = property(lambda self: self.a.device)
    mass = property(lambda self: torch.ones(2, dtype=self.dtype))

    def sample(self, num_samples, generator=None):
        pick = torch.rand(num_samples, 1, generator=generator, dtype=self.dtype) < 0.5
        xa, xb = self.a.sample(num_samples, generator), self.b.sample(num_samples, generator)
        return torch.where(pick, xa, xb)

    def weights(self, x):
        pa, pb = self.a.log_density(x).exp(), self.b.log_density(x).exp()
        mix = 0.5 * (pa + pb)
        return torch.stack([pa / mix, pb / mix], -1)

    def to(self, dtype=None, device=None):
        out = object.__new__(GaussianPair)
        out.a, out.b = self.a.to(dtype, device), self.b.to(dtype, device)
        return out


@register_embedding(gpytorch.kernels.RBFKernel, GaussianPair)
class RBFGaussianPair(Embedding):
    def kernel_mean(self, kernel, measure, x):
        return torch.cat([kernel_mean(kernel, measure.a, x), kernel_mean(kernel, measure.b, x)], -1)

    def initial_variance(self, kernel, measure):
        lam = kernel.lengthscale.reshape(-1).square().expand(measure.dim)
        cov = measure.a.covariance_matrix
        means = torch.stack([measure.a.mean, measure.b.mean])
        out = torch.empty(2, 2, dtype=measure.dtype)
        for i in range(2):
            for j in range(2):
                s = torch.diag(lam) + 2 * cov
                diff = means[i] - means[j]
                out[i, j] = torch.exp(-0.5 * diff @ torch.linalg.solve(s, diff)) / torch.sqrt(
                    torch.linalg.det(s) / lam.prod()
                )
        return out

    def examples(self):
        kernel = gpytorch.kernels.RBFKernel().double().requires_grad_(False)
        pair = GaussianPair(
            torch.tensor([0.0, 0.5], dtype=F64),
            torch.tensor([1.0, -0.5], dtype=F64),
            torch.tensor([0.7, 0.4], dtype=F64),
        )
        return [(kernel, pair)]


def test_vector_measure_shapes_and_components():
    kernel = rbf([0.8, 1.1], 1.5)
    pair = GaussianPair(
        torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64), torch.ones(2, dtype=F64)
    )
    x = design(12, 2)
    y = torch.sin(x).sum(-1)
    post = bq.integrate(kernel, pair, x, y, noise=1e-6)
    assert post.mean.shape == (2,) and post.covariance.shape == (2, 2)
    for c, component in enumerate((pair.a, pair.b)):
        single = bq.integrate(kernel, component, x, y, noise=1e-6)
        assert post.mean[c].item() == pytest.approx(single.mean.item(), rel=1e-10)
        assert post.covariance[c, c].item() == pytest.approx(single.variance.item(), rel=1e-8)
    assert post.covariance[0, 1].item() == pytest.approx(post.covariance[1, 0].item())
    bq.testing.check_embedding(*RBFGaussianPair().examples()[0])
    multi = bq.integrate(kernel, pair, x, torch.stack([y, 2 * y], -1), noise=1e-6)
    assert multi.mean.shape == (2, 2) and multi.covariance.shape == (2, 2, 2, 2)
    torch.testing.assert_close(multi.mean[1], 2 * post.mean)
    assert multi.covariance_matrix.shape == (4, 4)


# --- batches and dtypes ------------------------------------------------------------------------
def test_batch_equals_loop():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 9, 2, dtype=F64, generator=gen)
    y = torch.sin(x).sum(-1)
    means = torch.randn(4, 2, dtype=F64, generator=gen) * 0.3
    measure = GaussianMeasure(means, torch.ones(4, 2, dtype=F64))
    kernel = rbf([0.7, 0.9])
    noise = torch.rand(4, 9, dtype=F64, generator=gen) * 1e-2
    post = bq.integrate(kernel, measure, x, y, noise=noise)
    assert post.batch_shape == (4,) and post.mean.shape == (4,)
    for b in range(4):
        single = bq.integrate(
            kernel, GaussianMeasure(means[b], torch.ones(2, dtype=F64)), x[b], y[b], noise=noise[b]
        )
        assert post.mean[b].item() == pytest.approx(single.mean.item(), rel=1e-10)
        assert post.variance[b].item() == pytest.approx(single.variance.item(), rel=1e-10)


def test_shared_points_broadcast_over_a_batch_of_measures():
    x = design(9, 1)
    box = UniformMeasure(torch.tensor([[0.0], [-1.0], [-2.0]]), torch.tensor([[1.0], [1.0], [2.0]]))
    post = bq.integrate(rbf([0.8]), box, x, torch.cos(x[:, 0]), noise=1e-6)
    assert post.mean.shape == (3,)


def test_dtype_follows_the_data(dtype):
    kernel, measure, x, y = setup_multi(d=1)
    ref = bq.integrate(kernel, measure, x, y[:, 0], noise=1e-3)
    post = bq.integrate(kernel, measure, x.to(dtype), y[:, 0].to(dtype), noise=1e-3)
    assert post.mean.dtype == dtype
    assert post.mean.item() == pytest.approx(ref.mean.item(), rel=1e-4)
    assert post.variance.item() == pytest.approx(ref.variance.item(), rel=1e-2, abs=1e-6)


def test_float32_kernel_does_not_change_the_users_module():
    kernel = gpytorch.kernels.RBFKernel()  # float32
    measure = GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    x = design(5, 1)
    with pytest.warns(UserWarning, match="converted copy"):
        bq.integrate(kernel, measure, x, x[:, 0], noise=1e-4)
    assert kernel.raw_lengthscale.dtype == torch.float32


# --- errors ------------------------------------------------------------------------------------
MEASURE = GaussianMeasure(torch.zeros(2, dtype=F64), 1.0)
X = design(5, 2)
Y = torch.sin(X[:, 0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"y": torch.tensor([1.0, float("nan"), 0, 0, 0])}, "`y` must be finite.*NaN"),
        ({"x": torch.where(X > 1.0, math.inf, X)}, "`x` must be finite.*infinite"),
        ({"y": torch.zeros(4)}, "Expected `y` of shape `batch x 5`"),
        ({"x": torch.zeros(5, 3, dtype=F64)}, "`x` of shape `batch x M x 2`"),
        ({"x": torch.zeros(0, 2, dtype=F64), "y": torch.zeros(0)}, "empty sample"),
        ({"noise": -1e-3}, "`noise` must be non-negative"),
        ({"noise": torch.tensor([0.1, -0.1, 0.1, 0.1, 0.1])}, "`noise` must be non-negative"),
        ({"noise": torch.zeros(3)}, "Expected `noise` as a number"),
        ({"noise": torch.tensor(float("nan"))}, "`noise` must be finite"),
        ({"noise": torch.triu(torch.ones(5, 5))}, "`noise` must be a symmetric"),
        ({"noise": 2 * torch.ones(5, 5) - torch.eye(5)}, "positive semi-definite"),
        ({"prior_mean": torch.ones(4)}, "constant `prior_mean`"),
        ({"measure": "gaussian"}, "`measure` to be a bq Measure"),
        ({"kernel": lambda a, b: a}, "`kernel` to be a gpytorch Kernel"),
    ],
)
def test_bad_inputs_raise_clear_errors(kwargs, match):
    args = {"kernel": rbf([1.0, 1.0]), "measure": MEASURE, "x": X, "y": Y, "noise": 1e-4}
    args.update(kwargs)
    with pytest.raises(InputDataError, match=match):
        bq.integrate(args.pop("kernel"), args.pop("measure"), args.pop("x"), args.pop("y"), **args)


def test_duplicated_points_get_jitter_with_a_warning():
    x = torch.cat([X, X[:2]])
    y = torch.sin(x[:, 0])
    with pytest.warns(NumericalWarning, match="added jitter of .* to its diagonal"):
        post = bq.integrate(rbf([1.0, 1.0]), MEASURE, x, y, noise=0.0)
    assert torch.isfinite(post.mean) and post.variance >= 0


def test_well_posed_problems_add_no_jitter():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bq.integrate(rbf([1.0, 1.0]), MEASURE, X, Y, noise=1e-6)


def test_cholesky_failure_is_reported():
    with pytest.raises(NumericalError, match="not positive definite"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _linalg.cholesky(torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=F64))
    with pytest.raises(NumericalError, match="NaN"):
        _linalg.cholesky(torch.tensor([[1.0, float("nan")], [float("nan"), 1.0]], dtype=F64))


# --- the posterior object ----------------------------------------------------------------------
def test_posterior_sampling_and_intervals(generator):
    kernel, measure, x, y = setup_multi()
    post = bq.integrate(kernel, measure, x, y, noise=1e-2)
    draws = post.sample((20_000,), generator=generator)
    assert draws.shape == (20_000, 3)
    torch.testing.assert_close(
        draws.mean(0), post.mean, atol=4 * post.stddev.max().item() / 100, rtol=0
    )
    torch.testing.assert_close(draws.var(0), post.variance, rtol=0.05, atol=0)
    lo, hi = post.confidence_interval(0.95)
    torch.testing.assert_close((hi - lo) / (2 * post.stddev), torch.full_like(lo, 1.959964))


# --- properties that hold for every input ------------------------------------------------------
points = st.lists(
    st.lists(st.floats(-3, 3, allow_nan=False), min_size=2, max_size=2), min_size=1, max_size=12
)


@settings(max_examples=40, deadline=None)
@given(points=points, ell=st.floats(0.2, 3.0), log_noise=st.floats(-8, 0))
def test_variance_is_never_negative(points, ell, log_noise):
    x = torch.tensor(points, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        post = bq.integrate(rbf([ell, ell]), MEASURE, x, x.sum(-1), noise=10**log_noise)
    assert post.variance.item() >= 0.0


@settings(max_examples=40, deadline=None)
@given(
    points=points,
    new=st.lists(st.floats(-3, 3), min_size=2, max_size=2),
    ell=st.floats(0.2, 3.0),
    log_noise=st.floats(-6, 0),
)
def test_adding_a_point_never_increases_the_variance(points, new, ell, log_noise):
    x = torch.tensor(points, dtype=F64)
    more = torch.cat([x, torch.tensor([new], dtype=F64)])
    noise, kernel = 10**log_noise, rbf([ell, ell])
    before = bq.integrate(kernel, MEASURE, x, torch.zeros(len(x)), noise=noise).variance.item()
    after = bq.integrate(kernel, MEASURE, more, torch.zeros(len(more)), noise=noise).variance
    assert after.item() <= before + 1e-9 * max(1.0, abs(before))


@settings(max_examples=40, deadline=None)
@given(points=points, seed=st.integers(0, 2**16), log_noise=st.floats(-6, 0))
def test_posterior_does_not_depend_on_the_order_of_the_points(points, seed, log_noise):
    x = torch.tensor(points, dtype=F64)
    y = torch.sin(x).sum(-1)
    perm = torch.randperm(len(x), generator=torch.Generator().manual_seed(seed))
    noise = 10**log_noise * (1 + torch.arange(len(x), dtype=F64))
    kernel = rbf([0.9, 1.3])
    a = bq.integrate(kernel, MEASURE, x, y, noise=noise)
    b = bq.integrate(kernel, MEASURE, x[perm], y[perm], noise=noise[perm])
    assert b.mean.item() == pytest.approx(a.mean.item(), rel=1e-6, abs=1e-9)
    assert b.variance.item() == pytest.approx(a.variance.item(), rel=1e-6, abs=1e-9)


def test_a_batch_of_integrands_on_shared_points():
    x = torch.linspace(-2, 2, 6, dtype=F64).unsqueeze(-1)
    ys = torch.stack([x[:, 0] ** b for b in range(3)])  # 3 integrands, 6 points each
    kernel, measure = rbf([1.0]), GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    post = bq.integrate(kernel, measure, x, ys, noise=1e-6)
    assert post.mean.shape == (3,)
    for b in range(3):
        single = bq.integrate(kernel, measure, x, ys[b], noise=1e-6)
        assert post.mean[b].item() == pytest.approx(single.mean.item(), rel=1e-10)


def test_batch_dimensions_only_in_the_noise_or_the_prior_mean():
    x = design(6, 1)
    kernel, measure = rbf([1.0]), GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    noise = torch.rand(3, 6, dtype=F64, generator=torch.Generator().manual_seed(0)) * 0.1
    post = bq.integrate(kernel, measure, x, x[:, 0], noise=noise)
    assert post.mean.shape == (3,)
    for b in range(3):
        single = bq.integrate(kernel, measure, x, x[:, 0], noise=noise[b])
        assert post.mean[b].item() == pytest.approx(single.mean.item(), rel=1e-10)
    f0 = torch.linspace(0, 1, 3, dtype=F64).reshape(3, 1).expand(3, 6)
    shifted = bq.integrate(
        kernel, measure, x, x[:, 0], noise=1e-4, prior_mean=(f0, torch.zeros(3, dtype=F64))
    )
    assert shifted.mean.shape == (3,)


def test_gradients_do_not_reach_a_kernel_of_another_dtype_and_say_so():
    kernel = gpytorch.kernels.RBFKernel()  # float32 parameters that require gradients
    measure = GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    x = design(5, 1)
    with pytest.warns(UserWarning, match="gradients do not reach the kernel"):
        bq.integrate(kernel, measure, x, x[:, 0], noise=1e-4)
    kernel = kernel.double()
    bq.integrate(kernel, measure, x, x[:, 0], noise=1e-4).variance.backward()
    assert kernel.raw_lengthscale.grad is not None


# --- a measure subclass with its own embedding (the recipe of docs/adding_a_kernel.md) ----------
class ScaledGaussian(GaussianMeasure):
    """``weight`` times N(mean, covariance): a subclass that changes the mass, so it registers its
    own pair instead of inheriting the probability measure's."""

    def __init__(self, mean, covariance, weight):
        super().__init__(mean, covariance)
        self.weight = torch.as_tensor(weight, dtype=self.dtype)

    @property
    def mass(self):
        return self.weight * super().mass


@register_embedding(gpytorch.kernels.RBFKernel, ScaledGaussian)
class RBFScaledGaussian(Embedding):
    # x and the measure arrive restricted to active_dims: delegate to the Gaussian's embedding
    # object, not to bq.embeddings.kernel_mean, which would restrict them a second time
    def kernel_mean(self, kernel, measure, x):
        plain = GaussianMeasure(measure.mean, measure.covariance)
        z = bq.embeddings.get_embedding(kernel, plain).kernel_mean(kernel, plain, x)
        return measure.weight.to(x) * z

    def initial_variance(self, kernel, measure):
        plain = GaussianMeasure(measure.mean, measure.covariance)
        z0 = bq.embeddings.get_embedding(kernel, plain).initial_variance(kernel, plain)
        return measure.weight.to(z0).square() * z0

    def examples(self):
        kernel = gpytorch.kernels.RBFKernel(ard_num_dims=2).double()
        kernel.lengthscale = torch.tensor([0.7, 1.2], dtype=F64)
        return [(kernel, ScaledGaussian(torch.zeros(2, dtype=F64), [1.0, 0.5], 3.0))]


def test_a_measure_subclass_keeps_its_type_and_embedding_through_to():
    kernel, measure = RBFScaledGaussian().examples()[0]
    kernel.requires_grad_(False)
    moved = measure.to(torch.float32)
    assert type(moved) is ScaledGaussian and moved.weight.dtype == torch.float32
    assert type(moved.to(F64)) is ScaledGaussian and moved.to(F64).weight.item() == 3.0
    assert type(measure.marginal([1])) is ScaledGaussian and measure.marginal([1]).weight == 3.0
    assert bq.embeddings.get_embedding(kernel, moved).__class__ is RBFScaledGaussian
    bq.testing.check_embedding(kernel, measure)

    x = design(12, 2)
    y = torch.sin(x).sum(-1)
    plain = GaussianMeasure(measure.mean, measure.covariance)
    reference = bq.integrate(kernel, plain, x, y, noise=1e-4)
    # bq.integrate moves the measure to the data's dtype: the float32 run must use its own pair
    for data_dtype in (F64, torch.float32):
        post = bq.integrate(
            kernel.to(data_dtype), measure, x.to(data_dtype), y.to(data_dtype), noise=1e-4
        )
        tol = {"rtol": 1e-9, "atol": 0} if data_dtype == F64 else {"rtol": 1e-3, "atol": 1e-4}
        torch.testing.assert_close(post.mean.double(), 3.0 * reference.mean, **tol)
        torch.testing.assert_close(post.variance.double(), 9.0 * reference.variance, **tol)
    kernel.double()

    # active_dims: the push-forward onto x_1 is a ScaledGaussian too (same weight, factor 1)
    side = gpytorch.kernels.RBFKernel(active_dims=[1]).double().requires_grad_(False)
    side.lengthscale = torch.tensor(0.9, dtype=F64)
    on_side = bq.integrate(side, measure.to(torch.float32), x, y, noise=1e-4)
    side_plain = bq.integrate(side, plain, x, y, noise=1e-4)
    torch.testing.assert_close(on_side.mean, 3.0 * side_plain.mean, rtol=1e-9, atol=0)
    torch.testing.assert_close(on_side.variance, 9.0 * side_plain.variance, rtol=1e-9, atol=0)
    bq.testing.check_embedding(side, measure, num_samples=40_000)
