"""The sandwich noise model of Models 1 and 2: the GP's mean with a leave-one-out variance."""

from __future__ import annotations

import pytest
import torch

import bq
import policies
import tasks
from bq.pg.fisher_solves import sandwich_posterior
from bq.spectral import feature_spectrum, fit_spectrum

F64 = torch.float64


def lqr_sample(num_paths, batch=(), seed=0):
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    fisher = task.fisher_information(policy).detach()
    generator = torch.Generator().manual_seed(seed)
    paths = tasks.rollout(task, policy, num_paths, generator=generator, batch_shape=batch)
    return paths.scores.detach(), paths.returns.detach(), fisher


def reference(phi, a, y, floor):
    """The sandwich posterior by explicit leave-one-out refits, at the library's fitted ratio."""
    rho, scale, _ = fit_spectrum(feature_spectrum(phi, y.unsqueeze(-1)), None)
    rho = max(float(rho), floor)
    m = phi.shape[0]
    k = phi @ phi.T
    z = phi @ a
    w = torch.linalg.solve(k + rho * torch.eye(m, dtype=F64), z)
    loo = torch.empty(m, dtype=F64)
    for i in range(m):
        keep = torch.arange(m) != i
        fit = torch.linalg.solve(k[keep][:, keep] + rho * torch.eye(m - 1, dtype=F64), y[keep])
        loo[i] = y[i] - k[i, keep] @ fit
    bias = a.T @ a - w.T @ z - z.T @ w + w.T @ k @ w
    noise = loo.square().clamp_min(floor * float(scale))  # the fit's noise floor
    cov = float(scale) * bias + (w * noise.unsqueeze(-1)).T @ w
    df = m - torch.trace(k @ torch.linalg.inv(k + rho * torch.eye(m, dtype=F64)))
    return w.T @ y, cov, float(df)


def test_model2_matches_explicit_leave_one_out_refits():
    scores, returns, fisher = lqr_sample(12, seed=3)
    est = bq.pg.Model2(fisher, noise_model="sandwich")
    post = est.estimate(scores, returns)
    phi, a = est.features(scores, est._check(scores, returns, None, None)[2])
    mean, cov, df = reference(phi, a, returns, est.floor_noise)
    torch.testing.assert_close(post.mean, mean, rtol=1e-9, atol=1e-9)
    assert post.df == pytest.approx(df, rel=1e-9)
    torch.testing.assert_close(post.covariance, cov * df / (df - 2), rtol=1e-8, atol=1e-9)


def test_model1_fits_each_component_like_a_scalar_problem():
    scores, returns, fisher = lqr_sample(15, seed=4)
    est = bq.pg.Model1(fisher, noise_model="sandwich")
    post = est.estimate(scores, returns)
    phi, a = est.features(scores, est._check(scores, returns, None, None)[2])
    dfs, variances = [], []
    for j in range(2):
        mean, cov, df = reference(phi, a, returns * scores[:, j], est.floor_noise)
        assert post.mean[j].item() == pytest.approx(mean.item(), rel=1e-9)
        dfs.append(df)
        variances.append(cov.item())
    df = min(dfs)  # one t for the problem: the fewer degrees of freedom
    assert post.df == pytest.approx(df, rel=1e-9)
    expected = torch.tensor(variances, dtype=F64) * df / (df - 2)
    torch.testing.assert_close(post.variance, expected, rtol=1e-8, atol=0)
    assert post.covariance[0, 1] == 0  # independent components


