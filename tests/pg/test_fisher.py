"""Fisher-kernel embeddings on real policy scores, and the Fisher-information estimators."""

from __future__ import annotations

import pytest
import torch

import bq
import policies
import tasks

F64 = torch.float64
KERNELS_AND_MEASURES = [
    (bq.kernels.QuadraticFisherKernel, bq.measures.ScoreMeasure),
    (bq.kernels.FisherKernel, bq.measures.ScoreGradientMeasure),
    (bq.kernels.FisherKernel, bq.measures.ScoreMeasure),
]


@pytest.fixture(scope="module")
def lqr_paths():
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(-0.2, 1.0)
    paths = tasks.rollout(task, policy, 200_000, generator=torch.Generator().manual_seed(0))
    return task.fisher_information(policy).detach(), paths


@pytest.mark.parametrize(("kernel_cls", "measure_cls"), KERNELS_AND_MEASURES)
def test_embeddings_agree_with_monte_carlo_on_lqr_scores(kernel_cls, measure_cls, lqr_paths):
    fisher, paths = lqr_paths
    x = paths.scores[:6]
    bq.testing.check_embedding(kernel_cls(fisher), measure_cls(fisher), x, samples=paths.scores[6:])


@pytest.mark.parametrize(("kernel_cls", "measure_cls"), KERNELS_AND_MEASURES)
def test_embeddings_agree_with_monte_carlo_on_bandit_scores(kernel_cls, measure_cls):
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    paths = tasks.rollout(
        tasks.Bandit.linear(), policy, 200_000, generator=torch.Generator().manual_seed(1)
    )
    fisher = policy.fisher_information()
    bq.testing.check_embedding(
        kernel_cls(fisher), measure_cls(fisher), paths.scores[:6], samples=paths.scores[6:]
    )


def test_fisher_kernels_are_low_rank_roots():
    from linear_operator.operators import LowRankRootLinearOperator

    G = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=F64)
    u = torch.randn(50, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    for kernel, rank in [(bq.kernels.FisherKernel(G), 2), (bq.kernels.QuadraticFisherKernel(G), 6)]:
        op = kernel(u).evaluate_kernel()
        assert isinstance(op, LowRankRootLinearOperator) and op.root.shape == (50, rank)
    lin = u @ torch.linalg.inv(G) @ u.T
    torch.testing.assert_close(bq.kernels.FisherKernel(G)(u).to_dense(), lin)
    torch.testing.assert_close(bq.kernels.QuadraticFisherKernel(G)(u).to_dense(), (1 + lin) ** 2)
    v = u[:7] + 1.0
    torch.testing.assert_close(
        bq.kernels.QuadraticFisherKernel(G)(u, v).to_dense(),
        (1 + u @ torch.linalg.inv(G) @ v.T) ** 2,
    )


def test_monte_carlo_fisher_estimators(lqr_paths):
    fisher, paths = lqr_paths
    scores = paths.scores.reshape(2000, 100, 2)
    step = paths.step_scores.reshape(2000, 100, 20, 2)
    plain, stepwise = bq.pg.empirical_fisher(scores), bq.pg.stepwise_fisher(step)
    for estimate in (plain, stepwise):
        se = estimate.std(0) / 2000**0.5
        assert ((estimate.mean(0) - fisher).abs() <= 4 * se + 1e-12).all()
    assert (stepwise.var(0) < plain.var(0)).all()


def test_sherman_morrison_equals_the_inverse_of_the_recursive_average():
    scores = torch.randn(3, 30, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    inverse = bq.pg.sherman_morrison_inverse(scores)
    average = torch.eye(2, dtype=F64).expand(3, 2, 2)
    for i in range(30):
        z = 1.0 / (i + 2)
        u = scores[:, i].unsqueeze(-1)
        average = (1 - z) * average + z * u @ u.mT
    torch.testing.assert_close(inverse, torch.linalg.inv(average))
    with pytest.raises(ValueError, match="step_sizes"):
        bq.pg.sherman_morrison_inverse(scores, step_sizes=torch.ones(30))
