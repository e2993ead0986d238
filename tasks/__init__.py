"""Environments that turn a policy into sampled paths."""

from tasks.base import Task

__all__ = ["Task"]
