"""The Nystrom kernel: features, laziness, its embedding from the base kernel's, and BQ with it.

The generic embedding checks (Monte Carlo, batches, dtypes, ``active_dims``, gradients) run in
``test_embedding_contract.py`` over ``NystromEmbedding.examples()``; here are the checks
specific to the Nystrom kernel.
"""

from __future__ import annotations

import copy
import math
import warnings

import gpytorch
import pytest
import torch
from linear_operator.operators import LowRankRootLinearOperator, MatmulLinearOperator

import bq
import bq.kernels.nystrom
from bq.embeddings import feature_mean, initial_variance, kernel_mean
from bq.embeddings.registry import check_pair
from bq.exceptions import UnsupportedError
from bq.kernels import FisherKernel, NystromKernel, QuadraticFisherKernel
from bq.measures import GaussianMeasure, ScoreGradientMeasure, ScoreMeasure, UniformMeasure
from bq.testing import gaussian_bandit_scores

F64 = torch.float64
FISHER = torch.diag(torch.tensor([1.0, 2.0], dtype=F64))
GAUSS = GaussianMeasure(torch.tensor([0.3, -0.2], dtype=F64), [0.7, 1.3])
BOX = UniformMeasure([-1.0, 0.0], [1.0, 2.0])


def scaled_rbf(outputscale=2.0, lengthscale=(0.8, 1.1)):
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()
    kernel.outputscale = outputscale
    kernel.base_kernel.lengthscale = torch.tensor(lengthscale, dtype=F64)
    return kernel.requires_grad_(False)


def grid(num=4, low=-2.0, high=2.0):
    axis = torch.linspace(low, high, num, dtype=F64)
    return torch.cartesian_prod(axis, axis)


def sample(num, dim=2, seed=0, dtype=F64):
    return torch.randn(num, dim, dtype=dtype, generator=torch.Generator().manual_seed(seed))


def dense(op):
    return op.to_dense() if hasattr(op, "to_dense") else op


# --- the kernel ----------------------------------------------------------------------------------
def test_kernel_matrix_is_the_nystrom_formula():
    base, z = scaled_rbf(), grid()
    kernel = NystromKernel(base, z).requires_grad_(False)
    x1, x2 = sample(7), sample(5, seed=1)
    k_zz = dense(base(z))
    want = dense(base(x1, z)) @ torch.linalg.solve(k_zz, dense(base(z, x2)))
    with torch.no_grad():
        cross = kernel.forward(x1, x2)
        same = kernel.forward(x1, x1)
    assert isinstance(cross, MatmulLinearOperator) and isinstance(same, LowRankRootLinearOperator)
    torch.testing.assert_close(cross.to_dense(), want, rtol=1e-9, atol=1e-12)
    full = dense(base(x1, z)) @ torch.linalg.solve(k_zz, dense(base(z, x1)))
    torch.testing.assert_close(same.to_dense(), full, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(kernel(x1, diag=True), full.diagonal(), rtol=1e-9, atol=1e-12)
    assert kernel.num_features == 16 and kernel.features(x1).shape == (7, 16)


def test_exact_on_the_inducing_points_and_low_rank_elsewhere():
    base, z = scaled_rbf(), grid(3)
    kernel = NystromKernel(base, z)
    torch.testing.assert_close(dense(kernel(z)), dense(base(z)), rtol=1e-10, atol=1e-10)
    x = sample(40)
    assert torch.linalg.matrix_rank(dense(kernel(x)), hermitian=True) == 9
    gap = dense(base(x, diag=True)) - dense(kernel(x, diag=True))
    assert gap.min() > -1e-10  # the Nystrom prior variance never exceeds the base kernel's


def test_features_in_chunks_agree_with_one_solve(monkeypatch):
    kernel, x = NystromKernel(scaled_rbf(), grid()), sample(100)
    with torch.no_grad():
        whole = kernel.features(x)
        monkeypatch.setattr(bq.kernels.nystrom, "CHUNK_SIZE", 7)
        chunked = kernel.features(x)
        batched = kernel.features(torch.stack([x, -x]))
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-13)
    torch.testing.assert_close(batched[1], NystromKernel(scaled_rbf(), grid()).features(-x))


