"""One estimator interface: ``estimate(batch)`` on paths or steps, and what estimators declare."""

from __future__ import annotations

import pytest
import torch

import bq
import policies
import tasks
from bq.exceptions import UnsupportedError
from bq.pg.interface import FisherUse, GradientEstimator

F64 = torch.float64


def steps(m=6, t=5, n=2, d=2, seed=0) -> bq.pg.StepBatch:
    g = torch.Generator().manual_seed(seed)
    scores = torch.randn(m, t, n, dtype=F64, generator=g)
    rewards = torch.randn(m, t, dtype=F64, generator=g) + scores[..., 0]
    obs = torch.randn(m, t, d, dtype=F64, generator=g)
    mask = torch.arange(t) < torch.tensor([t, 3, 4, t, 2, 5]).unsqueeze(-1)
    return bq.pg.StepBatch(scores, rewards, obs, mask)


def bandit_paths(m=12, seed=0):
    task = tasks.Bandit(lambda a: a[..., 0])
    policy = policies.GaussianBanditPolicy(
        torch.tensor(0.0, dtype=F64), torch.tensor(1.0, dtype=F64)
    )
    return tasks.rollout(task, policy, m, generator=torch.Generator().manual_seed(seed))


def same(a: bq.pg.GradientPosterior, b: bq.pg.GradientPosterior) -> None:
    assert torch.equal(a.mean, b.mean)
    assert torch.equal(a.covariance, b.covariance)


