"""Models 1 and 2 and Monte Carlo: against Algorithm 1 written out densely, batches, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import bq
import policies
import tasks
from bq.exceptions import InputDataError, UnsupportedError

F64 = torch.float64


def algorithm_1(u: np.ndarray, r: np.ndarray, g: np.ndarray, noise: np.ndarray):
    """Journal Algorithm 1, dense and in numpy: both models' posterior moments."""
    n = u.shape[1]
    g_inv = np.linalg.inv(g)
    lin = u @ g_inv @ u.T
    k1, k2 = (1 + lin) ** 2, lin
    c1, c2 = np.linalg.inv(k1 + noise), np.linalg.inv(k2 + noise)
    b = 1 + np.einsum("ij,jk,ik->i", u, g_inv, u)
    y = (r[:, None] * u).T  # n x M
    mean1, cov1 = y @ c1 @ b, (1 + n - b @ c1 @ b) * np.eye(n)
    big_b = u.T  # n x M
    mean2, cov2 = big_b @ c2 @ r, g - big_b @ c2 @ big_b.T
    return mean1, cov1, mean2, cov2


def random_problem(m=12, n=3, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(m, n)) * rng.uniform(0.5, 2.0, size=n)
    r = rng.normal(size=m) + u @ rng.normal(size=n)
    a = rng.normal(size=(n, n))
    g = a @ a.T + n * np.eye(n)
    return u, r, g


@pytest.mark.parametrize(("m", "noise"), [(12, 1e-2), (12, 1e-6), (4, 1e-3), (30, 0.5)])
def test_models_equal_dense_algorithm_1(m, noise):
    u, r, g = random_problem(m=m)
    mean1, cov1, mean2, cov2 = algorithm_1(u, r, g, noise * np.eye(m))
    U, R, G = (torch.tensor(v) for v in (u, r, g))
    post1 = bq.pg.Model1(G, noise=noise).estimate(U, R)
    post2 = bq.pg.Model2(G, noise=noise, bias=0.0).estimate(U, R)  # the papers' kernel
    np.testing.assert_allclose(post1.mean, mean1, rtol=1e-8, atol=1e-8 * np.abs(mean1).max())
    # covariances: to 1e-8 of the prior's scale (Z0 = 1 + n, G), below which the dense
    # reference itself loses digits to cancellation in Z0 - Z^T C Z
    np.testing.assert_allclose(post1.covariance, cov1, rtol=1e-8, atol=1e-8 * (1 + u.shape[1]))
    np.testing.assert_allclose(post2.mean, mean2, rtol=1e-8, atol=1e-8 * np.abs(mean2).max())
    np.testing.assert_allclose(post2.covariance, cov2, rtol=1e-8, atol=1e-8 * np.abs(g).max())


