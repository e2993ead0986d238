"""Batched rollouts: (task, policy) -> paths, vectorised over paths, Python loop over time only."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.validation import broadcast_batch, check_generator, check_int
from policies.base import Policy
from policies.validation import check_shape
from tasks.base import Task


@dataclass(frozen=True)
class Paths:
    """Sampled paths, ``batch x M`` of them, each ``T`` steps long.

    Attributes:
        visited: ``batch x M x (T + 1) x S`` states, the last one after the last action.
        actions: ``batch x M x T x A``.
        rewards: ``batch x M x T`` (costs for a task that minimises).
        step_scores: ``batch x M x T x n`` per-step scores ``grad log mu(a_t | x_t)``.
        mask: ``batch x M x T``, true for the steps that happened (episodes of a
            :class:`~tasks.GymTask` end at different times), or ``None`` when every path runs the
            whole horizon. Rewards and scores of the other steps are zero, and their states
            repeat the episode's last one.
    """

    visited: Tensor
    actions: Tensor
    rewards: Tensor
    step_scores: Tensor
    mask: Tensor | None = None

    def __post_init__(self) -> None:
        fields = {
            "visited": (self.visited, 3, "batch x M x (T + 1) x S"),
            "actions": (self.actions, 3, "batch x M x T x A"),
            "rewards": (self.rewards, 2, "batch x M x T"),
            "step_scores": (self.step_scores, 3, "batch x M x T x n"),
        }
        for name, (value, ndim, layout) in fields.items():
            if not isinstance(value, Tensor) or value.dim() < ndim:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise InputDataError(f"Expected `{name}` of shape `{layout}`, got {got}.")
        lead = self.rewards.shape  # batch x M x T
        expected = {
            "visited": (*lead[:-1], lead[-1] + 1),
            "actions": lead,
            "step_scores": lead,
        }
        for name, shape in expected.items():
            if getattr(self, name).shape[:-1] != shape:
                raise InputDataError(
                    f"Expected `{name}` of shape {fields[name][2]} with `batch x M x T` = "
                    f"{tuple(lead)} as `rewards`, got {tuple(getattr(self, name).shape)}."
                )
        if self.mask is not None and (
            not isinstance(self.mask, Tensor)
            or self.mask.dtype != torch.bool
            or self.mask.shape != lead
        ):
            got = tuple(self.mask.shape) if isinstance(self.mask, Tensor) else self.mask
            raise InputDataError(
                f"Expected `mask` as a bool tensor of shape {tuple(lead)} (as `rewards`), "
                f"got {got}."
            )

    @property
    def observations(self) -> Tensor:
        """``batch x M x T x S`` observations before each action (as the environment gave them)."""
        return self.visited[..., :-1, :]

    @property
    def lengths(self) -> Tensor:
        """``batch x M`` number of steps of each path."""
        if self.mask is None:
            return torch.full(self.rewards.shape[:-1], self.rewards.shape[-1])
        return self.mask.sum(-1)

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
        num_paths = check_int(num_paths, "num_paths", minimum=1)
        if num_paths > self.num_paths:
            raise InputDataError(
                f"Expected `num_paths` <= {self.num_paths} (the paths there are), got {num_paths}."
            )
        return Paths(
            self.visited[..., :num_paths, :, :],
            self.actions[..., :num_paths, :, :],
            self.rewards[..., :num_paths, :],
            self.step_scores[..., :num_paths, :, :],
            None if self.mask is None else self.mask[..., :num_paths, :],
        )


def rollout(
    task: Task,
    policy,
    num_paths: int,
    *,
    generator: torch.Generator | None = None,
    batch_shape: tuple[int, ...] | None = None,
    scores: bool = True,
) -> Paths:
    """Sample ``batch_shape x num_paths`` paths of ``task`` under ``policy``.

    Args:
        task: a :class:`~tasks.Task` or a :class:`~tasks.GymTask` (episodes of different lengths:
            the paths carry a ``mask``).
        policy: a :class:`~policies.Policy`.
        num_paths: ``M``, paths per batch entry.
        generator: the source of all randomness (policy and task).
        batch_shape: independent repetitions, e.g. ``(10_000,)`` runs of an experiment; by
            default the policy's ``batch_shape`` (one set of paths per policy of a batch).

    Returns:
        :class:`Paths` with per-step scores computed by ``policy.scores``.

    Raises:
        UnsupportedError: ``task`` is not a :class:`~tasks.Task`, ``policy`` not a
            :class:`~policies.Policy`, or ``generator`` not a ``torch.Generator``.
        InputDataError: ``num_paths`` is not an integer >= 1, ``batch_shape`` not a tuple of
            integers, the policy's parameters are not finite or out of range, the batch shapes of
            the policy and the task do not fit ``batch_shape``, or the task or the policy give
            states, actions or rewards of the wrong shape.
    """
    from tasks.gym import GymTask

    if not isinstance(scores, bool):
        raise InputDataError(f"Expected `scores` to be True or False, got {scores!r}.")
    if isinstance(task, GymTask):
        return _gym_rollout(task, policy, num_paths, generator, batch_shape, scores)
    shape = _check_rollout(task, policy, num_paths, generator, batch_shape)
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
                _check_step(shape, state, action, reward, visited)
                actions = action.new_empty((task.horizon, *shape, action.shape[-1]))
                rewards = reward.new_empty((task.horizon, *shape))
            visited[t + 1] = state
            actions[t] = action
            rewards[t] = reward
    visited, actions = visited.movedim(0, -2), actions.movedim(0, -2)
    if scores:
        step_scores = policy.scores(visited[..., :-1, :], actions).detach()
    else:
        step_scores = visited.new_zeros((*actions.shape[:-1], 0))
    return Paths(visited, actions, rewards.movedim(0, -1), step_scores)


def _check_rollout(task, policy, num_paths, generator, batch_shape) -> tuple[int, ...]:
    """Validate the arguments of :func:`rollout`; return the shape ``batch x M`` of its paths."""
    if not isinstance(task, Task):
        raise UnsupportedError(f"Expected `task` to be a tasks.Task, got {type(task).__name__}.")
    if not isinstance(policy, Policy):
        raise UnsupportedError(
            f"Expected `policy` to be a policies.Policy, got {type(policy).__name__}."
        )
    num_paths = check_int(num_paths, "num_paths", minimum=1)
    check_generator(generator)
    check_int(task.horizon, "task.horizon", minimum=1)
    policy.check_parameters("policy")
    parts = {"policy": tuple(policy.batch_shape), "task": tuple(task.batch_shape)}
    if batch_shape is None:
        present = {k: v for k, v in parts.items() if v}
        batch_shape = broadcast_batch(*present.values(), names=list(present)) if present else ()
    batch_shape = check_shape(batch_shape, "batch_shape")
    for name, part in parts.items():
        # parameters are aligned with the leading dimensions: () or as many as batch_shape
        if part and (
            len(part) != len(batch_shape)
            or any(p not in (1, b) for p, b in zip(part, batch_shape, strict=True))
        ):
            raise InputDataError(
                f"The batch shape {part} of `{name}` does not fit `batch_shape` "
                f"{batch_shape}: it must be () or broadcast to it, dimension by dimension."
            )
    return (*batch_shape, num_paths)


def _check_step(shape, state: Tensor, action: Tensor, reward: Tensor, visited: Tensor) -> None:
    """The first step's states, actions and rewards must have the paths' shape."""
    checks = (
        ("policy", "actions", action, lambda v: v.dim() > len(shape) and v.shape[:-1] == shape),
        ("task", "states", state, lambda v: v.shape == visited.shape[1:]),
        ("task", "rewards", reward, lambda v: v.shape == shape),
    )
    for who, what, value, fits in checks:
        if not isinstance(value, Tensor) or not value.is_floating_point():
            raise InputDataError(
                f"`{who}` gave {what} as {type(value).__name__}; expected a floating tensor."
            )
        if not fits(value):
            raise InputDataError(
                f"`{who}` gave {what} of shape {tuple(value.shape)} for paths of shape {shape}."
            )


def check_one_policy(policy, who: str, hint: str = "") -> None:
    """Raise unless ``policy`` is one :class:`~policies.Policy` (no batch of parameters)."""
    if not isinstance(policy, Policy):
        raise UnsupportedError(
            f"Expected `policy` to be a policies.Policy, got {type(policy).__name__}."
        )
    if policy.batch_shape:
        raise UnsupportedError(
            f"{who} with one policy; got a batch of policies of shape "
            f"{tuple(policy.batch_shape)}{hint}."
        )


def _dtype_and_device(policy) -> tuple[torch.dtype, torch.device]:
    """The dtype and device of the policy's parameters (without copying them, as ``theta``)."""
    first = next(iter(policy.parameters()))
    return first.dtype, first.device


