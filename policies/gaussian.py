"""Gaussian policies: linear state feedback (the LQR's) and a state-free bandit policy.

Their parameters are scalars or tensors of one common ``batch_shape``: a batch of policies, one
per independent run, whose states and actions carry the same leading dimensions
(``batch x ... x S``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from bq.exceptions import InputDataError
from bq.validation import as_tensor, broadcast_batch, check_finite, check_positive
from policies.base import Policy
from policies.sampling import standard_normal
from policies.validation import align

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _parameters(values: dict[str, object], positive: tuple[str, ...] = ()) -> list[nn.Parameter]:
    """Validated parameters of one common dtype, device and (broadcast) batch shape.

    Numbers take the dtype and device of the tensors among ``values`` (float64 when there are
    none); each value must be finite, those named in ``positive`` strictly positive.
    """
    tensors = [v for v in values.values() if isinstance(v, Tensor) and v.is_floating_point()]
    dtype = tensors[0].dtype if tensors else torch.float64
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    device = next((v.device for v in values.values() if isinstance(v, Tensor)), None)
    checked = {
        name: check_finite(as_tensor(value, name, dtype=dtype, device=device), name)
        for name, value in values.items()
    }
    for name in positive:
        check_positive(checked[name], name)
    shape = broadcast_batch(*(t.shape for t in checked.values()), names=list(checked))
    return [nn.Parameter(t.detach().expand(shape).clone()) for t in checked.values()]


def _align(param: Tensor, like: Tensor, name: str = "states") -> Tensor:
    """``batch`` parameters reshaped to broadcast against ``batch x ... x A`` tensors."""
    return align(param, like, name)


def _check_scalar(tensor: Tensor, name: str) -> Tensor:
    if tensor.dim() < 1 or tensor.shape[-1] != 1:
        raise InputDataError(
            f"These Gaussian policies have scalar states and actions: expected `{name}` of shape "
            f"`... x 1`, got {tuple(tensor.shape)}."
        )
    return tensor


def _normal_log_prob(actions: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    z = (actions - mean) / std
    return (-0.5 * z.square() - torch.log(std) - _LOG_SQRT_2PI).sum(-1)


def _normal_scores(actions: Tensor, mean: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
    """Derivatives of the log-density of ``N(mean, std^2)`` in its mean and its std (scalar
    actions): ``eps / std`` and ``(eps^2 - 1) / std``, each ``...`` (the action axis dropped)."""
    _check_scalar(actions, "actions")
    std = std.detach()
    eps = (actions - mean.detach()) / std
    return (eps / std)[..., 0], ((eps.square() - 1) / std)[..., 0]


class _ScalarParameterPolicy(Policy):
    """A policy whose parameters all have one common ``batch_shape`` (scalars per policy).

    Assigning to a parameter (``policy.std = 0.5``) validates the value and copies it into the
    parameter in place; its shape must be the policy's ``batch_shape`` (or broadcast to it).
    """

    #: parameters that must be strictly positive
    _positive: tuple[str, ...] = ()

    @property
    def batch_shape(self) -> torch.Size:
        return self._first_parameter().shape

    def __setattr__(self, name: str, value) -> None:
        params = self.__dict__.get("_parameters")
        if params is None or name not in params or params[name] is None:
            super().__setattr__(name, value)
            return
        current = params[name]
        tensor = check_finite(as_tensor(value, name, like=current), name)
        self._check_parameter(name, tensor, name)
        if broadcast_batch(tensor.shape, current.shape, names=[name, "batch_shape"]) != (
            current.shape
        ):
            raise InputDataError(
                f"Expected `{name}` of the policy's batch shape {tuple(current.shape)}, got "
                f"{tuple(tensor.shape)}."
            )
        with torch.no_grad():
            current.copy_(tensor.detach().expand(current.shape))

    def _first_parameter(self) -> Tensor:
        # the module's own parameter dict: ``parameters()`` walks the module tree, which costs
        # more than a rollout step's arithmetic
        return next(iter(self._parameters.values()))

    def _check_parameter(self, name: str, value: Tensor, label: str) -> None:
        if name in self._positive:
            check_positive(value, label)

    def _inputs(self, states, actions=None) -> tuple[Tensor, Tensor | None]:
        """``states`` (and ``actions``) as floating tensors, checked to be ``... x 1``."""
        like = self._first_parameter()
        states = _check_scalar(as_tensor(states, "states", device=like.device), "states")
        if actions is not None:
            actions = _check_scalar(as_tensor(actions, "actions", device=like.device), "actions")
        return states, actions


class _LinearGaussian(_ScalarParameterPolicy):
    """:math:`a \\sim \\mathcal{N}(\\lambda x, \\sigma^2)` for subclasses that define ``gain``
    and ``std`` (as parameters or as functions of them)."""

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        states, actions = self._inputs(states, actions)
        return _normal_log_prob(
            actions, _align(self.gain, states) * states, _align(self.std, states)
        )

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        states, _ = self._inputs(states)
        eps = standard_normal(states.shape, states, generator)
        return _align(self.gain, states) * states + _align(self.std, states) * eps


class LinearGaussianPolicy(_LinearGaussian):
    r"""Linear-Gaussian state feedback :math:`a \sim \mathcal{N}(\lambda x, \sigma^2)`.

    :math:`\theta = (\lambda, \sigma)`: the gain and the standard deviation (journal 6.2).

    Args:
        gain: the feedback gain :math:`\lambda` (a number, or a ``batch`` tensor).
        std: the standard deviation :math:`\sigma > 0` (a number, or a tensor that broadcasts
            with ``gain``).

    Raises:
        InputDataError: a value is not a finite real number or tensor, ``std`` is not positive,
            or the two shapes do not broadcast.

    Example:
        >>> policy = LinearGaussianPolicy(gain=-0.2, std=1.0)
        >>> policy.theta
        tensor([-0.2000,  1.0000], dtype=torch.float64)
    """

    _positive = ("std",)

    def __init__(self, gain=-0.2, std=1.0) -> None:
        super().__init__()
        self.gain, self.std = _parameters({"gain": gain, "std": std}, positive=("std",))

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores ``(eps x / std, (eps^2 - 1) / std)`` (same as the generic ones)."""
        states, actions = self._inputs(states, actions)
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
        k1, k2: the unconstrained parameters (finite numbers, or tensors that broadcast).
    """

    def __init__(self, k1=0.0, k2=0.0) -> None:
        super().__init__()
        self.k1, self.k2 = _parameters({"k1": k1, "k2": k2})

    @classmethod
    def from_gain_std(cls, gain, std) -> BoundedLinearGaussianPolicy:
        """The parameters that give ``gain`` in (-1.999, -0.001) and ``std`` in (0.001, 1.001)
        (numbers, or tensors that broadcast)."""
        k = {}
        for name, value, low, high in (("gain", gain, -1.999, -0.001), ("std", std, 0.001, 1.001)):
            tensor = check_finite(as_tensor(value, name), name)
            if not ((tensor > low) & (tensor < high)).all():
                raise InputDataError(
                    f"Expected `{name}` in ({low}, {high}), got {tensor.detach().tolist()}."
                )
            k[name] = tensor.detach()
        k1 = torch.log(1.998 / (k["gain"] + 1.999) - 1)
        k2 = torch.log(1.0 / (k["std"] - 0.001) - 1)
        return cls(k1, k2)

    @property
    def gain(self) -> Tensor:
        return -1.999 + 1.998 * torch.sigmoid(-self.k1)

    @property
    def std(self) -> Tensor:
        return 0.001 + torch.sigmoid(-self.k2)

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores through the chain rule of the sigmoid parameterisation."""
        states, actions = self._inputs(states, actions)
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
        std: :math:`\theta_2 > 0` (a number, or a tensor that broadcasts with ``mean``).
    """

    _positive = ("std",)

    def __init__(self, mean=0.0, std=1.0) -> None:
        super().__init__()
        self.mean, self.std = _parameters({"mean": mean, "std": std}, positive=("std",))

    def _states(self, states) -> Tensor:
        like = self.mean
        states = as_tensor(states, "states", device=like.device)
        if states.dim() < 1:
            raise InputDataError(
                f"Expected `states` of shape `... x S`, got {tuple(states.shape)}."
            )
        return states

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        actions = _check_scalar(as_tensor(actions, "actions"), "actions")
        return _normal_log_prob(
            actions, _align(self.mean, actions, "actions"), _align(self.std, actions, "actions")
        )

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        states = self._states(states)
        eps = standard_normal((*states.shape[:-1], 1), states, generator)
        return _align(self.mean, eps, "states") + _align(self.std, eps, "states") * eps

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Closed-form scores ``(eps / std, (eps^2 - 1) / std)``."""
        actions = _check_scalar(as_tensor(actions, "actions"), "actions")
        return torch.stack(
            _normal_scores(
                actions,
                _align(self.mean, actions, "actions"),
                _align(self.std, actions, "actions"),
            ),
            -1,
        )

    def fisher_information(self) -> Tensor:
        """Exact Fisher information ``diag(1, 2) / std^2`` (``batch x 2 x 2``)."""
        self.check_parameters("policy")
        var = self.std.detach().square()
        return torch.diag_embed(torch.stack([1 / var, 2 / var], -1))
