"""A one-step bandit with a continuous action (journal section 6.1)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from bq.validation import check_callable, check_generator
from policies.validation import check_shape
from tasks.base import Task, check_policy


class Bandit(Task):
    """A single state and a continuous action; a path is one action ``a`` with reward ``r(a)``.

    Args:
        reward: maps ``... x 1`` actions to ``...`` rewards.
        expected_reward: optional exact :math:`E[r(a)]` as a function of a policy with ``mean`` and
            ``std`` (a Gaussian bandit policy), differentiable in its parameters.

    Raises:
        UnsupportedError: ``reward`` is not callable, or ``expected_reward`` is neither callable
            nor ``None``.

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
        self.expected_reward = expected_reward
        self._needs: tuple[str, ...] = ()

    @property
    def reward(self) -> Callable[[Tensor], Tensor]:
        """The reward function ``r``: ``... x 1`` actions to ``...`` rewards."""
        return self._reward

    @reward.setter
    def reward(self, value: Callable[[Tensor], Tensor]) -> None:
        self._reward = check_callable(value, "reward")

    @property
    def expected_reward(self) -> Callable[[object], Tensor] | None:
        """The exact expected reward as a function of a policy, or ``None``."""
        return self._expected_reward

    @expected_reward.setter
    def expected_reward(self, value: Callable[[object], Tensor] | None) -> None:
        self._expected_reward = check_callable(value, "expected_reward", optional=True)
        self._needs = ()

    @classmethod
    def linear(cls) -> Bandit:
        """``r(a) = a``: exact gradient ``(1, 0)`` at ``theta = (0, 1)``."""
        task = cls(lambda a: a[..., 0], lambda policy: policy.mean)
        task._needs = ("mean", "std")
        return task

    @classmethod
    def quadratic(cls) -> Bandit:
        """``r(a) = a^2``: exact gradient ``(0, 2)`` at ``theta = (0, 1)``."""
        task = cls(
            lambda a: a[..., 0].square(), lambda policy: policy.mean.square() + policy.std.square()
        )
        task._needs = ("mean", "std")
        return task

    def reset(self, shape, generator=None) -> Tensor:
        check_generator(generator)
        return torch.zeros((*check_shape(shape, "shape"), 1), dtype=torch.float64)

    def step(self, states, actions, generator=None):
        check_generator(generator)
        return states, self.reward(actions)

    def expected_return(self, policy) -> Tensor:
        """Exact expected reward, differentiable in the policy's parameters.

        Raises:
            UnsupportedError: ``policy`` is not a :class:`~policies.Policy`, or not one the
                expected reward is defined for (the journal's instances need a Gaussian bandit
                policy, with ``mean`` and ``std``).
            InputDataError: the policy's parameters are not finite or out of range.
        """
        check_policy(policy, self, "expected_return", self._needs)
        if self._expected_reward is None:
            raise NotImplementedError("This Bandit was built without an exact expected reward.")
        return self._expected_reward(policy)
