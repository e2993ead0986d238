"""Episodes in this process, each policy's episodes stepped together, in environments kept
between calls."""

from __future__ import annotations

import itertools

from torch import Tensor

from tasks.episodes import run_episodes
from tasks.samplers.base import EpisodeSampler

__all__ = ["InProcessSampler"]


class InProcessSampler(EpisodeSampler):
    """The reference sampler: every episode in this process.

    The episodes of one row of ``theta`` are stepped together, one environment each
    (:func:`tasks.episodes.run_episodes`): every step evaluates the policy once for all of them
    (``policy.sample_each``), and each episode still comes out bit for bit as run alone.

    Args:
        task: a :class:`~tasks.GymTask`.
        policy: the policy whose architecture the episodes run under (copied).

    Example:
        >>> import policies, tasks, torch
        >>> task = tasks.GymTask("CartPole-v1", check=False)
        >>> policy = policies.CategoricalMLPPolicy(4, 2, hidden_sizes=(8,),
        ...                                        generator=torch.Generator().manual_seed(0))
        >>> with tasks.samplers.InProcessSampler(task, policy) as sampler:
        ...     paths = sampler.sample(policy.theta, tasks.episode_seeds(0, 0, 3))
        >>> paths.returns.shape, paths.scores.shape
        (torch.Size([3]), torch.Size([3, 58]))
    """

    def __init__(self, task, policy) -> None:
        super().__init__(task, policy)
        self._envs: list = []

    def _run(self, theta: Tensor, jobs, scores: bool):
        out = []
        for b, group in itertools.groupby(jobs, key=lambda job: job[0]):
            seeds = [seed for _, seed in group]
            while len(self._envs) < len(seeds):
                self._envs.append(self.task.make_env())
            self.policy.theta = theta[b]
            out += run_episodes(self.task, self._envs, self.policy, seeds, scores)
        return out

    def close(self) -> None:
        for env in self._envs:
            env.close()
        self._envs = []
        super().close()
