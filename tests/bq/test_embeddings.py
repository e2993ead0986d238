"""Closed-form embeddings: Monte Carlo (every registered pair), independent closed forms, scipy."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch
from scipy import integrate as spi
from scipy import stats

import bq
from bq.embeddings import (
    Embedding,
    initial_variance,
    kernel_mean,
    register_embedding,
    registered_embeddings,
)
from bq.exceptions import InputDataError, UnsupportedError
from bq.measures import GaussianMeasure, UniformMeasure
from tests.bq import reference
from tests.bq._kernels import rbf

F64 = torch.float64


EXAMPLES = [
    pytest.param(kernel, measure, id=f"{type(e).__name__}-{i}")
    for e in registered_embeddings()
    for i, (kernel, measure) in enumerate(e.examples())
]


def test_every_registered_embedding_has_examples():
    """The examples feed the contract suite (tests/bq/test_embedding_contract.py)."""
    missing = [repr(e) for e in registered_embeddings() if not e.examples()]
    assert not missing, f"embeddings without examples for the contract suite: {missing}"


# --- the Monte Carlo check itself: right at every seed, and it catches a 5 % error -------------
def _judge_at_seeds(kernel, measure, seeds):
    from tests.bq.test_embedding_contract import wrong_forms

    for seed in seeds:
        check = bq.testing.check_embedding(
            kernel, measure, generator=torch.Generator().manual_seed(seed), raise_on_failure=False
        )
        wrong_z, wrong_z0 = wrong_forms(check)
        assert check.passed, f"seed {seed}: a correct closed form failed: {check}"
        assert not wrong_z.passed, f"seed {seed}: 1.05 Z passed: {wrong_z}"
        assert not wrong_z0.passed, f"seed {seed}: 1.05 Z0 passed: {wrong_z0}"


def test_check_embedding_of_rbf_gaussian_is_right_at_every_seed():
    # the points off the bulk of the measure made this correct closed form fail at 3 seeds in 20
    kernel = rbf([0.8, 0.4], 2.5)
    measure = GaussianMeasure(torch.ones(2, dtype=F64), [0.5, 2.0])
    _judge_at_seeds(kernel, measure, range(3))


@pytest.mark.slow
@pytest.mark.parametrize(("kernel", "measure"), EXAMPLES)
def test_check_embedding_is_right_at_20_seeds(kernel, measure):
    """The seeded version of docs/scripts/embedding_check_power.py (200 seeds there)."""
    _judge_at_seeds(kernel, measure, range(20))


# --- Gaussian measures against the independent closed form -------------------------------------
GAUSSIAN_CASES = {
    "isotropic-1d": ([0.3], [[0.5]], [0.7], 1.0),
    "isotropic-3d": ([0.0, 1.0, -1.0], np.eye(3) * 0.8, [1.1], 2.0),
    "diagonal-ard": ([0.2, -0.1], np.diag([0.4, 2.0]), [0.5, 1.5], 0.7),
    "full-ard": ([0.5, -0.3], [[1.0, 0.6], [0.6, 0.9]], [0.8, 1.2], 3.0),
    "full-4d": (
        [0.0] * 4,
        np.cov(np.random.default_rng(0).normal(size=(4, 9))),
        [1, 2, 0.5, 1],
        1.5,
    ),
}


@pytest.mark.parametrize("case", GAUSSIAN_CASES.values(), ids=GAUSSIAN_CASES.keys())
@pytest.mark.parametrize("layout", ["full", "diagonal-if-possible"])
def test_rbf_gaussian_matches_convolution_identity(case, layout):
    mean, cov, ell, scale = case
    mean, cov = np.asarray(mean, float), np.asarray(cov, float)
    is_diag = np.allclose(cov, np.diag(np.diag(cov)))
    cov_arg = np.diag(cov) if (layout != "full" and is_diag) else cov
    measure = GaussianMeasure(torch.tensor(mean), torch.tensor(cov_arg))
    ell_full = np.broadcast_to(ell, mean.shape)
    kernel = rbf(ell_full, scale)
    x = np.random.default_rng(1).normal(size=(7, len(mean))) * 1.5
    z_ref, z0_ref = reference.gaussian_embedding(x, mean, cov, ell_full, scale)
    z = kernel_mean(kernel, measure, torch.tensor(x)).squeeze(-1).numpy()
    z0 = initial_variance(kernel, measure).item()
    np.testing.assert_allclose(z, z_ref, rtol=1e-10)
    assert z0 == pytest.approx(z0_ref, rel=1e-10)


def test_isotropic_lengthscale_and_scalar_covariance():
    measure = GaussianMeasure(torch.zeros(3, dtype=F64), 0.5)
    kernel = gpytorch.kernels.RBFKernel().double().requires_grad_(False)
    kernel.lengthscale = torch.tensor(0.9, dtype=F64)
    x = torch.randn(4, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    z_ref, z0_ref = reference.gaussian_embedding(x.numpy(), np.zeros(3), 0.5 * np.eye(3), 0.9)
    np.testing.assert_allclose(kernel_mean(kernel, measure, x).squeeze(-1), z_ref, rtol=1e-10)
    assert initial_variance(kernel, measure).item() == pytest.approx(z0_ref, rel=1e-10)


def test_rbf_gaussian_against_scipy_quadrature_1d_and_2d():
    kernel = rbf([0.6])
    measure = GaussianMeasure(torch.tensor([0.4], dtype=F64), torch.tensor([0.7], dtype=F64))
    pdf = stats.norm(0.4, math.sqrt(0.7)).pdf
    for p in (-1.0, 0.2, 2.5):
        ref = spi.quad(lambda t, p=p: math.exp(-0.5 * ((p - t) / 0.6) ** 2) * pdf(t), -12, 12)[0]
        val = kernel_mean(kernel, measure, torch.tensor([[p]], dtype=F64)).item()
        assert val == pytest.approx(ref, rel=1e-8)

    cov = np.array([[0.8, 0.3], [0.3, 0.5]])
    kernel2 = rbf([0.7, 1.1], outputscale=2.0)
    measure2 = GaussianMeasure(torch.zeros(2, dtype=F64), torch.tensor(cov))
    density = stats.multivariate_normal(np.zeros(2), cov).pdf
    p = np.array([0.5, -0.4])

    def integrand(t2, t1):
        d = (p - np.array([t1, t2])) / np.array([0.7, 1.1])
        return 2.0 * math.exp(-0.5 * d @ d) * density([t1, t2])

    ref = spi.dblquad(integrand, -7, 7, -7, 7, epsabs=1e-11)[0]
    val = kernel_mean(kernel2, measure2, torch.tensor(p).unsqueeze(0)).item()
    assert val == pytest.approx(ref, rel=1e-7)


# --- boxes against scipy quadrature ------------------------------------------------------------
@pytest.mark.parametrize(
    ("lower", "upper", "ell", "scale"),
    [
        ([-1.0], [2.0], [0.4], 1.0),
        ([0.0], [0.3], [2.0], 2.5),
        ([0.0, -1.0], [1.0, 2.0], [0.3, 1.4], 1.7),
    ],
    ids=["1d", "1d-narrow", "2d"],
)
@pytest.mark.parametrize("normalized", [False, True])
def test_rbf_box_against_scipy_quadrature(lower, upper, ell, scale, normalized):
    measure = UniformMeasure(lower, upper, normalized=normalized)
    kernel = rbf(ell, scale)
    x = np.array(
        [
            lower,
            upper,
            [(a + b) / 2 for a, b in zip(lower, upper, strict=True)],
            [b + 0.5 for b in upper],
        ]
    )
    z_ref, z0_ref = reference.box_embedding_quad(x, lower, upper, ell, scale)
    volume = float(np.prod(np.subtract(upper, lower)))
    if normalized:
        z_ref, z0_ref = z_ref / volume, z0_ref / volume**2
    z = kernel_mean(kernel, measure, torch.tensor(x)).squeeze(-1).numpy()
    np.testing.assert_allclose(z, z_ref, rtol=1e-8)
    assert initial_variance(kernel, measure).item() == pytest.approx(z0_ref, rel=1e-8)


# --- composite kernels and active_dims ---------------------------------------------------------
def test_active_dims_push_the_measure_forward():
    mean = torch.tensor([0.1, -0.5, 0.8], dtype=F64)
    cov = torch.tensor([[1.0, 0.2, 0.1], [0.2, 0.6, 0.0], [0.1, 0.0, 0.9]], dtype=F64)
    kernel = rbf([0.7], active_dims=[1])
    x = torch.randn(5, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    full = kernel_mean(kernel, GaussianMeasure(mean, cov), x)
    marginal = kernel_mean(rbf([0.7]), GaussianMeasure(mean[1:2], cov[1:2, 1:2]), x[:, 1:2])
    torch.testing.assert_close(full, marginal)
    box = UniformMeasure([0.0, 0.0, 0.0], [2.0, 3.0, 0.5])
    sub = UniformMeasure([0.0], [3.0])
    torch.testing.assert_close(
        kernel_mean(kernel, box, x), kernel_mean(rbf([0.7]), sub, x[:, 1:2]) * 2.0 * 0.5
    )
    torch.testing.assert_close(
        initial_variance(kernel, box), initial_variance(rbf([0.7]), sub) * (2.0 * 0.5) ** 2
    )


def test_product_kernel_factorises_under_diagonal_gaussian():
    k1, k2 = rbf([0.5], active_dims=[0]), rbf([1.3, 0.8], active_dims=[1, 2])
    measure = GaussianMeasure(torch.tensor([0.0, 0.3, -0.2], dtype=F64), [0.5, 1.0, 2.0])
    x = torch.randn(6, 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    joint = rbf([0.5, 1.3, 0.8])  # the product of RBFs on disjoint dims is one ARD RBF
    torch.testing.assert_close(kernel_mean(k1 * k2, measure, x), kernel_mean(joint, measure, x))
    torch.testing.assert_close(initial_variance(k1 * k2, measure), initial_variance(joint, measure))


def test_product_kernel_rejects_correlated_measure_and_overlapping_dims():
    k1, k2 = rbf([0.5], active_dims=[0]), rbf([1.3], active_dims=[1])
    correlated = GaussianMeasure(torch.zeros(2, dtype=F64), torch.tensor([[1.0, 0.5], [0.5, 1.0]]))
    with pytest.raises(UnsupportedError, match="does not factorise"):
        kernel_mean(k1 * k2, correlated, torch.zeros(1, 2, dtype=F64))
    overlapping = rbf([0.5], active_dims=[0]) * rbf([0.9], active_dims=[0])
    with pytest.raises(UnsupportedError, match="disjoint"):
        initial_variance(overlapping, UniformMeasure([0.0, 0.0], [1.0, 1.0]))


def test_scale_and_sum_are_linear():
    measure = UniformMeasure([0.0, 0.0], [1.0, 2.0])
    a, b = rbf([0.3, 0.6], 2.0), rbf([1.0, 0.2], 0.5)
    x = measure.sample(4, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(
        kernel_mean(a + b, measure, x), kernel_mean(a, measure, x) + kernel_mean(b, measure, x)
    )
    torch.testing.assert_close(
        initial_variance(a, measure), 2.0 * initial_variance(a.base_kernel, measure)
    )


def test_bayes_hermite_kernel_uses_the_rbf_embedding():
    kernel = bq.kernels.BayesHermiteKernel(dim=2).double().requires_grad_(False)
    kernel.base_kernel.lengthscale = torch.tensor([0.4, 0.9], dtype=F64)
    kernel.outputscale = 1.7
    measure = GaussianMeasure(torch.zeros(2, dtype=F64), [1.0, 0.5])
    x = measure.sample(3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(
        kernel_mean(kernel, measure, x), kernel_mean(rbf([0.4, 0.9], 1.7), measure, x)
    )


# --- errors ------------------------------------------------------------------------------------
def test_unsupported_pair_names_both_types_and_lists_the_supported():
    kernel = gpytorch.kernels.RQKernel()
    measure = GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    with pytest.raises(UnsupportedError, match=r"RQKernel.*GaussianMeasure") as info:
        kernel_mean(kernel, measure, torch.zeros(2, 1, dtype=F64))
    assert "(RBFKernel, UniformMeasure)" in str(info.value)


def test_lengthscale_count_must_match_the_measure():
    with pytest.raises(InputDataError, match="ard_num_dims=3"):
        kernel_mean(
            rbf([1.0, 2.0]),
            GaussianMeasure(torch.zeros(3, dtype=F64), 1.0),
            torch.zeros(1, 3, dtype=F64),
        )


def test_x_shape_is_checked():
    with pytest.raises(InputDataError, match="M x 2"):
        kernel_mean(
            rbf([1.0]),
            GaussianMeasure(torch.zeros(2, dtype=F64), 1.0),
            torch.zeros(4, 3, dtype=F64),
        )


def test_check_embedding_catches_a_wrong_closed_form():
    class Wrong(gpytorch.kernels.RBFKernel):
        pass

    @register_embedding(Wrong, GaussianMeasure)
    class WrongEmbedding(Embedding):
        def kernel_mean(self, kernel, measure, x):
            return 1.05 * kernel_mean(rbf(kernel.lengthscale.reshape(-1)), measure, x)

        def initial_variance(self, kernel, measure):
            return initial_variance(rbf(kernel.lengthscale.reshape(-1)), measure)

    try:
        kernel = Wrong().double().requires_grad_(False)
        measure = GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
        for seed in range(2):
            with pytest.raises(AssertionError, match="disagrees with Monte Carlo"):
                bq.testing.check_embedding(
                    kernel, measure, generator=torch.Generator().manual_seed(seed)
                )
    finally:
        from bq.embeddings import registry

        registry._REGISTRY.pop((Wrong, GaussianMeasure))


# --- batches and dtypes ------------------------------------------------------------------------
def test_batch_equals_loop():
    batch = 3
    kernel = (
        gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=2, batch_shape=torch.Size([batch])),
            batch_shape=torch.Size([batch]),
        )
        .double()
        .requires_grad_(False)
    )
    gen = torch.Generator().manual_seed(0)
    kernel.base_kernel.lengthscale = torch.rand(batch, 1, 2, dtype=F64, generator=gen) + 0.3
    kernel.outputscale = torch.rand(batch, dtype=F64, generator=gen) + 0.5
    means = torch.randn(batch, 2, dtype=F64, generator=gen)
    a = torch.randn(batch, 2, 2, dtype=F64, generator=gen)
    covs = a @ a.mT + 0.5 * torch.eye(2, dtype=F64)
    measure = GaussianMeasure(means, covs)
    x = torch.randn(batch, 5, 2, dtype=F64, generator=gen)
    z, z0 = kernel_mean(kernel, measure, x), initial_variance(kernel, measure)
    assert z.shape == (batch, 5, 1) and z0.shape == (batch, 1, 1)
    for b in range(batch):
        kb = rbf(kernel.base_kernel.lengthscale[b].reshape(-1), kernel.outputscale[b].item())
        mb = GaussianMeasure(means[b], covs[b])
        torch.testing.assert_close(z[b], kernel_mean(kb, mb, x[b]))
        torch.testing.assert_close(z0[b], initial_variance(kb, mb))


def test_float32_follows_the_data(dtype):
    kernel = rbf([0.5, 0.8], 1.3)
    measure = UniformMeasure([0.0, 0.0], [1.0, 2.0])
    x = torch.rand(4, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    reference_z = kernel_mean(kernel, measure, x)
    z = kernel_mean(kernel.to(dtype), measure.to(dtype), x.to(dtype))
    assert z.dtype == dtype
    torch.testing.assert_close(z.double(), reference_z, rtol=1e-5, atol=1e-6)
