"""The journal's linear-quadratic regulator, with its exact return, gradient and Fisher."""

from __future__ import annotations

import torch
from torch import Tensor

from policies._random import standard_normal  # one source of draws for both packages
from tasks.base import Task, _jacobian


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
        if horizon < 1:
            raise ValueError(f"Expected `horizon` >= 1, got {horizon}.")

        def t(v):
            return torch.as_tensor(v, dtype=torch.float64)

        self.initial_mean, self.initial_variance = t(initial_mean), t(initial_variance)
        self.state_coef, self.action_coef, self.offset = t(state_coef), t(action_coef), t(offset)
        self.noise_variance, self.action_cost = t(noise_variance), t(action_cost)
        self.reward_noise_variance = t(reward_noise_variance)
        if any(
            (v < 0).any()
            for v in (self.initial_variance, self.noise_variance, self.reward_noise_variance)
        ):
            raise ValueError(
                "Expected non-negative `initial_variance`, `noise_variance` and "
                "`reward_noise_variance`."
            )
        self.horizon = horizon

    # --- simulation -----------------------------------------------------------------------------
    def reset(self, shape, generator=None) -> Tensor:
        eps = standard_normal((*shape, 1), self.initial_mean, generator)
        return self.initial_mean + self.initial_variance.sqrt() * eps

    def step(self, states, actions, generator=None):
        rewards = (states.square() + self.action_cost * actions.square()).sum(-1)
        if (self.reward_noise_variance > 0).any():
            eps = standard_normal(rewards.shape, rewards, generator)
            rewards = rewards + self.reward_noise_variance.sqrt() * eps
        noise = standard_normal(states.shape, states, generator)
        nxt = (
            self.state_coef * states
            + self.action_coef * actions
            + self.offset
            + self.noise_variance.sqrt() * noise
        )
        return nxt, rewards

    # --- exact quantities -----------------------------------------------------------------------
    def state_moments(self, gain: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
        """``E[x_t]``, ``E[x_t^2]`` (``... x T``, ``t < T``) under ``a ~ N(gain x, std^2)``."""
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
        """Exact expected cost of a linear-Gaussian policy (with ``gain`` and ``std``)."""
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
        """
        gain, std = policy.gain, policy.std
        _, second = self.state_moments(gain.detach(), std.detach())
        var = std.detach().square()
        g_natural = torch.diag_embed(
            torch.stack([second.sum(-1) / var, 2 * self.horizon / var + 0 * second.sum(-1)], -1)
        )
        jac = torch.stack([_jacobian(gain, policy), _jacobian(std, policy)], -2)  # batch x 2 x n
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