def _gym_rollout(task, policy, num_paths, generator, batch_shape, scores) -> Paths:
    """One episode per sub-environment of a gymnasium vector env, seeded from ``generator``."""
    check_one_policy(policy, "A GymTask is rolled out", " (use `batch_shape` for repetitions)")
    num_paths = check_int(num_paths, "num_paths", minimum=1)
    check_generator(generator)
    policy.check_parameters("policy")
    batch_shape = check_shape(() if batch_shape is None else batch_shape, "batch_shape")
    shape = (*batch_shape, num_paths)
    total = math.prod(shape)
    dtype, device = _dtype_and_device(policy)
    horizon = task.horizon
    seeds = torch.randint(0, 2**31 - 1, (total,), generator=generator).tolist()
    env = task.make_vector_env(total)
    try:
        try:
            obs, _ = env.reset(seed=seeds)
        except (task.gym_error, TypeError, ValueError):  # a native vector env: one seed for all
            obs, _ = env.reset(seed=seeds[0])
        first = task.record_observation(obs, dtype, device)
        visited = first.new_zeros((total, horizon + 1, first.shape[-1]))
        visited[:, 0] = first
        actions = rewards = None
        mask = torch.zeros((total, horizon), dtype=torch.bool, device=device)
        alive = torch.ones(total, dtype=torch.bool, device=device)
        steps = 0
        with torch.no_grad():
            for t in range(horizon):
                if not bool(alive.any()):
                    break
                action = policy.sample(task.features(visited[:, t]), generator=generator)
                if actions is None:
                    if action.shape != (total, task.action_dim):
                        raise InputDataError(
                            f"`policy` gave actions of shape {tuple(action.shape)} for "
                            f"{total} observations; expected ({total}, {task.action_dim})."
                        )
                    task.check_actions(action)
                    actions = action.new_zeros((total, horizon, task.action_dim))
                    rewards = torch.zeros((total, horizon), dtype=dtype, device=device)
                obs, reward, terminated, truncated, _ = env.step(task.env_action(action))
                now = task.record_observation(obs, dtype, device)
                actions[alive, t] = action[alive]
                reward = torch.as_tensor(np.asarray(reward), dtype=dtype, device=device)
                rewards[alive, t] = reward[alive]
                mask[:, t] = alive
                visited[:, t + 1] = torch.where(alive.unsqueeze(-1), now, visited[:, t])
                ended = np.asarray(terminated) | np.asarray(truncated)
                alive = alive & ~torch.as_tensor(ended, device=device)
                steps = t + 1
    finally:
        env.close()
    visited, actions = visited[:, : steps + 1], actions[:, :steps]
    rewards, mask = rewards[:, :steps], mask[:, :steps]
    n = policy.num_parameters if scores else 0
    step_scores = visited.new_zeros((total, steps, n))
    if scores:  # only the steps that happened: episodes end at different times
        step_scores[mask] = policy.scores(
            task.features(visited[:, :-1][mask]), actions[mask]
        ).detach()
    return unflatten_paths(shape, visited, actions, rewards, step_scores, mask)


def unflatten_paths(shape, visited, actions, rewards, step_scores, mask) -> Paths:
    """:class:`Paths` of shape ``shape`` from per-path tensors stacked along one first axis."""
    return Paths(
        visited.reshape(*shape, *visited.shape[1:]),
        actions.reshape(*shape, *actions.shape[1:]),
        rewards.reshape(*shape, *rewards.shape[1:]),
        step_scores.reshape(*shape, *step_scores.shape[1:]),
        mask.reshape(*shape, *mask.shape[1:]),
    )
