"""Gymnasium environments as tasks: batched, seeded episodes through gymnasium's vector envs."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.validation import check_int

__all__ = ["GymTask"]

#: how sub-environments are run: gymnasium's native vector env where the env registers one
VECTORIZATIONS = ("auto", "sync", "async")


def _gymnasium():
    try:
        import gymnasium
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise UnsupportedError("tasks.GymTask needs gymnasium (`pip install gymnasium`).") from exc
    return gymnasium


class GymTask:
    """A gymnasium environment (an id or an ``Env``) for :func:`tasks.rollout`.

    Each sampled path is one episode: it ends when the environment says ``terminated`` or
    ``truncated`` (a time limit), or after ``horizon`` steps. Rollouts step ``num_paths``
    sub-environments at once through gymnasium's vector envs (the environment's native vector
    entry point where it registers one, else ``SyncVectorEnv``; ``vectorization="async"`` for
    ``AsyncVectorEnv``); each sub-environment runs exactly one episode, so no autoreset
    transition enters a path. The resets are seeded from the rollout's ``torch.Generator``, so
    rollouts are reproducible.

    Spaces: observations ``Box`` (flattened) or ``Discrete`` (one-hot encoded for the policy, kept
    as the integer the environment returned in :attr:`Paths.observations`); actions ``Discrete``
    (an index, carried as a float ``... x 1``) or ``Box``. A ``Box`` action is clipped to the
    space's bounds when the environment is stepped; the path records the policy's unclipped
    action, so its log-probability and score are exact.

    Args:
        env: a registered gymnasium id (``"CartPole-v1"``) or a ``gymnasium.Env``. An ``Env`` is
            copied for each sub-environment (``copy.deepcopy``).
        horizon: the longest episode; by default the environment's time limit
            (``spec.max_episode_steps``), which must then exist.
        vectorization: ``"auto"`` (default), ``"sync"`` or ``"async"``.
        check: run gymnasium's environment checker on one instance first (default ``True``).
        **make_kwargs: passed to ``gymnasium.make`` / ``gymnasium.make_vec`` with an id.

    Raises:
        UnsupportedError: an unsupported space, or an environment the checker refuses.
        InputDataError: a bad ``horizon`` or ``vectorization``, or no time limit and no
            ``horizon``.
    """

    maximize = True

    def __init__(
        self,
        env,
        *,
        horizon: int | None = None,
        vectorization: str = "auto",
        check: bool = True,
        **make_kwargs,
    ) -> None:
        gym = _gymnasium()
        if vectorization not in VECTORIZATIONS:
            raise InputDataError(
                f"Expected `vectorization` to be one of {VECTORIZATIONS}, got {vectorization!r}."
            )
        if isinstance(env, str):
            try:
                probe = gym.make(env, **make_kwargs)
            except gym.error.Error as exc:
                raise InputDataError(f"Cannot make the gymnasium env `env` {env!r}: {exc}") from exc
            self.env_id = env
        elif isinstance(env, gym.Env):
            if make_kwargs:
                raise InputDataError(
                    f"`make_kwargs` ({sorted(make_kwargs)}) apply to an env id, not to an Env."
                )
            probe = env
            self.env_id = None
        else:
            raise UnsupportedError(
                f"Expected `env` to be a gymnasium id or gymnasium.Env, got {type(env).__name__}."
            )
        self.make_kwargs = dict(make_kwargs)
        self._env = env if self.env_id is None else None
        self.vectorization = vectorization
        self.observation_space = probe.observation_space
        self.action_space = probe.action_space
        self._check_spaces(gym)
        if check:
            self._check_env(gym, probe)
        limit = getattr(probe.spec, "max_episode_steps", None) if probe.spec is not None else None
        if horizon is None:
            if limit is None:
                raise InputDataError(
                    "The env has no time limit (spec.max_episode_steps); give `horizon`."
                )
            horizon = limit
        self.horizon = check_int(horizon, "horizon", minimum=1)
        if self.env_id is not None:
            probe.close()

    # -- spaces ------------------------------------------------------------------------------
    def _check_spaces(self, gym) -> None:
        spaces = gym.spaces
        obs, act = self.observation_space, self.action_space
        if not isinstance(obs, spaces.Box | spaces.Discrete):
            raise UnsupportedError(
                f"tasks.GymTask supports Box or Discrete observations, got {type(obs).__name__}."
            )
        if not isinstance(act, spaces.Box | spaces.Discrete):
            raise UnsupportedError(
                f"tasks.GymTask supports Discrete or Box actions, got {type(act).__name__}."
            )

    def _check_env(self, gym, env) -> None:
        from gymnasium.utils.env_checker import check_env

        target = (
            copy.deepcopy(env.unwrapped)
            if self.env_id is None
            else gym.make(self.env_id, **self.make_kwargs).unwrapped
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                check_env(target, skip_render_check=True)
            except Exception as exc:  # the checker raises assorted errors
                raise UnsupportedError(
                    f"The gymnasium env `env` fails gymnasium's env checker: {exc}"
                ) from exc
            finally:
                target.close()

    @property
    def gym_error(self) -> type[Exception]:
        """gymnasium's error type (what its environments raise for bad calls)."""
        return _gymnasium().error.Error

    @property
    def discrete_observations(self) -> bool:
        return isinstance(self.observation_space, _gymnasium().spaces.Discrete)

    @property
    def discrete_actions(self) -> bool:
        return isinstance(self.action_space, _gymnasium().spaces.Discrete)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        """The shape of one recorded observation (``(1,)`` for a Discrete space)."""
        if self.discrete_observations:
            return (1,)
        return (math.prod(self.observation_space.shape),)

    @property
    def observation_dim(self) -> int:
        """The width of the policy's input: the flattened Box, or the Discrete space's size."""
        if self.discrete_observations:
            return int(self.observation_space.n)
        return math.prod(self.observation_space.shape)

    @property
    def action_dim(self) -> int:
        """One index for a Discrete space, the Box's flattened size otherwise."""
        if self.discrete_actions:
            return 1
        return math.prod(self.action_space.shape)

    @property
    def num_actions(self) -> int | None:
        return int(self.action_space.n) if self.discrete_actions else None

    def features(self, observations: Tensor) -> Tensor:
        """The policy's input from recorded observations: one-hot for a Discrete space."""
        if not self.discrete_observations:
            return observations
        index = observations[..., 0].long()
        return torch.nn.functional.one_hot(index, self.observation_dim).to(observations.dtype)

    # -- stepping ----------------------------------------------------------------------------
    def make_env(self):
        """One environment: a fresh ``gymnasium.make`` of the id, or a copy of the ``Env``."""
        if self.env_id is not None:
            return _gymnasium().make(self.env_id, **self.make_kwargs)
        return copy.deepcopy(self._env)

    def make_vector_env(self, num_envs: int):
        """``num_envs`` sub-environments as one gymnasium vector env."""
        gym = _gymnasium()
        num_envs = check_int(num_envs, "num_envs", minimum=1)
        if self.env_id is not None:
            mode = None if self.vectorization == "auto" else self.vectorization
            try:
                return gym.make_vec(
                    self.env_id, num_envs=num_envs, vectorization_mode=mode, **self.make_kwargs
                )
            except (gym.error.Error, TypeError, ValueError):
                if mode is not None:
                    raise
                return gym.make_vec(
                    self.env_id, num_envs=num_envs, vectorization_mode="sync", **self.make_kwargs
                )
        fns = [lambda: copy.deepcopy(self._env) for _ in range(num_envs)]
        if self.vectorization == "async":
            return gym.vector.AsyncVectorEnv(fns)
        return gym.vector.SyncVectorEnv(fns)

    def check_actions(self, actions: Tensor) -> None:
        """Raise unless a policy's actions fit the action space (indices of a Discrete one)."""
        if not self.discrete_actions:
            return
        n = self.num_actions
        if not bool(((actions == actions.round()) & (actions >= 0) & (actions < n)).all()):
            raise InputDataError(
                f"`policy` gave actions outside the env's Discrete({n}) space (indices 0 to "
                f"{n - 1}); build it with num_actions={n}."
            )

    def env_action(self, actions: Tensor) -> np.ndarray:
        """What the vector env is stepped with: indices for Discrete, clipped Box actions."""
        if self.discrete_actions:
            return actions[..., 0].round().long().cpu().numpy()
        space = self.action_space
        flat = actions.detach().cpu().numpy().reshape(-1, *space.shape)
        return np.clip(flat, space.low, space.high).astype(space.dtype)

    def record_observation(self, obs, dtype: torch.dtype, device=None) -> Tensor:
        """Vector-env observations as ``num_envs x obs`` tensors, exactly as returned, on
        ``device`` (the policy's; the CPU by default)."""
        array = np.asarray(obs)
        device = torch.device("cpu") if device is None else device
        if self.discrete_observations:
            return torch.as_tensor(array, dtype=dtype, device=device).reshape(-1, 1)
        return torch.as_tensor(array, dtype=dtype, device=device).reshape(array.shape[0], -1)

    def __repr__(self) -> str:
        name = self.env_id if self.env_id is not None else type(self._env).__name__
        return f"GymTask({name!r}, horizon={self.horizon})"
