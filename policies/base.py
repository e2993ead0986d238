"""The policy interface: an action law with a log-probability, differentiable in theta."""

from __future__ import annotations

import abc
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from bq.exceptions import InputDataError
from bq.validation import as_tensor, check_finite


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

    def sample_each(self, states: Tensor, generators: Sequence[torch.Generator]) -> Tensor:
        """One action per row of ``K x S`` states, row ``i`` drawn with ``generators[i]``:
        ``K x A``, row ``i`` bit for bit ``sample(states[i:i + 1], generators[i])``.

        The episode samplers step several episodes at once with it, each episode keeping its own
        generator (:mod:`tasks.episodes`). This default calls :meth:`sample` once per row; a
        policy whose :meth:`sample` is invariant to the batch it evaluates (as the MLP
        policies' are) overrides it with one evaluation of all rows.
        """
        if states.dim() != 2 or len(generators) != states.shape[0]:
            raise InputDataError(
                f"Expected `states` of shape `K x S` and K generators, got states of shape "
                f"{tuple(states.shape)} and {len(generators)} generators."
            )
        return torch.cat([self.sample(states[i : i + 1], g) for i, g in enumerate(generators)])

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        return self.log_prob(states, actions)

    @property
    def num_parameters(self) -> int:
        """``n``, the length of :math:`\\theta` (per policy of a batch)."""
        batch = self.batch_shape.numel()
        return sum(p.numel() for p in self.parameters()) // batch

    @property
    def batch_shape(self) -> torch.Size:
        """Leading shape of a batch of policies (``()`` for one policy)."""
        return torch.Size()

    @property
    def theta(self) -> Tensor:
        """The parameters as a ``batch x n`` tensor (a detached copy), in ``parameters()`` order.

        For one policy (``batch_shape = ()``) the parameters are flattened into an ``n`` vector;
        for a batch, each parameter holds one scalar per policy.
        """
        if not self.batch_shape:
            return nn.utils.parameters_to_vector(self.parameters()).detach().clone()
        return torch.stack([p.detach() for p in self.parameters()], -1).clone()

    @theta.setter
    def theta(self, value: Tensor) -> None:
        current = self.theta
        value = as_tensor(value, "theta", dtype=current.dtype, device=current.device)
        if value.shape != current.shape:
            raise InputDataError(
                f"Expected `theta` of shape {tuple(current.shape)}, got {tuple(value.shape)}."
            )
        check_finite(value, "theta")
        pieces = self._split(value)
        for name, piece in pieces.items():
            self._check_parameter(name, piece, f"theta ({name})")
        with torch.no_grad():
            for p, piece in zip(self.parameters(), pieces.values(), strict=True):
                p.copy_(piece.reshape(p.shape))

    def _split(self, theta: Tensor) -> dict[str, Tensor]:
        """``theta`` cut into one tensor per named parameter (each in its parameter's shape)."""
        if self.batch_shape:
            return {name: theta[..., i] for i, (name, _) in enumerate(self.named_parameters())}
        pieces, offset = {}, 0
        for name, p in self.named_parameters():
            pieces[name] = theta[offset : offset + p.numel()].reshape(p.shape)
            offset += p.numel()
        return pieces

    def _check_parameter(self, name: str, value: Tensor, label: str) -> None:
        """Raise :class:`~bq.exceptions.InputDataError` (naming ``label``) if ``value`` is not
        allowed for parameter ``name``; finiteness is checked already. Override for constraints
        such as a positive standard deviation."""

    def check_parameters(self, name: str = "policy") -> None:
        """Raise :class:`~bq.exceptions.InputDataError` if a parameter is NaN, infinite or out of
        its range (e.g. a standard deviation set to a negative value in place).

        Args:
            name: how the policy is named in the message (the argument it was passed as).
        """
        for key, p in self.named_parameters():
            check_finite(p.detach(), f"{name}.{key}")
            self._check_parameter(key, p.detach(), f"{name}.{key}")

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Per-step scores :math:`\\nabla_\\theta \\log \\mu(a \\mid x; \\theta)`: ``... x n``.

        The entries follow the order of ``parameters()`` (the order of :attr:`theta`). This
        generic version handles one policy (``batch_shape = ()``); policies with a batch of
        parameters override it in closed form.
        """
        if self.batch_shape:
            raise NotImplementedError(
                f"{type(self).__name__} has a batch of parameters; override `scores` for it."
            )
        params = {name: p.detach() for name, p in self.named_parameters()}
        batch = states.shape[:-1]
        flat_s = states.reshape(-1, states.shape[-1])
        flat_a = actions.reshape(-1, actions.shape[-1])

        def log_prob(p, s, a):
            return functional_call(self, p, (s.unsqueeze(0), a.unsqueeze(0))).squeeze(0)

        grads = vmap(grad(log_prob), in_dims=(None, 0, 0))(params, flat_s, flat_a)
        parts = [grads[name].reshape(flat_s.shape[0], -1) for name in params]
        return torch.cat(parts, dim=-1).reshape(*batch, -1)