@pytest.mark.parametrize("model", [bq.pg.Model1, bq.pg.Model2])
def test_kernel_space_equals_weight_space(model):
    scores, returns, fisher = lqr_sample(12, batch=(3,), seed=5)
    est = model(fisher, noise_model="sandwich")
    scores, returns, metric, _ = est._check(scores, returns, None, None)
    values = est.values(scores, returns)
    weight = sandwich_posterior(est, scores, values, metric, weight=True)
    kernel = sandwich_posterior(est, scores, values, metric, weight=False)
    torch.testing.assert_close(weight.mean, kernel.mean, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(weight.covariance, kernel.covariance, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(torch.as_tensor(weight.df), torch.as_tensor(kernel.df))


@pytest.mark.parametrize("model", [bq.pg.Model1, bq.pg.Model2])
def test_batches_equal_separate_problems_and_the_mean_is_the_homoscedastic_one(model):
    scores, returns, fisher = lqr_sample(20, batch=(4,), seed=6)
    batched = model(fisher, noise_model="sandwich").estimate(scores, returns)
    assert batched.mean.shape == (4, 2) and batched.covariance.shape == (4, 2, 2)
    for b in range(4):
        one = model(fisher, noise_model="sandwich").estimate(scores[b], returns[b])
        torch.testing.assert_close(batched.mean[b], one.mean)
        torch.testing.assert_close(batched.covariance[b], one.covariance)
        assert torch.linalg.eigvalsh(one.covariance).min() > 0
    if model is bq.pg.Model2:  # one fit shared with the default model: the same mean
        plain = model(fisher, noise_model="homoscedastic").estimate(scores, returns)
        torch.testing.assert_close(batched.mean, plain.mean, rtol=1e-8, atol=1e-8)


def test_an_exact_fit_keeps_the_floor_s_variance():
    """Table 2's bandit: the integrand lies in Model 2's function class, the residuals vanish,
    and the error is the noise floor's shrinkage, which the floor's variance covers."""
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    task = tasks.Bandit.quadratic()
    fisher = policy.fisher_information().detach()
    exact = task.gradient(policy).detach()
    generator = torch.Generator().manual_seed(8)
    paths = tasks.rollout(task, policy, 50, generator=generator, batch_shape=(200,))
    post = bq.pg.Model2(fisher, noise_model="sandwich").estimate(paths.scores, paths.returns)
    error = (post.mean - exact).abs()
    assert error.max() < 1e-6
    assert (error <= 3 * post.stddev).all()


def test_sandwich_intervals_cover_the_lqr_gradient():
    """Seeded: 400 repetitions at M = 20; nominal-90 % intervals (the docs measure 1500)."""
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    fisher = task.fisher_information(policy).detach()
    exact = task.gradient(policy).detach()
    scores, returns, _ = lqr_sample(20, batch=(400,), seed=7)
    for model in (bq.pg.Model1, bq.pg.Model2):
        post = model(fisher, noise_model="sandwich").estimate(scores, returns)
        lower, upper = post.interval(0.9)
        inside = ((lower <= exact) & (exact <= upper)).double().mean().item()
        plain = model(fisher, noise_model="homoscedastic").estimate(scores, returns)
        lo, hi = plain.interval(0.9)
        assert inside > ((lo <= exact) & (exact <= hi)).double().mean().item() + 0.05
        assert 0.82 < inside < 0.97


@pytest.mark.parametrize("model", [bq.pg.Model1, bq.pg.Model2])
def test_the_sandwich_is_never_wider_than_the_prior(model):
    """With 5 paths (fewer than Model 1's features) the leave-one-out residuals are large."""
    scores, returns, fisher = lqr_sample(5, batch=(200,), seed=9)
    post = model(fisher, noise_model="sandwich").estimate(scores, returns)
    if model is bq.pg.Model1:
        assert (post.variance <= post.prior_variance * (1 + 1e-12)).all()
        return
    scale = post.prior_variance / fisher.diagonal()  # s^2 per problem
    prior = scale[..., :1, None] * fisher
    chol = torch.linalg.cholesky(prior)
    inner = torch.linalg.solve_triangular(chol, post.covariance, upper=False)
    inner = torch.linalg.solve_triangular(chol, inner.mT, upper=False)
    assert torch.linalg.eigvalsh(0.5 * (inner + inner.mT)).max() <= 1 + 1e-9


def test_the_sandwich_is_the_default_and_the_journal_s_model_is_implied_by_its_options():
    scores, returns, fisher = lqr_sample(12, seed=10)
    for model in (bq.pg.Model1, bq.pg.Model2):
        default = model(fisher)
        assert default.noise_model == bq.noise.Sandwich() and default.default_noise_model
        explicit = model(fisher, noise_model="sandwich").estimate(scores, returns)
        post = default.estimate(scores, returns)
        assert torch.equal(post.mean, explicit.mean)
        assert torch.equal(post.covariance, explicit.covariance) and post.df == explicit.df
        for options in ({"noise": 0.1}, {"reward_noise": bq.pg.RewardNoise(0.01, 20)}):
            assert model(fisher, **options).noise_model == bq.noise.Homoscedastic()
        assert model(fisher, sparsify=1e-6).noise_model == bq.noise.Homoscedastic()
        with pytest.raises(bq.exceptions.InputDataError, match="homoscedastic"):
            default.estimate(scores, returns, noise=0.1)


def test_the_default_below_three_paths_is_the_homoscedastic_posterior():
    """No leave-one-out residual from one or two paths: the default falls back, an explicit
    sandwich refuses."""
    scores, returns, fisher = lqr_sample(2, seed=11)
    for model in (bq.pg.Model1, bq.pg.Model2):
        post = model(fisher).estimate(scores, returns)
        journal = model(fisher, noise_model="homoscedastic").estimate(scores, returns)
        torch.testing.assert_close(post.mean, journal.mean, rtol=0, atol=0)
        torch.testing.assert_close(post.covariance, journal.covariance, rtol=0, atol=0)
        with pytest.raises(bq.exceptions.InputDataError, match="at least 3 paths"):
            model(fisher, noise_model="sandwich").estimate(scores, returns)
