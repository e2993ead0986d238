"""Neural-network policies: a multilayer perceptron from observations to an action law.

:class:`CategoricalMLPPolicy` (discrete actions: the network gives the logits) and
:class:`GaussianMLPPolicy` (continuous actions: the network gives the mean, a state-independent
log-standard deviation the spread). Both are one policy (``batch_shape = ()``) applied to
observations with any leading dimensions, e.g. ``M x T x obs`` for ``M`` paths of ``T`` steps.

Their scores come through ``torch.func``: :meth:`~policies.Policy.scores` vectorises
``grad(log_prob)`` over every step with ``vmap``. The module's ``forward`` is therefore the
log-probability *without* argument checks (data-dependent checks cannot run under ``vmap``); the
public methods check their arguments once, before any work, and then call it.

Initialisation (seeded by the constructor's ``generator``): orthogonal weights (Saxe et al. 2014)
with gain :math:`\\sqrt{2}` in the hidden layers and gain 0.01 in the output layer, zero biases
(the scheme of the PPO implementations of Stable-Baselines3 and cleanrl). The small output layer
makes the initial logits or means nearly zero: a nearly uniform categorical policy, a Gaussian
policy centred on zero. The weights are drawn in float64 and then rounded to ``dtype``, so a
float32 policy is its float64 twin rounded.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap
from torch.nn import functional

from bq.exceptions import InputDataError, UnsupportedError
from bq.validation import as_tensor, check_finite, check_generator, check_int
from policies.base import Policy
from policies.sampling import standard_normal

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)

#: the hidden layers' activations, by name
ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {
    "tanh": torch.tanh,
    "relu": torch.relu,
    "elu": functional.elu,
    "gelu": functional.gelu,
    "silu": functional.silu,
}
_HIDDEN_GAIN = math.sqrt(2.0)
_OUTPUT_GAIN = 0.01


def _check_hidden_sizes(hidden_sizes) -> tuple[int, ...]:
    if isinstance(hidden_sizes, Tensor | str) or not isinstance(
        hidden_sizes, tuple | list | torch.Size
    ):
        raise InputDataError(
            "Expected `hidden_sizes` to be a tuple of positive integers, got "
            f"{type(hidden_sizes).__name__} {hidden_sizes!r}."
        )
    return tuple(check_int(h, f"hidden_sizes[{i}]", minimum=1) for i, h in enumerate(hidden_sizes))


def _check_activation(activation) -> str:
    if not isinstance(activation, str):
        raise UnsupportedError(
            f"Expected `activation` to be one of {sorted(ACTIVATIONS)} (a string), got "
            f"{type(activation).__name__} {activation!r}."
        )
    if activation not in ACTIVATIONS:
        raise InputDataError(
            f"Expected `activation` to be one of {sorted(ACTIVATIONS)}, got {activation!r}."
        )
    return activation


def _check_dtype(dtype) -> torch.dtype:
    if dtype not in (torch.float32, torch.float64):
        raise InputDataError(
            f"Expected `dtype` to be torch.float32 or torch.float64, got {dtype!r}."
        )
    return dtype


def _shape(tensor: Tensor) -> tuple[int, ...]:
    return tuple(tensor.shape)


class _MLPPolicy(Policy):
    """An MLP ``observation_dim -> hidden_sizes -> output_dim`` and the checks of its inputs.

    Subclasses define :meth:`_log_prob` (unchecked, ``vmap``-safe), :meth:`_check_actions`
    (shapes) and :meth:`_check_action_values` (values).
    """

    def __init__(
        self,
        observation_dim,
        output_dim: int,
        hidden_sizes,
        activation,
        dtype,
        generator,
    ) -> None:
        super().__init__()
        self.observation_dim = check_int(observation_dim, "observation_dim", minimum=1)
        self.hidden_sizes = _check_hidden_sizes(hidden_sizes)
        self.activation = _check_activation(activation)
        dtype = _check_dtype(dtype)
        check_generator(generator)
        sizes = (self.observation_dim, *self.hidden_sizes, output_dim)
        layers = []
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
            # skip_init: no draw from the global generator before our own initialisation
            layer = nn.utils.skip_init(nn.Linear, fan_in, fan_out, dtype=torch.float64)
            gain = _OUTPUT_GAIN if i == len(sizes) - 2 else _HIDDEN_GAIN
            with torch.no_grad():
                nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
                layer.bias.zero_()
            layers.append(layer.to(dtype))
        self.layers = nn.ModuleList(layers)

    @property
    def dtype(self) -> torch.dtype:
        return self.layers[0].weight.dtype

    def _net(self, states: Tensor) -> Tensor:
        """The network's output ``... x output_dim`` (no checks)."""
        act = ACTIVATIONS[self.activation]
        *hidden, last = self.layers  # no slicing: a sliced ModuleList is a new module per call
        h = states
        for layer in hidden:
            h = act(functional.linear(h, layer.weight, layer.bias))
        return functional.linear(h, last.weight, last.bias)

    def _net_rows(self, states: Tensor) -> Tensor:
        """:meth:`_net` on ``K x obs`` states, every row's output bit for bit the same whatever
        the other rows: row-wise products summed over each row, where a matrix product's
        rounding depends on the rows beside it, and the activation applied to each row alone,
        where a vectorised kernel rounds a row by its place in the batch. The draws of
        :meth:`sample` for one state and of :meth:`sample_each` use it, so that episodes stepped
        together act as episodes stepped one by one."""
        act = ACTIVATIONS[self.activation]
        *hidden, last = self.layers
        h = states
        for layer in hidden:
            pre = (h.unsqueeze(-2) * layer.weight).sum(-1) + layer.bias
            h = torch.cat([act(pre[i : i + 1]) for i in range(pre.shape[0])])
        return (h.unsqueeze(-2) * last.weight).sum(-1) + last.bias

    def _draw(self, output: Tensor, generator: torch.Generator | None) -> Tensor:
        """Actions ``N x A`` from the network's ``N x output_dim`` outputs, with ``generator``."""
        raise NotImplementedError

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw actions ``... x A`` (no graph) for ``... x obs`` states, seeded by
        ``generator`` (the rows in order). One state is evaluated by :meth:`_net_rows`, as each
        row of :meth:`sample_each` is; more at once by the batched :meth:`_net`."""
        check_generator(generator)
        states = self._check_states(states)
        lead = states.shape[:-1]
        flat = states.reshape(-1, self.observation_dim)
        with torch.no_grad():
            output = self._net_rows(flat) if flat.shape[0] == 1 else self._net(flat)
            drawn = self._draw(output, generator)
        return drawn.reshape(*lead, drawn.shape[-1])

    def sample_each(self, states: Tensor, generators) -> Tensor:
        """One action per row of ``K x obs`` states, row ``i`` drawn with ``generators[i]``,
        from one evaluation of the network for all rows; row ``i`` is bit for bit
        ``sample(states[i:i + 1], generators[i])`` (see :meth:`policies.Policy.sample_each`)."""
        states = self._check_states(states)
        if states.dim() != 2 or len(generators) != states.shape[0]:
            raise InputDataError(
                f"Expected `states` of shape `K x {self.observation_dim}` and K generators, got "
                f"states of shape {_shape(states)} and {len(generators)} generators."
            )
        for generator in generators:
            check_generator(generator)
        with torch.no_grad():
            output = self._net_rows(states)
            return torch.cat([self._draw(output[i : i + 1], g) for i, g in enumerate(generators)])

    # --- checks ----------------------------------------------------------------------------
    def _check_states(self, states, values: bool = True) -> Tensor:
        like = self.layers[0].weight
        states = as_tensor(states, "states", like=like)
        if states.dim() < 1 or states.shape[-1] != self.observation_dim:
            raise InputDataError(
                f"Expected `states` of shape `... x {self.observation_dim}` (observation_dim = "
                f"{self.observation_dim}), got {_shape(states)}."
            )
        return check_finite(states, "states") if values else states

    def _check_actions(self, actions) -> Tensor:
        raise NotImplementedError

    def _check_action_values(self, actions: Tensor) -> Tensor:
        raise NotImplementedError

    def _inputs(self, states, actions, values: bool = True) -> tuple[Tensor, Tensor]:
        """Checked ``states`` and ``actions``, broadcast to common leading dimensions."""
        states = self._check_states(states, values)
        actions = self._check_actions(actions)
        try:
            lead = torch.broadcast_shapes(states.shape[:-1], actions.shape[:-1])
        except RuntimeError:
            raise InputDataError(
                f"Expected `actions` with leading dimensions that broadcast with those of "
                f"`states` {_shape(states)[:-1]}, got {_shape(actions)}."
            ) from None
        if values:
            self._check_action_values(actions)
        return (
            states.expand(*lead, states.shape[-1]),
            actions.expand(*lead, actions.shape[-1]),
        )

    # --- the policy ------------------------------------------------------------------------
    def _log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        raise NotImplementedError

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        """The log-probability *without argument checks*: the function that ``torch.func``
        differentiates for :meth:`scores`. Call :meth:`log_prob` for checked inputs."""
        return self._log_prob(states, actions)

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        """Log-probability ``...`` of ``... x A`` actions in ``... x obs`` states (the leading
        dimensions broadcast)."""
        states, actions = self._inputs(states, actions)
        return self._log_prob(states, actions)

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Per-step scores :math:`\\nabla_\\theta \\log \\mu(a \\mid x; \\theta)`, ``... x n``.

        ``torch.func.vmap`` of ``torch.func.grad`` over every step (see
        :meth:`policies.Policy.scores`), in the policy's dtype; entries in the order of
        ``parameters()`` (the order of :attr:`theta`).
        """
        states, actions = self._inputs(states, actions)
        return self._scores(states, actions)

    def _scores(self, states: Tensor, actions: Tensor) -> Tensor:
        """Checked ``... x obs`` states and ``... x A`` actions of equal leading shape."""
        if states.shape[:-1].numel() == 0:
            return states.new_zeros((*states.shape[:-1], self.num_parameters))
        return Policy.scores(self, states, actions)

    def path_scores(self, states: Tensor, actions: Tensor, mask: Tensor | None = None) -> Tensor:
        """Path scores :math:`u = \\sum_t m_t \\nabla_\\theta \\log \\mu(a_t \\mid x_t; \\theta)`
        (journal eq. 5 over the steps that happened), ``... x M x n``.

        ``torch.func.vmap`` over paths of ``torch.func.grad`` of each path's masked
        log-likelihood: the per-step scores (``... x M x T x n``) are never formed.

        Args:
            states: ``... x M x T x obs`` observations.
            actions: ``... x M x T x A`` actions (the same leading shape).
            mask: ``... x M x T``, true (or 1) for steps that happened; ``None`` for all steps.
                Steps where it is false may hold anything (padding, even NaN): they are
                neither checked nor counted.

        Returns:
            ``... x M x n`` scores, in the policy's dtype.

        Raises:
            InputDataError: a shape is wrong, ``mask`` is not boolean or 0/1, or a step that
                happened has a non-finite observation or an invalid action.
        """
        states, actions = self._check_states(states, values=False), self._check_actions(actions)
        if states.dim() < 3:
            raise InputDataError(
                f"Expected `states` of shape `... x M x T x {self.observation_dim}`, got "
                f"{_shape(states)}."
            )
        lead = states.shape[:-1]
        if actions.shape[:-1] != lead:
            raise InputDataError(
                f"Expected `actions` of shape `... x M x T x A` with `... x M x T` = "
                f"{tuple(lead)} as `states`, got {_shape(actions)}."
            )
        if mask is None:
            mask = torch.ones(lead, dtype=torch.bool, device=states.device)
        mask = self._check_mask(mask, lead)
        # steps that did not happen become a valid zero observation and action (whatever they
        # held), so that only the steps that happened are checked and none can poison a sum
        keep = mask.unsqueeze(-1)
        states = check_finite(torch.where(keep, states, 0), "states")
        actions = self._check_action_values(torch.where(keep, actions, 0))
        paths, steps = lead[:-1].numel(), lead[-1]
        if paths == 0:
            return states.new_zeros((*lead[:-1], self.num_parameters))
        params = {name: p.detach() for name, p in self.named_parameters()}

        def path_log_likelihood(p, s, a, m):
            # `where`, not a product: a step that did not happen adds exactly zero
            return torch.where(m, functional_call(self, p, (s, a)), 0).sum()

        grads = vmap(grad(path_log_likelihood), in_dims=(None, 0, 0, 0))(
            params,
            states.reshape(paths, steps, states.shape[-1]),
            actions.reshape(paths, steps, actions.shape[-1]),
            mask.reshape(paths, steps),
        )
        parts = [grads[name].reshape(paths, -1) for name in params]
        return torch.cat(parts, dim=-1).reshape(*lead[:-1], -1)

    @staticmethod
    def _check_mask(mask, lead: torch.Size) -> Tensor:
        if not isinstance(mask, Tensor):
            raise UnsupportedError(f"Expected `mask` to be a tensor, got {type(mask).__name__}.")
        if mask.shape != lead:
            raise InputDataError(
                f"Expected `mask` of shape `... x M x T` = {tuple(lead)} (that of `states`), "
                f"got {_shape(mask)}."
            )
        if mask.dtype == torch.bool:
            return mask
        if mask.is_complex() or not ((mask == 0) | (mask == 1)).all():
            raise InputDataError(
                f"Expected `mask` to be boolean or to hold only 0 and 1, got dtype {mask.dtype} "
                "with other values."
            )
        return mask != 0


