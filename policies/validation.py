"""Argument checks shared by policies and tasks (on top of :mod:`bq.validation`)."""

from __future__ import annotations

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.validation import check_int


def check_shape(shape, name: str) -> tuple[int, ...]:
    """A tuple of non-negative integer sizes (a ``torch.Size``, tuple or list of ints)."""
    if isinstance(shape, Tensor) or not isinstance(shape, tuple | list | torch.Size):
        raise InputDataError(
            f"Expected `{name}` to be a tuple of integers, got {type(shape).__name__} {shape!r}."
        )
    return tuple(check_int(s, f"{name}[{i}]", minimum=0) for i, s in enumerate(shape))


def align(param: Tensor, like: Tensor, name: str) -> Tensor:
    """``batch`` parameters reshaped to broadcast against ``batch x ...`` tensors (left-aligned).

    Raises unless ``like``'s leading dimensions match ``param``'s batch shape (sizes equal, or 1).
    """
    if param.dim() == 0:
        return param
    lead = like.shape[: param.dim()]
    if like.dim() < param.dim() or any(
        p != q and p != 1 and q != 1 for p, q in zip(param.shape, lead, strict=True)
    ):
        raise InputDataError(
            f"Expected `{name}` with leading batch dimensions {tuple(param.shape)} (the batch "
            f"shape of its parameters), got shape {tuple(like.shape)}."
        )
    return param.reshape(*param.shape, *([1] * (like.dim() - param.dim())))