def test_batch_shapes_of_x():
    kernel = NystromKernel(scaled_rbf(), grid())
    x = torch.stack([sample(6, seed=s) for s in range(3)]).unsqueeze(1)  # 3 x 1 x 6 x 2
    feats = kernel.features(x)
    assert feats.shape == (3, 1, 6, 16)
    for b in range(3):
        torch.testing.assert_close(feats[b, 0], kernel.features(x[b, 0]))
    assert dense(kernel(x)).shape == (3, 1, 6, 6)


def test_the_factor_is_cached_and_follows_the_hyperparameters():
    base = scaled_rbf()
    kernel = NystromKernel(base, grid())
    first = kernel.cholesky()
    assert kernel.cholesky() is first  # no change, no refactorisation
    base.outputscale = 5.0
    second = kernel.cholesky()
    assert second is not first
    torch.testing.assert_close(second, torch.linalg.cholesky(dense(base(grid()))))
    with torch.no_grad():
        kernel.inducing_points.mul_(1.1)
    torch.testing.assert_close(kernel.cholesky(), torch.linalg.cholesky(dense(base(1.1 * grid()))))
    moved = copy.deepcopy(kernel).float()
    assert moved.cholesky().dtype == torch.float32


def test_base_hyperparameters_stay_trainable():
    base = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()
    kernel = NystromKernel(base, grid(3))
    names = {n for n, _ in kernel.named_parameters()}
    assert {"base_kernel.raw_outputscale", "base_kernel.base_kernel.raw_lengthscale"} <= names
    x = sample(30)
    post = bq.integrate(kernel, GAUSS, x, torch.sin(x[:, 0]), noise=1e-2)
    (post.mean + post.variance).backward()
    grad = base.base_kernel.raw_lengthscale.grad
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert kernel.cholesky().requires_grad  # nothing cached while a gradient is needed


def test_a_singular_inducing_gram_is_jittered_with_a_warning():
    z = torch.cat([grid(2), grid(2)])  # duplicated points
    with pytest.warns(bq.exceptions.NumericalWarning, match="inducing-point Gram"):
        feats = NystromKernel(scaled_rbf(), z).features(sample(5))
    assert torch.isfinite(feats).all()


# --- the embedding -------------------------------------------------------------------------------
def test_embedding_is_the_base_embedding_projected():
    base, z = scaled_rbf(), grid()
    kernel, x = NystromKernel(base, z), sample(9)
    zz = kernel_mean(base, GAUSS, z)
    k_zz = dense(base(z))
    torch.testing.assert_close(
        kernel_mean(kernel, GAUSS, x), dense(base(x, z)) @ torch.linalg.solve(k_zz, zz)
    )
    torch.testing.assert_close(
        initial_variance(kernel, GAUSS), zz.mT @ torch.linalg.solve(k_zz, zz)
    )
    torch.testing.assert_close(kernel_mean(kernel, GAUSS, z), zz)  # exact on Z
    a = feature_mean(kernel, GAUSS)
    torch.testing.assert_close(a.mT @ a, initial_variance(kernel, GAUSS))
    # Z0 of the base kernel minus the Nystrom one is the base posterior variance given Z: >= 0
    assert initial_variance(base, GAUSS) - initial_variance(kernel, GAUSS) > 0


@pytest.mark.parametrize(
    ("kernel", "measure"),
    [
        (NystromKernel(scaled_rbf(), grid()), GAUSS),
        (NystromKernel(scaled_rbf(lengthscale=(0.5, 0.9)), grid(4, -1.0, 2.0)), BOX),
        (NystromKernel(scaled_rbf(), grid()), UniformMeasure([-1.0, 0.0], [1.0, 2.0], True)),
        (
            NystromKernel(QuadraticFisherKernel(FISHER), sample(4, seed=2)),
            ScoreMeasure(FISHER, sampler=gaussian_bandit_scores),
        ),
        (
            NystromKernel(FisherKernel(FISHER), sample(1, seed=3)),
            ScoreGradientMeasure(FISHER, sampler=gaussian_bandit_scores),
        ),
    ],
    ids=["gaussian", "lebesgue-box", "uniform-law", "score", "score-gradient"],
)
def test_embedding_agrees_with_monte_carlo(kernel, measure):
    check = bq.testing.check_embedding(kernel.requires_grad_(False), measure)
    assert check.passed


