"""Gaussian policies: linear state feedback (the LQR's) and a state-free bandit policy.

Their parameters are scalars or tensors of one common ``batch_shape``: a batch of policies, one
per independent run, whose states and actions carry the same leading dimensions
(``batch x ... x S``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from policies._random import standard_normal
from policies.base import Policy

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _parameter(value, name: str, positive: bool = False) -> nn.Parameter:
    tensor = value if isinstance(value, Tensor) else torch.as_tensor(value, dtype=torch.float64)
    if not tensor.is_floating_point():
        tensor = tensor.to(torch.float64)
    if not torch.isfinite(tensor).all():
        raise ValueError(f"Expected `{name}` to be finite, got {value!r}.")
    if positive and (tensor <= 0).any():
        raise ValueError(f"Expected `{name}` > 0, got {tensor.min().item()}.")
    return nn.Parameter(tensor.detach().clone())


def _align(param: Tensor, like: Tensor) -> Tensor:
    """``batch`` parameters reshaped to broadcast against ``batch x ... x A`` tensors."""
    return param.reshape(*param.shape, *([1] * (like.dim() - param.dim())))


def _normal_log_prob(actions: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    z = (actions - mean) / std
    return (-0.5 * z.square() - torch.log(std) - _LOG_SQRT_2PI).sum(-1)


def _normal_scores(actions: Tensor, mean: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
    """Derivatives of the log-density of ``N(mean, std^2)`` in its mean and its std (scalar
    actions): ``eps / std`` and ``(eps^2 - 1) / std``, each ``...`` (the action axis dropped)."""
    if actions.shape[-1] != 1 or mean.shape[-1] != 1:
        raise ValueError(
            f"These Gaussian policies have scalar states and actions; got actions of shape "
            f"{tuple(actions.shape)} for a mean of shape {tuple(mean.shape)}."
        )
    std = std.detach()
    eps = (actions - mean.detach()) / std
    return (eps / std)[..., 0], ((eps.square() - 1) / std)[..., 0]


class _ScalarParameterPolicy(Policy):
    """A policy whose parameters all have one common ``batch_shape`` (scalars per policy)."""

    @property
    def batch_shape(self) -> torch.Size:
        return next(iter(self.parameters())).shape

    def _check_shapes(self) -> None:
        shapes = {p.shape for p in self.parameters()}
        if len(shapes) != 1:
            raise ValueError(f"Expected parameters of one common shape, got {sorted(shapes)}.")


class _LinearGaussian(_ScalarParameterPolicy):
    """:math:`a \\sim \\mathcal{N}(\\lambda x, \\sigma^2)` for subclasses that define ``gain``
    and ``std`` (as parameters or as functions of them)."""

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        return _normal_log_prob(
            actions, _align(self.gain, states) * states, _align(self.std, states)
        )

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        eps = standard_normal(states.shape, states, generator)
        return _align(self.gain, states) * states + _align(self.std, states) * eps


class LinearGaussianPolicy(_LinearGaussian):
    r"""Linear-Gaussian state feedback :math:`a \sim \mathcal{N}(\lambda x, \sigma^2)`.

    :math:`\theta = (\lambda, \sigma)`: the gain and the standard deviation (journal 6.2).

    Args:
        gain: the feedback gain :math:`\lambda` (a number, or a ``batch`` tensor).
        std: the standard deviation :math:`\sigma > 0`, of the same shape.

    Example:
        >>> policy = LinearGaussianPolicy(gain=-0.2, std=1.0)
        >>> policy.theta
        tensor([-0.2000,  1.0000], dtype=torch.float64)
    """

    def __init__(self, gain=-0.2, std=1.0) -> None:
        super().__init__()
        self.gain = _parameter(gain, "gain")
        self.std = _parameter(std, "std", positive=True)
        self._check_shapes()

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores ``(eps x / std, (eps^2 - 1) / std)`` (same as the generic ones)."""
        d_mean, d_std = _normal_scores(
            actions, _align(self.gain, states) * states, _align(self.std, states)
        )
        return torch.stack([d_mean * states[..., 0], d_std], -1)


