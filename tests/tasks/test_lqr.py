"""The LQR: exact moments, return, gradient and Fisher against Monte Carlo; rollouts; ML fit."""

from __future__ import annotations

import math

import pytest
import torch

import policies
import tasks
from bq.exceptions import InputDataError

F64 = torch.float64


@pytest.fixture(scope="module")
def million_paths():
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(-0.2, 1.0)
    paths = tasks.rollout(task, policy, 10**6, generator=torch.Generator().manual_seed(2))
    return task, policy, paths


def within(samples: torch.Tensor, exact: torch.Tensor, sigmas: float = 3.0) -> bool:
    se = samples.std(0) / math.sqrt(samples.shape[0])
    return bool(((samples.mean(0) - exact).abs() <= sigmas * se).all())


def test_exact_quantities_agree_with_a_million_paths(million_paths):
    task, policy, paths = million_paths
    _, second = task.state_moments(policy.gain.detach(), policy.std.detach())
    assert within(paths.states[..., 0].square(), second)
    assert within(paths.returns, task.expected_return(policy).detach())
    assert within(paths.returns.unsqueeze(-1) * paths.scores, task.gradient(policy))
    outer = (paths.scores.unsqueeze(-1) * paths.scores.unsqueeze(-2)).flatten(-2)
    assert within(outer, task.fisher_information(policy).flatten())


def test_exact_values_at_the_papers_policy():
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(-0.2, 1.0)
    fisher = task.fisher_information(policy)
    assert fisher[1, 1].item() == pytest.approx(2 * 20)  # 2T / sigma^2
    assert fisher[0, 1].item() == 0.0
    # the gradient by autograd equals a central finite difference of the exact return
    eps = 1e-6
    plus, minus = (
        policies.LinearGaussianPolicy(-0.2 + eps, 1.0),
        policies.LinearGaussianPolicy(-0.2 - eps, 1.0),
    )
    fd = (task.expected_return(plus) - task.expected_return(minus)) / (2 * eps)
    assert task.gradient(policy)[0].item() == pytest.approx(fd.item(), rel=1e-6)


def test_optimum_of_the_bounded_problem():
    task = tasks.LQR()
    policy = policies.BoundedLinearGaussianPolicy.from_gain_std(-0.92, 0.0011)
    assert task.expected_return(policy).item() == pytest.approx(0.3067, abs=2e-3)


def test_fisher_follows_the_parameterisation():
    task = tasks.LQR()
    bounded = policies.BoundedLinearGaussianPolicy.from_gain_std(-0.5, 0.4)
    plain = policies.LinearGaussianPolicy(-0.5, 0.4)
    jac = torch.diag(
        torch.stack(
            [
                torch.autograd.grad(bounded.gain, bounded.k1)[0],
                torch.autograd.grad(bounded.std, bounded.k2)[0],
            ]
        )
    )
    torch.testing.assert_close(
        task.fisher_information(bounded), jac @ task.fisher_information(plain) @ jac
    )


def test_rollout_shapes_and_batches():
    task, policy = tasks.LQR(horizon=5), policies.LinearGaussianPolicy(-0.2, 1.0)
    paths = tasks.rollout(
        task, policy, 7, generator=torch.Generator().manual_seed(0), batch_shape=(3,)
    )
    assert paths.states.shape == (3, 7, 5, 1) and paths.actions.shape == (3, 7, 5, 1)
    assert paths.rewards.shape == (3, 7, 5) and paths.returns.shape == (3, 7)
    assert paths.step_scores.shape == (3, 7, 5, 2) and paths.scores.shape == (3, 7, 2)
    assert paths.first(4).returns.shape == (3, 4)
    torch.testing.assert_close(paths.states[..., 1:, :], paths.next_states[..., :-1, :])
    again = tasks.rollout(
        task, policy, 7, generator=torch.Generator().manual_seed(0), batch_shape=(3,)
    )
    torch.testing.assert_close(again.returns, paths.returns)
    with pytest.raises(ValueError, match="num_paths"):
        tasks.rollout(task, policy, 0)


def test_maximum_likelihood_model_recovers_the_dynamics():
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(-0.2, 1.0)
    paths = tasks.rollout(
        task, policy, 2000, generator=torch.Generator().manual_seed(0), batch_shape=(2,)
    )
    fitted = tasks.fit_lqr(paths)
    assert fitted.state_coef.shape == (2,)
    torch.testing.assert_close(fitted.state_coef, torch.ones(2, dtype=F64), atol=0.01, rtol=0)
    torch.testing.assert_close(fitted.action_coef, torch.ones(2, dtype=F64), atol=0.01, rtol=0)
    torch.testing.assert_close(
        fitted.noise_variance, torch.full((2,), 0.01, dtype=F64), rtol=0.05, atol=0
    )
    model_fisher = fitted.fisher_information(policy)
    torch.testing.assert_close(
        model_fisher, task.fisher_information(policy).expand(2, 2, 2), rtol=0.05, atol=0.5
    )


def test_a_batch_of_systems_rolls_out_one_system_per_batch_entry():
    """Coefficients with a batch shape (e.g. fitted models) simulate one system per entry: the
    Monte Carlo returns of each entry agree with that system's exact expected cost."""
    task = tasks.LQR(state_coef=torch.tensor([1.0, 0.5], dtype=F64), horizon=10)
    policy = policies.LinearGaussianPolicy(-0.2, 0.5)
    paths = tasks.rollout(task, policy, 40_000, generator=torch.Generator().manual_seed(3))
    assert task.batch_shape == (2,) and paths.returns.shape == (2, 40_000)
    exact = task.expected_return(policy).detach()
    assert exact.shape == (2,) and exact[0] > 1.5 * exact[1]  # the two systems differ
    assert within(paths.returns.mT, exact, sigmas=4.0)


def test_coefficients_are_float64_tensors_and_validated_when_assigned():
    task = tasks.LQR(initial_mean=torch.tensor(0.3, dtype=torch.float32), horizon=20.0)
    assert task.initial_mean.dtype == F64 and task.horizon == 20 and isinstance(task.horizon, int)
    task.noise_variance = 0.02
    assert task.noise_variance.dtype == F64 and task.noise_variance.item() == 0.02
    with pytest.raises(InputDataError, match="`action_cost`"):
        task.action_cost = -1.0


def test_a_coefficient_whose_batch_does_not_broadcast_is_rejected_before_it_is_set():
    task = tasks.LQR(state_coef=torch.tensor([1.0, 0.5], dtype=F64))
    with pytest.raises(InputDataError, match="`offset`"):
        task.offset = torch.zeros(3, dtype=F64)
    assert task.offset.shape == () and task.batch_shape == (2,)
    task.offset = torch.zeros(2, dtype=F64)
    assert task.batch_shape == (2,)
    task.state_coef = 1.0
    task.offset = 0.0
    assert task.batch_shape == ()
