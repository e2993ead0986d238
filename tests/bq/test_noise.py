"""Noise models as objects: aliases, bq.integrate's fitted posteriors, the estimators' use."""

from __future__ import annotations

import gpytorch
import pytest
import torch

import bq
from bq.exceptions import InputDataError, UnsupportedError
from bq.measures import gaussian_bandit_scores
from bq.noise import (
    Fixed,
    Heteroscedastic,
    Homoscedastic,
    RewardNoise,
    Sandwich,
    Sparse,
    as_noise_model,
)
from bq.spectral import fit_spectrum, gram_spectrum


def _problem(num_points=30, seed=0, noise_sd=0.3):
    g = torch.Generator().manual_seed(seed)
    measure = bq.measures.GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)
    x = measure.sample(num_points, generator=g)
    sd = noise_sd * (0.3 + x[:, 0].abs())  # heteroscedastic
    y = torch.sin(x[:, 0]) + x[:, 0] ** 2 + sd * torch.randn(num_points, generator=g).double()
    kernel = gpytorch.kernels.RBFKernel().double().requires_grad_(False)
    return kernel, measure, x, y


def test_aliases_build_the_objects_and_compare_equal():
    assert as_noise_model("sandwich") == Sandwich()
    assert as_noise_model("heteroscedastic") == Heteroscedastic()
    assert as_noise_model("homoscedastic") == Homoscedastic()
    assert Sandwich() == "sandwich" and Sandwich(min_df=5.0) != "sandwich"
    assert Sandwich() != Heteroscedastic() and hash(Sandwich()) == hash(Sandwich())
    model = Sandwich(min_df=4.0)
    assert as_noise_model(model) is model
    with pytest.raises(InputDataError, match=r"noise_model.*got 'robust'"):
        as_noise_model("robust")
    with pytest.raises(InputDataError, match=r"Sandwich\.min_df"):
        Sandwich(min_df=2.0)
    with pytest.raises(InputDataError, match=r"Sparse\.threshold"):
        Sparse(0.0)


def test_fixed_is_the_number():
    kernel, measure, x, y = _problem()
    a = bq.integrate(kernel, measure, x, y, noise=Fixed(0.04))
    b = bq.integrate(kernel, measure, x, y, noise=0.04)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.covariance, b.covariance)


def test_homoscedastic_is_the_fitted_ratio_and_scale():
    """The posterior of s^2 k with noise s^2 rho, both from the spectral fit: bq.integrate with
    noise rho, its covariance times s^2."""
    kernel, measure, x, y = _problem()
    post = bq.integrate(kernel, measure, x, y, noise=Homoscedastic())
    gram = kernel(x).to_dense().detach()
    rho, scale, _ = fit_spectrum(gram_spectrum(gram, y.unsqueeze(-1)), None)
    ref = bq.integrate(kernel, measure, x, y, noise=rho.clamp_min(1e-8))
    torch.testing.assert_close(post.mean, ref.mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(post.variance, scale * ref.variance, rtol=1e-10, atol=1e-14)
    assert post.df is None


def test_sandwich_keeps_the_mean_and_gives_student_t_intervals():
    kernel, measure, x, y = _problem()
    homo = bq.integrate(kernel, measure, x, y, noise=Homoscedastic())
    sand = bq.integrate(kernel, measure, x, y, noise=Sandwich())
    torch.testing.assert_close(sand.mean, homo.mean, rtol=1e-12, atol=1e-14)
    assert 3.0 <= sand.df < x.shape[0]
    lower, upper = sand.interval(0.9)
    assert float(lower) < float(sand.mean) < float(upper)
    prior = bq.integrate(kernel, measure, x[:1], y[:1], noise=1e30).variance
    gram = kernel(x).to_dense().detach()
    _, scale, _ = fit_spectrum(gram_spectrum(gram, y.unsqueeze(-1)), None)
    assert float(sand.variance) <= float(scale * prior) * (1 + 1e-12)  # capped at the prior


def test_sandwich_covers_a_noisy_integrand():
    """Seeded Monte Carlo: nominal-90 % sandwich intervals of 200 problems hold the exact
    integral (E[sin x + x^2] = 1 under N(0, 1)) 81-98 % of the time (the binomial band of
    +-3 standard errors around 90 % is 83.6-96.4 %; the law is approximate at M = 30)."""
    hits = 0
    for seed in range(200):
        kernel, measure, x, y = _problem(seed=seed)
        lower, upper = bq.integrate(kernel, measure, x, y, noise=Sandwich()).interval(0.9)
        hits += int(float(lower) <= 1.0 <= float(upper))
    assert 0.81 <= hits / 200 <= 0.98


def test_generic_integrate_refuses_what_it_cannot_do():
    kernel, measure, x, y = _problem()
    with pytest.raises(UnsupportedError, match="Heteroscedastic"):
        bq.integrate(kernel, measure, x, y, noise=Heteroscedastic())
    with pytest.raises(UnsupportedError, match="zero prior mean"):
        bq.integrate(kernel, measure, x, y, noise=Sandwich(), prior_mean=1.0)
    with pytest.raises(InputDataError, match="at least 3 points"):
        bq.integrate(kernel, measure, x[:2], y[:2], noise=Sandwich())
    with pytest.raises(UnsupportedError, match="one problem"):
        bq.integrate(kernel, measure, x.expand(2, -1, -1), y.expand(2, -1), noise=Sandwich())
    with pytest.raises(InputDataError, match="`y`"):
        bq.integrate(kernel, measure, x, y[:-1], noise=Sandwich())


@pytest.mark.parametrize("model", [bq.pg.Model1, bq.pg.Model2])
@pytest.mark.parametrize("alias", ["homoscedastic", "heteroscedastic", "sandwich"])
def test_estimators_take_objects_as_their_aliases(model, alias):
    u = gaussian_bandit_scores(40, generator=torch.Generator().manual_seed(3))
    r = u[:, 0] + 0.5 * u[:, 1]  # r(a) = a + (a^2 - 1) / 2
    g = torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))
    by_name = model(fisher=g, noise_model=alias).estimate(u, r)
    by_object = model(fisher=g, noise_model=as_noise_model(alias)).estimate(u, r)
    assert torch.equal(by_name.mean, by_object.mean)
    assert torch.equal(by_name.covariance, by_object.covariance)


