"""The episode-sampler interface: episodes of a gymnasium task, each a function of its seed."""

from __future__ import annotations

import abc
import copy

import numpy as np
import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from policies.base import Policy
from tasks.episodes import check_seed, collate_episodes
from tasks.gym import GymTask
from tasks.rollout import Paths, check_one_policy

__all__ = ["EpisodeSampler"]


class EpisodeSampler(abc.ABC):
    """Runs episodes of a :class:`~tasks.GymTask` under a policy, one per seed.

    The sampler sits between an optimiser and the environment. It holds a copy of ``policy`` (its
    architecture); each call of :meth:`sample` sets the copy's parameters to ``theta`` and runs
    one episode per seed. An episode is a function of its parameters and its seed only (see
    :mod:`tasks.episodes`), so every implementation returns the same paths, bit for bit: in
    process (:class:`~tasks.samplers.InProcessSampler`), on gymnasium's ``AsyncVectorEnv``
    (:class:`~tasks.samplers.VectorEnvSampler`) or on Ray actors
    (:class:`~tasks.samplers.RaySampler`).

    Samplers keep their environments (and processes) alive between calls; :meth:`close` (or a
    ``with`` block) releases them.

    Subclasses implement :meth:`_run`.
    """

    def __init__(self, task: GymTask, policy: Policy) -> None:
        if not isinstance(task, GymTask):
            raise UnsupportedError(
                f"Expected `task` to be a tasks.GymTask, got {type(task).__name__}."
            )
        check_one_policy(policy, "An episode sampler runs")
        self.task = task
        self.policy = copy.deepcopy(policy)
        self.closed = False

    @property
    def num_parameters(self) -> int:
        return self.policy.num_parameters

    def sample(self, theta: Tensor, seeds, *, scores: bool = True) -> Paths:
        """One episode per seed under the policy with parameters ``theta``.

        Args:
            theta: ``n`` parameters, or ``B x n`` for ``B`` policies.
            seeds: ``M`` episode seeds (integers in ``[0, 2**63)``, e.g. from
                :func:`tasks.episode_seeds`), or ``B x M`` with a batch of policies: row ``b``
                runs under ``theta[b]``.
            scores: compute the per-step scores (``False``: ``step_scores`` are ``... x 0``).

        Returns:
            :class:`~tasks.Paths` of shape ``M`` (or ``B x M``) ``x T``, padded to the longest
            episode, with a ``mask``.
        """
        if self.closed:
            raise InputDataError(f"This {type(self).__name__} is closed.")
        if not isinstance(scores, bool):
            raise InputDataError(f"Expected `scores` to be True or False, got {scores!r}.")
        rows, table, shape = self._check(theta, seeds)
        jobs = [(b, s) for b, row in enumerate(table) for s in row]
        episodes = self._run(rows, jobs, scores)
        return collate_episodes(episodes, shape)

    def _check(self, theta, seeds) -> tuple[Tensor, list[list[int]], tuple[int, ...]]:
        n = self.num_parameters
        dtype = self.policy.theta.dtype
        if not isinstance(theta, Tensor) or theta.dim() not in (1, 2) or theta.shape[-1] != n:
            got = tuple(theta.shape) if isinstance(theta, Tensor) else type(theta).__name__
            raise InputDataError(f"Expected `theta` of shape `n` or `B x n` (n = {n}), got {got}.")
        if not bool(torch.isfinite(theta).all()):
            raise InputDataError("Expected `theta` to be finite, got NaN or infinite entries.")
        array = np.asarray(seeds.tolist() if isinstance(seeds, Tensor) else seeds, dtype=object)
        if array.ndim != theta.dim() or array.size == 0:
            raise InputDataError(
                f"Expected `seeds` of shape {'M' if theta.dim() == 1 else 'B x M'} (one row of "
                f"seeds per row of `theta`), got an array of shape {array.shape}."
            )
        if theta.dim() == 2 and array.shape[0] != theta.shape[0]:
            raise InputDataError(
                f"Expected one row of `seeds` per row of `theta` ({theta.shape[0]}), got "
                f"{array.shape[0]}."
            )
        rows = theta.detach().to(dtype).reshape(-1, n)
        table = [[check_seed(s, "seeds") for s in row] for row in array.reshape(rows.shape[0], -1)]
        return rows, table, tuple(array.shape)

    @abc.abstractmethod
    def _run(
        self, theta: Tensor, jobs: list[tuple[int, int]], scores: bool
    ) -> list[dict[str, Tensor]]:
        """Run ``jobs`` (``(row of theta, seed)`` pairs); return their episodes in order."""

    def close(self) -> None:
        """Release the environments and processes (idempotent)."""
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.task!r})"
