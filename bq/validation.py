"""Argument checks shared by the BQ layer. Every failure names the argument."""

from __future__ import annotations

import contextlib
import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError

DEFAULT_DTYPE = torch.float64


def as_tensor(
    value, name: str, *, dtype: torch.dtype | None = None, device=None, like: Tensor | None = None
) -> Tensor:
    """Convert ``value`` to a real floating tensor; Python numbers and lists become float64.

    ``like`` gives the dtype and device (as ``dtype=like.dtype, device=like.device``). Bools,
    complex values (Python, NumPy or torch) and strings are rejected rather than converted.
    """
    if like is not None:
        dtype, device = like.dtype, like.device
    kind = _unreal_kind(value)
    if kind is not None:
        raise InputDataError(f"Expected `{name}` to be a real tensor or number, got {kind}.")
    if isinstance(value, Tensor):
        tensor = value
        if (dtype is not None and dtype != tensor.dtype) or (
            device is not None and torch.device(device) != tensor.device
        ):
            tensor = tensor.to(dtype=dtype or tensor.dtype, device=device or tensor.device)
        elif dtype is None and device is None and not tensor.is_floating_point():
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


def _unreal_kind(value) -> str | None:
    """What makes ``value`` not real (a bool or complex value), or ``None``."""
    if isinstance(value, bool | complex):
        return f"{type(value).__name__} {value!r}"
    if isinstance(value, Tensor):
        bad = value.dtype == torch.bool or value.is_complex()
        return f"dtype {value.dtype}" if bad else None
    dtype = getattr(value, "dtype", None)  # NumPy arrays and scalars
    if getattr(dtype, "kind", None) in ("b", "c"):
        return f"{type(value).__name__} of dtype {dtype}"
    return None


def check_finite(tensor: Tensor, name: str) -> Tensor:
    """Raise if ``tensor`` holds NaN or infinite values.

    A finite sum proves every entry finite (NaN and infinities propagate); only when the sum is
    not finite (a bad entry, or finite entries whose sum overflows) are the entries tested one by
    one. One read of the tensor and no temporary, in the common case.
    """
    if tensor.numel() == 0 or bool(torch.isfinite(tensor.sum())):
        return tensor
    if not torch.isfinite(tensor).all():
        bad = (~torch.isfinite(tensor)).sum().item()
        kind = "NaN" if torch.isnan(tensor).any() else "infinite"
        raise InputDataError(
            f"`{name}` must be finite, got {bad} non-finite ({kind}) value(s) of {tensor.numel()}."
        )
    return tensor


#: numerically singular: a reciprocal condition number below this many ``size * eps``
RCOND_FACTOR = 10.0


def rcond_tolerance(dtype: torch.dtype, size: int) -> float:
    """The reciprocal condition number below which a matrix counts as singular.

    ``RCOND_FACTOR * size * eps``: ``size`` is the largest dimension that round-off accumulates
    over (``n`` for an ``n x n`` matrix; ``max(M, n)`` for a Gram matrix of ``M`` rows).
    """
    return RCOND_FACTOR * max(int(size), 1) * torch.finfo(dtype).eps


