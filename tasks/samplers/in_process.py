"""Episodes one after another in this process, in one environment kept between calls."""

from __future__ import annotations

from torch import Tensor

from tasks.episodes import run_episode
from tasks.samplers.base import EpisodeSampler

__all__ = ["InProcessSampler"]


class InProcessSampler(EpisodeSampler):
    """The reference sampler: every episode in this process, in turn, in one environment.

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
        self._env = None

    def _run(self, theta: Tensor, jobs, scores: bool):
        if self._env is None:
            self._env = self.task.make_env()
        out, row = [], None
        for b, seed in jobs:
            if b != row:
                self.policy.theta, row = theta[b], b
            out.append(run_episode(self.task, self._env, self.policy, seed, scores))
        return out

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
        super().close()