def test_reward_noise_and_sparse_as_noise_models():
    u = gaussian_bandit_scores(40, generator=torch.Generator().manual_seed(4))
    r = u[:, 0] + 0.5 * u[:, 1]
    g = torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))
    reward = RewardNoise(0.1, 5)
    a = bq.pg.Model2(fisher=g, noise_model=reward).estimate(u, r)
    b = bq.pg.Model2(fisher=g, reward_noise=reward).estimate(u, r)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.covariance, b.covariance)
    a = bq.pg.Model1(fisher=g, noise_model=Sparse(1e-6)).estimate(u, r)
    b = bq.pg.Model1(fisher=g, sparsify=1e-6).estimate(u, r)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.covariance, b.covariance)
    assert bq.pg.RewardNoise is RewardNoise
    with pytest.raises(InputDataError, match="does not take `noise`"):
        bq.pg.Model1(fisher=g, noise=0.1, noise_model=Sandwich())


@pytest.mark.parametrize("model", [bq.pg.Model1, bq.pg.Model2])
@pytest.mark.parametrize("alias", ["homoscedastic", "heteroscedastic", "sandwich"])
def test_a_batch_of_fisher_matrices_is_a_batch_of_problems(model, alias):
    """One Fisher matrix per problem: the batched posterior is the loop's (the features' mean
    from the embedding carries the metric's batch dimension)."""
    g = torch.Generator().manual_seed(5)
    u = torch.stack([gaussian_bandit_scores(30, generator=g) for _ in range(3)])
    r = u[..., 0] + 0.5 * u[..., 1]
    fishers = torch.stack(
        [torch.diag(torch.tensor([1.0 + i, 2.0], dtype=torch.float64)) for i in range(3)]
    )
    batched = model(fisher=fishers, noise_model=alias).estimate(u, r)
    for i in range(3):
        one = model(fisher=fishers[i], noise_model=alias).estimate(u[i], r[i])
        torch.testing.assert_close(batched.mean[i], one.mean, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(batched.covariance[i], one.covariance, rtol=1e-10, atol=1e-12)


def test_noise_models_are_values():
    assert Sandwich() in {"sandwich"} and str(Sandwich()) == "sandwich"
    assert str(Sandwich(min_df=4.0)).startswith("Sandwich(")
    assert Fixed(torch.ones(3)) == Fixed(torch.ones(3)) and Fixed(0.1) != Fixed(0.2)
    assert Heteroscedastic(exponents=[0, 1]).exponents == (0.0, 1.0)
    hash(Heteroscedastic(exponents=[0, 1]))
    with pytest.raises(InputDataError, match=r"Homoscedastic\.floor"):
        Homoscedastic(floor=-1.0)
    with pytest.raises(InputDataError, match=r"Sandwich\.floor"):
        Sandwich(floor=float("nan"))
    with pytest.raises(InputDataError, match=r"Heteroscedastic\.exponents"):
        Heteroscedastic(exponents=())


def test_sandwich_fits_each_output_on_its_own():
    """An output's mean does not depend on the other outputs; its variance only through the
    common degrees of freedom (the fewest of the outputs')."""
    kernel, measure, x, y = _problem()
    other = 100.0 * torch.cos(3 * x[:, 0])
    both = bq.integrate(kernel, measure, x, torch.stack([y, other], -1), noise=Sandwich())
    alone = bq.integrate(kernel, measure, x, y, noise=Sandwich())
    torch.testing.assert_close(both.mean[0], alone.mean, rtol=1e-12, atol=1e-14)
    inflation = (alone.df / (alone.df - 2)) / (both.df / (both.df - 2))
    torch.testing.assert_close(both.variance[0] * inflation, alone.variance, rtol=1e-10, atol=0)
    assert both.df <= alone.df


def test_fixed_and_floors_reach_the_estimators():
    u = gaussian_bandit_scores(40, generator=torch.Generator().manual_seed(6))
    r = u[:, 0] + 0.5 * u[:, 1]
    g = torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))
    a = bq.pg.Model2(fisher=g, noise_model=Fixed(0.5)).estimate(u, r)
    b = bq.pg.Model2(fisher=g, noise=0.5).estimate(u, r)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.covariance, b.covariance)

    class Floored(bq.pg.Model1):
        floor_noise = 0.3

    a = bq.pg.Model1(fisher=g, noise_model=Homoscedastic(floor=0.3)).estimate(u, r)
    b = Floored(fisher=g, noise_model="homoscedastic").estimate(u, r)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.covariance, b.covariance)
    plain = bq.pg.Model1(fisher=g, noise_model="homoscedastic").estimate(u, r)
    assert not torch.equal(a.mean, plain.mean)
    with pytest.raises(InputDataError, match="say different things"):
        bq.pg.Model2(fisher=g, noise=0.1, noise_model=Fixed(0.5))
    with pytest.raises(InputDataError, match="say different things"):
        bq.pg.Model1(fisher=g, sparsify=1e-3, noise_model=Sparse(1e-6))


