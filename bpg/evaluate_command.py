"""``bpg evaluate``: the mean return of a policy that ``bpg train`` saved on a gym task.

``bpg evaluate --policy PATH [--task ID] [--episodes N] [--seed S]`` loads the policy file
(:mod:`bpg.policy_files`), runs ``N`` evaluation episodes of seed ``S`` in process
(:func:`bpg.gym_experiments.evaluate_policy`, the function ``bpg train`` evaluates the policies
it saves with) and prints their mean return and its standard error. With the episodes and the
seed of the training's evaluation it prints the number the training recorded, bit for bit.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bpg.console import Progress, UsageError, env_id, integer

__all__ = ["add_arguments", "check", "run"]


def add_arguments(evaluate: argparse.ArgumentParser) -> None:
    """The options of ``bpg evaluate``."""
    evaluate.add_argument(
        "--policy",
        required=True,
        metavar="PATH",
        help="a policy file of bpg train (OUT/policies/seed-S-final.pt or seed-S-best.pt)",
    )
    evaluate.add_argument(
        "--task",
        type=env_id,
        default=None,
        metavar="ID",
        help="the gymnasium id to run it on (default: the one it was trained on)",
    )
    evaluate.add_argument(
        "--episodes", type=integer(1), default=10, metavar="N", help="episodes, >= 1 (10)"
    )
    evaluate.add_argument(
        "--seed",
        type=integer(0, 2**63 - 1),
        default=0,
        help="seed of the episodes (0; bpg train evaluates with its --seed)",
    )


def check(args: argparse.Namespace) -> None:
    """Load the policy file and check it fits the task, before any episode."""
    from bpg import policy_files
    from bq.exceptions import InputDataError

    path = Path(args.policy)
    if not path.is_file():
        what = "a folder, not a file" if path.is_dir() else "no such file"
        raise UsageError(f"argument --policy: {path}: {what}")
    try:
        args.loaded = policy_files.load_policy(path)
    except InputDataError as exc:
        raise UsageError(f"argument --policy: {exc}") from exc
    policy, record = args.loaded
    args.task = args.task or record["task"]
    _check_spaces(args, policy, record)


def _check_spaces(args: argparse.Namespace, policy, record: dict) -> None:
    """The task's observations and actions are those the policy takes."""
    import tasks
    from bq.exceptions import InputDataError, UnsupportedError

    try:
        task = tasks.GymTask(args.task, check=False)
    except (InputDataError, UnsupportedError) as exc:
        raise UsageError(f"argument --task: {exc}") from exc
    actions = getattr(policy, "num_actions", None)
    wanted = (policy.observation_dim, actions, None if actions else policy.action_dim)
    given = (task.observation_dim, task.num_actions, None if task.num_actions else task.action_dim)
    if wanted != given:

        def spaces(obs, discrete, box):
            acts = f"{discrete} discrete actions" if discrete else f"{box}-dimensional actions"
            return f"{obs} observations and {acts}"

        raise UsageError(
            f"argument --task: the policy of {args.policy} (trained on {record['task']}) takes "
            f"{spaces(*wanted)}; {args.task} has {spaces(*given)}"
        )


def run(args: argparse.Namespace) -> int:
    """Run the episodes and print the mean return (and the one recorded at training)."""
    from bpg import gym_experiments as gym

    policy, record = args.loaded
    task = gym.make_task(args.task)
    with Progress("episode") as progress:
        out = gym.evaluate_policy(task, policy, args.episodes, args.seed, progress=progress)
    print(
        f"{args.task}, {args.policy}: mean return {_mean(out['mean'], out['stderr'])} over "
        f"{_episodes(args.episodes)} of seed {args.seed}"
    )
    recorded = record.get("info", {}).get("evaluation")
    if recorded is not None:
        print(
            f"recorded by bpg train on {record['task']}: "
            f"{_mean(recorded['mean'], recorded['stderr'])} over "
            f"{_episodes(recorded['episodes'])} of seed {recorded['seed']}"
        )
    return 0


def _mean(mean: float, stderr: float | None) -> str:
    """``mean +- s.e.``, or ``mean (one episode: no standard error)``."""
    if stderr is None:
        return f"{mean:.2f} (no standard error from one episode)"
    return f"{mean:.2f} +- {stderr:.2f} (standard error)"


def _episodes(n: int) -> str:
    return "1 episode" if n == 1 else f"{n} episodes"