def test_models_equal_dense_algorithm_1_on_held_out_lqr_paths():
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(-0.3, 0.8)
    paths = tasks.rollout(task, policy, 40, generator=torch.Generator().manual_seed(99))
    G = task.fisher_information(policy).detach()
    u, r, g = paths.scores.numpy(), paths.returns.numpy(), G.numpy()
    per_path = np.linspace(0.01, 0.1, 40)
    mean1, cov1, mean2, cov2 = algorithm_1(u, r, g, np.diag(per_path))
    noise = torch.tensor(per_path)
    post1 = bq.pg.Model1(G, noise=noise).estimate(paths.scores, paths.returns)
    # the journal's Model 2: the papers' kernel, without the constant
    post2 = bq.pg.Model2(G, noise=noise, bias=0.0).estimate(paths.scores, paths.returns)
    np.testing.assert_allclose(post1.mean, mean1, rtol=1e-7)
    np.testing.assert_allclose(post1.covariance, cov1, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(post2.mean, mean2, rtol=1e-7)
    np.testing.assert_allclose(post2.covariance, cov2, rtol=1e-6, atol=1e-7)


def test_monte_carlo_is_the_likelihood_ratio_estimator():
    u, r, _ = random_problem(m=9)
    post = bq.pg.MonteCarlo().estimate(torch.tensor(u), torch.tensor(r))
    terms = r[:, None] * u
    np.testing.assert_allclose(post.mean, terms.mean(0), rtol=1e-12)
    np.testing.assert_allclose(post.covariance, np.cov(terms.T) / 9, rtol=1e-10)


def test_natural_gradient():
    u, r, g = random_problem()
    U, R, G = (torch.tensor(v) for v in (u, r, g))
    post = bq.pg.Model2(G, noise=1e-3).estimate(U, R)
    natural = post.natural
    g_inv = np.linalg.inv(g)
    np.testing.assert_allclose(natural.mean, g_inv @ post.mean.numpy(), rtol=1e-10)
    np.testing.assert_allclose(
        natural.covariance, g_inv @ post.covariance.numpy() @ g_inv, rtol=1e-8, atol=1e-12
    )
    with pytest.raises(ValueError, match="no Fisher"):
        _ = bq.pg.MonteCarlo().estimate(U, R).natural


@pytest.mark.parametrize("estimator", [bq.pg.Model1, bq.pg.Model2, bq.pg.MonteCarlo])
def test_batch_equals_loop(estimator):
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(-0.2, 1.0)
    paths = tasks.rollout(
        task, policy, 15, generator=torch.Generator().manual_seed(0), batch_shape=(4,)
    )
    G = task.fisher_information(policy).detach()
    est = estimator(G) if estimator is not bq.pg.MonteCarlo else estimator()
    batched = est.estimate(paths.scores, paths.returns)
    assert batched.mean.shape == (4, 2) and batched.covariance.shape == (4, 2, 2)
    for b in range(4):
        single = est.estimate(paths.scores[b], paths.returns[b])
        torch.testing.assert_close(batched.mean[b], single.mean)
        torch.testing.assert_close(batched.covariance[b], single.covariance)


def test_fitted_noise_is_exact_when_the_integrand_is_in_the_span():
    """Bandit with r(a) = a^2: R u lies in the quadratic features, so Model 1 is exact."""
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    paths = tasks.rollout(
        tasks.Bandit.quadratic(),
        policy,
        10,
        generator=torch.Generator().manual_seed(0),
        batch_shape=(50,),
    )
    post = bq.pg.Model1(policy.fisher_information()).estimate(paths.scores, paths.returns)
    torch.testing.assert_close(
        post.mean, torch.tensor([0.0, 2.0], dtype=F64).expand(50, 2), atol=1e-3, rtol=0
    )


def test_fit_feature_scale_and_noise_recovers_a_known_ratio():
    gen = torch.Generator().manual_seed(0)
    phi = torch.randn(200, 2000, 4, dtype=F64, generator=gen)
    w = torch.randn(200, 4, 3, dtype=F64, generator=gen) * 2.0  # scale s^2 = 4
    y = phi @ w + torch.randn(200, 2000, 3, dtype=F64, generator=gen) * 0.5  # noise 0.25
    rho, scale = bq.fit_feature_scale_and_noise(phi, y, ratios=torch.logspace(-4, 2, 121))
    assert rho.shape == (200,) and scale.shape == (200,)
    assert (rho.log().mean() - torch.log(torch.tensor(0.25 / 4))).abs() < 0.1
    assert (scale.log().mean() - torch.log(torch.tensor(4.0))).abs() < 0.15


def test_reward_noise_models():
    """Known return noise (Model 2: T s_r^2 I; Model 1: T s_r^2 u_ij^2 per component j) with the
    prior's output scale fitted by marginal likelihood."""
    u, r, g = random_problem(m=10, n=2)
    U, R, G = (torch.tensor(v) for v in (u, r, g))
    noisy = bq.pg.RewardNoise(variance=0.5, horizon=20)

    post2 = bq.pg.Model2(G, noise=1e-3, reward_noise=noisy, bias=0.0).estimate(U, R)
    kernel2 = bq.kernels.FisherKernel(G)  # the papers' kernel, without the constant
    total2 = torch.full((10,), 1e-3 + 10.0, dtype=F64)
    s2 = bq.fit_feature_scale(kernel2.features(U), R.unsqueeze(-1), total2.unsqueeze(0))
    alone2 = bq.integrate(kernel2, bq.measures.ScoreGradientMeasure(G), U, R, noise=total2 / s2)
    torch.testing.assert_close(post2.mean, alone2.mean)
    torch.testing.assert_close(post2.covariance, alone2.covariance * s2)

    post1 = bq.pg.Model1(G, noise=1e-3, reward_noise=noisy).estimate(U, R)
    kernel1 = bq.kernels.QuadraticFisherKernel(G)
    total1 = 1e-3 + 10.0 * U**2  # M x n
    s1 = bq.fit_feature_scale(kernel1.features(U), R.unsqueeze(-1) * U, total1.mT)
    for j in range(2):
        alone = bq.integrate(
            kernel1, bq.measures.ScoreMeasure(G), U, R * U[:, j], noise=total1[:, j] / s1
        )
        assert post1.mean[j].item() == pytest.approx(alone.mean.item(), rel=1e-10)
        assert post1.covariance[j, j].item() == pytest.approx(
            s1.item() * alone.variance.item(), rel=1e-8
        )
    with pytest.raises(InputDataError, match="RewardNoise"):
        bq.pg.RewardNoise(variance=-1.0, horizon=20)


def test_fit_feature_scale_recovers_a_known_scale():
    gen = torch.Generator().manual_seed(3)
    phi = torch.randn(100, 500, 3, dtype=F64, generator=gen)
    noise = torch.rand(100, 1, 500, dtype=F64, generator=gen) + 0.5
    w = torch.randn(100, 3, 2, dtype=F64, generator=gen) * 3.0  # s^2 = 9
    y = phi @ w + torch.randn(100, 500, 2, dtype=F64, generator=gen) * noise.mT.sqrt()
    scale = bq.fit_feature_scale(phi, y, noise, scales=torch.logspace(-2, 3, 201))
    assert (scale.log().mean() - torch.log(torch.tensor(9.0))).abs() < 0.2


def test_fisher_defaults_to_the_empirical_estimate():
    u, r, _ = random_problem(m=25)
    U, R = torch.tensor(u), torch.tensor(r)
    post = bq.pg.Model2(noise=1e-2).estimate(U, R)
    ref = bq.pg.Model2(bq.pg.empirical_fisher(U), noise=1e-2).estimate(U, R)
    torch.testing.assert_close(post.mean, ref.mean)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"returns": torch.zeros(5)}, "Expected `returns` of shape `batch x 6`"),
        ({"scores": torch.full((6, 2), float("nan"))}, "`scores` must be finite"),
        ({"returns": torch.tensor([1.0, 2, 3, 4, 5, float("inf")])}, "`returns` must be finite"),
        ({"scores": torch.zeros(0, 2), "returns": torch.zeros(0)}, "empty sample"),
        ({"fisher": torch.tensor([[1.0, 2.0], [2.0, 1.0]])}, "positive definite"),
        ({"fisher": torch.eye(3)}, r"2 x 2 `fisher` for scores with n = 2, got \(3, 3\)"),
        ({"noise": -1.0}, r"`noise` >= 0"),
    ],
)
def test_bad_inputs(kwargs, match):
    args = {
        "scores": torch.randn(6, 2, dtype=F64),
        "returns": torch.randn(6, dtype=F64),
        "fisher": torch.eye(2, dtype=F64),
        "noise": 1e-3,
    }
    args.update(kwargs)
    with pytest.raises(InputDataError, match=match):
        bq.pg.Model2(noise=args.pop("noise")).estimate(
            args.pop("scores"), args.pop("returns"), **args
        )


