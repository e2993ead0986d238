"""Gaussian policies: linear state feedback (the LQR's) and a state-free bandit policy."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from policies.base import Policy

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _parameter(value, name: str, positive: bool = False) -> nn.Parameter:
    tensor = torch.as_tensor(value, dtype=torch.float64) if not isinstance(value, Tensor) else value
    if tensor.dim() != 0 or not torch.isfinite(tensor):
        raise ValueError(f"Expected `{name}` to be a finite number, got {value!r}.")
    if positive and tensor <= 0:
        raise ValueError(f"Expected `{name}` > 0, got {float(tensor)}.")
    return nn.Parameter(
        tensor.clone().to(torch.float64 if not tensor.is_floating_point() else tensor.dtype)
    )


def _normal_log_prob(actions: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    z = (actions - mean) / std
    return (-0.5 * z.square() - torch.log(std) - _LOG_SQRT_2PI).sum(-1)


def _normal_scores(actions: Tensor, mean: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
    """Derivatives of the log-density of ``N(mean, std^2)`` in its mean and its std (scalar
    actions): ``eps / std`` and ``(eps^2 - 1) / std``."""
    std = std.detach()
    eps = ((actions - mean.detach()) / std)[..., 0]
    return eps / std, (eps.square() - 1) / std


class LinearGaussianPolicy(Policy):
    r"""Linear-Gaussian state feedback :math:`a \sim \mathcal{N}(\lambda x, \sigma^2)`.

    :math:`\theta = (\lambda, \sigma)`: the gain and the standard deviation (journal 6.2).

    Args:
        gain: the feedback gain :math:`\lambda`.
        std: the standard deviation :math:`\sigma > 0`.

    Example:
        >>> policy = LinearGaussianPolicy(gain=-0.2, std=1.0)
        >>> policy.theta
        tensor([-0.2000,  1.0000], dtype=torch.float64)
    """

    def __init__(self, gain: float = -0.2, std: float = 1.0) -> None:
        super().__init__()
        self.gain = _parameter(gain, "gain")
        self.std = _parameter(std, "std", positive=True)

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        return _normal_log_prob(actions, self.gain * states, self.std)

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        eps = torch.randn(
            states.shape, dtype=states.dtype, device=states.device, generator=generator
        )
        return self.gain * states + self.std * eps

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores ``(eps x / std, (eps^2 - 1) / std)`` (same as the generic ones)."""
        d_mean, d_std = _normal_scores(actions, self.gain * states, self.std)
        return torch.stack([d_mean * states[..., 0], d_std], -1)


class BoundedLinearGaussianPolicy(Policy):
    r"""The linear-Gaussian policy with the journal's sigmoid parameterisation (section 6.2.2).

    .. math::
        \lambda = -1.999 + \frac{1.998}{1 + e^{k_1}}, \qquad
        \sigma = 0.001 + \frac{1}{1 + e^{k_2}},

    so that :math:`\lambda \in (-1.999, -0.001)` (a stable closed loop for the LQR) and
    :math:`\sigma \in (0.001, 1.001)`. :math:`\theta = (k_1, k_2)`.

    Args:
        k1, k2: the unconstrained parameters.
    """

    def __init__(self, k1: float = 0.0, k2: float = 0.0) -> None:
        super().__init__()
        self.k1 = _parameter(k1, "k1")
        self.k2 = _parameter(k2, "k2")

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

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        return _normal_log_prob(actions, self.gain * states, self.std)

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        eps = torch.randn(
            states.shape, dtype=states.dtype, device=states.device, generator=generator
        )
        return self.gain * states + self.std * eps

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores through the chain rule of the sigmoid parameterisation."""
        d_mean, d_std = _normal_scores(actions, self.gain * states, self.std)
        s1, s2 = torch.sigmoid(-self.k1.detach()), torch.sigmoid(-self.k2.detach())
        d_gain_d_k1, d_std_d_k2 = -1.998 * s1 * (1 - s1), -s2 * (1 - s2)
        return torch.stack([d_mean * states[..., 0] * d_gain_d_k1, d_std * d_std_d_k2], -1)


class GaussianBanditPolicy(Policy):
    r"""A state-free Gaussian policy :math:`a \sim \mathcal{N}(\theta_1, \theta_2^2)` (journal 6.1).

    :math:`\theta = (\theta_1, \theta_2)`: the mean and the standard deviation. With
    :math:`\theta = (0, 1)` the score is :math:`u = (a, a^2 - 1)` and
    :math:`G = \mathrm{diag}(1, 2)`.

    Args:
        mean: :math:`\theta_1`.
        std: :math:`\theta_2 > 0`.
    """

    def __init__(self, mean: float = 0.0, std: float = 1.0) -> None:
        super().__init__()
        self.mean = _parameter(mean, "mean")
        self.std = _parameter(std, "std", positive=True)

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        return _normal_log_prob(actions, self.mean, self.std)

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        eps = torch.randn(
            (*states.shape[:-1], 1), dtype=states.dtype, device=states.device, generator=generator
        )
        return self.mean + self.std * eps

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores ``(eps / std, (eps^2 - 1) / std)``."""
        return torch.stack(_normal_scores(actions, self.mean, self.std), -1)

    def fisher_information(self) -> Tensor:
        """Exact Fisher information ``diag(1, 2) / std^2``."""
        scale = self.std.detach().square()
        return torch.diag(torch.stack([1 / scale, 2 / scale]))