def test_the_cached_kernel_keeps_gradients_and_the_constant():
    """The models build their kernel once per metric, but not under autograd: a call with
    gradients after one without still differentiates, a Fisher given per call gets a graph each
    time, and a changed constant of Model 2 is seen."""
    u = gaussian_bandit_scores(40, generator=torch.Generator().manual_seed(7))
    r = u[:, 0] + 0.5 * u[:, 1]
    d = torch.tensor([1.0, 2.0], dtype=torch.float64, requires_grad=True)
    for model in (bq.pg.Model1, bq.pg.Model2):
        est = model(fisher=torch.diag(d), noise=0.1)
        with torch.no_grad():
            est.estimate(u, r)
        (grad,) = torch.autograd.grad(est.estimate(u, r).mean.sum(), d)
        (fresh,) = torch.autograd.grad(
            model(fisher=torch.diag(d), noise=0.1).estimate(u, r).mean.sum(), d
        )
        torch.testing.assert_close(grad, fresh, rtol=1e-12, atol=0)
        per_call = model(noise=0.1)
        for _ in range(2):
            (grad,) = torch.autograd.grad(
                per_call.estimate(u, r, fisher=torch.diag(d)).mean.sum(), d
            )
            torch.testing.assert_close(grad, fresh, rtol=1e-12, atol=0)
    est = bq.pg.Model2(fisher=torch.eye(2, dtype=torch.float64), noise=0.1)
    first = est.estimate(u, r).mean
    est.bias = 0.0
    assert not torch.equal(first, est.estimate(u, r).mean)
    fresh = bq.pg.Model2(fisher=torch.eye(2, dtype=torch.float64), noise=0.1, bias=0.0)
    assert torch.equal(est.estimate(u, r).mean, fresh.estimate(u, r).mean)


def test_zero_values_give_the_point_mass():
    kernel, measure, x, _ = _problem()
    post = bq.integrate(kernel, measure, x, torch.zeros(30, dtype=torch.float64), noise=Sandwich())
    assert float(post.mean) == 0.0 and float(post.variance) == 0.0
    u = gaussian_bandit_scores(20, generator=torch.Generator().manual_seed(8))
    g = torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))
    zero = bq.pg.Model2(fisher=g, noise_model="sandwich").estimate(u, torch.zeros(20).double())
    assert torch.equal(zero.mean, torch.zeros(2).double())
    assert torch.equal(zero.covariance, torch.zeros(2, 2).double())
