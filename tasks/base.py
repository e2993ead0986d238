"""The task interface: a batched, seeded episodic MDP."""

from __future__ import annotations

import abc

import torch
from torch import Tensor

from bq.exceptions import UnsupportedError
from bq.validation import broadcast_batch
from policies.base import Policy


def check_policy(policy, task: Task, method: str, needs: tuple[str, ...] = ()) -> Policy:
    """Check the policy handed to one of a task's exact methods.

    Args:
        policy: The policy to check.
        task: The task whose method receives it.
        method: The method's name, for the error message.
        needs: Attributes the method reads from the policy (``("gain", "std")``).

    Returns:
        ``policy`` itself.

    Raises:
        UnsupportedError: Unless ``policy`` is a :class:`~policies.Policy` with the attributes
            ``needs``.
        InputDataError: If its parameters are invalid or its batch shape does not broadcast
            with ``task``'s.
    """
    if not isinstance(policy, Policy):
        raise UnsupportedError(
            f"Expected `policy` to be a policies.Policy, got {type(policy).__name__}."
        )
    missing = [a for a in needs if not hasattr(policy, a)]
    if missing:
        raise UnsupportedError(
            f"{type(task).__name__}.{method} needs a `policy` with "
            f"{', '.join(f'`{a}`' for a in needs)}, got {type(policy).__name__} without "
            f"{', '.join(f'`{a}`' for a in missing)}."
        )
    policy.check_parameters("policy")
    broadcast_batch(task.batch_shape, policy.batch_shape, names=["task", "policy"])
    return policy


def jacobian(value: Tensor, policy) -> Tensor:
    """Derivatives of ``value`` (one entry per policy of a batch) in each policy's own theta.

    Args:
        value: ``batch`` values, differentiable in the policy's parameters.
        policy: The policy (or batch of policies) whose parameters ``value`` depends on.

    Returns:
        ``batch x n`` derivatives (``n`` for one policy); a parameter that ``value`` does not
        depend on gets zeros.
    """
    params = list(policy.parameters())
    grads = torch.autograd.grad(value.sum(), params, retain_graph=True, allow_unused=True)
    grads = [torch.zeros_like(p) if g is None else g for g, p in zip(grads, params, strict=True)]
    if getattr(policy, "batch_shape", torch.Size()):
        return torch.stack(grads, -1)
    return torch.cat([g.reshape(-1) for g in grads])


class Task(abc.ABC):
    """An episodic MDP stepped for many paths at once.

    Subclasses implement :meth:`reset` and :meth:`step`; all randomness comes from the generator.
    ``maximize`` says whether the rewards are rewards (``True``) or costs to minimise (``False``).
    """

    #: number of steps per path
    horizon: int = 1
    #: dimensions of a state and of an action
    state_dim: int = 1
    action_dim: int = 1
    #: whether returns are to be maximised (rewards) or minimised (costs)
    maximize: bool = True

    @property
    def batch_shape(self) -> torch.Size:
        """Leading shape of a batch of tasks (``()`` for one task), e.g. of fitted models."""
        return torch.Size()

    @abc.abstractmethod
    def reset(self, shape: tuple[int, ...], generator: torch.Generator | None = None) -> Tensor:
        """Initial states, ``*shape x S``."""

    def expected_return(self, policy) -> Tensor:
        """Exact expected return, differentiable in the policy's parameters (optional)."""
        raise NotImplementedError(f"{type(self).__name__} has no exact expected return.")

    def gradient(self, policy) -> Tensor:
        """Exact gradient of :meth:`expected_return` with respect to ``policy.theta``."""
        check_policy(policy, self, "gradient")
        return jacobian(self.expected_return(policy), policy)

    @abc.abstractmethod
    def step(
        self, states: Tensor, actions: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Next states ``... x S`` and rewards ``...`` after actions ``... x A``."""
