r"""Mountain car as the journal formulates it (section 8.2): gymnasium's ``MountainCar-v0`` with
uniform random starts and the state mapped to the unit square, optionally as 16 Gaussian features.

The dynamics, the reward (-1 per step) and the three actions are gymnasium's ``MountainCarEnv``,
which are those of Sutton and Barto (1998) that the journal uses:

.. math::
    \dot x_{t+1} = \mathrm{bound}[\dot x_t + 0.001 a_t - 0.0025 \cos(3 x_t)], \qquad
    x_{t+1} = \mathrm{bound}[x_t + \dot x_{t+1}],

with :math:`a_t \in \{-1, 0, 1\}` (gymnasium's actions 0, 1, 2), the velocity set to zero at the
left boundary and the episode ending when :math:`x_{t+1} \ge 0.5`. Two wrappers make it the
journal's task:

* :class:`UniformStart`: every episode starts from a position and a velocity drawn uniformly from
  their domains, :math:`[-1.2, 0.5) \times [-0.07, 0.07]`, with the env's own seeded
  ``np_random`` (gymnasium's own start is :math:`x_0 \sim U[-0.6, -0.4]`, :math:`\dot x_0 = 0`);
* :class:`UnitSquareState` (the state mapped to the unit square) or :class:`GaussianFeatures`
  (the 16 Gaussian features of that point, :func:`grid_features`).

:func:`mountain_car_task` builds the :class:`~tasks.GymTask`.
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.validation import check_int, check_real
from tasks.gym import GymTask

__all__ = [
    "GRID",
    "GRID_AS_PRINTED",
    "KAPPA",
    "POSITION_RANGE",
    "VELOCITY_RANGE",
    "GaussianFeatures",
    "UniformStart",
    "UnitSquareState",
    "grid_centres",
    "grid_features",
    "mountain_car_env",
    "mountain_car_task",
    "to_unit_square",
]

#: the position's domain (the journal's bounds; the goal is the right end)
POSITION_RANGE = (-1.2, 0.5)
#: the velocity's domain
VELOCITY_RANGE = (-0.07, 0.07)
#: the coordinates of the 4 x 4 grid of feature centres on each axis of the unit square: four
#: evenly spaced points from 0 to 1. The journal prints {0, 0.25, 0.5, 1}, which is not evenly
#: spaced and most likely a misprint; :data:`GRID_AS_PRINTED` keeps it for comparison.
GRID = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
#: the grid exactly as the journal prints it (section 8.2)
GRID_AS_PRINTED = (0.0, 0.25, 0.5, 1.0)
#: the features' width :math:`\kappa = 1.3 \times 0.25` (journal section 8.2)
KAPPA = 1.3 * 0.25


def grid_centres(grid=GRID) -> Tensor:
    """The ``len(grid)^2 x 2`` feature centres :math:`\\bar x_i`, position-major (float64)."""
    values = _check_grid(grid)
    return torch.tensor(list(itertools.product(values, values)), dtype=torch.float64)


def to_unit_square(state):
    r"""Map ``... x 2`` states :math:`(x, \dot x)` to the unit square (numpy or torch).

    .. math::
        \left(\frac{x + 1.2}{1.7}, \frac{\dot x + 0.07}{0.14}\right).

    The domain :math:`[-1.2, 0.5] \times [-0.07, 0.07]` goes to :math:`[0, 1]^2`; gymnasium's
    last position of an episode that reaches the goal can pass 0.5 (it clips at 0.6), which
    maps a little beyond 1.
    """
    lo = (POSITION_RANGE[0], VELOCITY_RANGE[0])
    width = (POSITION_RANGE[1] - POSITION_RANGE[0], VELOCITY_RANGE[1] - VELOCITY_RANGE[0])
    if isinstance(state, Tensor):
        lo_t = torch.tensor(lo, dtype=state.dtype, device=state.device)
        width_t = torch.tensor(width, dtype=state.dtype, device=state.device)
        return (state - lo_t) / width_t
    state = np.asarray(state, dtype=np.float64)
    return (state - np.array(lo)) / np.array(width)


def grid_features(unit_state: Tensor, centres: Tensor | None = None, kappa: float = KAPPA):
    r"""The Gaussian features of ``... x 2`` unit-square states, ``... x K`` (journal 8.2).

    .. math::
        \phi_i(x) = \exp\bigl(-\lVert x - \bar x_i \rVert^2 / (2 \kappa^2)\bigr),
        \qquad i = 1, \dots, K,

    with the centres :math:`\bar x_i` of :func:`grid_centres` (``K = 16``) by default.

    Args:
        unit_state: ``... x 2`` points of the unit square (a tensor or an array).
        centres: ``K x 2`` centres; default :func:`grid_centres`.
        kappa: the width :math:`\kappa > 0`.

    Example:
        >>> grid_features(torch.tensor([0.0, 0.0], dtype=torch.float64))[0].item()
        1.0
    """
    kappa = check_real(kappa, "kappa", minimum=0.0, strict=True)
    is_tensor = isinstance(unit_state, Tensor)
    x = unit_state if is_tensor else torch.as_tensor(np.asarray(unit_state, dtype=np.float64))
    if x.dim() < 1 or x.shape[-1] != 2:
        raise InputDataError(
            f"Expected `unit_state` of shape `... x 2` (position, velocity), got {tuple(x.shape)}."
        )
    c = grid_centres() if centres is None else torch.as_tensor(centres)
    if c.dim() != 2 or c.shape[-1] != 2:
        raise InputDataError(f"Expected `centres` of shape `K x 2`, got {tuple(c.shape)}.")
    c = c.to(dtype=x.dtype, device=x.device)
    d2 = (x.unsqueeze(-2) - c).square().sum(-1)
    out = torch.exp(-d2 / (2 * kappa**2))
    return out if is_tensor else out.numpy()


def _check_grid(grid) -> tuple[float, ...]:
    if isinstance(grid, str) or not isinstance(grid, tuple | list):
        raise InputDataError(
            f"Expected `grid` as a tuple of numbers in [0, 1], got {type(grid).__name__}."
        )
    values = tuple(check_real(g, f"grid[{i}]") for i, g in enumerate(grid))
    if not values or any(not 0.0 <= v <= 1.0 for v in values):
        raise InputDataError(f"Expected `grid` of at least one number in [0, 1], got {grid!r}.")
    return values


def _mountain_car_base(env) -> None:
    from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

    if not isinstance(env.unwrapped, MountainCarEnv):
        raise UnsupportedError(
            f"Expected `env` to wrap gymnasium's MountainCarEnv, got "
            f"{type(env.unwrapped).__name__}."
        )


class UniformStart(gym.Wrapper):
    """Start every episode from a position and a velocity uniform over their domains.

    The position is drawn from :data:`POSITION_RANGE` ``[-1.2, 0.5)`` and the velocity from
    :data:`VELOCITY_RANGE` ``[-0.07, 0.07)``, by the env's ``np_random`` after the env's own
    (seeded) reset: ``reset(seed=s)`` gives the same start for the same ``s``.

    Args:
        env: a gymnasium ``MountainCarEnv`` (possibly wrapped).
    """

    def __init__(self, env) -> None:
        _mountain_car_base(env)
        super().__init__(env)

    def reset(self, *, seed=None, options=None):
        _, info = self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        position = base.np_random.uniform(*POSITION_RANGE)
        velocity = base.np_random.uniform(*VELOCITY_RANGE)
        base.state = np.array([position, velocity], dtype=np.float64)
        return np.array(base.state, dtype=np.float32), info


class UnitSquareState(gym.ObservationWrapper):
    """The observation: the state mapped to the unit square (:func:`to_unit_square`), float64.

    The space is the image of the env's observation space (``[0, 1.06] x [0, 1]`` for
    gymnasium's, whose position runs to 0.6).
    """

    def __init__(self, env) -> None:
        _mountain_car_base(env)
        super().__init__(env)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(
            to_unit_square(space.low), to_unit_square(space.high), dtype=np.float64
        )

    def observation(self, observation):
        return to_unit_square(observation)


class GaussianFeatures(gym.ObservationWrapper):
    r"""The observation: the ``len(grid)^2`` Gaussian features of the unit-square state
    (:func:`grid_features`), a float64 ``Box`` in :math:`[0, 1]^K`.

    Args:
        env: a gymnasium ``MountainCarEnv`` (possibly wrapped) with the raw state as observation.
        grid: the centres' coordinates on each axis (default :data:`GRID`).
        kappa: the features' width (default :data:`KAPPA`).
    """

    def __init__(self, env, grid=GRID, kappa: float = KAPPA) -> None:
        _mountain_car_base(env)
        super().__init__(env)
        self.centres = grid_centres(grid)
        self.kappa = check_real(kappa, "kappa", minimum=0.0, strict=True)
        k = self.centres.shape[0]
        self.observation_space = gym.spaces.Box(0.0, 1.0, (k,), dtype=np.float64)

    def observation(self, observation):
        return grid_features(to_unit_square(observation), self.centres, self.kappa)


def mountain_car_env(horizon: int = 200, features: bool = True, grid=GRID, kappa: float = KAPPA):
    """The journal's mountain car as a gymnasium env: ``MountainCarEnv``, :class:`UniformStart`,
    then :class:`GaussianFeatures` (``features=True``) or :class:`UnitSquareState`, and a
    ``TimeLimit`` of ``horizon`` steps."""
    from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

    horizon = check_int(horizon, "horizon", minimum=1)
    if not isinstance(features, bool):
        raise InputDataError(f"Expected `features` to be True or False, got {features!r}.")
    env = UniformStart(MountainCarEnv())
    env = GaussianFeatures(env, grid, kappa) if features else UnitSquareState(env)
    return gym.wrappers.TimeLimit(env, max_episode_steps=horizon)


def mountain_car_task(
    horizon: int = 200, features: bool = True, grid=GRID, kappa: float = KAPPA, check: bool = True
) -> GymTask:
    """The journal's mountain car (section 8.2) as a :class:`~tasks.GymTask`.

    Args:
        horizon: the longest episode (the journal's limit is 200 steps).
        features: observations are the 16 Gaussian features (``True``) or the unit-square
            state (``False``: for a policy that computes the features itself and a state kernel
            on the state).
        grid: the centres' coordinates on each axis (default :data:`GRID`).
        kappa: the features' width (default :data:`KAPPA`).
        check: run gymnasium's env checker (see :class:`~tasks.GymTask`).

    Example:
        >>> task = mountain_car_task(features=False)
        >>> task.observation_dim, task.num_actions, task.horizon
        (2, 3, 200)
    """
    env = mountain_car_env(horizon, features, grid, kappa)
    return GymTask(env, horizon=horizon, check=check)
