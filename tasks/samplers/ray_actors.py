"""Episodes on Ray actors: one environment per actor, kept alive between calls."""

from __future__ import annotations

import contextlib
import math
import os
from collections import deque

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.validation import check_int, check_real
from tasks.episodes import run_episode
from tasks.samplers.base import EpisodeSampler

__all__ = ["RaySampler"]


def _ray():
    try:
        import ray
    except ImportError as exc:
        raise UnsupportedError(
            'tasks.samplers.RaySampler needs Ray: pip install -e ".[distributed]"'
        ) from exc
    return ray


class EpisodeWorker:
    """The body of a Ray actor: one environment and one copy of the policy, alive between
    calls; each call runs a list of episodes under one row of the parameters it is sent."""

    def __init__(self, task, policy, threads: int = 1) -> None:
        torch.set_num_threads(threads)
        self.task, self.policy = task, policy
        self.env = task.make_env()

    def run(self, theta: Tensor, row: int, seeds: list[int], scores: bool) -> list[dict]:
        self.policy.theta = theta[row]
        return [run_episode(self.task, self.env, self.policy, s, scores) for s in seeds]

    def pid(self) -> int:
        return os.getpid()


class RaySampler(EpisodeSampler):
    """Episodes on ``num_workers`` Ray actors, each keeping one environment alive.

    Each call puts the parameters in Ray's object store once (``ray.put``), shares the episodes
    out in chunks to the actors as they become free, and gets back what the estimators need:
    each episode's observations, actions, rewards and per-step scores (computed on the worker).
    An episode is a function of its parameters and its seed, so the paths are those of
    :class:`~tasks.samplers.InProcessSampler`, bit for bit, for any number of workers.

    A worker that dies (its process killed, its node lost) is replaced by a new actor (the call
    waits for it to start, at most ``start_timeout``), and its unfinished episodes are re-run on
    the replacement and the others: nothing is lost, and the result is the same. If no new actor
    can start, the call goes on with the workers left. After ``max_failures`` losses in one call
    the call fails.

    With Ray not yet initialised, the sampler calls ``ray.init(address=address)``: a local Ray
    on this machine with no ``address``, or a running cluster (``"auto"`` or
    ``"ray://host:10001"``), and shuts it down on :meth:`close`.

    Args:
        task: a :class:`~tasks.GymTask` (sent to every actor; its environment must be
            constructible there).
        policy: the policy whose architecture the episodes run under (copied to every actor).
        num_workers: actors, an integer >= 1.
        address: the cluster to join, or ``None`` for a local Ray.
        cpus_per_worker: the CPUs Ray reserves for each actor (> 0; 1 by default).
        threads: torch threads in each actor (1).
        chunk_size: episodes per actor call; by default about a quarter of an even share,
            so that free actors take over the episodes of slow ones.
        max_failures: lost workers tolerated per call (by default ``2 * num_workers``).
        start_timeout: seconds to wait for the actors to start (they wait for free CPUs).

    Raises:
        InputDataError: a bad option.
        UnsupportedError: Ray is not installed, or the actors did not start in time (too few
            free CPUs), or more than ``max_failures`` workers were lost in one call.
    """

    def __init__(
        self,
        task,
        policy,
        num_workers: int = 2,
        *,
        address: str | None = None,
        cpus_per_worker: float = 1.0,
        threads: int = 1,
        chunk_size: int | None = None,
        max_failures: int | None = None,
        start_timeout: float = 300.0,
    ) -> None:
        super().__init__(task, policy)
        self.num_workers = check_int(num_workers, "num_workers", minimum=1)
        if address is not None and not isinstance(address, str):
            raise InputDataError(f"Expected `address` a string or None, got {address!r}.")
        self.cpus_per_worker = check_real(
            cpus_per_worker, "cpus_per_worker", minimum=0, strict=True
        )
        self.threads = check_int(threads, "threads", minimum=1)
        self.chunk_size = (
            None if chunk_size is None else check_int(chunk_size, "chunk_size", minimum=1)
        )
        self.max_failures = (
            2 * self.num_workers
            if max_failures is None
            else check_int(max_failures, "max_failures", minimum=0)
        )
        self.start_timeout = check_real(start_timeout, "start_timeout", minimum=0, strict=True)
        self.actors: list = []  # None where a lost worker could not be replaced
        ray = _ray()
        self._owns_ray = not ray.is_initialized()
        if not self._owns_ray and address is not None:
            raise InputDataError(
                f"Ray is already initialised, so `address` ({address!r}) cannot apply: call "
                f"ray.init(address=...) yourself, or leave `address` out."
            )
        if self._owns_ray:
            ray.init(address=address, include_dashboard=False, configure_logging=False)
        self._remote = ray.remote(EpisodeWorker).options(
            num_cpus=self.cpus_per_worker, max_restarts=0
        )
        #: workers lost so far (over all calls)
        self.failures = 0
        try:
            self.actors = self._start(self.num_workers)
        except BaseException:
            self._shutdown()
            raise

    def _start(self, count: int) -> list:
        """``count`` new actors, once each has started (its environment made)."""
        ray = _ray()
        actors = [self._remote.remote(self.task, self.policy, self.threads) for _ in range(count)]
        try:
            ray.get([a.pid.remote() for a in actors], timeout=self.start_timeout)
        except ray.exceptions.GetTimeoutError:
            for actor in actors:
                ray.kill(actor, no_restart=True)
            free = ray.available_resources().get("CPU", 0.0)
            total = ray.cluster_resources().get("CPU", 0.0)
            raise UnsupportedError(
                f"Ray did not start {count} worker(s) of {self.cpus_per_worker:g} CPU each "
                f"within {self.start_timeout:g} s; the cluster has {free:g} of {total:g} CPUs "
                f"free. Lower `num_workers` or `cpus_per_worker`."
            ) from None
        except ray.exceptions.RayError as exc:  # the environment or the policy failed there
            for actor in actors:
                ray.kill(actor, no_restart=True)
            raise UnsupportedError(f"A Ray worker failed to start: {exc}") from exc
        return actors

    def _chunks(self, jobs) -> list[tuple[int, list[int], list[int]]]:
        """``(row, job indices, seeds)`` of at most ``chunk_size`` jobs of one row each."""
        size = self.chunk_size or max(1, math.ceil(len(jobs) / (4 * self.num_workers)))
        chunks, start = [], 0
        while start < len(jobs):
            row = jobs[start][0]
            stop = start
            while stop < len(jobs) and stop - start < size and jobs[stop][0] == row:
                stop += 1
            chunks.append((row, list(range(start, stop)), [s for _, s in jobs[start:stop]]))
            start = stop
        return chunks

    def _run(self, theta: Tensor, jobs, scores: bool):
        ray = _ray()
        lost = (
            ray.exceptions.RayActorError,
            ray.exceptions.WorkerCrashedError,
            ray.exceptions.ObjectLostError,
        )
        self._revive()
        calls = _Calls(self, ray.put(theta), self._chunks(jobs), scores)
        results: list = [None] * len(jobs)
        failures = 0
        for _ in range(2):  # two calls in flight per actor: the next is queued while one runs
            for slot in range(self.num_workers):
                calls.submit(slot)
        while calls.inflight:
            (ref,), _ = ray.wait(list(calls.inflight), num_returns=1)
            slot, actor, c = calls.inflight.pop(ref)
            try:
                episodes = ray.get(ref)
            except lost as exc:
                calls.waiting.appendleft(c)
                failures = self._recover(calls, slot, actor, exc, failures)
                continue
            for k, episode in zip(calls.chunks[c][1], episodes, strict=True):
                results[k] = episode
            calls.submit(slot)
        return results

    def _revive(self) -> None:
        """Start new actors in the slots of workers lost earlier and not replaced."""
        for slot, actor in enumerate(self.actors):
            if actor is None:
                with contextlib.suppress(UnsupportedError):
                    self.actors[slot] = self._start(1)[0]
        if all(actor is None for actor in self.actors):
            raise UnsupportedError("RaySampler has no live worker and could start no new one.")

    def _recover(self, calls: _Calls, slot: int, actor, exc: Exception, failures: int) -> int:
        """After a call lost with ``actor``: replace it (once), resubmit, and count the losses.

        Returns:
            The number of workers lost so far in this call.
        """
        if self.actors[slot] is actor:  # the first loss seen of this actor: replace it
            failures += 1
            self.failures += 1
            if failures > self.max_failures:
                raise UnsupportedError(
                    f"RaySampler lost {failures} workers in one call (more than "
                    f"`max_failures` = {self.max_failures}); the last error: {exc}"
                ) from exc
            _ray().kill(actor, no_restart=True)
            try:
                self.actors[slot] = self._start(1)[0]
            except UnsupportedError:  # no room for a new one: the others go on
                self.actors[slot] = None
            calls.submit(slot)
        # another call lost with the same actor: its replacement takes it too
        calls.submit(slot)
        if not calls.inflight:
            live = [i for i, a in enumerate(self.actors) if a is not None]
            if not live:
                raise UnsupportedError(
                    "RaySampler lost every worker and could start no new one."
                ) from exc
            for i in live:
                calls.submit(i)
        return failures

    def worker_pids(self) -> list[int]:
        """The process ids of the live actors (one remote call each)."""
        ray = _ray()
        return ray.get([a.pid.remote() for a in self.actors if a is not None])

    def _shutdown(self) -> None:
        ray = _ray()
        for actor in self.actors:
            if actor is not None:
                ray.kill(actor, no_restart=True)
        self.actors = []
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self.closed = True

    def close(self) -> None:
        if not self.closed:
            self._shutdown()
        super().close()

    def __repr__(self) -> str:
        return f"RaySampler({self.task!r}, num_workers={self.num_workers})"


class _Calls:
    """The chunks of one :meth:`RaySampler._run` waiting for a worker, and the calls in flight.

    Args:
        sampler: The sampler whose actors run the chunks.
        theta_ref: The parameters, in Ray's object store.
        chunks: ``(row, job indices, seeds)`` of each chunk.
        scores: Whether the workers compute per-step scores.
    """

    def __init__(self, sampler: RaySampler, theta_ref, chunks: list, scores: bool) -> None:
        self.sampler, self.theta_ref, self.chunks, self.scores = sampler, theta_ref, chunks, scores
        self.waiting = deque(range(len(chunks)))
        self.inflight: dict = {}  # object ref -> (worker slot, actor handle, chunk index)

    def submit(self, slot: int) -> None:
        """Send the next waiting chunk to the worker in ``slot``, if there is one and it lives."""
        actor = self.sampler.actors[slot]
        if self.waiting and actor is not None:
            c = self.waiting.popleft()
            row, _, seeds = self.chunks[c]
            ref = actor.run.remote(self.theta_ref, row, seeds, self.scores)
            self.inflight[ref] = (slot, actor, c)
