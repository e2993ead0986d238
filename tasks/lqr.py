"""The journal's linear-quadratic regulator, with its exact return, gradient and Fisher."""

from __future__ import annotations

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.validation import (
    as_tensor,
    broadcast_batch,
    check_finite,
    check_generator,
    check_int,
    check_positive,
)
from policies.sampling import standard_normal  # one source of draws for both packages
from policies.validation import align, check_shape
from tasks.base import Task, check_policy, jacobian
from tasks.rollout import Paths

#: the coefficients of the system, and whether each must be non-negative
_COEFFICIENTS = {
    "initial_mean": False,
    "initial_variance": True,
    "state_coef": False,
    "action_coef": False,
    "offset": False,
    "noise_variance": True,
    "action_cost": True,
    "reward_noise_variance": True,
}


class LQR(Task):
    r"""A scalar linear system with quadratic cost (journal section 6.2).

    .. math::
        x_0 \sim \mathcal{N}(m_0, v_0), \quad x_{t+1} = c_1 x_t + c_2 a_t + c_3 + n_t, \quad
        n_t \sim \mathcal{N}(0, c_4^2), \quad r_t = x_t^2 + \rho a_t^2,

    with return :math:`R = \sum_{t=0}^{T-1} r_t`, a cost to minimise (optionally observed with
    i.i.d. noise :math:`\mathcal{N}(0, \sigma_r^2)` on each reward, ``reward_noise_variance``).
    The defaults are the journal's: :math:`m_0 = 0.3`, :math:`v_0 = 0.001`,
    :math:`c_1 = c_2 = 1`, :math:`c_3 = 0`, :math:`c_4^2 = 0.01`, :math:`\rho = 0.1`,
    :math:`T = 20`.
    The coefficients may be tensors with a batch shape (e.g. a batch of fitted models).

    For a linear-Gaussian policy :math:`a \sim \mathcal{N}(\lambda x, \sigma^2)` every quantity of
    interest follows from the first two moments of :math:`x_t`, so :meth:`expected_return`
    (differentiable: autograd gives the exact gradient) and :meth:`fisher_information` are exact.
    """

    maximize = False

    def __init__(
        self,
        *,
        initial_mean=0.3,
        initial_variance=0.001,
        state_coef=1.0,
        action_coef=1.0,
        offset=0.0,
        noise_variance=0.01,
        action_cost=0.1,
        reward_noise_variance=0.0,
        horizon: int = 20,
    ) -> None:
        self._ready = False
        self.initial_mean, self.initial_variance = initial_mean, initial_variance
        self.state_coef, self.action_coef, self.offset = state_coef, action_coef, offset
        self.noise_variance, self.action_cost = noise_variance, action_cost
        self.reward_noise_variance = reward_noise_variance
        self.horizon = horizon
        self._batch_shape = self._broadcast()
        self._ready = True

    def __setattr__(self, name: str, value) -> None:
        """Coefficients are validated (finite float64 tensors; variances and the action cost
        non-negative) and their batch shapes must broadcast, all before the value is set;
        ``horizon`` is an integer >= 1."""
        if name in _COEFFICIENTS:
            value = check_finite(as_tensor(value, name, dtype=torch.float64), name)
            if _COEFFICIENTS[name]:
                check_positive(value, name, strict=False)
            if self.__dict__.get("_ready"):
                self.__dict__["_batch_shape"] = self._broadcast(**{name: value})
        elif name == "horizon":
            value = check_int(value, "horizon", minimum=1)
        super().__setattr__(name, value)

    def _broadcast(self, **replaced: Tensor) -> torch.Size:
        """The coefficients' broadcast batch shape (with ``replaced`` ones in place of theirs)."""
        shapes = [
            replaced[k].shape if k in replaced else getattr(self, k).shape for k in _COEFFICIENTS
        ]
        return broadcast_batch(*shapes, names=list(_COEFFICIENTS))

    @property
    def batch_shape(self) -> torch.Size:
        """The broadcast shape of the coefficients (``()`` for one system)."""
        return self._batch_shape

    # --- simulation -----------------------------------------------------------------------------
    def reset(self, shape, generator=None) -> Tensor:
        check_generator(generator)
        shape = check_shape(shape, "shape")
        eps = standard_normal((*shape, 1), self.initial_mean, generator)
        return (
            align(self.initial_mean, eps, "shape")
            + align(self.initial_variance.sqrt(), eps, "shape") * eps
        )

    def step(self, states, actions, generator=None):
        check_generator(generator)
        if self.batch_shape:  # a batch of systems: one per leading entry of the states

            def c(name: str, like: Tensor) -> Tensor:
                return align(getattr(self, name), like, "states")
        else:

            def c(name: str, like: Tensor) -> Tensor:
                return getattr(self, name)

        rewards = (states.square() + c("action_cost", states) * actions.square()).sum(-1)
        if (self.reward_noise_variance > 0).any():
            eps = standard_normal(rewards.shape, rewards, generator)
            rewards = rewards + c("reward_noise_variance", rewards).sqrt() * eps
        noise = standard_normal(states.shape, states, generator)
        nxt = (
            c("state_coef", states) * states
            + c("action_coef", states) * actions
            + c("offset", states)
            + c("noise_variance", states).sqrt() * noise
        )
        return nxt, rewards

    # --- exact quantities -----------------------------------------------------------------------
    def state_moments(self, gain: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
        """``E[x_t]``, ``E[x_t^2]`` (``... x T``, ``t < T``) under ``a ~ N(gain x, std^2)``.

        ``gain`` and ``std`` are finite (``std >= 0``) numbers or tensors whose shapes broadcast
        with each other and with the task's :attr:`batch_shape`.
        """
        gain = check_finite(as_tensor(gain, "gain"), "gain")
        std = check_finite(as_tensor(std, "std"), "std")
        check_positive(std, "std", strict=False)
        broadcast_batch(self.batch_shape, gain.shape, std.shape, names=["task", "gain", "std"])
        closed = self.state_coef + self.action_coef * gain
        mean = self.initial_mean + 0 * closed
        second = self.initial_variance + self.initial_mean.square() + 0 * closed
        means, seconds = [mean], [second]
        for _ in range(self.horizon - 1):
            second = (
                closed.square() * second
                + 2 * closed * self.offset * mean
                + self.offset.square()
                + self.action_coef.square() * std.square()
                + self.noise_variance
            )
            mean = closed * mean + self.offset
            means.append(mean)
            seconds.append(second)
        return torch.stack(means, -1), torch.stack(seconds, -1)

    def expected_return(self, policy) -> Tensor:
        """Exact expected cost of a linear-Gaussian policy (with ``gain`` and ``std``).

        Raises:
            UnsupportedError: ``policy`` is not a linear-Gaussian :class:`~policies.Policy`.
            InputDataError: its parameters are not finite or out of range, or its batch shape
                does not broadcast with the task's.
        """
        check_policy(policy, self, "expected_return", ("gain", "std"))
        gain, std = policy.gain, policy.std
        _, second = self.state_moments(gain, std)
        per_step = second + self.action_cost * (
            gain.unsqueeze(-1).square() * second + std.unsqueeze(-1).square()
        )
        return per_step.sum(-1)

    def fisher_information(self, policy) -> Tensor:
        r"""Exact Fisher information of the path law, ``n x n`` in ``policy.theta``.

        In :math:`(\lambda, \sigma)`: :math:`G = \mathrm{diag}(\sum_t E[x_t^2] / \sigma^2,
        2T / \sigma^2)` (the cross terms vanish); other parameterisations follow by the chain
        rule through the Jacobian of :math:`(\lambda, \sigma)` in :math:`\theta`.

        Raises:
            UnsupportedError: ``policy`` is not a linear-Gaussian :class:`~policies.Policy`.
            InputDataError: as :meth:`expected_return`.
        """
        check_policy(policy, self, "fisher_information", ("gain", "std"))
        gain, std = policy.gain, policy.std
        _, second = self.state_moments(gain.detach(), std.detach())
        var = std.detach().square()
        g_natural = torch.diag_embed(
            torch.stack([second.sum(-1) / var, 2 * self.horizon / var + 0 * second.sum(-1)], -1)
        )
        jac = torch.stack([jacobian(gain, policy), jacobian(std, policy)], -2)  # batch x 2 x n
        return jac.mT @ g_natural @ jac


def fit_lqr(paths, template: LQR | None = None) -> LQR:
    r"""Maximum-likelihood LQR model from observed transitions (journal section 4.3, ML approach).

    Fits :math:`x' = c_1 x + c_2 a + c_3 + \mathcal{N}(0, c_4^2)` by least squares over all
    transitions of each batch entry, and the initial-state law from the observed :math:`x_0`;
    the cost is taken from ``template`` (the journal's LQR by default). The result can give the
    model-based Fisher information, ``fit_lqr(paths).fisher_information(policy)``.

    Args:
        paths: :class:`~tasks.Paths` of the LQR (``batch x M x T x 1`` states).
        template: supplies ``action_cost`` and ``horizon``.

    Returns:
        An :class:`LQR` whose coefficients have the paths' batch shape.
    """
    if not isinstance(paths, Paths):
        raise UnsupportedError(f"Expected `paths` to be tasks.Paths, got {type(paths).__name__}.")
    if template is not None and not isinstance(template, LQR):
        raise UnsupportedError(
            f"Expected `template` to be a tasks.LQR or None, got {type(template).__name__}."
        )
    if paths.visited.shape[-1] != 1 or paths.actions.shape[-1] != 1:
        raise InputDataError(
            f"Expected `paths` of a scalar LQR (states and actions `... x 1`), got states "
            f"{tuple(paths.visited.shape)} and actions {tuple(paths.actions.shape)}."
        )
    transitions = paths.actions.shape[-3] * paths.actions.shape[-2]
    if transitions < 3:
        raise InputDataError(
            f"Expected `paths` with at least 3 transitions per batch entry to fit the 3 "
            f"coefficients, got {transitions}."
        )
    check_finite(paths.visited, "paths.visited")
    check_finite(paths.actions, "paths.actions")
    template = template or LQR()
    x = paths.states[..., 0].flatten(-2)  # batch x (M T)
    a = paths.actions[..., 0].flatten(-2)
    nxt = paths.next_states[..., 0].flatten(-2)
    design = torch.stack([x, a, torch.ones_like(x)], -1)  # batch x N x 3
    coef = torch.linalg.lstsq(design, nxt.unsqueeze(-1)).solution.squeeze(-1)  # batch x 3
    resid = nxt - (design @ coef.unsqueeze(-1)).squeeze(-1)
    noise_var = resid.square().mean(-1)
    x0 = paths.states[..., 0, 0]  # batch x M
    return LQR(
        initial_mean=x0.mean(-1),
        initial_variance=x0.var(-1, unbiased=False) if x0.shape[-1] > 1 else torch.zeros(()),
        state_coef=coef[..., 0],
        action_coef=coef[..., 1],
        offset=coef[..., 2],
        noise_variance=noise_var,
        action_cost=template.action_cost,
        horizon=template.horizon,
    )
