"""MLP policies: scores against autograd, sampling against the probabilities, initialisation."""

from __future__ import annotations

import copy
import itertools
import math
import pickle

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bq.exceptions import InputDataError
from policies import CategoricalMLPPolicy, GaussianMLPPolicy, Policy
from policies.mlp import ACTIVATIONS

F64 = torch.float64
TOLERANCE = {torch.float64: 1e-12, torch.float32: 1e-5}


def _seed(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _categorical(dtype=F64, **kwargs):
    return CategoricalMLPPolicy(
        4, 3, hidden_sizes=(8, 6), dtype=dtype, generator=_seed(0), **kwargs
    )


def _gaussian(dtype=F64, **kwargs):
    return GaussianMLPPolicy(
        4, 2, hidden_sizes=(8, 6), log_std=[-0.3, 0.2], dtype=dtype, generator=_seed(0), **kwargs
    )


def _perturbed(policy, scale=0.5, seed=7):
    """The policy with every parameter moved by ``scale`` standard normals (a generic policy:
    the initial output layer is nearly zero)."""
    theta = policy.theta
    policy.theta = theta + scale * torch.randn(theta.shape, generator=_seed(seed)).to(theta.dtype)
    return policy


MAKERS = [
    pytest.param(_categorical, id="categorical"),
    pytest.param(_gaussian, id="gaussian"),
]


def _data(policy, shape=(5, 7), seed=1):
    states = torch.randn(*shape, policy.observation_dim, generator=_seed(seed)).to(policy.dtype)
    return states, policy.sample(states, _seed(seed + 1))


def _autograd(policy, log_likelihood: torch.Tensor) -> torch.Tensor:
    grads = torch.autograd.grad(log_likelihood, list(policy.parameters()))
    return torch.cat([g.reshape(-1) for g in grads])


@pytest.mark.parametrize("make", MAKERS)
def test_path_scores_equal_autograd_of_the_masked_path_log_likelihood(make, dtype):
    policy = _perturbed(make(dtype))
    states, actions = _data(policy, (6, 9))
    mask = torch.rand(6, 9, generator=_seed(3)) < 0.7
    mask[0] = False  # a path with no step
    mask[1] = True  # a path that ran to the end
    padded = states.clone()
    padded[~mask] = math.nan  # what is not a step is never read
    scores = policy.path_scores(padded, actions, mask)
    assert scores.shape == (6, policy.num_parameters) and scores.dtype == dtype
    tol = TOLERANCE[dtype]
    for m in range(6):
        steps = mask[m]
        log_lik = policy.log_prob(states[m][steps], actions[m][steps]).sum()
        expected = _autograd(policy, log_lik) if steps.any() else torch.zeros_like(scores[m])
        torch.testing.assert_close(scores[m], expected, rtol=tol, atol=tol)
    # an all-true mask is the default; 0/1 masks are read as booleans
    torch.testing.assert_close(
        policy.path_scores(states, actions), policy.path_scores(states, actions, mask | True)
    )
    torch.testing.assert_close(policy.path_scores(states, actions, mask.to(dtype)), scores)


@pytest.mark.parametrize("make", MAKERS)
def test_step_scores_equal_autograd_of_each_step(make, dtype):
    policy = _perturbed(make(dtype))
    states, actions = _data(policy, (4, 5))
    scores = policy.scores(states, actions)
    assert scores.shape == (4, 5, policy.num_parameters) and scores.dtype == dtype
    tol = TOLERANCE[dtype]
    for m, t in [(0, 0), (1, 3), (3, 4), (2, 2)]:
        expected = _autograd(policy, policy.log_prob(states[m, t], actions[m, t]))
        torch.testing.assert_close(scores[m, t], expected, rtol=tol, atol=tol)
    # the generic torch.func scores of the interface agree; so do the path sums
    torch.testing.assert_close(Policy.scores(policy, states, actions), scores)
    torch.testing.assert_close(
        policy.path_scores(states, actions), scores.sum(-2), rtol=10 * tol, atol=10 * tol
    )


@pytest.mark.parametrize("make", MAKERS)
def test_batch_shapes(make):
    policy = _perturbed(make())
    states, actions = _data(policy, (2, 3, 4))  # B x M x T
    n = policy.num_parameters
    width = 1 if isinstance(policy, CategoricalMLPPolicy) else policy.action_dim
    assert actions.shape == (2, 3, 4, width)
    assert policy.log_prob(states, actions).shape == (2, 3, 4)
    assert policy.scores(states, actions).shape == (2, 3, 4, n)
    mask = torch.rand(2, 3, 4, generator=_seed(5)) < 0.6
    batched = policy.path_scores(states, actions, mask)
    assert batched.shape == (2, 3, n)
    for b in range(2):
        torch.testing.assert_close(
            batched[b], policy.path_scores(states[b], actions[b], mask[b]), rtol=0, atol=0
        )
    # leading dimensions broadcast: one state for many actions
    one_state = states[0, 0, :1]
    assert policy.log_prob(one_state, actions[0, 0]).shape == (4,)
    # float32 observations (as environments give them) go in a float64 policy
    torch.testing.assert_close(
        policy.log_prob(states.float(), actions), policy.log_prob(states.float().double(), actions)
    )


def test_categorical_log_prob_and_probabilities_match_torch_distributions():
    policy = _perturbed(_categorical())
    states, actions = _data(policy)
    logits = policy.logits(states)
    torch.testing.assert_close(logits.exp().sum(-1), torch.ones(5, 7, dtype=F64))
    torch.testing.assert_close(policy.probs(states), logits.exp())
    reference = torch.distributions.Categorical(logits=logits).log_prob(actions[..., 0])
    torch.testing.assert_close(policy.log_prob(states, actions), reference)
    # integer tensors of indices are the same actions
    torch.testing.assert_close(policy.log_prob(states, actions.long()), reference)
    torch.testing.assert_close(
        policy.scores(states, actions.long()), policy.scores(states, actions)
    )


def test_categorical_scores_have_zero_mean_exactly():
    policy = _perturbed(_categorical())
    states = torch.randn(5, 4, generator=_seed(2), dtype=F64)
    probs = policy.probs(states).detach()
    mean = sum(
        probs[:, [a]] * policy.scores(states, torch.full((5, 1), float(a), dtype=F64))
        for a in range(3)
    )
    torch.testing.assert_close(mean, torch.zeros_like(mean), rtol=0, atol=1e-12)


def test_categorical_sampling_frequencies_match_the_probabilities():
    policy = _perturbed(_categorical())
    states = torch.randn(4, 1, 4, generator=_seed(2), dtype=F64)
    n = 40_000
    draws = policy.sample(states.expand(4, n, 4), _seed(11))
    assert draws.dtype == F64 and ((draws == 0) | (draws == 1) | (draws == 2)).all()
    freq = torch.stack([(draws[..., 0] == a).double().mean(-1) for a in range(3)], -1)
    probs = policy.probs(states[:, 0]).detach()
    assert probs.min() > 0.04 and (probs.max(-1).values - probs.min(-1).values).min() > 0.1
    se = (probs * (1 - probs) / n).sqrt()
    assert ((freq - probs).abs() < 5 * se).all()
    # a seed fixes the draws
    again = policy.sample(states.expand(4, n, 4), _seed(11))
    assert torch.equal(draws, again)
    assert not torch.equal(draws, policy.sample(states.expand(4, n, 4), _seed(12)))


def test_gaussian_log_prob_matches_torch_distributions_normal():
    policy = _perturbed(_gaussian())
    states, actions = _data(policy)
    mean = policy.mean(states)
    reference = torch.distributions.Normal(mean, policy.std).log_prob(actions).sum(-1)
    torch.testing.assert_close(policy.log_prob(states, actions), reference)


def test_gaussian_sampling_moments_and_zero_mean_scores():
    policy = _perturbed(_gaussian())
    state = torch.randn(1, 4, generator=_seed(2), dtype=F64)
    n = 100_000
    states = state.expand(n, 4)
    draws = policy.sample(states, _seed(11))
    assert draws.shape == (n, 2) and not draws.requires_grad
    mean, std = policy.mean(state)[0].detach(), policy.std.detach()
    assert ((draws.mean(0) - mean).abs() < 5 * std / math.sqrt(n)).all()
    # the sample std's standard error is about std / sqrt(2 n)
    assert ((draws.std(0) - std).abs() < 5 * std / math.sqrt(2 * n)).all()
    scores = policy.scores(states, draws)
    se = scores.std(0) / math.sqrt(n)
    assert (scores.mean(0).abs() < 5 * se).all()
    assert torch.equal(draws, policy.sample(states, _seed(11)))


@pytest.mark.parametrize("make", MAKERS)
def test_theta_round_trip_and_parameter_count(make):
    policy = make()
    sizes = (4, 8, 6, 3 if isinstance(policy, CategoricalMLPPolicy) else 2)
    expected = sum(i * o + o for i, o in itertools.pairwise(sizes))
    if isinstance(policy, GaussianMLPPolicy):
        expected += 2  # log_std
    assert policy.num_parameters == expected == sum(p.numel() for p in policy.parameters())
    theta = torch.randn(expected, generator=_seed(4), dtype=F64)
    policy.theta = theta
    assert torch.equal(policy.theta, theta)
    # a fresh policy given the same theta is the same policy
    other = make()
    other.theta = policy.theta
    states, actions = _data(policy)
    torch.testing.assert_close(
        other.log_prob(states, actions), policy.log_prob(states, actions), rtol=0, atol=0
    )
    # the order of theta is that of parameters(), the order of the scores
    offset = 0
    for p in policy.parameters():
        assert torch.equal(p.detach().reshape(-1), theta[offset : offset + p.numel()])
        offset += p.numel()
    restored = pickle.loads(pickle.dumps(policy))
    assert torch.equal(restored.theta, theta)
    assert torch.equal(copy.deepcopy(policy).theta, theta)


@pytest.mark.parametrize("make", MAKERS)
def test_initialisation_is_seeded_orthogonal_and_small_at_the_output(make):
    before = torch.random.get_rng_state()
    policy = make()
    assert torch.equal(torch.random.get_rng_state(), before)  # no draw from the global generator
    assert torch.equal(make().theta, policy.theta)
    kind = type(policy)
    width = 3 if kind is CategoricalMLPPolicy else 2
    other_seed = kind(4, width, hidden_sizes=(8, 6), generator=_seed(1))
    assert other_seed.theta.shape == policy.theta.shape
    assert not torch.isclose(other_seed.layers[0].weight, policy.layers[0].weight).any()
    gains = [math.sqrt(2), math.sqrt(2), 0.01]
    for layer, gain in zip(policy.layers, gains, strict=True):
        w = layer.weight.detach()
        small = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        torch.testing.assert_close(small, gain**2 * torch.eye(small.shape[0], dtype=F64))
        assert (layer.bias == 0).all()
    # the output is nearly zero: |f(x)| <= 0.01 |h| <= 0.01 sqrt(6) with tanh features
    states, _ = _data(policy, (50,))
    output = policy._net(states).detach()
    assert output.abs().max() <= 0.01 * math.sqrt(6) + 1e-12
    # float32 is the float64 policy rounded
    single = make(torch.float32)
    assert single.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in single.parameters())
    assert torch.equal(single.theta, policy.theta.float())


