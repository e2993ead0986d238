"""One episode as a pure function of the policy's parameters and the episode's seed.

This is the unit of work of the episode samplers (:mod:`tasks.samplers`). An episode of a
:class:`~tasks.GymTask` depends on nothing but its seed: the environment is reset with it, and the
policy's actions are drawn from a ``torch.Generator`` seeded from it. Every step computes the
policy on that episode's observation alone, and the scores of an episode are computed on its own
steps, so an episode comes out bit for bit the same whichever process, worker or sub-environment
runs it, and whatever other episodes run beside it. (Batched matrix products are not invariant to
the batch they are part of: a row's result can differ in the last bit.)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.validation import check_int
from tasks.rollout import Paths, unflatten_paths

__all__ = ["EpisodeRecorder", "collate_episodes", "episode_seeds", "run_episode", "run_episodes"]

#: episode seeds are non-negative integers below this bound (63 bits: a torch seed and a numpy one)
SEED_BOUND = 2**63

#: the streams of episode seeds: the training episodes and the evaluation episodes of a run
STREAMS = {"train": 0, "evaluation": 1}


def episode_seeds(
    seed: int, update: int, count: int, *, start: int = 0, stream: str = "train"
) -> list[int]:
    """The seeds of episodes ``start, ..., start + count - 1`` of update ``update`` of a run
    seeded ``seed``.

    Each is drawn by ``numpy.random.SeedSequence`` from the tuple ``(stream, seed, update,
    index)``, so that episodes of different updates, indices or streams are independent and an
    episode's seed does not depend on how the episodes are shared out.

    Example:
        >>> episode_seeds(0, 3, 2) == episode_seeds(0, 3, 3)[:2]
        True
        >>> episode_seeds(0, 3, 1, start=1) == episode_seeds(0, 3, 2)[1:]
        True
    """
    seed = check_int(seed, "seed", minimum=0)
    update = check_int(update, "update", minimum=0)
    count = check_int(count, "count", minimum=0)
    start = check_int(start, "start", minimum=0)
    if stream not in STREAMS:
        raise InputDataError(f"Expected `stream` to be one of {sorted(STREAMS)}, got {stream!r}.")
    out = []
    for index in range(start, start + count):
        words = np.random.SeedSequence((STREAMS[stream], seed, update, index)).generate_state(2)
        out.append(_join(words))
    return out


def _join(words: np.ndarray) -> int:
    """Two 32-bit words as one integer below :data:`SEED_BOUND`."""
    return ((int(words[0]) << 32) | int(words[1])) % SEED_BOUND


def check_seed(seed, name: str = "seed") -> int:
    """``seed`` as an ``int`` in ``[0, 2**63)``: an integer, never a float (a float above
    ``2**53`` would be another seed)."""
    if isinstance(seed, np.integer):
        seed = int(seed)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InputDataError(f"Expected `{name}` to hold integers, got {seed!r}.")
    seed = check_int(seed, name, minimum=0)
    if seed >= SEED_BOUND:
        raise InputDataError(f"Expected `{name}` below 2**63, got {seed}.")
    return seed


class EpisodeRecorder:
    """One episode of ``task`` in progress: the seeded draws of its actions and its records.

    A sampler resets an environment with :attr:`env_seed`, passes the observation to
    :meth:`start`, then alternates :meth:`act` (the action to step the environment with) and
    :meth:`record` (what the step returned) until :attr:`done`; :meth:`result` gives the
    episode's tensors. The policy is evaluated on this episode's observation alone.
    """

    def __init__(self, task, seed: int, dtype: torch.dtype, device=None) -> None:
        self.task = task
        self.seed = check_seed(seed)
        self.env_seed = self.seed
        words = np.random.SeedSequence(self.seed).generate_state(2)
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.generator = torch.Generator(device=self.device).manual_seed(_join(words))
        self.dtype = dtype
        self.observations: list[Tensor] = []
        self.actions: list[Tensor] = []
        self.rewards: list[float] = []
        self.done = False

    def start(self, observation) -> None:
        """The observation the reset returned."""
        self.observations.append(self._record(observation))

    def _record(self, observation) -> Tensor:
        # in the space's dtype, as a vector env would store it
        array = np.asarray(observation, dtype=self.task.observation_space.dtype)
        return self.task.record_observation(array[None], self.dtype, self.device)

    def state(self) -> Tensor:
        """The policy's input at the last observation, ``1 x S``."""
        return self.task.features(self.observations[-1])

    def act(self, policy):
        """Draw the next action; return what the environment is stepped with."""
        return self.take(policy.sample(self.state(), generator=self.generator))

    def take(self, action: Tensor):
        """Record the ``1 x A`` action drawn with :attr:`generator` for :meth:`state` (by
        :meth:`act`, or by ``policy.sample_each`` for several episodes at once); return what
        the environment is stepped with."""
        if not self.actions:
            expected = (1, self.task.action_dim)
            if not isinstance(action, Tensor) or tuple(action.shape) != expected:
                got = tuple(action.shape) if isinstance(action, Tensor) else type(action).__name__
                raise InputDataError(
                    f"`policy` gave an action of shape {got} for one observation; expected "
                    f"{expected}."
                )
            self.task.check_actions(action)
        self.actions.append(action)
        env_action = self.task.env_action(action)[0]
        n = self.task.num_actions
        if n is not None and not 0 <= env_action < n:  # every step: cheap on the index
            self.task.check_actions(action)
        return env_action

    def record(self, observation, reward, terminated, truncated) -> None:
        """What ``env.step`` returned for the last action."""
        self.observations.append(self._record(observation))
        self.rewards.append(float(reward))
        if bool(terminated) or bool(truncated) or len(self.rewards) >= self.task.horizon:
            self.done = True

    def result(self, policy, scores: bool = True) -> dict[str, Tensor]:
        """The episode's ``visited`` (``(T + 1) x S``), ``actions`` (``T x A``), ``rewards``
        (``T``) and ``step_scores`` (``T x n``, or ``T x 0`` without ``scores``)."""
        if not self.done:
            raise InputDataError("The episode has not ended yet.")
        visited = torch.cat(self.observations)
        actions = torch.cat(self.actions)
        rewards = torch.tensor(self.rewards, dtype=self.dtype, device=self.device)
        if scores:
            with torch.enable_grad():
                step_scores = policy.scores(self.task.features(visited[:-1]), actions).detach()
        else:
            step_scores = visited.new_zeros((actions.shape[0], 0))
        return {
            "visited": visited,
            "actions": actions,
            "rewards": rewards,
            "step_scores": step_scores,
        }