def test_quadratic_fisher_kernel_under_the_gradient_measure_is_unsupported():
    G = torch.eye(2, dtype=F64)
    with pytest.raises(UnsupportedError, match="third moments"):
        bq.integrate(
            bq.kernels.QuadraticFisherKernel(G),
            bq.measures.ScoreGradientMeasure(G),
            torch.randn(5, 2, dtype=F64),
            torch.randn(5, dtype=F64),
            noise=1e-3,
        )


@pytest.mark.parametrize("estimator", [bq.pg.Model1, bq.pg.Model2])
def test_float32_agrees_with_float64(estimator):
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    paths = tasks.rollout(
        tasks.Bandit.quadratic(),
        policy,
        10,
        generator=torch.Generator().manual_seed(0),
        batch_shape=(200,),
    )
    G = policy.fisher_information()
    ref = estimator(G).estimate(paths.scores, paths.returns).mean
    low = estimator(G.float()).estimate(paths.scores.float(), paths.returns.float()).mean
    assert low.dtype == torch.float32
    torch.testing.assert_close(low.double(), ref, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("estimator", [bq.pg.Model1, bq.pg.Model2])
@pytest.mark.parametrize(("m", "n"), [(1, 2), (2, 3), (3, 5)])
def test_singular_empirical_fisher_is_reported(estimator, m, n):
    """Fewer paths than parameters: the empirical Fisher information has rank M < n, whatever
    Cholesky makes of its round-off."""
    gen = torch.Generator().manual_seed(0)
    scores = torch.randn(m, n, dtype=F64, generator=gen)
    returns = torch.randn(m, dtype=F64, generator=gen)
    with pytest.raises(InputDataError, match="empirical Fisher information of `scores`"):
        estimator().estimate(scores, returns)


def test_duplicated_paths_give_a_singular_empirical_fisher():
    """Many copies of fewer distinct paths than parameters: singular relative to its scale."""
    gen = torch.Generator().manual_seed(0)
    distinct = torch.randn(2, 3, dtype=F64, generator=gen) * torch.tensor([1e-3, 1.0, 1e3])
    scores = distinct.repeat(500, 1)
    with pytest.raises(InputDataError, match="empirical Fisher information of `scores`"):
        bq.pg.Model2().estimate(scores, torch.ones(1000, dtype=F64))


def test_badly_scaled_but_regular_fisher_is_accepted():
    """The singularity test is invariant to the units of the parameters."""
    gen = torch.Generator().manual_seed(0)
    scores = torch.randn(50, 2, dtype=F64, generator=gen) * torch.tensor([1e-7, 1e7])
    returns = torch.randn(50, dtype=F64, generator=gen)
    post = bq.pg.Model2(noise=1e-3).estimate(scores, returns)
    assert torch.isfinite(post.mean).all()


def test_natural_step_of_monte_carlo_with_a_singular_fisher_is_rejected():
    singular = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64)
    with pytest.raises(InputDataError, match="`fisher`"):
        bq.pg.MonteCarlo(fisher=singular)
    scores = torch.randn(6, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    with pytest.raises(InputDataError, match="`fisher`"):
        bq.pg.MonteCarlo().estimate(scores, torch.ones(6, dtype=F64), fisher=singular)
    post = bq.pg.GradientPosterior(torch.ones(2, dtype=F64), torch.eye(2, dtype=F64), singular)
    with pytest.raises(bq.exceptions.NumericalError, match="`fisher`"):
        _ = post.natural


# --- degenerate samples: a well-defined answer with the default fitted noise -------------------

DEGENERATE_KINDS = [
    "random",
    "duplicated",
    "one_distinct",
    "zero_scores",
    "few_paths",
    "zero_returns",
]


def degenerate_sample(kind: str, seed: int):
    """Scores, returns and the Fisher matrix to give (``None``: estimated from the scores)."""
    gen = torch.Generator().manual_seed(seed)
    n = 2
    G = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=F64)
    scores = torch.randn(12, n, dtype=F64, generator=gen)
    returns = torch.randn(12, dtype=F64, generator=gen) + scores @ torch.tensor(
        [1.0, -0.5], dtype=F64
    )
    if kind == "random":
        return scores, returns, None
    if kind == "duplicated":  # 3 distinct paths, each 4 times: fewer than Model 1's 6 features
        return scores[:3].repeat(4, 1), returns[:3].repeat(4), None
    if kind == "one_distinct":
        return scores[:1].repeat(6, 1), returns[:1].repeat(6), G
    if kind == "zero_scores":
        return torch.zeros_like(scores), returns, G
    if kind == "few_paths":  # M < n
        return scores[:1], returns[:1], G
    if kind == "zero_returns":
        return scores, torch.zeros_like(returns), None
    raise AssertionError(kind)


