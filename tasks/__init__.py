"""Environments that turn a policy into sampled paths."""

from tasks.bandit import Bandit
from tasks.base import Task
from tasks.lqr import LQR, fit_lqr
from tasks.rollout import Paths, rollout

__all__ = ["LQR", "Bandit", "Paths", "Task", "fit_lqr", "rollout"]
