"""Batched rollouts: (task, policy) -> paths, vectorised over paths, Python loop over time only."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from tasks.base import Task


@dataclass(frozen=True)
class Paths:
    """Sampled paths, ``batch x M`` of them, each ``T`` steps long.

    Attributes:
        visited: ``batch x M x (T + 1) x S`` states, the last one after the last action.
        actions: ``batch x M x T x A``.
        rewards: ``batch x M x T`` (costs for a task that minimises).
        step_scores: ``batch x M x T x n`` per-step scores ``grad log mu(a_t | x_t)``.
    """

    visited: Tensor
    actions: Tensor
    rewards: Tensor
    step_scores: Tensor

    @property
    def states(self) -> Tensor:
        """``batch x M x T x S`` states before each action."""
        return self.visited[..., :-1, :]

    @property
    def next_states(self) -> Tensor:
        """``batch x M x T x S`` states after each action."""
        return self.visited[..., 1:, :]

    @property
    def returns(self) -> Tensor:
        """``batch x M`` path returns ``R = sum_t r_t``."""
        return self.rewards.sum(-1)

    @property
    def scores(self) -> Tensor:
        """``batch x M x n`` path scores ``u = sum_t grad log mu(a_t | x_t)`` (journal eq. 5)."""
        return self.step_scores.sum(-2)

    @property
    def num_paths(self) -> int:
        return self.rewards.shape[-2]

    def first(self, num_paths: int) -> Paths:
        """The first ``num_paths`` paths of each batch entry."""
        return Paths(
            self.visited[..., :num_paths, :, :],
            self.actions[..., :num_paths, :, :],
            self.rewards[..., :num_paths, :],
            self.step_scores[..., :num_paths, :, :],
        )


def rollout(
    task: Task,
    policy,
    num_paths: int,
    *,
    generator: torch.Generator | None = None,
    batch_shape: tuple[int, ...] | None = None,
) -> Paths:
    """Sample ``batch_shape x num_paths`` paths of ``task`` under ``policy``.

    Args:
        task: a :class:`~tasks.Task`.
        policy: a :class:`~policies.Policy` (anything with ``sample``, ``scores``).
        num_paths: ``M``, paths per batch entry.
        generator: the source of all randomness (policy and task).
        batch_shape: independent repetitions, e.g. ``(10_000,)`` runs of an experiment; by
            default the policy's ``batch_shape`` (one set of paths per policy of a batch).

    Returns:
        :class:`Paths` with per-step scores computed by ``policy.scores``.
    """
    if num_paths < 1:
        raise ValueError(f"Expected `num_paths` >= 1, got {num_paths}.")
    if batch_shape is None:
        batch_shape = tuple(getattr(policy, "batch_shape", ()))
    shape = (*batch_shape, num_paths)
    with torch.no_grad():
        state = task.reset(shape, generator=generator)
        # time-major buffers: each step writes one contiguous block
        visited = state.new_empty((task.horizon + 1, *shape, state.shape[-1]))
        visited[0] = state
        actions, rewards = None, None
        for t in range(task.horizon):
            action = policy.sample(state, generator=generator)
            state, reward = task.step(state, action, generator=generator)
            if actions is None:
                actions = action.new_empty((task.horizon, *shape, action.shape[-1]))
                rewards = reward.new_empty((task.horizon, *shape))
            visited[t + 1] = state
            actions[t] = action
            rewards[t] = reward
    visited, actions = visited.movedim(0, -2), actions.movedim(0, -2)
    step_scores = policy.scores(visited[..., :-1, :], actions).detach()
    return Paths(visited, actions, rewards.movedim(0, -1), step_scores)
