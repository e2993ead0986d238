"""Lebesgue measure on a box, or the uniform law on it."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from bq._validation import as_tensor, check_finite
from bq.exceptions import InputDataError
from bq.measures.base import Measure, normalize_dims


class UniformMeasure(Measure):
    r"""Lebesgue measure on the box :math:`[a, b] = \prod_d [a_d, b_d]`, or the uniform law on it.

    Args:
        lower: ``batch x D`` lower corner :math:`a`.
        upper: ``batch x D`` upper corner :math:`b`, with :math:`b > a` everywhere.
        normalized: ``False`` (default) for Lebesgue measure (mass equal to the box's volume);
            ``True`` for the uniform probability law on the box.

    Example:
        >>> nu = UniformMeasure([0.0, -1.0], [1.0, 1.0])
        >>> float(nu.mass)
        2.0
    """

    def __init__(self, lower, upper, normalized: bool = False) -> None:
        lower = check_finite(as_tensor(lower, "lower"), "lower")
        upper = check_finite(
            as_tensor(upper, "upper", dtype=lower.dtype, device=lower.device), "upper"
        )
        if lower.dim() == 0:
            lower = lower.unsqueeze(0)
        if upper.dim() == 0:
            upper = upper.unsqueeze(0)
        if lower.shape[-1] != upper.shape[-1]:
            raise InputDataError(
                f"`lower` and `upper` must have the same last dimension D, got shapes "
                f"{tuple(lower.shape)} and {tuple(upper.shape)}."
            )
        if not (upper > lower).all():
            raise InputDataError(
                f"Expected `upper` > `lower` in every coordinate, got lower={lower.tolist()} and "
                f"upper={upper.tolist()}."
            )
        if not isinstance(normalized, bool):
            raise InputDataError(f"Expected `normalized` to be a bool, got {normalized!r}.")
        self.lower, self.upper = torch.broadcast_tensors(lower, upper)
        self.normalized = normalized

    @property
    def dim(self) -> int:
        return self.lower.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return self.lower.shape[:-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.lower.dtype

    @property
    def device(self) -> torch.device:
        return self.lower.device

    @property
    def volume(self) -> Tensor:
        """Volume of the box, of shape ``batch_shape``."""
        return (self.upper - self.lower).prod(-1)

    @property
    def mass(self) -> Tensor:
        return torch.ones_like(self.volume) if self.normalized else self.volume

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        shape = (*self.batch_shape, num_samples, self.dim)
        u = torch.rand(shape, dtype=self.dtype, device=self.device, generator=generator)
        return self.lower.unsqueeze(-2) + u * (self.upper - self.lower).unsqueeze(-2)

    def log_density(self, x: Tensor) -> Tensor:
        self._check_points(x)
        inside = ((x >= self.lower) & (x <= self.upper)).all(-1)
        value = -self.volume.log() if self.normalized else torch.zeros_like(self.volume)
        value = value.expand(torch.broadcast_shapes(value.shape, inside.shape))
        return torch.where(inside, value, torch.full_like(value, -torch.inf))

    def marginal(self, dims: Sequence[int] | Tensor) -> UniformMeasure:
        idx = torch.tensor(normalize_dims(dims, self.dim), device=self.device)
        return UniformMeasure(
            self.lower.index_select(-1, idx), self.upper.index_select(-1, idx), self.normalized
        )

    def factorizes(self, groups: Sequence[Sequence[int]]) -> bool:
        return True

    def to(self, dtype: torch.dtype | None = None, device=None) -> UniformMeasure:
        out = object.__new__(UniformMeasure)
        out.lower = self.lower.to(dtype=dtype or self.dtype, device=device or self.device)
        out.upper = self.upper.to(dtype=dtype or self.dtype, device=device or self.device)
        out.normalized = self.normalized
        return out

    def __repr__(self) -> str:
        return (
            f"UniformMeasure(dim={self.dim}, normalized={self.normalized}, "
            f"batch_shape={tuple(self.batch_shape)})"
        )
