"""The heteroscedastic gradient estimators: profile-weighted fits averaged by evidence, the output
scale integrated out (a Student-t posterior), and the calibration they buy on the LQR."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.stats import t as student_t

import bq
import policies
import tasks
from bq.pg.estimators import PROFILE_EXPONENTS
from bq.pg.fisher_solves import mixture_posterior as _mixture
from bq.pg.posterior import GradientPosterior
from bq.spectral import feature_spectrum, fit_spectrum

F64 = torch.float64
HET = {"noise_model": "heteroscedastic"}


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _lqr_paths(m, runs, seed=0):
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    paths = tasks.rollout(task, policy, m, generator=_gen(seed), batch_shape=(runs,))
    exact = task.gradient(policy).detach()
    return paths.scores.detach(), paths.returns.detach(), task.fisher_information(policy), exact


def test_evidence_is_the_negative_log_marginal_likelihood():
    phi = torch.randn(3, 30, 4, dtype=F64, generator=_gen(0))
    y = 1e3 * torch.randn(3, 30, 2, dtype=F64, generator=_gen(1))  # units matter
    rho, scale, _, nll = fit_spectrum(feature_spectrum(phi, y), None, evidence=True)
    cov = scale[:, None, None] * (phi @ phi.mT + rho[:, None, None] * torch.eye(30, dtype=F64))
    dist = torch.distributions.MultivariateNormal(torch.zeros(30, dtype=F64), cov)
    direct = -dist.log_prob(y.permute(2, 0, 1)).sum(0)  # d x batch x M values
    # up to the constant M d (1 + log 2 pi) / 2
    constant = 0.5 * 30 * 2 * (1 + math.log(2 * math.pi))
    torch.testing.assert_close(nll + constant, direct, rtol=1e-9, atol=1e-8)


class _OneComponent(bq.pg.Model1):
    """Model 1 on one gradient component only (its homoscedastic fit is that component's)."""

    component = 0

    def values(self, scores, returns):
        return (returns * scores[..., self.component]).unsqueeze(-1)


def _circle_problem():
    # scores of one norm under G = I: every path has the same prior variance, so every
    # exponent fits the same model and the average is the homoscedastic posterior, its
    # covariance that of a t
    angle = torch.rand(2, 40, generator=_gen(3), dtype=F64) * 2 * math.pi
    scores = 1.3 * torch.stack([angle.cos(), angle.sin()], -1)
    noise = torch.randn(2, 40, dtype=F64, generator=_gen(4))
    return scores, scores @ torch.tensor([2.0, -1.0], dtype=F64) + noise, torch.eye(2, dtype=F64)


def test_a_constant_profile_gives_the_homoscedastic_student_t():
    scores, returns, fisher = _circle_problem()
    het = bq.pg.Model2(fisher, **HET).estimate(scores, returns)
    homo = bq.pg.Model2(fisher, noise_model="homoscedastic").estimate(scores, returns)
    assert het.df == 40
    torch.testing.assert_close(het.mean, homo.mean, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(het.covariance, homo.covariance * 40 / 38, rtol=1e-8, atol=0)


def test_model1_fits_each_component_on_its_own():
    scores, returns, fisher = _circle_problem()
    returns = returns * (1 + 3 * scores[..., 0].abs())  # components of different noise
    het = bq.pg.Model1(fisher, **HET).estimate(scores, returns)
    assert het.df == 40
    for j in range(2):
        one = _OneComponent(fisher, noise_model="homoscedastic")
        one.component = j
        # that component's homoscedastic fit, by the same (direct) route: under autograd the
        # estimator skips its sufficient statistics
        homo = one.estimate(scores, returns.clone().requires_grad_())
        torch.testing.assert_close(
            het.mean[..., j], homo.mean[..., 0].detach(), rtol=1e-9, atol=1e-12
        )
        expected = homo.variance[..., 0].detach() * 40 / 38
        torch.testing.assert_close(het.variance[..., j], expected, rtol=1e-8, atol=0)


@pytest.mark.parametrize(
    ("model", "m", "n"),
    [(bq.pg.Model1, 30, 2), (bq.pg.Model2, 30, 2), (bq.pg.Model1, 5, 2), (bq.pg.Model2, 5, 8)],
    ids=["model1-weight", "model2-weight", "model1-kernel", "model2-kernel"],
)
def test_batch_equals_loop_and_paths_permute(model, m, n):
    scores = torch.randn(3, m, n, dtype=F64, generator=_gen(5))
    returns = (scores.square().sum(-1) + scores[..., 0]) * (1 + scores[..., 0].abs())
    fisher = torch.eye(n, dtype=F64) * 1.5
    estimator = model(fisher, **HET)
    post = estimator.estimate(scores, returns)
    assert post.mean.shape == (3, n) and post.covariance.shape == (3, n, n)
    for i in range(3):
        one = estimator.estimate(scores[i], returns[i])
        torch.testing.assert_close(one.mean, post.mean[i], rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(one.covariance, post.covariance[i], rtol=1e-8, atol=1e-10)
    perm = torch.randperm(m, generator=_gen(6))
    shuffled = estimator.estimate(scores[:, perm], returns[:, perm])
    torch.testing.assert_close(shuffled.mean, post.mean, rtol=1e-8, atol=1e-10)
    # scaling the returns scales the mean and the standard deviation
    scaled = estimator.estimate(scores, -7.0 * returns)
    torch.testing.assert_close(scaled.mean, -7.0 * post.mean, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(scaled.stddev, 7.0 * post.stddev, rtol=1e-8, atol=1e-10)
    cov = post.covariance
    torch.testing.assert_close(cov, cov.mT)
    assert bool((torch.linalg.eigvalsh(cov) > -1e-9 * cov.abs().amax()).all())
    torch.testing.assert_close(post.variance, cov.diagonal(dim1=-2, dim2=-1))


@pytest.mark.parametrize(
    ("model", "m", "n"),
    [(bq.pg.Model1, 30, 2), (bq.pg.Model2, 30, 2), (bq.pg.Model1, 5, 2), (bq.pg.Model2, 5, 8)],
)
def test_natural_gradient_of_the_mixture(model, m, n):
    scores = torch.randn(2, m, n, dtype=F64, generator=_gen(10))
    returns = scores.square().sum(-1) + scores[..., 0]
    post = model(2 * torch.eye(n, dtype=F64), **HET).estimate(scores, returns)
    natural = post.natural
    assert natural.df == post.df
    torch.testing.assert_close(natural.mean, post.mean / 2)
    torch.testing.assert_close(natural.covariance, post.covariance / 4)


def test_kernel_space_draws_have_the_mixture_covariance():
    scores = torch.randn(6, 8, dtype=F64, generator=_gen(7))
    returns = scores.square().sum(-1) * (1 + scores[:, 0])
    post = bq.pg.Model2(torch.eye(8, dtype=F64), **HET).estimate(scores, returns)
    draws = post.sample((40_000,), generator=_gen(8))
    empirical = torch.cov((draws - post.mean).T)
    scale = post.covariance.diagonal().sqrt()
    torch.testing.assert_close(
        empirical / scale.outer(scale), post.covariance / scale.outer(scale), atol=0.03, rtol=0
    )


def test_mixture_moments():
    means = [torch.tensor([[0.0, 1.0]], dtype=F64), torch.tensor([[2.0, -1.0]], dtype=F64)]
    covs = [torch.eye(2, dtype=F64)[None], 2 * torch.eye(2, dtype=F64)[None]]
    posts = [
        GradientPosterior(m, c, None, 10, torch.ones(1, 2, dtype=F64))
        for m, c in zip(means, covs, strict=True)
    ]
    weights = torch.tensor([[0.25], [0.75]], dtype=F64)
    mix = _mixture(posts, weights, None, 10, 10)
    torch.testing.assert_close(mix.mean, torch.tensor([[1.5, -0.5]], dtype=F64))
    spread = torch.tensor([[-1.5, 1.5], [0.5, -0.5]], dtype=F64)
    expected = 0.25 * (torch.eye(2, dtype=F64) + spread[0].outer(spread[0])) + 0.75 * (
        2 * torch.eye(2, dtype=F64) + spread[1].outer(spread[1])
    )
    torch.testing.assert_close(mix.covariance[0], expected)


def test_intervals_take_student_t_quantiles():
    mean = torch.zeros(2, 3, dtype=F64)
    cov = torch.diag_embed(torch.full((2, 3), 4.0, dtype=F64))
    gaussian = GradientPosterior(mean, cov)
    lower, upper = gaussian.interval(0.9)
    torch.testing.assert_close(lower, -upper)
    torch.testing.assert_close(upper, torch.full((2, 3), 2 * 1.6448536269514722, dtype=F64))
    t = GradientPosterior(mean, cov, df=torch.tensor([5.0, 50.0], dtype=F64))
    half = t.interval(0.9)[1]
    for i, nu in enumerate((5.0, 50.0)):  # the t whose variance is 4
        expected = student_t.ppf(0.95, nu) * 2 * math.sqrt((nu - 2) / nu)
        torch.testing.assert_close(half[i], torch.full((3,), expected, dtype=F64))
    with pytest.raises(bq.exceptions.InputDataError, match="level"):
        gaussian.interval(1.0)


def test_exact_where_the_integrand_is_in_the_span():
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    bandit = tasks.Bandit.quadratic()
    paths = tasks.rollout(bandit, policy, 20, generator=_gen(9), batch_shape=(4,))
    for model in (bq.pg.Model1, bq.pg.Model2):
        post = model(policy.fisher_information(), **HET).estimate(paths.scores, paths.returns)
        torch.testing.assert_close(
            post.mean, bandit.gradient(policy).expand(4, 2), atol=1e-6, rtol=0
        )


def test_heteroscedastic_intervals_cover_on_the_lqr():
    # 600 seeded repetitions at M = 20 (docs/calibration.md: 1500 give 85 % and 78 %)
    scores, returns, fisher, exact = _lqr_paths(20, 600)
    rates = {}
    for name, estimator in {
        "model2": bq.pg.Model2(fisher, noise_model="homoscedastic"),
        "model2-het": bq.pg.Model2(fisher, **HET),
        "model1": bq.pg.Model1(fisher, noise_model="homoscedastic"),
        "model1-het": bq.pg.Model1(fisher, **HET),
    }.items():
        lower, upper = estimator.estimate(scores, returns).interval(0.9)
        rates[name] = ((lower <= exact) & (exact <= upper)).double().mean().item()
    assert 0.82 <= rates["model2-het"] <= 0.95, rates
    assert rates["model2"] < 0.8 and rates["model1"] < 0.72, rates
    assert rates["model1-het"] > rates["model1"] + 0.05, rates


def test_profile_exponents_include_the_homoscedastic_model():
    assert PROFILE_EXPONENTS[0] == 0.0 and list(PROFILE_EXPONENTS) == sorted(PROFILE_EXPONENTS)


def test_one_parameter_and_zero_score_paths():
    gen = _gen(11)
    scores = torch.randn(20, 1, dtype=F64, generator=gen)
    post = bq.pg.Model1(torch.eye(1, dtype=F64), **HET).estimate(scores, 2 * scores[:, 0] ** 2)
    assert post.mean.shape == (1,) and bool(torch.isfinite(post.variance).all())
    # the papers' kernel has zero prior variance at zero scores: the profile's floor keeps such
    # paths from being fitted as noise-free (without it the mean moved to (5.2, -3.2))
    scores = torch.randn(40, 2, dtype=F64, generator=gen)
    returns = scores @ torch.tensor([2.0, -1.0], dtype=F64)
    returns = returns + 0.3 * torch.randn(40, dtype=F64, generator=gen)
    scores[:4], returns[:4] = 0.0, 0.0
    het = bq.pg.Model2(torch.eye(2, dtype=F64), bias=0.0, **HET).estimate(scores, returns)
    homo = bq.pg.Model2(torch.eye(2, dtype=F64), bias=0.0).estimate(scores, returns)
    assert (het.mean - homo.mean).abs().max() < 2 * homo.stddev.max()
