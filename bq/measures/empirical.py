"""Weighted point masses: :math:`\\nu = \\sum_j w_j \\delta_{x_j}`."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.measures.base import Measure, draw_categories, normalize_dims
from bq.validation import as_tensor, broadcast_batch, check_finite, check_positive


class EmpiricalMeasure(Measure):
    r"""The weighted sum of point masses :math:`\nu = \sum_{j=1}^N w_j \delta_{x_j}`.

    Every kernel has closed-form embeddings under it, :math:`Z(x) = k(x, X) w` and
    :math:`Z_0 = w^\top k(X, X) w` (``bq.embeddings.empirical``): it is how a sample, a quadrature
    rule or a particle approximation becomes a measure. Its sampling law picks :math:`x_j` with
    probability :math:`w_j / \sum_l w_l`, so the weights :math:`d\nu / dP` are the constant mass.

    Args:
        points: the ``batch x N x D`` support points :math:`x_j` (a 1-d tensor of ``N`` numbers is
            ``N`` points on the line).
        weights: ``batch x N`` non-negative weights :math:`w_j`, not all zero in any batch member
            (they need not sum to one); by default :math:`1 / N` each (the empirical law).

    Example:
        >>> import torch
        >>> nu = EmpiricalMeasure(torch.tensor([[0.0], [1.0], [3.0]], dtype=torch.float64))
        >>> nu.first_moment()
        tensor([1.3333], dtype=torch.float64)
    """

    def __init__(self, points, weights=None) -> None:
        if isinstance(points, bool):
            raise InputDataError(f"Expected `points` to be a tensor, got {points!r}.")
        points = check_finite(as_tensor(points, "points"), "points")
        if points.dim() == 1:
            points = points.unsqueeze(-1)
        if points.dim() < 2 or points.shape[-2] == 0 or points.shape[-1] == 0:
            raise InputDataError(
                f"Expected `points` of shape `batch x N x D` with N >= 1 and D >= 1, got shape "
                f"{tuple(points.shape)}."
            )
        num = points.shape[-2]
        if weights is None:
            weights = torch.full((num,), 1.0 / num, dtype=points.dtype, device=points.device)
        elif isinstance(weights, bool):
            raise InputDataError(f"Expected `weights` to be a tensor, got {weights!r}.")
        weights = as_tensor(weights, "weights", dtype=points.dtype, device=points.device)
        check_positive(weights, "weights", strict=False)
        if weights.dim() < 1 or weights.shape[-1] != num:
            raise InputDataError(
                f"Expected `weights` of shape `batch x {num}` (one per point of `points` "
                f"{tuple(points.shape)}), got shape {tuple(weights.shape)}."
            )
        broadcast_batch(points.shape[:-2], weights.shape[:-1], names=("points", "weights"))
        if not (weights.sum(-1) > 0).all():
            raise InputDataError(
                "Expected `weights` with a positive sum in every batch member, got sums "
                f"{weights.sum(-1).tolist()}."
            )
        self.points = points
        self.point_weights = weights

    @property
    def num_points(self) -> int:
        """``N``, the number of support points."""
        return self.points.shape[-2]

    @property
    def dim(self) -> int:
        return self.points.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.points.shape[:-2], self.point_weights.shape[:-1])

    @property
    def dtype(self) -> torch.dtype:
        return self.points.dtype

    @property
    def device(self) -> torch.device:
        return self.points.device

    @property
    def mass(self) -> Tensor:
        return self.point_weights.sum(-1).expand(self.batch_shape)

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        num_samples = self._check_sample_args(num_samples, generator)
        batch = self.batch_shape
        weights = self.point_weights.expand(*batch, self.num_points)
        index = draw_categories(weights, num_samples, generator)  # batch x n
        points = self.points.expand(*batch, self.num_points, self.dim)
        return points.gather(-2, index.unsqueeze(-1).expand(*batch, num_samples, self.dim))

    def first_moment(self) -> Tensor:
        moment = (self.point_weights.unsqueeze(-1) * self.points).sum(-2)
        return moment.expand(*self.batch_shape, self.dim)

    def affine(self, scale, shift) -> EmpiricalMeasure:
        scale, shift = self._check_affine(scale, shift)
        return self._replace(points=self.points * scale.unsqueeze(-2) + shift.unsqueeze(-2))

    def marginal(self, dims: Sequence[int] | Tensor) -> EmpiricalMeasure:
        """The push-forward onto ``dims``: the points' coordinates ``dims``, the same weights
        (the mass is kept)."""
        idx = torch.tensor(normalize_dims(dims, self.dim), device=self.device)
        return self._replace(points=self.points.index_select(-1, idx))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(dim={self.dim}, num_points={self.num_points}, "
            f"batch_shape={tuple(self.batch_shape)})"
        )
