"""What :func:`bq.pg.optimize` did, update by update."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["History"]

#: the per-update records of a :class:`History` (each a list of tensors), in checkpoint order
HISTORY_FIELDS = ("theta", "expected_return", "gradient_mean", "gradient_covariance", "num_paths")


@dataclass
class History:
    """What :func:`optimize` did, update by update (all tensors carry the runs' batch shape).

    Attributes:
        theta: parameters before each update and after the last: ``(N + 1) x batch x n``.
        expected_return: exact expected return at each ``theta`` when an evaluator was given.
        gradient_mean, gradient_covariance: the posterior of each update's gradient (the
            covariance ``batch x n x n``, or its diagonal ``batch x n`` when
            :func:`optimize` was given ``covariance="diagonal"``).
        num_paths: paths used by each update (``N x batch``).
        completed: number of updates done (less than ``N`` for an interrupted run).
    """

    theta: list[Tensor] = field(default_factory=list)
    expected_return: list[Tensor] = field(default_factory=list)
    gradient_mean: list[Tensor] = field(default_factory=list)
    gradient_covariance: list[Tensor] = field(default_factory=list)
    num_paths: list[Tensor] = field(default_factory=list)
    interrupted: bool = False

    @property
    def completed(self) -> int:
        return len(self.gradient_mean)

    def truncate(self, done: int) -> None:
        """Drop what an interrupted update had recorded, keeping ``done`` completed updates."""
        del self.theta[done + 1 :]
        del self.expected_return[done + 1 :]
        for name in ("gradient_mean", "gradient_covariance", "num_paths"):
            del getattr(self, name)[done:]

    def stacked(self) -> dict[str, Tensor]:
        """The history as stacked tensors."""
        out = {k: torch.stack(v) for k, v in vars(self).items() if isinstance(v, list) and v}
        return out

    def to_dict(self) -> dict:
        """A JSON-ready dictionary of lists."""
        return {k: v.tolist() for k, v in self.stacked().items()} | {
            "completed": self.completed,
            "interrupted": self.interrupted,
        }
