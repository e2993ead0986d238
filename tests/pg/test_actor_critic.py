"""The Bayesian actor-critic and REINFORCE with a baseline: closed forms, the LQR, sparsity."""

from __future__ import annotations

import gpytorch
import pytest
import torch
from linear_operator.operators import (
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
)

import bq
import policies
import tasks
from bq.exceptions import InputDataError, UnsupportedError

F64 = torch.float64


def lqr_steps(
    num_paths: int, seed: int, gain=-0.9, std=0.5
) -> tuple[bq.pg.StepBatch, torch.Tensor]:
    """Per-step samples of the journal's LQR and its exact gradient (of the expected cost)."""
    task = tasks.LQR()
    policy = policies.LinearGaussianPolicy(
        torch.tensor(gain, dtype=F64), torch.tensor(std, dtype=F64)
    )
    paths = tasks.rollout(task, policy, num_paths, generator=torch.Generator().manual_seed(seed))
    steps = bq.pg.StepBatch(paths.step_scores, paths.rewards, paths.states, paths.mask)
    return steps, task.gradient(policy).detach()


def random_steps(m=4, t=6, n=3, d=2, seed=0, ragged=True) -> bq.pg.StepBatch:
    g = torch.Generator().manual_seed(seed)
    scores = torch.randn(m, t, n, dtype=F64, generator=g)
    rewards = torch.randn(m, t, dtype=F64, generator=g) + scores[..., 0]
    obs = torch.randn(m, t, d, dtype=F64, generator=g)
    mask = None
    if ragged:
        lengths = torch.randint(2, t + 1, (m,), generator=g)
        lengths[0] = t
        mask = torch.arange(t) < lengths.unsqueeze(-1)
    return bq.pg.StepBatch(scores, rewards, obs, mask)


def dense_reference(steps: bq.pg.StepBatch, bac: bq.pg.BayesianActorCritic, terms: bool = False):
    """The Gaussian process's posterior written out from the formulas, at the initial
    hyperparameters (with ``terms``, also the episodes' terms ``s_F sum_t u_t alpha_t``)."""
    keep = steps.weights[...] > 0
    u, x = steps.scores[keep], steps.observations[keep]
    y = steps.returns_to_go(bac.discount)[keep]
    w = steps.discounts(bac.discount).expand_as(keep)[keep]
    m, n = steps.num_paths, u.shape[-1]
    g = (u.mT * w) @ u / m
    g = g + bac.damping * g.diagonal().mean() * torch.eye(n, dtype=F64)
    xs = (x - x.mean(0)) / x.std(0)
    ys = (y - y.mean()) / y.std()
    k_f = u @ torch.linalg.solve(g, u.mT)
    s_f = 0.5 / k_f.diagonal().mean()
    rbf = gpytorch.kernels.RBFKernel().to(F64)
    rbf.lengthscale = 1.0
    k = 0.5 * rbf(xs).to_dense() + s_f * k_f + (0.1 + 1e-6) * torch.eye(len(y), dtype=F64)
    c = torch.linalg.inv(k)
    mean = s_f * u.mT @ c @ ys * y.std()
    cov = (s_f * g - s_f**2 * u.mT @ c @ u) * y.var()
    if not terms:
        return mean.detach(), cov.detach(), g
    alpha = c @ (ys * y.std())
    episode = torch.arange(m).unsqueeze(-1).expand(keep.shape)[keep]
    t = torch.stack([s_f * (u[episode == i].mT @ alpha[episode == i]) for i in range(m)])
    return mean.detach(), cov.detach(), g, s_f * y.var(), t.detach()


