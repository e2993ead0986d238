"""Episode samplers: each episode a function of its seed, the same paths from every sampler."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import tasks
from bq.exceptions import InputDataError, UnsupportedError
from policies import LinearGaussianPolicy, Policy
from policies.mlp import CategoricalMLPPolicy, GaussianMLPPolicy
from tasks.episodes import SEED_BOUND, collate_episodes
from tests.tasks._paths import assert_same_paths


def _policy(task: tasks.GymTask, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    if task.discrete_actions:
        return CategoricalMLPPolicy(
            task.observation_dim, task.num_actions, hidden_sizes=(8,), generator=generator
        )
    return GaussianMLPPolicy(
        task.observation_dim, task.action_dim, hidden_sizes=(8,), generator=generator
    )


@pytest.fixture(scope="module")
def cartpole():
    return tasks.GymTask("CartPole-v1", check=False)


@pytest.fixture(scope="module")
def pendulum():
    # a short horizon: every episode is cut there (Pendulum has no terminal state)
    return tasks.GymTask("Pendulum-v1", horizon=15, check=False)


# --- episode seeds -------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**40),
    update=st.integers(0, 10**6),
    start=st.integers(0, 50),
    count=st.integers(0, 8),
)
def test_an_episode_seed_depends_on_its_index_only_not_on_the_others_asked_with_it(
    seed, update, start, count
):
    seeds = tasks.episode_seeds(seed, update, count, start=start)
    assert len(seeds) == count
    assert all(0 <= s < SEED_BOUND for s in seeds)
    for i, s in enumerate(seeds):
        assert tasks.episode_seeds(seed, update, 1, start=start + i) == [s]


def test_episode_seeds_differ_across_updates_indices_streams_and_run_seeds():
    pool = (
        tasks.episode_seeds(0, 0, 50)
        + tasks.episode_seeds(0, 1, 50)
        + tasks.episode_seeds(1, 0, 50)
        + tasks.episode_seeds(0, 0, 50, stream="evaluation")
    )
    assert len(set(pool)) == len(pool)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seed": -1, "update": 0, "count": 1}, "seed"),
        ({"seed": 0, "update": 1.5, "count": 1}, "update"),
        ({"seed": 0, "update": 0, "count": -2}, "count"),
        ({"seed": 0, "update": 0, "count": 1, "start": "0"}, "start"),
        ({"seed": 0, "update": 0, "count": 1, "stream": "test"}, "stream"),
    ],
)
def test_episode_seeds_reject_bad_arguments(kwargs, match):
    with pytest.raises(InputDataError, match=match):
        tasks.episode_seeds(**kwargs)


# --- one episode ---------------------------------------------------------------------------------
def test_an_episode_replays_from_its_seed_alone(cartpole):
    policy = _policy(cartpole)
    seed = tasks.episode_seeds(0, 0, 1)[0]
    episode = tasks.run_episode(cartpole, cartpole.make_env(), policy, seed)
    t = episode["rewards"].shape[0]
    assert episode["visited"].shape == (t + 1, 4) and episode["actions"].shape == (t, 1)
    assert episode["step_scores"].shape == (t, policy.num_parameters)
    # CartPole pays 1 per step, and the episode ends where the env says so
    assert torch.equal(episode["rewards"], torch.ones(t, dtype=torch.float64))
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=seed)
    assert np.array_equal(obs, episode["visited"][0].numpy().astype(np.float32))
    ended = False
    for a in episode["actions"][:, 0].long().tolist():
        obs, _, terminated, truncated, _ = env.step(a)
        ended = terminated or truncated
    assert ended
    assert np.array_equal(obs, episode["visited"][-1].numpy().astype(np.float32))
    # the scores are the policy's on the episode's own steps; a second run is the same episode
    assert torch.equal(
        episode["step_scores"], policy.scores(episode["visited"][:-1], episode["actions"])
    )
    again = tasks.run_episode(cartpole, cartpole.make_env(), policy, seed)
    assert all(torch.equal(episode[k], again[k]) for k in episode)


def test_an_episode_stops_at_the_tasks_horizon(pendulum):
    episode = tasks.run_episode(pendulum, pendulum.make_env(), _policy(pendulum), 7)
    assert episode["rewards"].shape == (15,) and episode["visited"].shape == (16, 3)


def test_collated_episodes_are_padded_with_the_last_state_and_a_mask(cartpole):
    policy = _policy(cartpole)
    env = cartpole.make_env()
    episodes = [tasks.run_episode(cartpole, env, policy, s) for s in tasks.episode_seeds(0, 0, 4)]
    paths = collate_episodes(episodes, (2, 2))
    lengths = [e["rewards"].shape[0] for e in episodes]
    assert paths.rewards.shape == (2, 2, max(lengths))
    assert paths.lengths.flatten().tolist() == lengths
    for i, e in enumerate(episodes):
        b, m, t = i // 2, i % 2, lengths[i]
        assert torch.equal(paths.visited[b, m, : t + 1], e["visited"])
        assert (paths.visited[b, m, t + 1 :] == e["visited"][-1]).all()
        assert (paths.step_scores[b, m, t:] == 0).all() and (paths.rewards[b, m, t:] == 0).all()
    with pytest.raises(InputDataError, match="Expected 3 episodes"):
        collate_episodes(episodes, (3,))


# --- the samplers agree --------------------------------------------------------------------------
@pytest.mark.parametrize("num_envs", [1, 3, 8])
def test_the_vector_env_sampler_gives_the_in_process_paths_bit_for_bit(cartpole, num_envs):
    policy = _policy(cartpole)
    theta = torch.stack([policy.theta, 1.5 * policy.theta])
    seeds = [tasks.episode_seeds(0, 2, 3, start=3 * r) for r in range(2)]
    with tasks.samplers.InProcessSampler(cartpole, policy) as sampler:
        reference = sampler.sample(theta, seeds)
    # 8 sub-environments for 6 episodes: two idle from the start
    with tasks.samplers.VectorEnvSampler(cartpole, policy, num_envs) as sampler:
        assert_same_paths(sampler.sample(theta, seeds), reference)
        # the environments stay alive between calls
        assert_same_paths(sampler.sample(theta, seeds), reference)
    assert reference.rewards.shape[:2] == (2, 3)


def test_box_actions_are_clipped_in_the_env_and_recorded_unclipped(pendulum):
    policy = GaussianMLPPolicy(3, 1, hidden_sizes=(8,), log_std=1.5)
    seeds = tasks.episode_seeds(3, 0, 4)
    with tasks.samplers.InProcessSampler(pendulum, policy) as sampler:
        reference = sampler.sample(policy.theta, seeds)
    with tasks.samplers.VectorEnvSampler(pendulum, policy, 2) as sampler:
        assert_same_paths(sampler.sample(policy.theta, seeds), reference)
    assert reference.actions.abs().max() > 2.0  # beyond Pendulum's bound of 2
    assert reference.mask.all()


def test_the_sampler_copies_the_policy_and_leaves_it_alone(cartpole):
    policy = _policy(cartpole)
    before = policy.theta.clone()
    with tasks.samplers.InProcessSampler(cartpole, policy) as sampler:
        sampler.sample(torch.zeros_like(before), tasks.episode_seeds(0, 0, 2))
    assert torch.equal(policy.theta, before)


def test_without_scores_the_paths_carry_none(cartpole):
    policy = _policy(cartpole)
    with tasks.samplers.InProcessSampler(cartpole, policy) as sampler:
        paths = sampler.sample(policy.theta, tasks.episode_seeds(0, 0, 2), scores=False)
    assert paths.step_scores.shape[-1] == 0


# --- bad input -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("theta", "seeds", "match"),
    [
        (torch.zeros(5), [1, 2], "theta"),
        (torch.zeros(2, 3, 4), [1], "theta"),
        ("x", [1], "theta"),
        (None, [], "seeds"),
        (None, [[1, 2]], "seeds"),
        (None, [-1], "seeds"),
        (None, [2**63], "seeds"),
        (None, [1.5], "seeds"),
        (None, [3.0], "integers"),
        (None, torch.tensor([3.0]), "integers"),
        ("nan", [1], "finite"),
        ("rows", [[1], [2], [3]], "one row of `seeds` per row"),
    ],
)
def test_sample_rejects_bad_parameters_and_seeds(cartpole, theta, seeds, match):
    policy = _policy(cartpole)
    if theta is None:
        theta = policy.theta
    elif theta == "nan":
        theta = torch.full_like(policy.theta, float("nan"))
    elif theta == "rows":
        theta = policy.theta.expand(2, -1)
    with (
        tasks.samplers.InProcessSampler(cartpole, policy) as sampler,
        pytest.raises(InputDataError, match=match),
    ):
        sampler.sample(theta, seeds)


def test_samplers_reject_other_tasks_policies_and_use_after_close(cartpole):
    policy = _policy(cartpole)
    with pytest.raises(UnsupportedError, match=r"tasks\.GymTask"):
        tasks.samplers.InProcessSampler(tasks.LQR(), policy)
    with pytest.raises(UnsupportedError, match=r"policies\.Policy"):
        tasks.samplers.InProcessSampler(cartpole, object())
    batch = LinearGaussianPolicy(gain=torch.zeros(3), std=torch.ones(3))
    with pytest.raises(UnsupportedError, match="batch of policies"):
        tasks.samplers.InProcessSampler(cartpole, batch)
    with pytest.raises(InputDataError, match="num_envs"):
        tasks.samplers.VectorEnvSampler(cartpole, policy, 0)
    sampler = tasks.samplers.InProcessSampler(cartpole, policy)
    sampler.close()
    sampler.close()
    with pytest.raises(InputDataError, match="closed"):
        sampler.sample(policy.theta, [1])
    with pytest.raises(InputDataError, match="scores"):
        tasks.samplers.InProcessSampler(cartpole, policy).sample(policy.theta, [1], scores=1)


def test_a_policy_with_the_wrong_actions_is_named(cartpole):
    policy = CategoricalMLPPolicy(4, 3, hidden_sizes=(4,))  # CartPole has 2 actions
    with (
        tasks.samplers.InProcessSampler(cartpole, policy) as sampler,
        pytest.raises(InputDataError, match="Discrete"),
    ):
        sampler.sample(policy.theta, tasks.episode_seeds(0, 0, 3))


@pytest.mark.parametrize("task_name", ["cartpole", "pendulum"])
def test_episodes_stepped_together_are_the_episodes_run_alone(task_name, request):
    task = request.getfixturevalue(task_name)
    policy = _perturbed_policy(task)
    seeds = tasks.episode_seeds(3, 1, 6)
    envs = [task.make_env() for _ in seeds]
    together = tasks.run_episodes(task, envs, policy, seeds)
    env = task.make_env()
    for seed, episode in zip(seeds, together, strict=True):
        alone = tasks.run_episode(task, env, policy, seed)
        assert all(torch.equal(episode[k], alone[k]) for k in alone)
    with pytest.raises(InputDataError, match="an environment per episode: 6, got 2"):
        tasks.run_episodes(task, envs[:2], policy, seeds)


class _OneRowAtATime(GaussianMLPPolicy):
    """A policy with the interface's own ``sample_each``: one ``sample`` per row."""

    sample_each = Policy.sample_each


def test_a_policy_without_its_own_sample_each_steps_together_too(pendulum):
    policy = _OneRowAtATime(3, 1, hidden_sizes=(4,), generator=torch.Generator().manual_seed(2))
    seeds = tasks.episode_seeds(0, 0, 3)
    together = tasks.run_episodes(pendulum, [pendulum.make_env() for _ in seeds], policy, seeds)
    for seed, episode in zip(seeds, together, strict=True):
        alone = tasks.run_episode(pendulum, pendulum.make_env(), policy, seed)
        assert all(torch.equal(episode[k], alone[k]) for k in alone)


def _perturbed_policy(task):
    """An MLP policy far from its initial near-uniform output: long, varied episodes."""
    policy = _policy(task)
    theta = policy.theta
    policy.theta = theta + 0.7 * torch.randn(
        theta.shape, generator=torch.Generator().manual_seed(5)
    )
    return policy