def close(a: bq.pg.GradientPosterior, b: bq.pg.GradientPosterior) -> None:
    """Equal up to rounding: the baseline's least squares are not bitwise reproducible."""
    torch.testing.assert_close(a.mean, b.mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(a.covariance, b.covariance, rtol=1e-10, atol=1e-12)


PATH_ESTIMATORS = [
    bq.pg.MonteCarlo,
    bq.pg.Model1,
    bq.pg.Model2,
    lambda: bq.pg.Model2(noise_model="sandwich"),
]


@pytest.mark.parametrize("build", PATH_ESTIMATORS)
def test_every_form_of_a_path_batch_gives_the_same_posterior(build):
    paths = bandit_paths()
    u, r = paths.scores, paths.returns
    est = build()
    reference = est.estimate(u, r)
    same(est.estimate(scores=u, returns=r), reference)
    same(est.estimate(u, returns=r), reference)
    same(est.estimate(paths), reference)  # a rollout's paths: `.scores` and `.returns`
    same(est.estimate(bq.pg.PathBatch(u, r)), reference)
    same(est.estimate_paths(u, r), reference)


@pytest.mark.parametrize("build", PATH_ESTIMATORS)
def test_a_path_estimator_given_steps_uses_their_path_scores_and_returns(build):
    batch = steps()
    est = build()
    reference = est.estimate(batch.path_scores, batch.returns)
    same(est.estimate(batch), reference)
    same(est.estimate_steps(batch), reference)
    same(est.estimate(bq.pg.PathBatch.from_steps(batch)), reference)


def test_the_fisher_information_and_options_reach_the_estimator():
    batch = steps()
    g = torch.diag(torch.tensor([2.0, 3.0], dtype=F64))
    model = bq.pg.Model2(noise=0.1)
    same(
        model.estimate(batch, fisher=g, noise=0.2),
        model.estimate(batch.path_scores, batch.returns, fisher=g, noise=0.2),
    )
    post = bq.pg.MonteCarlo().estimate(batch, fisher=g)
    torch.testing.assert_close(post.natural.mean, torch.linalg.solve(g, post.mean))


@pytest.mark.parametrize(
    "build", [bq.pg.MonteCarloBaseline, lambda: bq.pg.BayesianActorCritic(max_iterations=2)]
)
def test_a_step_estimator_takes_steps_or_a_path_batch_that_carries_them(build):
    batch = steps()
    reference = build().estimate_steps(batch)
    close(build().estimate(batch), reference)
    close(build().estimate(bq.pg.PathBatch.from_steps(batch)), reference)


@pytest.mark.parametrize("build", [bq.pg.MonteCarloBaseline, bq.pg.BayesianActorCritic])
def test_a_step_estimator_given_paths_names_itself_and_what_it_needs(build):
    batch = steps()
    name = build.__name__
    for call in (
        lambda est: est.estimate(batch.path_scores, batch.returns),
        lambda est: est.estimate(scores=batch.path_scores, returns=batch.returns),
        lambda est: est.estimate(bq.pg.PathBatch(batch.path_scores, batch.returns)),
        lambda est: est.estimate(bandit_paths()),
    ):
        with pytest.raises(UnsupportedError, match=f"{name} needs per-step samples.*StepBatch"):
            call(build())


def test_what_is_not_a_batch_is_refused():
    u, r = torch.randn(5, 2, dtype=F64), torch.randn(5, dtype=F64)
    with pytest.raises(UnsupportedError, match=r"path batch.*got object"):
        bq.pg.MonteCarlo().estimate(object())
    with pytest.raises(UnsupportedError, match="got nothing"):
        bq.pg.MonteCarlo().estimate()
    with pytest.raises(UnsupportedError, match="got both"):
        bq.pg.MonteCarlo().estimate(u, r, scores=u)
    with pytest.raises(UnsupportedError, match="StepBatch, got tuple"):
        bq.pg.Model2().estimate_steps((u, r))


def test_each_estimator_declares_what_it_needs():
    declared = {
        bq.pg.MonteCarlo: (False, FisherUse.CARRIED),
        bq.pg.Model1: (False, FisherUse.PATHS),
        bq.pg.Model2: (False, FisherUse.PATHS),
        bq.pg.MonteCarloBaseline: (True, FisherUse.CARRIED),
        bq.pg.BayesianActorCritic: (True, FisherUse.STEPS),
    }
    for cls, (needs_steps, fisher_use) in declared.items():
        assert issubclass(cls, GradientEstimator)
        assert cls.needs_steps is needs_steps and cls.fisher_use is fisher_use, cls.__name__
    eye = torch.eye(2, dtype=F64)
    assert bq.pg.MonteCarlo().needs_fisher_for_natural
    assert not bq.pg.MonteCarlo(fisher=eye).needs_fisher_for_natural
    assert bq.pg.MonteCarloBaseline().needs_fisher_for_natural
    assert not bq.pg.MonteCarloBaseline(fisher=eye).needs_fisher_for_natural
    assert not bq.pg.Model1().needs_fisher_for_natural
    assert not bq.pg.BayesianActorCritic().needs_fisher_for_natural


def test_a_new_estimator_declares_in_its_class_line_and_implements_one_hook():
    class Mean(GradientEstimator, fisher_use=FisherUse.CARRIED):
        def estimate_paths(self, scores, returns, *, fisher=None):
            terms = returns.unsqueeze(-1) * scores
            return bq.pg.GradientPosterior(terms.mean(-2), torch.eye(scores.shape[-1]), fisher)

    batch = steps()
    assert not Mean.needs_steps and Mean().needs_fisher_for_natural
    torch.testing.assert_close(Mean().estimate(batch).mean, bq.pg.MonteCarlo().estimate(batch).mean)

    class Nothing(GradientEstimator):
        pass

    with pytest.raises(UnsupportedError, match="Nothing implements neither"):
        Nothing().estimate(batch)
    with pytest.raises(TypeError, match="needs_steps"):
        type("Bad", (GradientEstimator,), {}, needs_steps="yes")
    with pytest.raises(TypeError, match="fisher_use"):
        type("Bad", (GradientEstimator,), {}, fisher_use="paths")


def test_the_old_import_paths_still_work():
    from bq.pg import estimators
    from bq.pg.optimize import PathBatch
    from bq.pg.steps import StepBatch, StepEstimator

    assert estimators.MonteCarlo is bq.pg.MonteCarlo
    assert estimators.GradientEstimator is GradientEstimator
    assert PathBatch is bq.pg.PathBatch and StepBatch is bq.pg.StepBatch
    assert issubclass(bq.pg.BayesianActorCritic, StepEstimator)