@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_posterior_equals_the_written_out_formulas(discount):
    steps = random_steps(m=5, t=8, n=3)
    bac = bq.pg.BayesianActorCritic(discount=discount, max_iterations=0)
    post = bac.estimate_steps(steps)
    mean, cov, g = dense_reference(steps, bac)
    torch.testing.assert_close(post.mean, mean, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(post.covariance, cov, rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(post.fisher.to_dense(), g, rtol=1e-10, atol=1e-12)
    assert torch.linalg.eigvalsh(post.covariance).min() > -1e-10
    assert post.natural.mean.shape == (3,)


@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_deshrunk_posterior_equals_its_written_out_formulas(discount):
    """The de-shrunk posterior from the Gaussian process's, written out with explicit loops: the
    shrinkage along the mean in the prior's metric, the mean divided by it, and the Student-t
    covariance of the sum of the episodes' terms."""
    steps = random_steps(m=6, t=8, n=3, seed=5)
    bac = bq.pg.BayesianActorCritic(discount=discount, max_iterations=0, posterior="deshrunk")
    post = bac.estimate_steps(steps)
    mean, cov, g, prior_scale, terms = dense_reference(steps, bac, terms=True)
    torch.testing.assert_close(terms.sum(0), mean, rtol=1e-10, atol=1e-12)
    h = torch.linalg.solve(g, mean)
    shrinkage = 1 - (h @ cov @ h) / (prior_scale * h @ g @ h)
    assert 0 < shrinkage < 1
    assert bac.hyperparameters[0]["shrinkage"] == pytest.approx(float(shrinkage), rel=1e-9)
    m, df = 6, 5.0
    centred = terms - terms.mean(0)
    spread = sum(centred[i].outer(centred[i]) for i in range(m)) * m / (m - 1)
    torch.testing.assert_close(post.mean, mean / shrinkage, rtol=1e-9, atol=1e-12)
    expected = spread / shrinkage**2 * df / (df - 2)
    torch.testing.assert_close(post.covariance, expected, rtol=1e-9, atol=1e-12)
    assert post.df == df
    # the interval is the t's: mean +- t_{0.95, 5} sqrt(spread) / shrinkage
    lower, upper = post.interval(0.9)
    half = 2.015048372669157 * spread.diagonal().sqrt() / shrinkage
    torch.testing.assert_close((upper - lower) / 2, half, rtol=1e-9, atol=1e-12)
    # the direction (so the cosine to anything) is the Gaussian process's
    torch.testing.assert_close(post.mean / post.mean.norm(), mean / mean.norm())


def test_deshrunk_posterior_shapes_and_batches():
    """A batch of entries: ``n x n`` covariances held as a root of ``M`` columns, ``M - 1``
    degrees of freedom, the natural gradient through the Fisher information, and each entry the
    estimate of its own steps."""
    a, b = random_steps(m=5, t=6, n=4, seed=1), random_steps(m=5, t=6, n=4, seed=2)
    both = bq.pg.StepBatch.stack([a, b])
    deshrunk = {
        "max_iterations": 3,
        "fisher": 2.0 * torch.eye(4, dtype=F64),
        "posterior": "deshrunk",
    }
    post = bq.pg.BayesianActorCritic(**deshrunk).estimate_steps(both)
    assert isinstance(post.stored_covariance, LowRankRootLinearOperator)
    assert post.stored_covariance.root.shape == (2, 4, 5)
    assert post.mean.shape == (2, 4) and post.covariance.shape == (2, 4, 4)
    assert post.df == 4.0 and post.structure is None and post.natural.mean.shape == (2, 4)
    assert torch.linalg.eigvalsh(post.covariance).min() > -1e-12
    alone = bq.pg.BayesianActorCritic(**deshrunk).estimate_steps(b)
    torch.testing.assert_close(post.mean[1], alone.mean)
    torch.testing.assert_close(post.covariance[1], alone.covariance)


def test_deshrunk_posterior_needs_three_episodes():
    steps = random_steps(m=2, t=6, n=3, seed=3)
    with pytest.raises(InputDataError, match=r"at least 3 episodes.*got 2.*posterior='gp'"):
        bq.pg.BayesianActorCritic(max_iterations=0, posterior="deshrunk").estimate_steps(steps)
    post = bq.pg.BayesianActorCritic(max_iterations=0).estimate_steps(steps)
    assert post.df is None and torch.isfinite(post.mean).all()


def test_deshrunk_intervals_cover_the_exact_lqr_gradient_where_the_gp_ones_do_not():
    """A seeded coverage smoke test: 16 batches of 6 LQR paths, nominal-90 % intervals of the
    exact gradient's two components. The Gaussian process's mean is shrunk and its intervals
    miss; the de-shrunk one keeps its direction and covers (measured: 0.94 against 0.56)."""
    task = tasks.LQR()
    policy = policies.LinearGaussianPolicy(
        torch.tensor(-0.9, dtype=F64), torch.tensor(0.5, dtype=F64)
    )
    paths = tasks.rollout(
        task, policy, 6, generator=torch.Generator().manual_seed(0), batch_shape=(16,)
    )
    steps = bq.pg.StepBatch(paths.step_scores, paths.rewards, paths.states, paths.mask)
    exact = task.gradient(policy).detach()
    coverage, means = {}, {}
    for posterior in ("gp", "deshrunk"):
        bac = bq.pg.BayesianActorCritic(max_iterations=20, posterior=posterior)
        post = bac.estimate_steps(steps)
        lower, upper = post.interval(0.9)
        coverage[posterior] = ((lower <= exact) & (exact <= upper)).double().mean().item()
        means[posterior] = post.mean
    shrinkage = torch.tensor([h["shrinkage"] for h in bac.hyperparameters])
    assert ((shrinkage > 0) & (shrinkage <= 1)).all() and shrinkage.numel() == 16
    assert coverage["deshrunk"] >= 0.9 and coverage["gp"] <= 0.6
    cosine = torch.nn.functional.cosine_similarity(means["gp"], means["deshrunk"], dim=-1)
    torch.testing.assert_close(cosine, torch.ones(16, dtype=F64))


def test_returns_to_go_and_path_quantities():
    steps = random_steps(m=3, t=5, n=2)
    w = steps.weights
    r = steps.rewards * w
    for gamma in (1.0, 0.8):
        expected = torch.stack(
            [sum(gamma ** (k - t) * r[:, k] for k in range(t, 5)) for t in range(5)], -1
        )
        torch.testing.assert_close(steps.returns_to_go(gamma), expected * w)
    torch.testing.assert_close(steps.path_scores, (steps.scores * w.unsqueeze(-1)).sum(-2))
    torch.testing.assert_close(steps.returns, r.sum(-1))
    both = steps.cat(random_steps(m=2, t=7, n=2, seed=1))
    assert both.scores.shape == (5, 7, 2) and both.mask.shape == (5, 7)
    assert not both.mask[:3, 5:].any()
    batch = bq.pg.PathBatch.from_steps(steps)
    torch.testing.assert_close(batch.scores, steps.path_scores)
    assert batch.cat(batch).steps.num_paths == 6


@pytest.mark.parametrize("posterior", ["gp", "deshrunk"])
def test_sparse_posterior_with_every_step_equals_the_exact_one(posterior):
    steps = random_steps(m=6, t=10, n=4, d=10, seed=3)  # a well-conditioned K_mm
    total = int(steps.weights.sum())
    options = {"max_iterations": 5, "posterior": posterior}
    exact = bq.pg.BayesianActorCritic(**options).estimate_steps(steps)
    sparse = bq.pg.BayesianActorCritic(max_exact=2, num_inducing=total, **options)
    post = sparse.estimate_steps(steps)
    assert int(post.dictionary_size) == total
    torch.testing.assert_close(post.mean, exact.mean, rtol=1e-6, atol=1e-8)
    # the de-shrunk covariance divides the residuals by the noise, and the dictionary's ridge
    # (1e-8 of its mean diagonal) moves them a little more
    tol = {"rtol": 1e-5, "atol": 1e-8} if posterior == "gp" else {"rtol": 1e-4, "atol": 1e-7}
    torch.testing.assert_close(post.covariance, exact.covariance, **tol)


def test_sparse_posterior_survives_a_degenerate_dictionary():
    """Repeated steps, scores of magnitudes 1e-6 to 1 and a low-rank Fisher information: the
    dictionary's kernel matrix is singular, and the posterior must still be finite, with a
    positive semi-definite covariance."""
    base = random_steps(m=3, t=8, n=12, d=2, seed=9, ragged=False)
    g = torch.Generator().manual_seed(9)
    magnitude = 10.0 ** -torch.randint(0, 7, (3, 8, 1), generator=g).double()
    scores = (base.scores * magnitude).repeat(1, 3, 1)  # every step three times
    steps = bq.pg.StepBatch(scores, base.rewards.repeat(1, 3), base.observations.repeat(1, 3, 1))
    bac = bq.pg.BayesianActorCritic(max_iterations=5, max_exact=2, num_inducing=72)
    post = bac.estimate_steps(steps)
    assert torch.isfinite(post.mean).all() and int(post.dictionary_size) == 72
    assert torch.linalg.eigvalsh(post.covariance).min() > -1e-8 * post.covariance.diagonal().max()


def test_ald_dictionary_keeps_fewer_steps_and_a_close_mean():
    # seed 1 fits a state kernel of outputscale 0.07: the dictionary needs states as well as the
    # two score directions (seeds 0 and 2 fit it to ~1e-9 and keep 2 steps)
    steps, _ = lqr_steps(6, seed=1)
    exact = bq.pg.BayesianActorCritic().estimate_steps(steps)
    for threshold, size, tol in ((1e-2, 30, 0.02), (1e-4, 40, 1e-5)):
        post = bq.pg.BayesianActorCritic(sparsify=threshold).estimate_steps(steps)
        assert 2 < int(post.dictionary_size) < size < int(steps.weights.sum())
        assert (post.mean - exact.mean).norm() < tol * exact.mean.norm()


@pytest.mark.slow
def test_lqr_gradient_beats_monte_carlo():
    """Mean squared error against the exact LQR gradient over 12 seeded batches of 10 paths."""
    errors = {"BAC": [], "MC": [], "MC-baseline": []}
    for seed in range(12):
        steps, exact = lqr_steps(10, seed)
        bac = bq.pg.BayesianActorCritic().estimate_steps(steps)
        mc = bq.pg.MonteCarlo().estimate(steps.path_scores, steps.returns)
        mcb = bq.pg.MonteCarloBaseline().estimate_steps(steps)
        for name, post in (("BAC", bac), ("MC", mc), ("MC-baseline", mcb)):
            errors[name].append(((post.mean - exact) ** 2).sum() / (exact**2).sum())
    mse = {k: torch.stack(v).mean().item() for k, v in errors.items()}
    assert mse["BAC"] < mse["MC"]
    assert mse["MC-baseline"] < mse["MC"]


def test_monte_carlo_baseline_is_unbiased_on_the_lqr():
    """The leave-one-episode-out baseline keeps the estimator unbiased: 400 batches of 5."""
    steps, exact = lqr_steps(2000, seed=7)
    batches = bq.pg.StepBatch(
        steps.scores.reshape(400, 5, *steps.scores.shape[-2:]),
        steps.rewards.reshape(400, 5, -1),
        steps.observations.reshape(400, 5, *steps.observations.shape[-2:]),
    )
    means = bq.pg.MonteCarloBaseline().estimate_steps(batches).mean  # 400 x 2
    stderr = means.std(0) / 20
    assert ((means.mean(0) - exact).abs() < 4 * stderr).all()


def test_monte_carlo_baseline_written_out():
    steps = random_steps(m=4, t=6, n=3, seed=5)
    x = bq.pg.baseline.baseline_features(steps)
    y = steps.returns_to_go()
    w = steps.weights
    terms = []
    for i in range(4):
        others = [j for j in range(4) if j != i]
        xo, yo = x[others][w[others] > 0], y[others][w[others] > 0]
        a = xo.mT @ xo
        a = a + 1e-6 * a.diagonal().mean().clamp_min(1.0) * torch.eye(a.shape[0], dtype=F64)
        coef = torch.linalg.solve(a, xo.mT @ yo)
        adv = (y[i] - x[i] @ coef) * w[i]
        terms.append((steps.scores[i] * adv.unsqueeze(-1)).sum(0))
    post = bq.pg.MonteCarloBaseline().estimate_steps(steps)
    torch.testing.assert_close(post.mean, torch.stack(terms).mean(0), rtol=1e-6, atol=1e-9)
    one = bq.pg.StepBatch(steps.scores[:1], steps.rewards[:1], steps.observations[:1])
    plain = (one.scores * one.returns_to_go().unsqueeze(-1)).sum(-2).mean(-2)
    torch.testing.assert_close(bq.pg.MonteCarloBaseline().estimate_steps(one).mean, plain)


def test_monte_carlo_baseline_gives_the_same_bits_on_every_call():
    """Its least squares rounded with the memory's alignment (LAPACK's gelsy): the same steps
    gave estimates 1e-13 apart from one call to the next, so that a resumed training run was
    not the uninterrupted one. Buffers of other sizes are allocated in between."""
    steps = random_steps(m=8, t=12, n=5, seed=3)
    estimator = bq.pg.MonteCarloBaseline()
    first = estimator.estimate_steps(steps).mean
    kept = []
    for size in range(1, 60, 7):
        kept.append(torch.empty(size * 13, dtype=F64))
        assert torch.equal(estimator.estimate_steps(steps).mean, first)
    singular = bq.pg.MonteCarloBaseline(
        ridge=0.0
    ).estimate_steps(  # the least-squares fallback
        bq.pg.StepBatch(steps.scores[:2], steps.rewards[:2], steps.observations[:2])
    )
    assert torch.isfinite(singular.mean).all()


def test_batches_are_independent_estimates():
    a, b = random_steps(seed=1, ragged=False), random_steps(seed=2, ragged=False)
    both = bq.pg.StepBatch(
        torch.stack([a.scores, b.scores]),
        torch.stack([a.rewards, b.rewards]),
        torch.stack([a.observations, b.observations]),
    )
    bac = bq.pg.BayesianActorCritic(max_iterations=10)
    post = bac.estimate_steps(both)
    assert len(bac.hyperparameters) == 2
    for i, single in enumerate((a, b)):
        one = bq.pg.BayesianActorCritic(max_iterations=10).estimate_steps(single)
        torch.testing.assert_close(post.mean[i], one.mean)
        torch.testing.assert_close(post.covariance[i], one.covariance)


def test_given_fisher_and_state_kernel_are_used_and_left_unchanged():
    steps = random_steps(n=3, seed=4)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=2.5)).to(F64)
    before = [p.clone() for p in kernel.parameters()]
    g = torch.eye(3, dtype=F64) * 2.0
    post = bq.pg.BayesianActorCritic(kernel, fisher=g).estimate_steps(steps)
    torch.testing.assert_close(post.fisher, g)
    assert all(torch.equal(p, q) for p, q in zip(kernel.parameters(), before, strict=True))
    assert torch.isfinite(post.mean).all()