def relative_eigenvalues(eigenvalues: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Eigenvalues relative to the largest one in magnitude, and which of them are numerically zero.

    Args:
        eigenvalues: ``batch x r`` eigenvalues of a symmetric matrix.
        size: the dimension round-off accumulates over (see :func:`rcond_tolerance`).

    Returns:
        ``(ratio, zero)``: ``eigenvalues / max |eigenvalues|`` (0 where the matrix is 0) and a
        mask of the eigenvalues with ``ratio <= rcond_tolerance``, negative ones included. A zero
        matrix has every eigenvalue numerically zero.
    """
    top = eigenvalues.abs().amax(-1, keepdim=True)
    ratio = torch.where(top > 0, eigenvalues / torch.where(top > 0, top, 1.0), 0.0)
    return ratio, ratio <= rcond_tolerance(eigenvalues.dtype, size)


#: above this size the relative SPD test factorises instead of computing every eigenvalue
EIGEN_LIMIT = 384

#: inverse and power iterations of the large-matrix SPD test
SPD_ITERATIONS = 8


def spd_defect(matrix: Tensor, *, size: int | None = None) -> str | None:
    """Why a symmetric ``... x n x n`` matrix is not numerically positive definite, or ``None``.

    The test is relative to the matrix's scale and invariant to rescaling its coordinates: the
    matrix is scaled to unit diagonal (``D^-1/2 A D^-1/2``), and its smallest eigenvalue, relative
    to the largest, must exceed :func:`rcond_tolerance`. A matrix that a Cholesky factorisation
    happens to accept with tiny pivots (a rank-deficient empirical Fisher information, say) is
    reported as singular. Up to :data:`EIGEN_LIMIT` rows the eigenvalues are computed; above, the
    scaled matrix is factorised and its extreme eigenvalues are estimated by
    :data:`SPD_ITERATIONS` inverse and power iterations (:math:`O(n^2)` each, after the
    :math:`O(n^3 / 3)` factorisation): accurate to a small factor, which is all a threshold at
    round-off level needs.

    Args:
        matrix: a symmetric ``... x n x n`` matrix with finite entries.
        size: dimension for the tolerance; ``n`` by default (never less).
    """
    return spd_factor(matrix, size=size)[0]


def spd_factor(matrix: Tensor, *, size: int | None = None) -> tuple[str | None, Tensor | None]:
    """:func:`spd_defect` and, when the test factorised a positive definite matrix, its lower
    Cholesky factor (else ``None``), so callers need not factorise again."""
    n = matrix.shape[-1]
    size = n if size is None else max(int(size), n)
    diag = matrix.diagonal(dim1=-2, dim2=-1)
    if (diag < 0).any():
        return f"a negative diagonal entry of {diag.min().item():.3g}", None
    if (diag == 0).any():
        return "a zero diagonal entry (singular)", None
    root = diag.sqrt()
    scaled = matrix / (root.unsqueeze(-1) * root.unsqueeze(-2))
    scaled = 0.5 * (scaled + scaled.mT)
    tol = rcond_tolerance(matrix.dtype, size)
    if n <= EIGEN_LIMIT:
        eig = torch.linalg.eigvalsh(scaled)
        if (eig[..., 0] <= 0).any():
            low = torch.linalg.eigvalsh(matrix)[..., 0].min().item()
            return f"a smallest eigenvalue of {low:.3g}", None
        ratio, zero = relative_eigenvalues(eig, size)
        if zero.any():
            return _singular(ratio[..., 0].min().item(), tol), None
        return None, None
    chol, info = torch.linalg.cholesky_ex(scaled)
    if bool((info > 0).any()):
        low = torch.linalg.eigvalsh(matrix)[..., 0].min().item()
        return f"a smallest eigenvalue of {low:.3g}", None
    ratio = _extreme_ratio(scaled, chol)
    if bool((ratio <= tol).any()):
        return _singular(ratio.min().item(), tol), None
    return None, chol * root.unsqueeze(-1)  # the factor of the unscaled matrix


def _extreme_ratio(scaled: Tensor, chol: Tensor) -> Tensor:
    """Estimated ``lambda_min / lambda_max`` of an SPD matrix from its Cholesky factor."""
    gen = torch.Generator(device=scaled.device).manual_seed(0)
    start = torch.randn(
        scaled.shape[-1], 1, generator=gen, dtype=scaled.dtype, device=scaled.device
    )
    low = high = start.expand(*scaled.shape[:-1], 1)
    for _ in range(SPD_ITERATIONS):
        low = torch.cholesky_solve(low, chol)
        low = low / low.norm(dim=-2, keepdim=True)
        high = scaled @ high
        high = high / high.norm(dim=-2, keepdim=True)
    inv_min = (low.mT @ torch.cholesky_solve(low, chol))[..., 0, 0]  # 1 / lambda_min (below)
    top = (high.mT @ (scaled @ high))[..., 0, 0]
    return 1.0 / (inv_min * top)


def _singular(ratio: float, tol: float) -> str:
    return (
        f"a reciprocal condition number (of its unit-diagonal scaling) of {ratio:.3g}, at or "
        f"below {tol:.3g}: it is singular to working precision"
    )


def check_spd(matrix: Tensor, name: str, *, size: int | None = None) -> Tensor:
    """Raise unless ``matrix`` (``... x n x n``) is symmetric positive definite, relative to its
    scale (see :func:`spd_defect`; ``size`` widens the tolerance for accumulated round-off)."""
    check_spd_factor(matrix, name, size=size)
    return matrix


def check_spd_factor(matrix: Tensor, name: str, *, size: int | None = None) -> Tensor | None:
    """:func:`check_spd`, returning the Cholesky factor of the symmetrised matrix when the test
    computed one (large matrices), so that callers need not factorise again."""
    if matrix.dim() < 2 or matrix.shape[-1] != matrix.shape[-2] or matrix.shape[-1] == 0:
        raise InputDataError(
            f"Expected `{name}` to be a square matrix `... x n x n` with n >= 1, got shape "
            f"{tuple(matrix.shape)}."
        )
    check_finite(matrix, name)
    scale = matrix.abs().amax((-2, -1), keepdim=True)
    tol = 1e3 * torch.finfo(matrix.dtype).eps * scale
    asym = (matrix - matrix.mT).abs()
    if (asym > tol).any():
        raise InputDataError(
            f"`{name}` must be symmetric, got a largest asymmetry |A - A^T| of "
            f"{asym.max().item():.3g}."
        )
    defect, chol = spd_factor(0.5 * (matrix + matrix.mT), size=size)
    if defect is not None:
        raise InputDataError(f"`{name}` must be symmetric positive definite, got {defect}.")
    return chol


def check_positive(tensor: Tensor, name: str, *, strict: bool = True) -> Tensor:
    check_finite(tensor, name)
    bad = (tensor <= 0) if strict else (tensor < 0)
    if bad.any():
        relation = "positive" if strict else "non-negative"
        raise InputDataError(
            f"`{name}` must be {relation}, got a minimum of {tensor.min().item():.3g}."
        )
    return tensor


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """``torch.broadcast_shapes``, without its cost when the shapes are equal or empty."""
    first = tuple(shapes[0])
    if all(tuple(s) == first or len(s) == 0 for s in shapes[1:]):
        return torch.Size(first)
    return torch.broadcast_shapes(*shapes)


def broadcast_batch(*shapes: Sequence[int], names: Sequence[str]) -> torch.Size:
    """Broadcast batch shapes, naming the arguments when they do not fit."""
    try:
        return broadcast_shapes(*shapes)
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


def check_generator(generator, name: str = "generator") -> None:
    """Raise :class:`~bq.exceptions.UnsupportedError` unless ``generator`` is a
    ``torch.Generator`` or ``None``."""
    if generator is not None and not isinstance(generator, torch.Generator):
        raise UnsupportedError(
            f"Expected `{name}` to be a torch.Generator or None, got {type(generator).__name__}."
        )


def check_callable(value, name: str, *, optional: bool = False):
    """Return ``value``; raise :class:`~bq.exceptions.UnsupportedError` unless it is callable
    (or ``None`` when ``optional``)."""
    if (value is None and not optional) or (value is not None and not callable(value)):
        expected = "a callable or None" if optional else "a callable"
        raise UnsupportedError(f"Expected `{name}` to be {expected}, got {type(value).__name__}.")
    return value


def on_device(device: torch.device):
    """A context in which tensors are made on ``device`` by default: for building GPyTorch
    modules (whose constraints and buffers are made on the default device) beside the data they
    are for, rather than on the default device and moved. Nothing when ``device`` already is the
    default (the context costs every torch call inside it a dispatch)."""
    device = torch.device(device)
    if device == torch.empty(0).device:  # the default device (torch.get_default_device, 2.3+)
        return contextlib.nullcontext()
    return device