def _close(a: torch.Tensor, b: torch.Tensor, scale: float, rtol: float) -> None:
    torch.testing.assert_close(a, b, rtol=0, atol=rtol * scale)


@settings(deadline=None, derandomize=True, max_examples=40)
@given(
    kind=st.sampled_from(DEGENERATE_KINDS),
    seed=st.integers(0, 10_000),
    estimator=st.sampled_from([bq.pg.Model1, bq.pg.Model2]),
    exponent=st.floats(-6, 6),
    negative=st.booleans(),
)
def test_fitted_noise_is_permutation_invariant_and_equivariant_to_return_scaling(
    kind, seed, estimator, exponent, negative
):
    scores, returns, G = degenerate_sample(kind, seed)
    est = estimator(G)
    ref = est.estimate(scores, returns)
    again = est.estimate(scores, returns)
    assert torch.equal(ref.mean, again.mean) and torch.equal(ref.covariance, again.covariance)
    # on degenerate samples the fit's answer is the grid's smallest noise ratio, where the
    # posterior mean carries round-off amplified by the ratio's 1e-8: 1e-5 of the posterior's
    # scale; on a random sample the fitted ratio is moderate and round-off stays at 1e-10
    rtol = 1e-10 if kind == "random" else 1e-5
    scale = max(ref.mean.abs().max().item(), ref.covariance.abs().max().item() ** 0.5, 1e-150)
    perm = torch.randperm(len(scores), generator=torch.Generator().manual_seed(seed))
    permuted = est.estimate(scores[perm], returns[perm])
    _close(permuted.mean, ref.mean, scale, rtol)
    _close(permuted.covariance, ref.covariance, scale**2, rtol)
    c = (-1.0 if negative else 1.0) * 10.0**exponent
    scaled = est.estimate(scores, c * returns)
    _close(scaled.mean / c, ref.mean, scale, rtol)
    _close(scaled.covariance / c**2, ref.covariance, scale**2, rtol)