def test_time_limit_gives_truncated_entries_the_steps_left():
    """Under a time limit, an entry with an episode that reached it sees the steps left as one
    more observation column; an entry where none did sees the observations alone."""
    steps = random_steps(m=4, t=6, n=3, d=2, seed=6)  # entry 0 lasts all 6 steps
    left = (6 - torch.arange(6, dtype=F64)).expand(4, 6).unsqueeze(-1)
    widened = bq.pg.StepBatch(
        steps.scores, steps.rewards, torch.cat([steps.observations, left], -1), steps.mask
    )
    limited = bq.pg.BayesianActorCritic(time_limit=6, max_iterations=0).estimate_steps(steps)
    plain = bq.pg.BayesianActorCritic(max_iterations=0)
    wide = plain.estimate_steps(widened)
    torch.testing.assert_close(limited.mean, wide.mean)
    torch.testing.assert_close(limited.covariance, wide.covariance)
    never = bq.pg.BayesianActorCritic(time_limit=7, max_iterations=0).estimate_steps(steps)
    torch.testing.assert_close(never.mean, plain.estimate_steps(steps).mean)
    assert not torch.allclose(never.mean, limited.mean)
    # per entry: a batch of a truncated and an untruncated entry is the two estimates
    short = random_steps(m=4, t=6, n=3, d=2, seed=8)
    short = bq.pg.StepBatch(short.scores, short.rewards, short.observations, short.mask.clone())
    short.mask[:, -1] = False
    both = bq.pg.StepBatch.stack([steps, short])
    fitted = bq.pg.BayesianActorCritic(time_limit=6, max_iterations=5)
    post = fitted.estimate_steps(both)
    widths = [len(h["state.base_kernel.lengthscale"]) for h in fitted.hyperparameters]
    assert widths == [3, 2]
    alone = bq.pg.BayesianActorCritic(time_limit=6, max_iterations=5).estimate_steps(short)
    torch.testing.assert_close(post.mean[1], alone.mean)


