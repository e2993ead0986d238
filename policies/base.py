"""The policy interface: an action law with a log-probability, differentiable in theta."""

from __future__ import annotations

import abc

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap


class Policy(nn.Module, abc.ABC):
    """A stochastic policy :math:`\\mu(a \\mid x; \\theta)`; ``theta`` are its torch parameters.

    Subclasses implement :meth:`log_prob` and :meth:`sample`; everything else has a default.
    Leading batch dimensions go through both. :meth:`scores` differentiates :meth:`log_prob` per
    sample with ``torch.func`` (vectorised, no Python loop), so any policy gets its scores.
    """

    @abc.abstractmethod
    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        """Log-probability ``...`` of ``... x A`` actions in ``... x S`` states."""

    @abc.abstractmethod
    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw actions (``... x A``) for ``... x S`` states."""

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        return self.log_prob(states, actions)

    @property
    def num_parameters(self) -> int:
        """``n``, the length of :math:`\\theta`."""
        return sum(p.numel() for p in self.parameters())

    @property
    def theta(self) -> Tensor:
        """The parameters flattened into one ``n`` vector (a detached copy)."""
        return nn.utils.parameters_to_vector(self.parameters()).detach().clone()

    @theta.setter
    def theta(self, value: Tensor) -> None:
        value = torch.as_tensor(value, dtype=self.theta.dtype)
        if value.shape != (self.num_parameters,):
            raise ValueError(
                f"Expected `theta` of shape ({self.num_parameters},), got {tuple(value.shape)}."
            )
        with torch.no_grad():
            nn.utils.vector_to_parameters(value, self.parameters())

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Per-step scores :math:`\\nabla_\\theta \\log \\mu(a \\mid x; \\theta)`: ``... x n``.

        The entries follow the order of ``parameters()`` (the order of :attr:`theta`).
        """
        params = {name: p.detach() for name, p in self.named_parameters()}
        batch = states.shape[:-1]
        flat_s = states.reshape(-1, states.shape[-1])
        flat_a = actions.reshape(-1, actions.shape[-1])

        def log_prob(p, s, a):
            return functional_call(self, p, (s.unsqueeze(0), a.unsqueeze(0))).squeeze(0)

        grads = vmap(grad(log_prob), in_dims=(None, 0, 0))(params, flat_s, flat_a)
        parts = [grads[name].reshape(flat_s.shape[0], -1) for name in params]
        return torch.cat(parts, dim=-1).reshape(*batch, -1)
