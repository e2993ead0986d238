"""tasks.GymTask: gymnasium environments through vector envs, one seeded episode per path."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import tasks
from bq.exceptions import InputDataError, UnsupportedError
from policies.mlp import CategoricalMLPPolicy, GaussianMLPPolicy

F64 = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _policy(task: tasks.GymTask, seed: int = 0, **kwargs):
    if task.discrete_actions:
        return CategoricalMLPPolicy(
            task.observation_dim, task.num_actions, hidden_sizes=(8,), generator=_gen(seed)
        )
    return GaussianMLPPolicy(
        task.observation_dim, task.action_dim, hidden_sizes=(8,), generator=_gen(seed), **kwargs
    )


def _seeds(seed: int, count: int) -> list[int]:
    """The reset seeds a rollout draws first from its generator."""
    return torch.randint(0, 2**31 - 1, (count,), generator=_gen(seed)).tolist()


def _replay(env_id: str, seed: int, actions: np.ndarray, **make_kwargs):
    """Step a fresh single env from ``seed`` with ``actions``: observations, rewards, length."""
    env = gym.make(env_id, **make_kwargs)
    obs, _ = env.reset(seed=seed)
    observations, rewards = [np.asarray(obs, dtype=np.float64).reshape(-1)], []
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(np.asarray(obs, dtype=np.float64).reshape(-1))
        rewards.append(float(reward))
        if terminated or truncated:
            break
    env.close()
    return np.stack(observations), np.array(rewards)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1", "FrozenLake-v1"])
def test_recorded_transitions_are_the_environments_own(env_id):
    """Each path replays exactly in a fresh env reset with its seed: the observations, the
    rewards and the episode's end (the mask) are the environment's, with no autoreset step."""
    task = tasks.GymTask(env_id, horizon=60, vectorization="sync")
    policy = _policy(task)
    m = 6
    paths = tasks.rollout(task, policy, m, generator=_gen(3))
    seeds = _seeds(3, m)
    for i in range(m):
        length = int(paths.lengths[i])
        sent = task.env_action(paths.actions[i, :length])
        obs, rewards = _replay(env_id, seeds[i], sent)
        assert len(rewards) == length  # the episode ended where the mask does (or at 60)
        np.testing.assert_array_equal(paths.visited[i, : length + 1].numpy(), obs)
        np.testing.assert_array_equal(paths.rewards[i, :length].numpy(), rewards)
        assert not paths.mask[i, length:].any() and paths.mask[i, :length].all()
        assert (paths.rewards[i, length:] == 0).all()
        assert (paths.step_scores[i, length:] == 0).all()


def test_rollouts_are_reproducible_from_the_generator():
    task = tasks.GymTask("CartPole-v1")
    policy = _policy(task)
    a = tasks.rollout(task, policy, 8, generator=_gen(1))
    b = tasks.rollout(task, policy, 8, generator=_gen(1))
    c = tasks.rollout(task, policy, 8, generator=_gen(2))
    assert torch.equal(a.visited, b.visited) and torch.equal(a.actions, b.actions)
    assert torch.equal(a.mask, b.mask) and torch.equal(a.step_scores, b.step_scores)
    assert not torch.equal(a.returns, c.returns)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_scores_are_autograd_of_the_masked_log_likelihood(env_id):
    task = tasks.GymTask(env_id, horizon=40)
    policy = _policy(task)
    paths = tasks.rollout(task, policy, 5, generator=_gen(4))
    feats = task.features(paths.observations)
    for i in range(5):
        policy.zero_grad()
        logp = policy.log_prob(feats[i], paths.actions[i])  # T
        (logp * paths.mask[i]).sum().backward()
        expected = torch.cat([p.grad.reshape(-1) for p in policy.parameters()])
        torch.testing.assert_close(paths.scores[i], expected, rtol=1e-12, atol=1e-12)


def test_box_actions_are_clipped_for_the_env_and_recorded_unclipped():
    task = tasks.GymTask("Pendulum-v1", horizon=30, vectorization="sync")
    policy = _policy(task, log_std=1.5)  # std 4.5 against bounds of +-2
    paths = tasks.rollout(task, policy, 4, generator=_gen(5))
    assert (paths.actions.abs() > 2).any()  # the policy's own draws
    sent = task.env_action(paths.actions[0])
    assert np.abs(sent).max() <= 2.0
    _, rewards = _replay("Pendulum-v1", _seeds(5, 4)[0], sent)
    np.testing.assert_array_equal(paths.rewards[0].numpy(), rewards)


def test_discrete_observations_are_kept_and_one_hot_for_the_policy():
    task = tasks.GymTask("FrozenLake-v1")
    assert task.observation_shape == (1,) and task.observation_dim == 16
    policy = _policy(task)
    paths = tasks.rollout(task, policy, 4, generator=_gen(6))
    states = paths.observations
    assert (states == states.round()).all() and (states >= 0).all() and (states < 16).all()
    feats = task.features(states)
    assert feats.shape[-1] == 16 and torch.equal(
        feats.sum(-1), torch.ones(feats.shape[:-1], dtype=F64)
    )


def test_batch_shape_and_paths_api():
    task = tasks.GymTask("CartPole-v1", horizon=20)
    policy = _policy(task)
    paths = tasks.rollout(task, policy, 3, generator=_gen(7), batch_shape=(2,))
    assert paths.scores.shape == (2, 3, policy.num_parameters)
    assert paths.returns.shape == (2, 3) and paths.mask.shape[:2] == (2, 3)
    assert (paths.lengths <= 20).all()
    first = paths.first(2)
    assert first.mask.shape[:2] == (2, 2) and torch.equal(first.returns, paths.returns[:, :2])


def test_a_time_limit_truncates():
    task = tasks.GymTask("CartPole-v1", horizon=5)
    paths = tasks.rollout(task, _policy(task), 4, generator=_gen(8))
    assert paths.rewards.shape[-1] <= 5 and (paths.lengths <= 5).all()


def test_async_vectorization_gives_the_sync_paths():
    sync = tasks.GymTask("CartPole-v1", horizon=15, vectorization="sync")
    asyn = tasks.GymTask("CartPole-v1", horizon=15, vectorization="async")
    policy = _policy(sync)
    a = tasks.rollout(sync, policy, 2, generator=_gen(9))
    b = tasks.rollout(asyn, policy, 2, generator=_gen(9))
    assert torch.equal(a.visited, b.visited) and torch.equal(a.rewards, b.rewards)


def test_an_env_instance_is_copied_per_path():
    env = gym.make("CartPole-v1")
    task = tasks.GymTask(env, horizon=10)
    paths = tasks.rollout(task, _policy(task), 3, generator=_gen(10))
    assert paths.visited.shape[0] == 3


class _DictEnv(gym.Env):
    observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (2,))})
    action_space = gym.spaces.Discrete(2)


class _NoLimitEnv(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float64)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action):
        return np.zeros(2), 1.0, False, False, {}


@pytest.mark.parametrize(
    ("make", "error", "pattern"),
    [
        (lambda: tasks.GymTask("NoSuchEnv-v0"), InputDataError, "env"),
        (lambda: tasks.GymTask(3), UnsupportedError, "env"),
        (lambda: tasks.GymTask(_DictEnv(), check=False), UnsupportedError, "observations"),
        (lambda: tasks.GymTask("CartPole-v1", horizon=0), InputDataError, "horizon"),
        (lambda: tasks.GymTask("CartPole-v1", horizon=2.5), InputDataError, "horizon"),
        (lambda: tasks.GymTask("CartPole-v1", vectorization="x"), InputDataError, "vectorization"),
        (lambda: tasks.GymTask(_NoLimitEnv()), InputDataError, "horizon"),
        (lambda: tasks.GymTask(gym.make("CartPole-v1"), foo=1), InputDataError, "make_kwargs"),
    ],
    ids=[
        "unknown-id",
        "not-an-env",
        "dict-space",
        "horizon-0",
        "horizon-float",
        "vectorization",
        "no-time-limit",
        "kwargs-with-env",
    ],
)
def test_bad_environments_are_refused(make, error, pattern):
    with pytest.raises(error, match=pattern):
        make()


def test_rollout_arguments_are_checked():
    task = tasks.GymTask("CartPole-v1", horizon=5)
    policy = _policy(task)
    with pytest.raises(InputDataError, match="num_paths"):
        tasks.rollout(task, policy, 0, generator=_gen(0))
    with pytest.raises(UnsupportedError, match="policy"):
        tasks.rollout(task, object(), 2, generator=_gen(0))
    wrong = CategoricalMLPPolicy(4, 3, hidden_sizes=(4,), generator=_gen(0))  # 3 actions
    with pytest.raises(InputDataError, match="num_actions=2"):
        for seed in range(20):  # until a draw of the third action
            tasks.rollout(task, wrong, 8, generator=_gen(seed))


def test_a_batch_of_policies_is_refused():
    import policies

    task = tasks.GymTask("CartPole-v1", horizon=5)
    batched = policies.LinearGaussianPolicy(gain=torch.zeros(3), std=torch.ones(3))
    with pytest.raises(UnsupportedError, match="batch of policies"):
        tasks.rollout(task, batched, 2, generator=_gen(0))