def test_warm_start_begins_where_the_last_fit_ended():
    steps = random_steps(m=5, t=8, n=3, seed=7)
    cold = bq.pg.BayesianActorCritic(max_iterations=20)
    cold.estimate_steps(steps)
    warm = bq.pg.BayesianActorCritic(max_iterations=20, warm_start=True)
    warm.estimate_steps(steps)
    assert warm.hyperparameters == cold.hyperparameters
    warm.max_iterations = 0  # no iterations: the fit stays at its start
    warm.estimate_steps(steps)
    assert warm.hyperparameters == cold.hyperparameters
    cold.max_iterations = 0
    cold.estimate_steps(steps)
    assert cold.hyperparameters != warm.hyperparameters
    # another batch shape starts afresh
    both = bq.pg.StepBatch(
        *(torch.stack([t, t]) for t in (steps.scores, steps.rewards)),
        torch.stack([steps.observations] * 2),
        torch.stack([steps.mask] * 2),
    )
    warm.estimate_steps(both)
    assert warm.hyperparameters == [cold.hyperparameters[0]] * 2


def test_optimize_runs_the_actor_critic_on_per_step_batches():
    task = tasks.LQR()

    def sampler(theta, num_paths, generator):
        policy = policies.BoundedLinearGaussianPolicy(theta[..., 0], theta[..., 1])
        paths = tasks.rollout(task, policy, num_paths, generator=generator)
        return bq.pg.PathBatch.from_steps(
            bq.pg.StepBatch(paths.step_scores, paths.rewards, paths.states)
        )

    theta = torch.tensor([[0.2, -0.5], [0.1, 0.3]], dtype=F64)
    history = bq.pg.optimize(
        sampler,
        bq.pg.BayesianActorCritic(max_iterations=10),
        theta,
        num_updates=2,
        sample_size=5,
        learning_rate=0.01,
        maximize=False,
        generator=torch.Generator().manual_seed(0),
    )
    assert history.completed == 2 and torch.isfinite(history.theta[-1]).all()
    with pytest.raises(UnsupportedError, match="per-step"):
        bq.pg.optimize(
            lambda t, m, g: bq.pg.PathBatch(
                torch.ones(2, m, 2, dtype=F64), torch.ones(2, m, dtype=F64)
            ),
            bq.pg.MonteCarloBaseline(),
            theta,
            num_updates=1,
            sample_size=3,
            learning_rate=0.1,
        )


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: bq.pg.BayesianActorCritic(state_kernel="rbf"), "state_kernel"),
        (lambda: bq.pg.BayesianActorCritic(time_limit=0), "time_limit"),
        (lambda: bq.pg.BayesianActorCritic(warm_start=1), "warm_start"),
        (lambda: bq.pg.BayesianActorCritic(posterior="calibrated"), "posterior"),
        (lambda: bq.pg.BayesianActorCritic(posterior=None), "posterior"),
        (lambda: bq.pg.BayesianActorCritic(discount=0.0), "discount"),
        (lambda: bq.pg.BayesianActorCritic(discount=1.5), "discount"),
        (lambda: bq.pg.BayesianActorCritic(damping=0.0), "damping"),
        (lambda: bq.pg.BayesianActorCritic(fit_size=1), "fit_size"),
        (lambda: bq.pg.BayesianActorCritic(sparsify=1.0), "sparsify"),
        (lambda: bq.pg.BayesianActorCritic(max_iterations=-1), "max_iterations"),
        (lambda: bq.pg.MonteCarloBaseline(discount=2.0), "discount"),
        (lambda: bq.pg.MonteCarloBaseline(ridge=-1.0), "ridge"),
    ],
)
def test_bad_options_are_refused(build, match):
    with pytest.raises((InputDataError, UnsupportedError), match=match):
        build()


