"""Environments that turn a policy into sampled paths."""

from tasks.bandit import Bandit
from tasks.base import Task
from tasks.gym import GymTask
from tasks.lqr import LQR, fit_lqr
from tasks.mountain_car import mountain_car_task
from tasks.rollout import Paths, rollout

__all__ = ["LQR", "Bandit", "GymTask", "Paths", "Task", "fit_lqr", "mountain_car_task", "rollout"]