def run_episode(task, env, policy, seed: int, scores: bool = True) -> dict[str, Tensor]:
    """Run one episode of ``task`` in ``env`` (one gymnasium environment) under ``policy``.

    Returns :meth:`EpisodeRecorder.result`.
    """
    like = next(iter(policy.parameters()))
    episode = EpisodeRecorder(task, seed, like.dtype, like.device)
    observation, _ = env.reset(seed=episode.env_seed)
    episode.start(observation)
    with torch.no_grad():
        while not episode.done:
            observation, reward, terminated, truncated, _ = env.step(episode.act(policy))
            episode.record(observation, reward, terminated, truncated)
    return episode.result(policy, scores)


def run_episodes(task, envs, policy, seeds, scores: bool = True) -> list[dict[str, Tensor]]:
    """Episodes of ``task`` under ``policy``, one per seed, stepped together: ``envs[i]`` (one
    gymnasium environment per episode) runs the episode of ``seeds[i]``, and every step
    evaluates the policy once for the episodes still running (``policy.sample_each``), each
    drawing with its own generator. Each episode is bit for bit :func:`run_episode`'s.

    Returns one :meth:`EpisodeRecorder.result` per seed.
    """
    if len(envs) < len(seeds):
        raise InputDataError(f"Expected an environment per episode: {len(seeds)}, got {len(envs)}.")
    like = next(iter(policy.parameters()))
    episodes = [EpisodeRecorder(task, seed, like.dtype, like.device) for seed in seeds]
    for env, episode in zip(envs, episodes, strict=False):
        observation, _ = env.reset(seed=episode.env_seed)
        episode.start(observation)
    live = list(range(len(episodes)))
    with torch.no_grad():
        while live:
            states = torch.cat([episodes[i].state() for i in live])
            actions = policy.sample_each(states, [episodes[i].generator for i in live])
            for row, i in enumerate(live):
                step = envs[i].step(episodes[i].take(actions[row : row + 1]))
                episodes[i].record(*step[:4])
            live = [i for i in live if not episodes[i].done]
    return [episode.result(policy, scores) for episode in episodes]


def collate_episodes(episodes: Sequence[dict[str, Tensor]], shape: tuple[int, ...]) -> Paths:
    """Episodes (in row-major order of ``shape``) as :class:`~tasks.Paths` of that shape,
    padded to the longest: the padding repeats the last state, with zero rewards and scores,
    and the ``mask`` marks the steps that happened."""
    if len(episodes) != int(np.prod(shape)) or not episodes:
        raise InputDataError(
            f"Expected {int(np.prod(shape))} episodes for paths of shape {shape}, got "
            f"{len(episodes)}."
        )
    steps = max(e["rewards"].shape[0] for e in episodes)
    first = episodes[0]
    count = len(episodes)
    visited = first["visited"].new_zeros((count, steps + 1, first["visited"].shape[-1]))
    actions = first["actions"].new_zeros((count, steps, first["actions"].shape[-1]))
    rewards = first["rewards"].new_zeros((count, steps))
    step_scores = first["step_scores"].new_zeros((count, steps, first["step_scores"].shape[-1]))
    mask = torch.zeros((count, steps), dtype=torch.bool, device=rewards.device)
    for i, e in enumerate(episodes):
        t = e["rewards"].shape[0]
        visited[i, : t + 1] = e["visited"]
        visited[i, t + 1 :] = e["visited"][-1]
        actions[i, :t] = e["actions"]
        rewards[i, :t] = e["rewards"]
        step_scores[i, :t] = e["step_scores"]
        mask[i, :t] = True
    return unflatten_paths(shape, visited, actions, rewards, step_scores, mask)