def test_bad_steps_are_refused():
    good = random_steps()
    with pytest.raises(UnsupportedError, match="StepBatch"):
        bq.pg.BayesianActorCritic().estimate_steps((good.scores, good.rewards))
    with pytest.raises(UnsupportedError, match="estimate_steps"):
        bq.pg.BayesianActorCritic().estimate(good.path_scores, good.returns)
    with pytest.raises(InputDataError, match="fisher"):
        bq.pg.BayesianActorCritic(fisher=torch.eye(2, dtype=F64)).estimate_steps(good)
    with pytest.raises(InputDataError, match="all zero"):
        bq.pg.BayesianActorCritic().estimate_steps(
            bq.pg.StepBatch(torch.zeros_like(good.scores), good.rewards, good.observations)
        )
    with pytest.raises(InputDataError, match="rewards"):
        bq.pg.StepBatch(good.scores, good.rewards[:, :-1], good.observations)
    with pytest.raises(InputDataError, match="observations"):
        bq.pg.StepBatch(good.scores, good.rewards, good.observations[..., :0])
    with pytest.raises(InputDataError, match="mask"):
        bq.pg.StepBatch(good.scores, good.rewards, good.observations, good.mask[:, :-1])
    with pytest.raises(InputDataError, match="mask"):
        bq.pg.StepBatch(good.scores, good.rewards, good.observations, good.weights.double())
    with pytest.raises(InputDataError, match="scores"):
        bq.pg.StepBatch(good.scores * torch.nan, good.rewards, good.observations)
    with pytest.raises(InputDataError, match="no steps"):
        bq.pg.StepBatch(
            good.scores,
            good.rewards,
            good.observations,
            torch.zeros_like(good.weights, dtype=torch.bool),
        )


