"""The Ray sampler on a local 2-CPU Ray: the in-process paths for any number of workers, and
nothing lost when a worker dies."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

import tasks
from bq.exceptions import InputDataError, UnsupportedError
from policies.mlp import CategoricalMLPPolicy
from tests.tasks._paths import assert_same_paths

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module", autouse=True)
def _ray(local_ray):
    return local_ray


class DyingCartPole(CartPoleEnv):
    """CartPole whose process exits, once, when reset with ``fatal_seed``: the marker file
    says that the death has happened, so the episode's rerun goes through."""

    def __init__(self, fatal_seed: int, marker: str) -> None:
        super().__init__()
        self.fatal_seed, self.marker = fatal_seed, marker

    def reset(self, *, seed=None, options=None):
        if seed == self.fatal_seed and not os.path.exists(self.marker):
            Path(self.marker).touch()
            os._exit(1)
        return super().reset(seed=seed, options=options)


def _policy(seed: int = 0):
    return CategoricalMLPPolicy(
        4, 2, hidden_sizes=(8,), generator=torch.Generator().manual_seed(seed)
    )


def _reference(task, policy, theta, seeds):
    with tasks.samplers.InProcessSampler(task, policy) as sampler:
        return sampler.sample(theta, seeds)


@pytest.fixture(scope="module")
def cartpole():
    return tasks.GymTask("CartPole-v1", check=False)


@pytest.fixture(scope="module")
def ray_sampler(cartpole):
    """Two workers kept for the module (starting actors costs seconds), on one of the 2 CPUs."""
    with tasks.samplers.RaySampler(cartpole, _policy(), 2, cpus_per_worker=0.5) as sampler:
        yield sampler


@pytest.mark.parametrize("chunk_size", [None, 1, 3])
def test_ray_workers_give_the_in_process_paths_bit_for_bit(cartpole, ray_sampler, chunk_size):
    policy = _policy()
    theta = torch.stack([policy.theta, 1.5 * policy.theta])
    seeds = [tasks.episode_seeds(0, 4, 5, start=5 * r) for r in range(2)]
    reference = _reference(cartpole, policy, theta, seeds)
    ray_sampler.chunk_size = chunk_size
    pids = ray_sampler.worker_pids()
    assert len(set(pids)) == 2 and os.getpid() not in pids
    assert_same_paths(ray_sampler.sample(theta, seeds), reference)
    # the actors (and their environments) stay alive between calls
    assert ray_sampler.worker_pids() == pids
    # Ray stays up: the sampler did not start it
    assert ray.is_initialized()


def test_one_worker_gives_the_same_paths_as_two(cartpole, ray_sampler):
    policy = _policy(3)
    seeds = tasks.episode_seeds(2, 0, 3)
    ray_sampler.chunk_size = None
    reference = ray_sampler.sample(policy.theta, seeds)
    with tasks.samplers.RaySampler(cartpole, policy, 1, cpus_per_worker=0.1) as sampler:
        assert_same_paths(sampler.sample(policy.theta, seeds), reference)


def test_workers_that_cannot_start_for_want_of_cpus_are_an_error(cartpole):
    with pytest.raises(UnsupportedError, match="did not start 1 worker"):
        tasks.samplers.RaySampler(cartpole, _policy(), 1, cpus_per_worker=3, start_timeout=2)


def test_a_worker_killed_mid_run_has_its_episode_rerun_elsewhere(cartpole, tmp_path):
    policy = _policy(1)
    seeds = tasks.episode_seeds(0, 0, 8)
    marker = tmp_path / "died"
    env = DyingCartPole(seeds[5], str(marker))
    task = tasks.GymTask(env, horizon=500, check=False)
    with tasks.samplers.RaySampler(task, policy, 2, chunk_size=1, cpus_per_worker=0.1) as sampler:
        before = sampler.worker_pids()
        paths = sampler.sample(policy.theta, seeds)
        assert marker.exists() and sampler.failures == 1
        after = sampler.worker_pids()
    assert len(set(before) & set(after)) == 1  # one worker was replaced
    # the same episodes as a run in which no worker died
    assert_same_paths(paths, _reference(task, policy, policy.theta, seeds))
    reference = _reference(cartpole, policy, policy.theta, seeds)
    assert torch.equal(paths.rewards, reference.rewards)


def test_a_worker_killed_between_updates_is_replaced(cartpole, ray_sampler):
    policy = _policy(2)
    seeds = tasks.episode_seeds(1, 0, 4)
    reference = _reference(cartpole, policy, policy.theta, seeds)
    failures = ray_sampler.failures
    ray.kill(ray_sampler.actors[0], no_restart=True)
    assert_same_paths(ray_sampler.sample(policy.theta, seeds), reference)
    assert ray_sampler.failures == failures + 1


def test_more_lost_workers_than_allowed_fail_the_call(tmp_path):
    policy = _policy()
    seeds = tasks.episode_seeds(0, 0, 2)
    env = DyingCartPole(seeds[0], str(tmp_path / "died"))
    task = tasks.GymTask(env, horizon=500, check=False)
    with (
        tasks.samplers.RaySampler(task, policy, 1, max_failures=0, cpus_per_worker=0.1) as sampler,
        pytest.raises(UnsupportedError, match="max_failures"),
    ):
        sampler.sample(policy.theta, seeds)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_workers": 0}, "num_workers"),
        ({"address": 3}, "address"),
        ({"cpus_per_worker": 0}, "cpus_per_worker"),
        ({"threads": 0}, "threads"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"max_failures": -1}, "max_failures"),
        ({"start_timeout": 0}, "start_timeout"),
        ({"address": "auto"}, "already initialised"),
    ],
)
def test_ray_sampler_rejects_bad_options(cartpole, kwargs, match):
    with pytest.raises(InputDataError, match=match):
        tasks.samplers.RaySampler(cartpole, _policy(), **kwargs)