class CategoricalMLPPolicy(_MLPPolicy):
    r"""A softmax policy over ``num_actions`` discrete actions, logits from an MLP.

    .. math::
        \mu(a \mid x; \theta) = \mathrm{softmax}(f_\theta(x))_a, \qquad
        f_\theta: \mathbb{R}^{\mathrm{obs}} \to \mathbb{R}^{\mathrm{num\_actions}}.

    Actions are integer indices ``0 .. num_actions - 1`` carried as the policy interface's
    ``... x A`` tensors with ``A = 1``: :meth:`sample` returns them as floats of the policy's
    dtype; :meth:`log_prob`, :meth:`scores` and :meth:`path_scores` accept integer-valued floats or
    integer tensors, and check that the values are whole numbers in range.

    :math:`\theta` is the layers' weights and biases in ``parameters()`` order
    (``layers.0.weight``, ``layers.0.bias``, ...). Initialisation: see :mod:`policies.mlp`
    (orthogonal, output gain 0.01, so the initial policy is nearly uniform).

    Args:
        observation_dim: the observation width (an integer >= 1).
        num_actions: the number of actions (an integer >= 1).
        hidden_sizes: the hidden layers' widths (positive integers; ``()`` for a linear softmax).
        activation: the hidden layers' activation, one of ``"tanh"``, ``"relu"``, ``"elu"``,
            ``"gelu"``, ``"silu"``.
        dtype: ``torch.float64`` (default) or ``torch.float32``.
        generator: draws the initial weights (``None``: torch's global generator).

    Raises:
        InputDataError: a size is not a positive integer, ``activation`` is unknown or
            ``dtype`` is not float32 or float64.
        UnsupportedError: ``generator`` is not a ``torch.Generator``, ``activation`` not a string.

    Example:
        >>> policy = CategoricalMLPPolicy(4, 2, hidden_sizes=(8,),
        ...                               generator=torch.Generator().manual_seed(0))
        >>> policy.num_parameters
        58
        >>> states = torch.zeros(3, 5, 4, dtype=torch.float64)
        >>> actions = policy.sample(states, torch.Generator().manual_seed(1))
        >>> actions.shape, policy.scores(states, actions).shape
        (torch.Size([3, 5, 1]), torch.Size([3, 5, 58]))
    """

    def __init__(
        self,
        observation_dim,
        num_actions,
        hidden_sizes=(32, 32),
        activation="tanh",
        dtype=torch.float64,
        generator: torch.Generator | None = None,
    ) -> None:
        num_actions = check_int(num_actions, "num_actions", minimum=1)
        super().__init__(observation_dim, num_actions, hidden_sizes, activation, dtype, generator)
        self.num_actions = num_actions

    def _check_actions(self, actions) -> Tensor:
        actions = as_tensor(actions, "actions", like=self.layers[0].weight)
        if actions.dim() < 1 or actions.shape[-1] != 1:
            raise InputDataError(
                f"Expected `actions` of shape `... x 1` (action indices), got {_shape(actions)}."
            )
        return actions

    def _check_action_values(self, actions: Tensor) -> Tensor:
        bad = ~((actions >= 0) & (actions < self.num_actions) & (actions == actions.round()))
        if bad.any():
            first = actions[bad][0].item()
            raise InputDataError(
                f"Expected `actions` to hold integer action indices in 0 .. "
                f"{self.num_actions - 1}, got {bad.sum().item()} other value(s), e.g. {first!r}."
            )
        return actions

    def logits(self, states: Tensor) -> Tensor:
        """The normalised log-probabilities of every action, ``... x num_actions``."""
        return torch.log_softmax(self._net(self._check_states(states)), -1)

    def probs(self, states: Tensor) -> Tensor:
        """The action probabilities ``... x num_actions``."""
        return torch.softmax(self._net(self._check_states(states)), -1)

    def _log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        log_p = torch.log_softmax(self._net(states), -1)
        return log_p.gather(-1, actions.long()).squeeze(-1)

    def _draw(self, output: Tensor, generator: torch.Generator | None) -> Tensor:
        """Action indices ``N x 1`` (floats of the policy's dtype): ``torch.multinomial`` of
        the softmax, with ``generator``, so a seed fixes them."""
        if output.shape[0] == 0:
            return output.new_zeros((0, 1))
        probs = torch.softmax(output, -1)
        return torch.multinomial(probs, 1, generator=generator).to(output.dtype)