def test_mixed_batches_share_one_posterior_kind_and_keep_low_rank_metrics():
    long, short = (
        random_steps(m=3, t=6, n=20, seed=6, ragged=False),
        random_steps(m=3, t=6, n=20, seed=7),
    )
    both = bq.pg.StepBatch(
        torch.stack([long.scores, short.scores]),
        torch.stack([long.rewards, short.rewards]),
        torch.stack([long.observations, short.observations]),
        torch.stack([long.weights > 0, short.mask]),
    )
    post = bq.pg.BayesianActorCritic(max_iterations=3, max_exact=10, num_inducing=4).estimate_steps(
        both
    )
    assert post.dictionary_size.tolist() == [4, 4]
    assert isinstance(post.fisher, LowRankRootAddedDiagLinearOperator)
    assert post.fisher.shape == (2, 20, 20)
    with pytest.raises(InputDataError, match="batch"):
        bq.pg.BayesianActorCritic(fisher=torch.eye(20, dtype=F64).expand(3, 20, 20)).estimate_steps(
            both
        )


def test_zero_scores_with_a_given_fisher_are_refused():
    good = random_steps(n=2)
    zero = bq.pg.StepBatch(torch.zeros_like(good.scores), good.rewards * 1e3, good.observations)
    with pytest.raises(InputDataError, match="all zero"):
        bq.pg.BayesianActorCritic(fisher=torch.eye(2, dtype=F64)).estimate_steps(zero)


