"""The task interface: a batched, seeded Markov decision process with a finite horizon."""

from __future__ import annotations

import abc

import torch
from torch import Tensor


class Task(abc.ABC):
    """An episodic MDP stepped for many paths at once.

    Subclasses implement :meth:`reset` and :meth:`step`; all randomness comes from the generator.
    """

    #: number of steps per path
    horizon: int

    @abc.abstractmethod
    def reset(self, num_paths: int, generator: torch.Generator | None = None) -> Tensor:
        """Initial states, ``num_paths x S``."""

    @abc.abstractmethod
    def step(
        self, states: Tensor, actions: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Next states ``... x S`` and rewards ``...`` after actions ``... x A``."""
