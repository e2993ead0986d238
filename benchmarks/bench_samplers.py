"""Episode samplers: episodes per second and the overhead per update against the workers.

Run from the repository root on a quiet machine (Ray from ``pip install -e ".[distributed]"``)::

    python benchmarks/bench_samplers.py                         # the table of docs/benchmarks.md
    python benchmarks/bench_samplers.py --quick                 # a smoke run
    python benchmarks/bench_samplers.py --env CartPole-v1 --workers 1 2 --json out.json

For each environment cost (``--step-cost-ms``: 0 is the bare environment; a positive cost adds
that much busy work to every ``env.step``, standing in for a physics simulator) and each sampler
(in process; gymnasium's ``AsyncVectorEnv`` with N subprocesses; N Ray actors on a local Ray
started with this machine's CPUs), the script starts the sampler and runs one warm-up update
(together, the start-up time), then times ``--updates`` updates of ``--episodes`` episodes
each, every update with new episode seeds, under one fixed MLP policy (32, 32). It prints the
mean wall time per update, episodes and environment steps per second, the speed-up over the
in-process sampler and the overhead per update, ``wall(N) - wall(in process) / N``: the time
beyond a perfect split of the in-process work over N workers. Every sampler's paths are checked
equal to the in-process ones. For comparison, ``tasks.rollout`` runs the same number of
episodes batched (one policy evaluation per step for all episodes, draws from one generator:
other episodes, and not worker-invariant). Torch runs one thread in this process and in every
worker.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import gymnasium as gym
import torch

import policies
import tasks


class SlowStep(gym.Wrapper):
    """Busy work of ``cost_ms`` milliseconds in every ``step`` (a costly simulator)."""

    def __init__(self, env, cost_ms: float) -> None:
        super().__init__(env)
        self.cost = cost_ms / 1e3

    def step(self, action):
        end = time.perf_counter() + self.cost
        while time.perf_counter() < end:
            pass
        return self.env.step(action)


def make_task(env_id: str, cost_ms: float) -> tasks.GymTask:
    if cost_ms <= 0:
        return tasks.GymTask(env_id, check=False)
    env = gym.make(env_id)
    return tasks.GymTask(SlowStep(env, cost_ms), horizon=env.spec.max_episode_steps, check=False)


def make_policy(task: tasks.GymTask) -> policies.Policy:
    generator = torch.Generator().manual_seed(0)
    if task.discrete_actions:
        return policies.CategoricalMLPPolicy(
            task.observation_dim, task.num_actions, hidden_sizes=(32, 32), generator=generator
        )
    return policies.GaussianMLPPolicy(
        task.observation_dim, task.action_dim, hidden_sizes=(32, 32), generator=generator
    )


class BatchedRollout:
    """``tasks.rollout`` behind the sampler interface: all episodes of an update batched, drawn
    from one generator (seeded with the first episode seed), so not episode by episode."""

    def __init__(self, task, policy) -> None:
        self.task, self.policy = task, policy

    def sample(self, theta, seeds):
        self.policy.theta = theta
        generator = torch.Generator().manual_seed(seeds[0])
        return tasks.rollout(self.task, self.policy, len(seeds), generator=generator)

    def close(self) -> None:
        pass


def samplers(task, policy, workers, cpus: float) -> list:
    """``(label, N, factory)`` of every sampler measured."""
    cases = [("in process", 0, lambda: tasks.samplers.InProcessSampler(task, policy))]
    cases.append(("tasks.rollout, batched", 0, lambda: BatchedRollout(task, policy)))
    for n in workers:
        cases.append(
            ("AsyncVectorEnv", n, lambda n=n: tasks.samplers.VectorEnvSampler(task, policy, n))
        )
    for n in workers:
        share = min(1.0, cpus / n)  # more actors than CPUs: each reserves a share

        def ray_sampler(n=n, share=share):
            return tasks.samplers.RaySampler(task, policy, n, cpus_per_worker=share)

        cases.append(("Ray actors", n, ray_sampler))
    return cases


def measure(factory, policy, episodes: int, updates: int) -> dict:
    start = time.perf_counter()
    sampler = factory()
    try:
        sampler.sample(policy.theta, tasks.episode_seeds(0, 0, episodes))  # warm-up
        startup = time.perf_counter() - start
        walls, steps, returns = [], 0, []
        for u in range(1, updates + 1):
            t0 = time.perf_counter()
            paths = sampler.sample(policy.theta, tasks.episode_seeds(0, u, episodes))
            walls.append(time.perf_counter() - t0)
            steps += int(paths.lengths.sum())
            returns.append(paths.returns)
    finally:
        sampler.close()
    wall = sum(walls) / len(walls)
    return {
        "startup_s": startup,
        "wall_per_update_s": wall,
        "episodes_per_s": episodes / wall,
        "steps_per_s": steps / sum(walls),
        "returns": torch.cat(returns),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Pendulum-v1", help="gymnasium id (Pendulum-v1)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per update (20)")
    parser.add_argument("--updates", type=int, default=5, help="timed updates (5)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4], help="N (1 2 4)")
    parser.add_argument(
        "--step-cost-ms", type=float, nargs="+", default=[0.0, 2.0], help="costs (0 2)"
    )
    parser.add_argument("--quick", action="store_true", help="small sizes: a smoke run")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.updates, args.workers = 4, 1, [2]
        args.step_cost_ms = [0.0]
    torch.set_num_threads(1)
    import ray

    ray.init(include_dashboard=False, configure_logging=False, log_to_driver=False)
    cpus = ray.cluster_resources().get("CPU")
    print(
        f"{args.env}, MLP (32, 32), {args.episodes} episodes per update, {args.updates} timed "
        f"updates; {platform.processor() or platform.machine()}, Ray {ray.__version__} with "
        f"{cpus:g} CPUs, torch {torch.__version__}, 1 thread"
    )
    rows = []
    for cost in args.step_cost_ms:
        task = make_task(args.env, cost)
        policy = make_policy(task)
        cases = samplers(task, policy, args.workers, cpus)
        base = None
        print(f"\nstep cost {cost:g} ms")
        print(
            "| sampler | N | start-up + first update (s) | wall per update (s) | episodes/s | "
            "steps/s | speed-up | overhead per update (s) |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for label, n, factory in cases:
            out = measure(factory, policy, args.episodes, args.updates)
            if base is None:
                base = out
            elif label.startswith("tasks.rollout"):
                pass  # other draws: one generator for the whole batch
            elif not torch.equal(out["returns"], base["returns"]):
                raise SystemExit(f"{label} N={n}: the paths differ from the in-process ones")
            speedup = base["wall_per_update_s"] / out["wall_per_update_s"]
            overhead = (
                out["wall_per_update_s"] - base["wall_per_update_s"] / n if n else float("nan")
            )
            print(
                f"| {label} | {n or '-'} | {out['startup_s']:.2f} | "
                f"{out['wall_per_update_s']:.3f} | {out['episodes_per_s']:.1f} | "
                f"{out['steps_per_s']:.0f} | {speedup:.2f} | "
                + ("-" if not n else f"{overhead:+.3f}")
                + " |"
            )
            rows.append(
                {"step_cost_ms": cost, "sampler": label, "workers": n}
                | {k: v for k, v in out.items() if k != "returns"}
                | {"speedup": speedup, "overhead_per_update_s": overhead if n else None}
            )
    ray.shutdown()
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": args.env, "episodes": args.episodes, "rows": rows}, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
