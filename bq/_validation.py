"""Argument checks shared by the BQ layer. Every failure names the argument."""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import InputDataError

DEFAULT_DTYPE = torch.float64


def as_tensor(value, name: str, *, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """Convert ``value`` to a floating tensor; Python numbers and lists become float64."""
    if isinstance(value, Tensor):
        tensor = value
        if dtype is not None or device is not None:
            tensor = tensor.to(dtype=dtype or tensor.dtype, device=device or tensor.device)
        elif not tensor.is_floating_point():
            tensor = tensor.to(DEFAULT_DTYPE)
    else:
        try:
            tensor = torch.as_tensor(value, dtype=dtype or DEFAULT_DTYPE, device=device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise InputDataError(
                f"Expected `{name}` to be a tensor or a number, got {type(value).__name__}."
            ) from exc
    if not tensor.is_floating_point():
        raise InputDataError(f"Expected `{name}` to be floating point, got dtype {tensor.dtype}.")
    return tensor


def check_finite(tensor: Tensor, name: str) -> Tensor:
    """Raise if ``tensor`` holds NaN or infinite values."""
    if not torch.isfinite(tensor).all():
        bad = (~torch.isfinite(tensor)).sum().item()
        kind = "NaN" if torch.isnan(tensor).any() else "infinite"
        raise InputDataError(
            f"`{name}` must be finite, got {bad} non-finite ({kind}) value(s) of {tensor.numel()}."
        )
    return tensor


def check_min_dim(tensor: Tensor, name: str, ndim: int, layout: str) -> Tensor:
    if tensor.dim() < ndim:
        raise InputDataError(
            f"Expected `{name}` of shape `{layout}`, got shape {tuple(tensor.shape)}."
        )
    return tensor


def check_spd(matrix: Tensor, name: str) -> Tensor:
    """Raise unless ``matrix`` (``... x n x n``) is symmetric positive definite."""
    if matrix.dim() < 2 or matrix.shape[-1] != matrix.shape[-2]:
        raise InputDataError(
            f"Expected `{name}` to be a square matrix `... x n x n`, got shape "
            f"{tuple(matrix.shape)}."
        )
    check_finite(matrix, name)
    scale = matrix.diagonal(dim1=-2, dim2=-1).abs().amax(-1, keepdim=True).unsqueeze(-1)
    tol = 1e3 * torch.finfo(matrix.dtype).eps * scale.clamp_min(1.0)
    asym = (matrix - matrix.mT).abs()
    if (asym > tol).any():
        raise InputDataError(
            f"`{name}` must be symmetric, got a largest asymmetry |A - A^T| of "
            f"{asym.max().item():.3g}."
        )
    _, info = torch.linalg.cholesky_ex(0.5 * (matrix + matrix.mT))
    if (info > 0).any():
        eig = torch.linalg.eigvalsh(0.5 * (matrix + matrix.mT)).min().item()
        raise InputDataError(
            f"`{name}` must be positive definite, got a smallest eigenvalue of {eig:.3g}."
        )
    return matrix


def check_positive(tensor: Tensor, name: str, *, strict: bool = True) -> Tensor:
    check_finite(tensor, name)
    bad = (tensor <= 0) if strict else (tensor < 0)
    if bad.any():
        relation = "positive" if strict else "non-negative"
        raise InputDataError(
            f"`{name}` must be {relation}, got a minimum of {tensor.min().item():.3g}."
        )
    return tensor


def broadcast_batch(*shapes: Sequence[int], names: Sequence[str]) -> torch.Size:
    """Broadcast batch shapes, naming the arguments when they do not fit."""
    try:
        return torch.broadcast_shapes(*shapes)
    except RuntimeError as exc:
        described = ", ".join(f"`{n}` {tuple(s)}" for n, s in zip(names, shapes, strict=True))
        raise InputDataError(f"Batch shapes do not broadcast: {described}.") from exc


def check_int(value, name: str, *, minimum: int | None = None) -> int:
    """Return ``value`` as an ``int``; raise unless it is an integer (not a bool) ``>= minimum``.

    Integral floats (``10.0``) and 0-d integer tensors are accepted; ``10.5``, ``True``, strings and
    NaN are not.
    """
    if isinstance(value, Tensor) and value.dim() == 0 and not value.is_floating_point():
        value = int(value.item())
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        value = int(value)
    elif isinstance(value, numbers.Real) and not isinstance(value, bool):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputDataError(
            f"Expected `{name}` to be an integer, got {type(value).__name__} {value!r}."
        )
    if isinstance(value, float):
        if not (value == value and abs(value) != float("inf") and value.is_integer()):
            raise InputDataError(f"Expected `{name}` to be an integer, got {value!r}.")
        value = int(value)
    if minimum is not None and value < minimum:
        raise InputDataError(f"Expected `{name}` >= {minimum}, got {value}.")
    return value


def check_real(value, name: str, *, minimum: float | None = None, strict: bool = False) -> float:
    """Return ``value`` as a finite ``float``; raise unless it is a real number in range.

    ``minimum`` bounds it from below (``strict=True``: ``value > minimum``). Bools, strings,
    NaN and infinities are rejected; 0-d tensors are accepted.
    """
    if isinstance(value, Tensor) and value.dim() == 0:
        value = value.item()
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputDataError(
            f"Expected `{name}` to be a real number, got {type(value).__name__} {value!r}."
        )
    value = float(value)
    if value != value or abs(value) == float("inf"):
        raise InputDataError(f"Expected `{name}` to be finite, got {value!r}.")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        relation = ">" if strict else ">="
        raise InputDataError(f"Expected `{name}` {relation} {minimum}, got {value!r}.")
    return value
