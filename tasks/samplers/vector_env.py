"""Episodes on gymnasium's ``AsyncVectorEnv``: sub-environments in subprocesses of this machine."""

from __future__ import annotations

import copy
from collections import deque

import numpy as np
import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.validation import check_int
from tasks.episodes import EpisodeRecorder
from tasks.samplers.base import EpisodeSampler

__all__ = ["VectorEnvSampler"]

#: the seed an idle sub-environment is reset with (its steps are discarded)
IDLE_SEED = 0


class VectorEnvSampler(EpisodeSampler):
    """Episodes on ``num_envs`` sub-environments stepped in parallel by gymnasium's
    ``AsyncVectorEnv`` (one subprocess each), the policy evaluated in this process.

    The vector env runs without autoreset: when a sub-environment's episode ends it is reset
    with the seed of the next episode waiting, and once none waits it idles (reset with a fixed
    seed, stepped with a fixed action, its steps discarded) until the last episode ends. The
    environments stay alive between calls.

    This pays where stepping the environment costs more than the inter-process round trip of a
    step (physics simulators); a cheap environment such as CartPole runs faster in process
    (docs/benchmarks.md).

    Args:
        task: a :class:`~tasks.GymTask`.
        policy: the policy whose architecture the episodes run under (copied).
        num_envs: sub-environments (subprocesses), an integer >= 1.
        context: the ``multiprocessing`` start method (``None``: the platform's default).
    """

    def __init__(self, task, policy, num_envs: int = 2, *, context: str | None = None) -> None:
        super().__init__(task, policy)
        self.num_envs = check_int(num_envs, "num_envs", minimum=1)
        if context is not None and not isinstance(context, str):
            raise InputDataError(
                f"Expected `context` a multiprocessing start method or None, got {context!r}."
            )
        self.context = context
        self._env = None
        self._idle_action = task.env_action(
            torch.zeros(1, task.action_dim, dtype=torch.float64, device="cpu")
        )[0]

    def _vector_env(self):
        if self._env is None:
            import gymnasium

            self._env = gymnasium.vector.AsyncVectorEnv(
                [self.task.make_env for _ in range(self.num_envs)],
                autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED,
                context=self.context,
            )
        return self._env

    def _run(self, theta: Tensor, jobs, scores: bool):
        try:
            return self._episodes(self._vector_env(), theta, jobs, scores)
        except BaseException:
            # a sub-environment that raised, or an interrupted step, leaves the vector env
            # unusable: the next call starts new ones
            if self._env is not None:
                self._env.close(terminate=True)
                self._env = None
            raise

    def _episodes(self, env, theta: Tensor, jobs, scores: bool):
        n = self.num_envs
        like = next(iter(self.policy.parameters()))
        dtype, device = like.dtype, like.device
        rows = {}  # one policy per row of theta met in this call

        def policy_of(b):
            if b not in rows:
                rows[b] = self.policy if not rows else copy.deepcopy(self.policy)
                rows[b].theta = theta[b]
            return rows[b]

        waiting = deque(range(len(jobs)))
        slots: list[tuple[int, EpisodeRecorder] | None] = [None] * n
        results: list = [None] * len(jobs)

        def reset(which) -> None:
            seeds, mask = [None] * n, np.zeros(n, dtype=bool)
            for j in which:
                mask[j] = True
                if waiting:
                    k = waiting.popleft()
                    slots[j] = (
                        k,
                        EpisodeRecorder(self.task, jobs[k][1], dtype, device),
                    )
                    seeds[j] = slots[j][1].env_seed
                else:
                    slots[j], seeds[j] = None, IDLE_SEED
            observations, _ = env.reset(seed=seeds, options={"reset_mask": mask})
            for j in which:
                if slots[j] is not None:
                    slots[j][1].start(observations[j])

        reset(range(n))
        with torch.no_grad():
            while any(slot is not None for slot in slots):
                actions = [
                    self._idle_action if slot is None else slot[1].act(policy_of(jobs[slot[0]][0]))
                    for slot in slots
                ]
                observations, rewards, terminated, truncated, _ = env.step(np.stack(actions))
                ended = []
                for j, slot in enumerate(slots):
                    if slot is None:
                        if terminated[j] or truncated[j]:
                            ended.append(j)
                        continue
                    k, episode = slot
                    episode.record(observations[j], rewards[j], terminated[j], truncated[j])
                    if episode.done:
                        results[k] = episode.result(policy_of(jobs[k][0]), scores)
                        slots[j] = None
                        ended.append(j)
                # an ended sub-environment takes the next episode, or idles while others run
                if ended and (waiting or any(slot is not None for slot in slots)):
                    reset(ended)
        return results

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
        super().close()

    def __repr__(self) -> str:
        return f"VectorEnvSampler({self.task!r}, num_envs={self.num_envs})"