def test_path_batches_check_their_steps():
    steps = random_steps(m=4, n=3)
    with pytest.raises(InputDataError, match="steps"):
        bq.pg.PathBatch(torch.ones(4, 5, dtype=F64), torch.ones(4, dtype=F64), steps=steps)
    with_steps = bq.pg.PathBatch.from_steps(steps)
    without = bq.pg.PathBatch(steps.path_scores, steps.returns)
    with pytest.raises(InputDataError, match="both batches"):
        with_steps.cat(without)


def test_an_indefinite_dictionary_matrix_falls_back_to_clamped_eigenvalues():
    from bq.exceptions import NumericalWarning
    from bq.pg.actor_critic import _root_solves

    g = torch.Generator().manual_seed(11)
    v = torch.randn(6, 6, dtype=F64, generator=g)
    k = v @ v.mT
    solve, solve_t = _root_solves(k)  # positive definite: the Cholesky factor
    m = torch.randn(6, 3, dtype=F64, generator=g)
    torch.testing.assert_close(solve_t(solve(m)), torch.linalg.solve(k, m))
    vals, vecs = torch.linalg.eigh(k)
    vals[0] = -1e-3 * vals.mean()  # indefinite beyond any jitter's reach
    bad = vecs @ torch.diag(vals) @ vecs.mT
    with pytest.warns(NumericalWarning, match="indefinite"):
        solve, solve_t = _root_solves(bad)
    floor = 1e-8 * bad.diagonal().mean()
    expected = vecs @ torch.diag(1 / vals.clamp_min(floor)) @ vecs.mT @ m
    torch.testing.assert_close(solve_t(solve(m)), expected)