class GaussianMLPPolicy(_MLPPolicy):
    r"""A diagonal Gaussian policy, mean from an MLP and a state-independent log-std.

    .. math::
        a \sim \mathcal{N}\big(f_\theta(x), \mathrm{diag}(e^{2 \ell})\big), \qquad
        \ell \in \mathbb{R}^{\mathrm{action\_dim}}.

    Action bounds: none are applied here. Actions are unbounded Gaussian draws (no squashing);
    an environment adapter clips them to the action space's bounds when it steps the
    environment and records the *unclipped* draw, so that the log-likelihood and the scores are
    exactly those of the recorded action.

    :math:`\theta` is ``log_std``, then the layers' weights and biases (``parameters()`` order).
    Initialisation: see :mod:`policies.mlp` (orthogonal, output gain 0.01, so the initial mean is
    nearly zero).

    Args:
        observation_dim: the observation width (an integer >= 1).
        action_dim: the action width (an integer >= 1).
        hidden_sizes: the hidden layers' widths (positive integers; ``()`` for a linear mean).
        activation: the hidden layers' activation, one of ``"tanh"``, ``"relu"``, ``"elu"``,
            ``"gelu"``, ``"silu"``.
        log_std: the initial log-standard deviation, a number or ``action_dim`` values.
        dtype: ``torch.float64`` (default) or ``torch.float32``.
        generator: draws the initial weights (``None``: torch's global generator).

    Raises:
        InputDataError: a size is not a positive integer, ``activation`` is unknown,
            ``log_std`` is not finite or of the wrong shape, or ``dtype`` is not float32 or
            float64.
        UnsupportedError: ``generator`` is not a ``torch.Generator``, ``activation`` not a string.

    Example:
        >>> policy = GaussianMLPPolicy(3, 1, hidden_sizes=(8,),
        ...                            generator=torch.Generator().manual_seed(0))
        >>> policy.num_parameters
        42
        >>> states = torch.zeros(2, 3, dtype=torch.float64)
        >>> policy.sample(states, torch.Generator().manual_seed(1)).shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        observation_dim,
        action_dim,
        hidden_sizes=(32, 32),
        activation="tanh",
        log_std=0.0,
        dtype=torch.float64,
        generator: torch.Generator | None = None,
    ) -> None:
        action_dim = check_int(action_dim, "action_dim", minimum=1)
        dtype = _check_dtype(dtype)
        log_std = check_finite(as_tensor(log_std, "log_std", dtype=dtype), "log_std")
        if log_std.shape not in ((), (1,), (action_dim,)):
            raise InputDataError(
                f"Expected `log_std` to be a number or {action_dim} value(s) (action_dim), got "
                f"shape {_shape(log_std)}."
            )
        super().__init__(observation_dim, action_dim, hidden_sizes, activation, dtype, generator)
        self.action_dim = action_dim
        self.log_std = nn.Parameter(log_std.detach().expand(action_dim).clone())

    @property
    def std(self) -> Tensor:
        """The standard deviations ``exp(log_std)``, ``action_dim``."""
        return self.log_std.exp()

    def _check_actions(self, actions) -> Tensor:
        actions = as_tensor(actions, "actions", like=self.log_std)
        if actions.dim() < 1 or actions.shape[-1] != self.action_dim:
            raise InputDataError(
                f"Expected `actions` of shape `... x {self.action_dim}` (action_dim = "
                f"{self.action_dim}), got {_shape(actions)}."
            )
        return actions

    def _check_action_values(self, actions: Tensor) -> Tensor:
        return check_finite(actions, "actions")

    def mean(self, states: Tensor) -> Tensor:
        """The mean action ``... x action_dim`` in ``... x obs`` states."""
        return self._net(self._check_states(states))

    def _log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        z = (actions - self._net(states)) * torch.exp(-self.log_std)
        return (-0.5 * z.square() - self.log_std - _LOG_SQRT_2PI).sum(-1)

    def _draw(self, output: Tensor, generator: torch.Generator | None) -> Tensor:
        """Unbounded actions ``N x action_dim`` about the means ``output``, with ``generator``."""
        return output + self.log_std.exp() * standard_normal(output.shape, output, generator)


__all__ = ["ACTIVATIONS", "CategoricalMLPPolicy", "GaussianMLPPolicy"]