def test_all_zero_returns_give_a_point_mass_at_zero():
    """The documented limit: zero returns are best explained by a zero prior scale."""
    scores, returns, _ = degenerate_sample("zero_returns", 0)
    for estimator in (bq.pg.Model1, bq.pg.Model2):
        post = estimator().estimate(scores, returns)
        assert torch.equal(post.mean, torch.zeros(2, dtype=F64))
        assert torch.equal(post.covariance, torch.zeros(2, 2, dtype=F64))


def test_zero_scores_keep_the_prior_uncertainty():
    """Zero scores carry no information on the gradient: Model 2 returns its prior."""
    scores, returns, G = degenerate_sample("zero_scores", 0)
    # the papers' kernel is zero at every path: the likelihood is flat and the tie goes to the
    # smallest ratio (1e-8), so the prior is the largest, s^2 = mean(R^2) / 1e-8
    post = bq.pg.Model2(G, bias=0.0).estimate(scores, returns)
    assert torch.equal(post.mean, torch.zeros(2, dtype=F64))
    torch.testing.assert_close(post.covariance, returns.square().mean() / 1e-8 * G)
    # the default kernel is its constant c = n = 2 at every path: the scale is fitted to the
    # returns by the constant feature alone, s^2 = R^T (c 1 1^T + rho I)^-1 R / M
    post = bq.pg.Model2(G).estimate(scores, returns)
    assert torch.equal(post.mean, torch.zeros(2, dtype=F64))
    phi = bq.kernels.FisherKernel(G, bias=2.0).features(scores)  # (sqrt(c), 0, 0) per path
    assert torch.equal(phi, torch.tensor([2.0**0.5, 0.0, 0.0], dtype=F64).expand(12, 3))
    rho, _ = bq.fit_feature_scale_and_noise(phi, returns.unsqueeze(-1))
    scale = returns @ torch.linalg.solve(phi @ phi.T + rho * torch.eye(12, dtype=F64), returns)
    torch.testing.assert_close(post.covariance, scale / 12 * G, rtol=1e-10, atol=0)
