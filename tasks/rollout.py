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
        states: ``batch x M x T x S`` states before each action.
        actions: ``batch x M x T x A``.
        rewards: ``batch x M x T`` (costs for a task that minimises).
        next_states: ``batch x M x T x S`` states after each action.
        step_scores: ``batch x M x T x n`` per-step scores ``grad log mu(a_t | x_t)``.
    """

    states: Tensor
    actions: Tensor
    rewards: Tensor
    next_states: Tensor
    step_scores: Tensor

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

    def __getitem__(self, index) -> Paths:
        """Select paths along the leading dimensions (e.g. ``paths[..., :10]`` on the M axis is
        not supported by plain slicing; use :meth:`first`)."""
        return Paths(*(t[index] for t in self._tensors()))

    def first(self, num_paths: int) -> Paths:
        """The first ``num_paths`` paths of each batch entry."""
        return Paths(
            *(
                t[..., :num_paths, :, :]
                if t.dim() == self.rewards.dim() + 1
                else t[..., :num_paths, :]
                for t in self._tensors()
            )
        )

    def _tensors(self):
        return (self.states, self.actions, self.rewards, self.next_states, self.step_scores)


def rollout(
    task: Task,
    policy,
    num_paths: int,
    *,
    generator: torch.Generator | None = None,
    batch_shape: tuple[int, ...] = (),
) -> Paths:
    """Sample ``batch_shape x num_paths`` paths of ``task`` under ``policy``.

    Args:
        task: a :class:`~tasks.Task`.
        policy: a :class:`~policies.Policy` (anything with ``sample``, ``scores``).
        num_paths: ``M``, paths per batch entry.
        generator: the source of all randomness (policy and task).
        batch_shape: independent repetitions, e.g. ``(10_000,)`` runs of an experiment.

    Returns:
        :class:`Paths` with per-step scores computed by ``policy.scores``.
    """
    if num_paths < 1:
        raise ValueError(f"Expected `num_paths` >= 1, got {num_paths}.")
    shape = (*batch_shape, num_paths)
    states, actions, rewards, nexts = [], [], [], []
    with torch.no_grad():
        state = task.reset(shape, generator=generator)
        for _ in range(task.horizon):
            action = policy.sample(state, generator=generator)
            nxt, reward = task.step(state, action, generator=generator)
            states.append(state)
            actions.append(action)
            rewards.append(reward)
            nexts.append(nxt)
            state = nxt
    states_t, actions_t = torch.stack(states, -2), torch.stack(actions, -2)
    step_scores = policy.scores(states_t, actions_t).detach()
    return Paths(states_t, actions_t, torch.stack(rewards, -1), torch.stack(nexts, -2), step_scores)
