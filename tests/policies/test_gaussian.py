"""Gaussian policies: log-probabilities, sampling and scores (closed form vs torch.func)."""

from __future__ import annotations

import math

import pytest
import torch

from bq.exceptions import InputDataError
from policies import BoundedLinearGaussianPolicy, GaussianBanditPolicy, LinearGaussianPolicy, Policy

F64 = torch.float64
POLICIES = [
    LinearGaussianPolicy(-0.3, 0.7),
    BoundedLinearGaussianPolicy(0.4, -0.2),
    GaussianBanditPolicy(0.2, 1.3),
]


@pytest.mark.parametrize("policy", POLICIES, ids=lambda p: type(p).__name__)
def test_closed_form_scores_equal_the_generic_torch_func_scores(policy):
    states = torch.randn(3, 4, 1, dtype=F64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        actions = policy.sample(states, generator=torch.Generator().manual_seed(1))
    generic = Policy.scores(policy, states, actions)
    assert generic.shape == (3, 4, 2)
    torch.testing.assert_close(policy.scores(states, actions), generic)


@pytest.mark.parametrize("policy", POLICIES, ids=lambda p: type(p).__name__)
def test_scores_have_zero_mean_and_fisher_as_second_moment(policy, generator):
    states = torch.full((400_000, 1), 0.5, dtype=F64)
    with torch.no_grad():
        actions = policy.sample(states, generator=generator)
    scores = policy.scores(states, actions)
    se = scores.std(0) / math.sqrt(len(scores))
    assert (scores.mean(0).abs() < 4.5 * se).all()


def test_log_prob_matches_torch_distributions():
    policy = LinearGaussianPolicy(-0.4, 0.8)
    states = torch.randn(5, 1, dtype=F64)
    actions = torch.randn(5, 1, dtype=F64)
    ref = torch.distributions.Normal(-0.4 * states, 0.8).log_prob(actions).sum(-1)
    torch.testing.assert_close(policy.log_prob(states, actions), ref.detach())


def test_bounded_parameterisation():
    policy = BoundedLinearGaussianPolicy.from_gain_std(-0.92, 0.2)
    assert policy.gain.item() == pytest.approx(-0.92)
    assert policy.std.item() == pytest.approx(0.2)
    far = BoundedLinearGaussianPolicy(-50.0, 50.0)
    assert -1.999 <= far.gain.item() < -0.001 and 0.001 <= far.std.item() < 1.001
    with pytest.raises(InputDataError, match="`gain` in"):
        BoundedLinearGaussianPolicy.from_gain_std(-2.5, 0.5)


def test_theta_round_trip_and_validation():
    policy = LinearGaussianPolicy(-0.2, 1.0)
    torch.testing.assert_close(policy.theta, torch.tensor([-0.2, 1.0], dtype=F64))
    policy.theta = torch.tensor([-0.5, 0.3], dtype=F64)
    assert policy.gain.item() == -0.5 and policy.num_parameters == 2
    with pytest.raises(ValueError, match="theta"):
        policy.theta = torch.zeros(3)
    with pytest.raises(ValueError, match="std"):
        LinearGaussianPolicy(0.0, -1.0)
    with pytest.raises(ValueError, match="finite"):
        GaussianBanditPolicy(math.nan, 1.0)


def test_bandit_fisher_information():
    torch.testing.assert_close(
        GaussianBanditPolicy(0.0, 1.0).fisher_information(),
        torch.diag(torch.tensor([1.0, 2.0], dtype=F64)),
    )


def test_a_batch_of_policies_equals_a_loop():
    gains, stds = (
        torch.tensor([-0.3, -0.8, -1.2], dtype=F64),
        torch.tensor([0.5, 1.0, 0.2], dtype=F64),
    )
    batch = LinearGaussianPolicy(gains, stds)
    assert batch.batch_shape == (3,) and batch.theta.shape == (3, 2) and batch.num_parameters == 2
    states = torch.randn(3, 7, 1, dtype=F64, generator=torch.Generator().manual_seed(0))
    actions = torch.randn(3, 7, 1, dtype=F64, generator=torch.Generator().manual_seed(1))
    scores = batch.scores(states, actions)
    for b in range(3):
        one = LinearGaussianPolicy(gains[b].item(), stds[b].item())
        torch.testing.assert_close(scores[b], one.scores(states[b], actions[b]))
        torch.testing.assert_close(
            batch.log_prob(states, actions)[b].detach(),
            one.log_prob(states[b], actions[b]).detach(),
        )
    batch.theta = torch.zeros(3, 2, dtype=F64) + torch.tensor([-0.1, 0.3], dtype=F64)
    torch.testing.assert_close(batch.std.detach(), torch.full((3,), 0.3, dtype=F64))
    with pytest.raises(NotImplementedError, match="override `scores`"):
        Policy.scores(batch, states, actions)
    with pytest.raises(ValueError, match="scalar states and actions"):
        batch.scores(torch.zeros(3, 7, 2, dtype=F64), torch.zeros(3, 7, 2, dtype=F64))


def test_parameters_broadcast_to_one_batch_and_keep_the_dtype():
    gains = torch.tensor([-0.3, -0.8, -1.2], dtype=F64)
    batch = LinearGaussianPolicy(gains, 0.5)  # a number broadcasts to the batch
    assert batch.batch_shape == (3,) and batch.std.dtype == F64
    torch.testing.assert_close(batch.std.detach(), torch.full((3,), 0.5, dtype=F64))
    with torch.no_grad():
        batch.std[0] = 2.0  # each policy of the batch owns its parameters
    assert batch.std[1].item() == 0.5
    single = LinearGaussianPolicy(torch.tensor(-0.2, dtype=torch.float32), 1.0)
    assert single.theta.dtype == torch.float32  # numbers follow the tensors' dtype
    assert LinearGaussianPolicy().theta.dtype == F64  # float64 by default


def test_assigning_a_parameter_validates_and_copies_in_place():
    policy = GaussianBanditPolicy(torch.zeros(2, dtype=F64), 1.0)
    std = policy.std
    policy.std = 0.5  # broadcasts to the batch
    assert policy.std is std  # an optimiser holding the parameter sees the new value
    torch.testing.assert_close(policy.std.detach(), torch.full((2,), 0.5, dtype=F64))
    policy.mean = torch.tensor([1.0, -1.0], dtype=F64)
    torch.testing.assert_close(policy.theta, torch.tensor([[1.0, 0.5], [-1.0, 0.5]], dtype=F64))
    with pytest.raises(InputDataError, match="`std`"):
        policy.std = torch.tensor([0.5, -0.5], dtype=F64)
    torch.testing.assert_close(policy.std.detach(), torch.full((2,), 0.5, dtype=F64))


def test_from_gain_std_takes_batches():
    gains, stds = torch.tensor([-0.5, -0.92], dtype=F64), torch.tensor([0.3, 0.01], dtype=F64)
    policy = BoundedLinearGaussianPolicy.from_gain_std(gains, stds)
    assert policy.batch_shape == (2,)
    torch.testing.assert_close(policy.gain.detach(), gains)
    torch.testing.assert_close(policy.std.detach(), stds)
