"""The policy interface: an action law with a log-probability, differentiable in theta."""

from __future__ import annotations

import abc

import torch
from torch import Tensor, nn


class Policy(nn.Module, abc.ABC):
    """A stochastic policy :math:`\\mu(a \\mid x; \\theta)`; ``theta`` are its torch parameters.

    Subclasses implement :meth:`log_prob` and :meth:`sample`; batch dimensions lead everywhere.
    """

    @abc.abstractmethod
    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        """Log-probability ``...`` of ``... x A`` actions in ``... x S`` states."""

    @abc.abstractmethod
    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw actions (``... x A``) for ``... x S`` states."""

    @property
    def num_parameters(self) -> int:
        """``n``, the length of :math:`\\theta`."""
        return sum(p.numel() for p in self.parameters())
