"""Lebesgue measure on a box, or the uniform law on it."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.measures.base import Measure, normalize_dims
from bq.measures.mixture import MixtureMeasure
from bq.validation import as_tensor, broadcast_batch, check_finite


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
        if lower.shape[-1] == 0:
            raise InputDataError(
                f"Expected `lower` and `upper` of shape `batch x D` with D >= 1, got "
                f"{tuple(lower.shape)}."
            )
        batch = broadcast_batch(lower.shape[:-1], upper.shape[:-1], names=("lower", "upper"))
        lower = lower.expand(*batch, lower.shape[-1])
        upper = upper.expand(*batch, upper.shape[-1])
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
        num_samples = self._check_sample_args(num_samples, generator)
        shape = (*self.batch_shape, num_samples, self.dim)
        u = torch.rand(shape, dtype=self.dtype, device=self.device, generator=generator)
        return self.lower.unsqueeze(-2) + u * (self.upper - self.lower).unsqueeze(-2)

    def log_density(self, x: Tensor) -> Tensor:
        self._check_points(x)
        inside = ((x >= self.lower) & (x <= self.upper)).all(-1)
        value = -self.volume.log() if self.normalized else torch.zeros_like(self.volume)
        value = value.expand(torch.broadcast_shapes(value.shape, inside.shape))
        return torch.where(inside, value, torch.full_like(value, -torch.inf))

    def first_moment(self) -> Tensor:
        return 0.5 * (self.lower + self.upper) * self.mass.unsqueeze(-1)

    def affine(self, scale, shift) -> Measure:
        """The push-forward under :math:`x \\mapsto s \\odot x + t`: the uniform law on the moved
        box when ``normalized``; for Lebesgue measure on a box :math:`B`, :math:`1 / \\prod_d s_d`
        times Lebesgue measure on the moved box (a one-component
        :class:`~bq.measures.MixtureMeasure`), whose mass is the volume of :math:`B`."""
        scale, shift = self._check_affine(scale, shift)
        moved = self._replace(lower=self.lower * scale + shift, upper=self.upper * scale + shift)
        if self.normalized:
            return moved
        return MixtureMeasure(weights=scale.prod(-1, keepdim=True).reciprocal(), components=[moved])

    def marginal(self, dims: Sequence[int] | Tensor) -> UniformMeasure:
        idx = torch.tensor(normalize_dims(dims, self.dim), device=self.device)
        return self._replace(
            lower=self.lower.index_select(-1, idx), upper=self.upper.index_select(-1, idx)
        )

    def factorizes(self, groups: Sequence[Sequence[int]]) -> bool:
        return True

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(dim={self.dim}, normalized={self.normalized}, "
            f"batch_shape={tuple(self.batch_shape)})"
        )