def test_an_indefinite_exact_kernel_matrix_falls_back_to_clamped_eigenvalues():
    """The exact posterior's solves from the eigendecomposition when the Cholesky factor fails:
    the clamped inverse, and a root whose outer product is the scores' reduction by it."""
    from bq.exceptions import NumericalWarning
    from bq.pg.actor_critic import _eigen_solves

    g = torch.Generator().manual_seed(12)
    vecs = torch.linalg.qr(torch.randn(5, 5, dtype=F64, generator=g)).Q
    vals = torch.tensor([-1e-3, 0.5, 1.0, 2.0, 3.0], dtype=F64)
    bad = (vecs * vals) @ vecs.mT
    centred = torch.randn(5, 1, dtype=F64, generator=g)
    scores = torch.randn(5, 3, dtype=F64, generator=g)
    with pytest.warns(NumericalWarning, match="kernel matrix plus noise"):
        alpha, root = _eigen_solves(bad, centred, scores)
    floor = 1e-8 * bad.diagonal().mean()
    inverse = (vecs / vals.clamp_min(floor)) @ vecs.mT
    torch.testing.assert_close(alpha, (inverse @ centred).squeeze(-1))
    torch.testing.assert_close(root @ root.mT, scores.mT @ inverse @ scores)


@pytest.mark.parametrize(
    "build",
    [
        lambda: bq.pg.BayesianActorCritic(max_iterations=3),
        lambda: bq.pg.BayesianActorCritic(max_iterations=3, discount=0.9),
        lambda: bq.pg.BayesianActorCritic(max_iterations=3, posterior="deshrunk"),
        lambda: bq.pg.BayesianActorCritic(max_iterations=3, max_exact=10, num_inducing=7),
        lambda: bq.pg.MonteCarloBaseline(),
        lambda: bq.pg.MonteCarloBaseline(discount=0.8),
    ],
    ids=["bac", "bac-discounted", "bac-deshrunk", "bac-sparse", "mc-baseline", "mc-discounted"],
)
def test_the_mean_is_the_step_weights_times_the_steps_scores(build):
    """The step weights the posterior carries give its mean back from the per-step scores, on
    the steps that happened (zero on padding), for every batch entry."""
    steps = bq.pg.StepBatch.stack([random_steps(m=4, t=6, n=3, seed=s) for s in range(2)])
    post = build().estimate(steps)
    weights = post.step_weights
    assert weights.shape == steps.weights.shape
    assert (weights[steps.weights == 0] == 0).all()
    mean = (steps.scores * weights.unsqueeze(-1)).sum((-3, -2))
    torch.testing.assert_close(mean, post.mean, rtol=1e-9, atol=1e-12)
    assert post.with_mean(post.mean * 2).step_weights is None  # they gave the old mean
