"""Sequential design by integral-variance reduction."""

from __future__ import annotations

import math

import gpytorch
import pytest
import torch

import bq
from bq.exceptions import InputDataError

F64 = torch.float64


def kernel_2d():
    k = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()
    k.base_kernel.lengthscale = torch.tensor([0.6, 0.9], dtype=F64)
    return k.requires_grad_(False)


@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_integral_variance_equals_the_posterior_with_the_point_added(noise):
    measure = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), [1.0, 0.5])
    kernel = kernel_2d()
    x = measure.sample(6, generator=torch.Generator().manual_seed(0))
    candidates = measure.sample(5, generator=torch.Generator().manual_seed(1))
    predicted = bq.integral_variance(kernel, measure, x, candidates, noise=noise)
    for i in range(5):
        more = torch.cat([x, candidates[i : i + 1]])
        post = bq.integrate(kernel, measure, more, torch.zeros(7, dtype=F64), noise=noise + 1e-12)
        assert predicted[i].item() == pytest.approx(post.variance.item(), rel=1e-5, abs=1e-12)
    empty = bq.integral_variance(kernel, measure, x[:0], candidates, noise=noise)
    single = bq.integrate(kernel, measure, candidates[:1], torch.zeros(1, dtype=F64), noise=noise)
    assert empty[0].item() == pytest.approx(single.variance.item(), rel=1e-8)


def test_selected_points_beat_random_ones():
    measure = bq.measures.UniformMeasure([0.0, 0.0], [1.0, 1.0])
    kernel = kernel_2d()
    gen = torch.Generator().manual_seed(0)
    x = measure.sample(3, generator=gen)
    chosen = bq.select_points(kernel, measure, x, 5, noise=1e-8, generator=gen)
    assert chosen.shape == (5, 2)
    assert ((chosen >= 0) & (chosen <= 1)).all()
    designed = torch.cat([x, chosen])
    random = torch.cat([x, measure.sample(5, generator=gen)])
    zeros = torch.zeros(8, dtype=F64)
    v_designed = bq.integrate(kernel, measure, designed, zeros, noise=1e-8).variance.item()
    v_random = bq.integrate(kernel, measure, random, zeros, noise=1e-8).variance.item()
    assert v_designed < v_random


def test_a_batch_is_the_points_sequential_design_would_choose_one_at_a_time():
    # fixed hyperparameters: the variance does not depend on y, so fantasising is exact
    measure = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), [1.0, 0.5])
    kernel = kernel_2d()
    x = measure.sample(3, generator=torch.Generator().manual_seed(0))
    pool = measure.sample(200, generator=torch.Generator().manual_seed(1))
    options = {"noise": 1e-6, "candidates": pool, "refine_steps": 0}
    batch = bq.select_points(kernel, measure, x, batch_size=6, **options)
    design = x
    for _ in range(6):
        design = torch.cat([design, bq.select_points(kernel, measure, design, **options)])
    torch.testing.assert_close(batch, design[3:], rtol=0, atol=0)
    assert torch.equal(batch, bq.select_points(kernel, measure, x, 6, **options))
    with pytest.raises(InputDataError, match="not both"):
        bq.select_points(kernel, measure, x, 2, batch_size=2, **options)
    with pytest.raises(InputDataError, match="batch_size"):
        bq.select_points(kernel, measure, x, batch_size=0, **options)


def test_adaptive_integration_reaches_the_target():
    measure = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)

    def f(x):
        return torch.cos(2 * x[:, 0]) + x[:, 0]

    truth = math.exp(-2.0)
    result = bq.adaptive_integrate(
        f,
        bq.kernels.BayesHermiteKernel(dim=1),
        measure,
        num_initial=4,
        budget=30,
        target_std=1e-3,
        generator=torch.Generator().manual_seed(0),
    )
    assert result.converged and result.x.shape[0] <= 30
    assert result.history[-1]["std"] <= 1e-3
    assert abs(result.posterior.mean.item() - truth) < 5e-3
    stds = [h["std"] for h in result.history]
    assert stds[-1] < stds[0]


def test_adaptive_integration_stops_at_the_budget():
    measure = bq.measures.UniformMeasure([0.0], [1.0])
    calls = []
    result = bq.adaptive_integrate(
        lambda x: torch.sin(20 * x[:, 0]),
        bq.kernels.BayesHermiteKernel(dim=1),
        measure,
        num_initial=3,
        budget=7,
        batch_size=2,
        target_std=0.0,
        fit=False,
        noise=1e-8,
        generator=torch.Generator().manual_seed(0),
        callback=lambda n, post: calls.append(n),
    )
    assert result.x.shape[0] == 7 and not result.converged
    assert calls == [3, 5, 7]


def test_design_errors():
    measure = bq.measures.UniformMeasure([0.0], [1.0])
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()
    with pytest.raises(InputDataError, match="num_points"):
        bq.select_points(kernel, measure, torch.zeros(1, 1), 0)
    with pytest.raises(InputDataError, match="budget"):
        bq.adaptive_integrate(lambda x: x[:, 0], kernel, measure, budget=0)
    with pytest.raises(InputDataError, match="return 3 values"):
        bq.adaptive_integrate(lambda x: torch.zeros(1), kernel, measure, num_initial=3)
    with pytest.raises(InputDataError, match=r"2 lengthscales but the measure lives on R\^1"):
        bq.select_points(kernel_2d(), measure, torch.zeros(1, 1), 1)
