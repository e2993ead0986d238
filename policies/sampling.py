"""Standard normal draws for sampling actions and simulating tasks."""

from __future__ import annotations

import torch
from torch import Tensor

from bq.validation import check_generator


def standard_normal(shape, like: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Standard normal draws in ``like``'s dtype and device.

    Double-precision draws are made in single precision and widened: torch's CPU sampler is
    four to five times faster in float32, and a 24-bit normal draw is far finer than any Monte
    Carlo error it feeds (its tails are cut only beyond about 5.8 standard deviations).
    """
    check_generator(generator)
    dtype = torch.float32 if like.dtype == torch.float64 else like.dtype
    return torch.randn(shape, dtype=dtype, device=like.device, generator=generator).to(like.dtype)
