"""The kernel-space sandwich posteriors: Model 2 lazy, Model 1 on one shared decomposition."""

from __future__ import annotations

import pytest
import torch
from linear_operator.operators import DiagLinearOperator, LinearOperator

import bq
from bq.noise import cap_at_prior, sandwich_eigen_space, sandwich_kernel_space
from bq.spectral import fit_spectrum, gram_spectrum

F64 = torch.float64


def problem(n, m, batch=(), seed=0, diag=False):
    """A random SPD Fisher (or a diagonal one), scores and heavy-tailed, heteroscedastic returns."""
    gen = torch.Generator().manual_seed(seed)
    if diag:
        fisher = DiagLinearOperator(torch.rand(n, generator=gen, dtype=F64) + 0.5)
    else:
        a = torch.randn(n, n, generator=gen, dtype=F64)
        fisher = a @ a.T / n + torch.eye(n, dtype=F64)
    scores = torch.randn(*batch, m, n, generator=gen, dtype=F64)
    noise = torch.randn(*batch, m, generator=gen, dtype=F64) * (1 + scores[..., 0].abs())
    returns = 3.0 + scores[..., :2].sum(-1) + noise
    return fisher, scores, returns


def dense_reference(est, fisher, scores, returns):
    """The dense sandwich: explicit ``n x n`` bias and noise terms, inflation, cap at the prior."""
    metric = est._check(scores, returns, None, None)[2]
    gram, z = est.gram(scores, metric)
    y = returns.unsqueeze(-1)
    rho, scale, _ = fit_spectrum(gram_spectrum(gram, y, est.num_features(scores.shape[-1])), None)
    lam = rho.clamp_min(est.floor_noise)[..., None, None]
    prior = torch.as_tensor(fisher.to_dense() if isinstance(fisher, LinearOperator) else fisher)
    terms = sandwich_kernel_space(gram, z, prior, y, lam)
    cov = terms.covariance(scale[..., None, None], est.floor_noise)
    df = terms.residual_df.clamp_min(3.0)
    cov = 0.5 * (cov + cov.mT) * (df / (df - 2))[..., None, None]
    return (terms.weights.mT @ y)[..., 0], cap_at_prior(cov, scale[..., None, None] * prior), df


@pytest.mark.parametrize(("n", "m", "batch"), [(8, 6, ()), (12, 7, (3,)), (30, 10, ())])
def test_the_lazy_covariance_equals_the_dense_sandwich(n, m, batch):
    fisher, scores, returns = problem(n, m, batch, seed=n)
    est = bq.pg.Model2(fisher, noise_model="sandwich")
    post = est.estimate(scores, returns)
    assert isinstance(post.covariance_operator, LinearOperator)  # never formed n x n
    mean, cov, df = dense_reference(est, fisher, scores, returns)
    torch.testing.assert_close(post.mean, mean, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(post.covariance, cov, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(torch.as_tensor(post.df, dtype=F64), df)


def test_the_natural_gradient_keeps_the_structure():
    fisher, scores, returns = problem(10, 6, seed=1)
    post = bq.pg.Model2(fisher, noise_model="sandwich").estimate(scores, returns)
    natural = post.natural
    inverse = torch.linalg.inv(fisher)
    torch.testing.assert_close(natural.mean, inverse @ post.mean)
    torch.testing.assert_close(natural.covariance, inverse @ post.covariance @ inverse)


def test_draws_have_the_posterior_covariance():
    """Seeded: 200000 centred draws; their covariance within 2 % of the lazy one."""
    fisher, scores, returns = problem(6, 5, seed=2)
    post = bq.pg.Model2(fisher, noise_model="sandwich").estimate(scores, returns)
    draws = post.centred_draws(torch.Size([200_000]), torch.Generator().manual_seed(0))
    empirical = draws.T @ draws / draws.shape[0]
    scale = post.covariance.diagonal().sqrt()
    torch.testing.assert_close(
        empirical / scale.outer(scale), post.covariance / scale.outer(scale), rtol=0, atol=0.02
    )


def test_many_parameters_with_a_diagonal_fisher_stay_lazy():
    """n = 5000 parameters, 40 paths: B is n x M, the n x n covariance (200 MB) is never made."""
    fisher, scores, returns = problem(5000, 40, seed=3, diag=True)
    post = bq.pg.Model2(fisher, noise_model="sandwich").estimate(scores, returns)
    root = post.structure[1]
    assert root.shape == (5000, 40)
    variance = post.variance
    assert (variance > 0).all() and (variance <= post.prior_variance * (1 + 1e-12)).all()
    lower, upper = post.interval(0.9)
    assert (lower < post.mean).all() and (post.mean < upper).all()


def test_zero_returns_give_the_point_mass():
    fisher, scores, _ = problem(8, 5, seed=4)
    post = bq.pg.Model2(fisher, noise_model="sandwich").estimate(scores, torch.zeros(5, dtype=F64))
    assert torch.equal(post.mean, torch.zeros(8, dtype=F64))
    assert torch.equal(post.covariance, torch.zeros(8, 8, dtype=F64))


def test_the_eigen_space_terms_equal_one_factorisation_per_output():
    """Model 1's components: one decomposition of the shared K, a ratio per output."""
    gen = torch.Generator().manual_seed(5)
    a = torch.randn(7, 4, generator=gen, dtype=F64)
    gram, z = a @ a.T, torch.randn(7, 2, generator=gen, dtype=F64)
    z0 = torch.tensor([[3.0, 0.5], [0.5, 2.0]], dtype=F64)
    y = torch.randn(3, 7, 1, generator=gen, dtype=F64)
    lam = torch.tensor([1e-3, 0.1, 2.0], dtype=F64)[:, None, None]
    evals, vecs = torch.linalg.eigh(gram)
    terms = sandwich_eigen_space(evals[None], vecs[None], z[None], z0, y, lam)
    for j in range(3):
        one = sandwich_kernel_space(gram, z, z0, y[j], lam[j])
        torch.testing.assert_close(terms.weights[j], one.weights)
        torch.testing.assert_close(terms.loo[j], one.loo)
        torch.testing.assert_close(terms.bias[j], one.bias)
        torch.testing.assert_close(terms.residual_df[j], one.residual_df)
