"""A one-step bandit with a continuous action (journal section 6.1)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from tasks.base import Task


class Bandit(Task):
    """A single state and a continuous action; a path is one action ``a`` with reward ``r(a)``.

    Args:
        reward: maps ``... x 1`` actions to ``...`` rewards.
        expected_reward: optional exact :math:`E[r(a)]` as a function of a policy with ``mean`` and
            ``std`` (a Gaussian bandit policy), differentiable in its parameters.

    Use :meth:`linear` (``r(a) = a``) or :meth:`quadratic` (``r(a) = a^2``) for the journal's two
    instances.
    """

    horizon = 1

    def __init__(
        self,
        reward: Callable[[Tensor], Tensor],
        expected_reward: Callable[[object], Tensor] | None = None,
    ) -> None:
        self.reward = reward
        self._expected_reward = expected_reward

    @classmethod
    def linear(cls) -> Bandit:
        """``r(a) = a``: exact gradient ``(1, 0)`` at ``theta = (0, 1)``."""
        return cls(lambda a: a[..., 0], lambda policy: policy.mean)

    @classmethod
    def quadratic(cls) -> Bandit:
        """``r(a) = a^2``: exact gradient ``(0, 2)`` at ``theta = (0, 1)``."""
        return cls(
            lambda a: a[..., 0].square(), lambda policy: policy.mean.square() + policy.std.square()
        )

    def reset(self, shape, generator=None) -> Tensor:
        return torch.zeros((*shape, 1), dtype=torch.float64)

    def step(self, states, actions, generator=None):
        return states, self.reward(actions)

    def expected_return(self, policy) -> Tensor:
        """Exact expected reward, differentiable in the policy's parameters."""
        if self._expected_reward is None:
            raise NotImplementedError("This Bandit was built without an exact expected reward.")
        return self._expected_reward(policy)