def test_hidden_sizes_and_activations():
    linear = CategoricalMLPPolicy(3, 2, hidden_sizes=(), generator=_seed(0))
    assert linear.num_parameters == 3 * 2 + 2
    states = torch.randn(5, 3, generator=_seed(1), dtype=F64)
    torch.testing.assert_close(
        linear.logits(states), torch.log_softmax(linear.layers[0](states), -1)
    )
    relu = GaussianMLPPolicy(3, 1, hidden_sizes=[16], activation="relu", generator=_seed(0))
    hidden = torch.relu(relu.layers[0](states))
    torch.testing.assert_close(relu.mean(states), relu.layers[1](hidden))
    for activation in ("elu", "gelu", "silu"):
        policy = _perturbed(CategoricalMLPPolicy(3, 2, (4,), activation, generator=_seed(0)))
        s, a = _data(policy, (2, 3))
        expected = _autograd(policy, policy.log_prob(s[1], a[1]).sum())
        torch.testing.assert_close(policy.path_scores(s, a)[1], expected, rtol=1e-12, atol=1e-12)


# --- several episodes' draws at once -------------------------------------------------------------
@settings(max_examples=80, deadline=None)
@given(
    rows=st.integers(1, 40),
    width=st.integers(1, 70),
    depth=st.integers(0, 2),
    gaussian=st.booleans(),
    activation=st.sampled_from(sorted(ACTIVATIONS)),
    seed=st.integers(0, 2**16),
)
def test_each_rows_draw_is_the_draw_of_that_row_alone(
    rows, width, depth, gaussian, activation, seed
):
    hidden = (width,) * depth
    kind = GaussianMLPPolicy if gaussian else CategoricalMLPPolicy
    built = kind(5, 3, hidden_sizes=hidden, activation=activation, generator=_seed(seed))
    policy = _perturbed(built, seed=seed + 1)
    states = 2 * torch.randn(rows, 5, generator=_seed(seed + 2), dtype=F64)
    together = policy.sample_each(states, [_seed(seed + 3 + i) for i in range(rows)])
    for i in range(rows):  # bit for bit: the network's rows do not see each other
        alone = policy.sample(states[i : i + 1], _seed(seed + 3 + i))
        assert torch.equal(together[i : i + 1], alone)
    output = policy._net_rows(states)  # the same network as the one differentiated
    torch.testing.assert_close(output, policy._net(states), rtol=1e-12, atol=1e-12)


def test_sample_each_names_what_it_expected():
    policy = _categorical()
    with pytest.raises(InputDataError, match="K generators"):
        policy.sample_each(torch.zeros(3, 4, dtype=F64), [_seed(0)])
    with pytest.raises(InputDataError, match="K generators"):
        Policy.sample_each(policy, torch.zeros(3, 4, dtype=F64), [_seed(0)])
    states = torch.randn(4, 4, generator=_seed(1), dtype=F64)
    generators = [_seed(i) for i in range(4)]
    default = Policy.sample_each(policy, states, generators)  # one sample() per row
    assert torch.equal(default, policy.sample_each(states, [_seed(i) for i in range(4)]))
