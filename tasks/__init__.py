"""Environments that turn a policy into sampled paths."""

from tasks import samplers
from tasks.bandit import Bandit
from tasks.base import Task
from tasks.episodes import episode_seeds, run_episode, run_episodes
from tasks.gym import GymTask
from tasks.lqr import LQR, fit_lqr
from tasks.rollout import Paths, rollout

__all__ = [
    "LQR",
    "Bandit",
    "GymTask",
    "Paths",
    "Task",
    "episode_seeds",
    "fit_lqr",
    "mountain_car_task",
    "rollout",
    "run_episode",
    "run_episodes",
    "samplers",
]


def __getattr__(name: str):
    # the mountain car's wrappers subclass gymnasium's: imported on first use, not with `tasks`
    if name == "mountain_car_task":
        from tasks.mountain_car import mountain_car_task

        return mountain_car_task
    raise AttributeError(f"module 'tasks' has no attribute {name!r}")