def test_float32_inputs():
    kernel, x = NystromKernel(scaled_rbf(), grid(3)), sample(50)
    y = torch.cos(x).sum(-1)
    post = bq.integrate(kernel, GAUSS, x, y, noise=1e-2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the float32 copy cuts off gradients
        post32 = bq.integrate(kernel, GAUSS, x.float(), y.float(), noise=1e-2)
    assert post32.mean.dtype == torch.float32
    torch.testing.assert_close(post32.mean.double(), post.mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(post32.variance.double(), post.variance, rtol=1e-3, atol=1e-5)
    assert kernel.features(x.float()).dtype == torch.float32


# --- unsupported bases ---------------------------------------------------------------------------
class CountingMatern(gpytorch.kernels.MaternKernel):
    calls = 0

    def forward(self, x1, x2, diag=False, **params):
        CountingMatern.calls += 1
        return super().forward(x1, x2, diag=diag, **params)


def test_a_base_without_an_embedding_fails_before_any_work():
    kernel = NystromKernel(CountingMatern().double(), grid())
    CountingMatern.calls = 0
    pattern = r"NystromKernel.*CountingMatern.*GaussianMeasure"
    with pytest.raises(UnsupportedError, match=pattern):
        check_pair(kernel, GAUSS)
    with pytest.raises(UnsupportedError, match=pattern):
        bq.integrate(kernel, GAUSS, sample(5), torch.zeros(5, dtype=F64), noise=1e-3)
    with pytest.raises(UnsupportedError, match=pattern):
        kernel_mean(kernel, GAUSS, sample(5))
    with pytest.raises(UnsupportedError, match=pattern):
        initial_variance(kernel, GAUSS)
    assert CountingMatern.calls == 0


def test_a_pair_registered_unsupported_for_the_base_stays_unsupported():
    kernel = NystromKernel(QuadraticFisherKernel(FISHER), sample(3))
    with pytest.raises(UnsupportedError, match=r"NystromKernel.*QuadraticFisherKernel.*third"):
        check_pair(kernel, ScoreGradientMeasure(FISHER))
    rbf_on_scores = NystromKernel(scaled_rbf(), sample(3))
    with pytest.raises(UnsupportedError, match=r"NystromKernel.*ScaleKernel.*ScoreMeasure"):
        check_pair(rbf_on_scores, ScoreMeasure(FISHER))


def test_gpytorch_inducing_point_kernel_points_to_nystrom():
    likelihood = gpytorch.likelihoods.GaussianLikelihood()
    sgpr = gpytorch.kernels.InducingPointKernel(
        gpytorch.kernels.RBFKernel(), grid(2).float(), likelihood
    )
    with pytest.raises(UnsupportedError, match=r"InducingPointKernel.*NystromKernel"):
        check_pair(sgpr, GAUSS)


# --- BQ with the Nystrom kernel ------------------------------------------------------------------
def test_inducing_points_at_the_data_reproduce_the_base_mean():
    base, x = scaled_rbf(lengthscale=(0.6, 0.6)), grid(4, -1.5, 1.5)
    y = torch.sin(x[:, 0]) + x[:, 1] ** 2
    kernel = NystromKernel(base, x)
    for noise in (1e-6, 1e-2):
        full = bq.integrate(base, GAUSS, x, y, noise=noise)
        low = bq.integrate(kernel, GAUSS, x, y, noise=noise)
        torch.testing.assert_close(low.mean, full.mean, rtol=0, atol=1e-8)
        # the variances differ by the base kernel's noiseless posterior variance given Z = x
        given_z = bq.integrate(base, GAUSS, x, y, noise=0.0).variance
        torch.testing.assert_close(low.variance, full.variance - given_z, rtol=0, atol=1e-8)


@pytest.mark.parametrize(
    ("base", "measure", "num_inducing"),
    [
        (QuadraticFisherKernel(FISHER), ScoreMeasure(FISHER), 6),  # rank 6: Z spans it
        (FisherKernel(FISHER), ScoreGradientMeasure(FISHER), 2),  # rank 2, two components
    ],
    ids=["model-1-kernel", "model-2-kernel"],
)
def test_spanning_inducing_points_reproduce_a_finite_rank_base(base, measure, num_inducing):
    u = gaussian_bandit_scores(40, torch.Generator().manual_seed(0)).to(F64)
    returns = u[:, 0] + 0.5 * u[:, 1] ** 2
    z = sample(num_inducing, seed=4)
    kernel = NystromKernel(base, z)
    for noise in (1e-4, 0.3):
        full = bq.integrate(base, measure, u, returns, noise=noise)
        low = bq.integrate(kernel, measure, u, returns, noise=noise)
        torch.testing.assert_close(low.mean, full.mean, rtol=0, atol=1e-8)
        torch.testing.assert_close(low.covariance, full.covariance, rtol=0, atol=1e-8)


def test_integrate_is_the_subset_of_regressors_posterior():
    base, z = scaled_rbf(), grid(3)
    kernel = NystromKernel(base, z)
    x = sample(200, seed=5)
    y = torch.sin(x).sum(-1)
    noise = 0.05
    post = bq.integrate(kernel, GAUSS, x, y, noise=noise)
    # subset of regressors in kernel space, with dense matrices
    k_xz, k_zz = dense(base(x, z)), dense(base(z))
    zz = kernel_mean(base, GAUSS, z)
    gram = k_xz @ torch.linalg.solve(k_zz, k_xz.mT) + noise * torch.eye(200, dtype=F64)
    zx = k_xz @ torch.linalg.solve(k_zz, zz)
    z0 = zz.mT @ torch.linalg.solve(k_zz, zz)
    torch.testing.assert_close(post.mean, (zx.mT @ torch.linalg.solve(gram, y)).squeeze())
    torch.testing.assert_close(
        post.variance, (z0 - zx.mT @ torch.linalg.solve(gram, zx)).squeeze(), rtol=1e-6, atol=1e-10
    )


def test_integrate_with_batched_x_equals_a_loop():
    kernel = NystromKernel(scaled_rbf(), grid(3))
    x = torch.stack([sample(30, seed=s) for s in range(3)])
    y = torch.cos(x[..., 0])
    post = bq.integrate(kernel, GAUSS, x, y, noise=1e-2)
    for b in range(3):
        one = bq.integrate(kernel, GAUSS, x[b], y[b], noise=1e-2)
        torch.testing.assert_close(post.mean[b], one.mean)
        torch.testing.assert_close(post.variance[b], one.variance)


def test_inducing_points_from_each_method_give_close_integrals():
    x = GAUSS.sample(2000, generator=torch.Generator().manual_seed(0))
    y = torch.sin(x[:, 0]) + 0.5 * x[:, 1]
    base = scaled_rbf(outputscale=1.0, lengthscale=(1.0, 1.0))
    truth = math.sin(0.3) * math.exp(-0.35) + 0.5 * -0.2  # E sin(X) = sin(mu) exp(-var / 2)
    for method in ("kmeans", "random", "ald"):
        z = bq.inducing_points(
            base, x, 40, method=method, generator=torch.Generator().manual_seed(1)
        )
        post = bq.integrate(NystromKernel(base, z), GAUSS, x, y, noise=1e-3)
        # calibrated: the truth within 4 posterior standard deviations, which are small
        assert abs(float(post.mean - truth)) < 4 * float(post.stddev), method
        assert float(post.stddev) < 2e-3, method