class BoundedLinearGaussianPolicy(_LinearGaussian):
    r"""The linear-Gaussian policy with the journal's sigmoid parameterisation (section 6.2.2).

    .. math::
        \lambda = -1.999 + \frac{1.998}{1 + e^{k_1}}, \qquad
        \sigma = 0.001 + \frac{1}{1 + e^{k_2}},

    so that :math:`\lambda \in (-1.999, -0.001)` (a stable closed loop for the LQR) and
    :math:`\sigma \in (0.001, 1.001)`. :math:`\theta = (k_1, k_2)`.

    Args:
        k1, k2: the unconstrained parameters (numbers, or ``batch`` tensors).
    """

    def __init__(self, k1=0.0, k2=0.0) -> None:
        super().__init__()
        self.k1 = _parameter(k1, "k1")
        self.k2 = _parameter(k2, "k2")
        self._check_shapes()

    @classmethod
    def from_gain_std(cls, gain: float, std: float) -> BoundedLinearGaussianPolicy:
        """The parameters that give ``gain`` in (-1.999, -0.001) and ``std`` in (0.001, 1.001)."""
        if not -1.999 < gain < -0.001 or not 0.001 < std < 1.001:
            raise ValueError(
                f"Expected gain in (-1.999, -0.001) and std in (0.001, 1.001), got {gain}, {std}."
            )
        k1 = math.log(1.998 / (gain + 1.999) - 1)
        k2 = math.log(1.0 / (std - 0.001) - 1)
        return cls(k1, k2)

    @property
    def gain(self) -> Tensor:
        return -1.999 + 1.998 * torch.sigmoid(-self.k1)

    @property
    def std(self) -> Tensor:
        return 0.001 + torch.sigmoid(-self.k2)

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores through the chain rule of the sigmoid parameterisation."""
        d_mean, d_std = _normal_scores(
            actions, _align(self.gain, states) * states, _align(self.std, states)
        )
        s1 = torch.sigmoid(-_align(self.k1.detach(), d_mean))
        s2 = torch.sigmoid(-_align(self.k2.detach(), d_mean))
        d_gain_d_k1, d_std_d_k2 = -1.998 * s1 * (1 - s1), -s2 * (1 - s2)
        return torch.stack([d_mean * states[..., 0] * d_gain_d_k1, d_std * d_std_d_k2], -1)


class GaussianBanditPolicy(_ScalarParameterPolicy):
    r"""A state-free Gaussian policy :math:`a \sim \mathcal{N}(\theta_1, \theta_2^2)` (journal 6.1).

    :math:`\theta = (\theta_1, \theta_2)`: the mean and the standard deviation. With
    :math:`\theta = (0, 1)` the score is :math:`u = (a, a^2 - 1)` and
    :math:`G = \mathrm{diag}(1, 2)`.

    Args:
        mean: :math:`\theta_1`.
        std: :math:`\theta_2 > 0`.
    """

    def __init__(self, mean=0.0, std=1.0) -> None:
        super().__init__()
        self.mean = _parameter(mean, "mean")
        self.std = _parameter(std, "std", positive=True)
        self._check_shapes()

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        return _normal_log_prob(actions, _align(self.mean, actions), _align(self.std, actions))

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        eps = standard_normal((*states.shape[:-1], 1), states, generator)
        return _align(self.mean, eps) + _align(self.std, eps) * eps

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores ``(eps / std, (eps^2 - 1) / std)``."""
        return torch.stack(
            _normal_scores(actions, _align(self.mean, actions), _align(self.std, actions)), -1
        )

    def fisher_information(self) -> Tensor:
        """Exact Fisher information ``diag(1, 2) / std^2`` (``batch x 2 x 2``)."""
        var = self.std.detach().square()
        return torch.diag_embed(torch.stack([1 / var, 2 / var], -1))
