"""Factorisations with reported jitter."""

from __future__ import annotations

import warnings

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky
from linear_operator.utils.errors import NanError, NotPSDError
from torch import Tensor

from bq.exceptions import NumericalError, NumericalWarning

#: relative jitter, as a multiple of the mean diagonal, of the first escalation step
JITTER = {torch.float64: 1e-10, torch.float32: 1e-6, torch.float16: 1e-3, torch.bfloat16: 1e-2}


def cholesky(matrix: Tensor, *, name: str = "kernel matrix plus noise", max_tries: int = 6):
    """Lower Cholesky factor of a symmetric ``... x n x n`` matrix.

    If the plain factorisation fails, jitter proportional to the mean diagonal is added, ten times
    larger at each try, with a :class:`~bq.exceptions.NumericalWarning` that says how much. A
    matrix that still fails raises :class:`~bq.exceptions.NumericalError`.
    """
    chol, info = torch.linalg.cholesky_ex(matrix)
    if not bool((info > 0).any()):
        return chol
    if torch.isnan(matrix).any():
        raise NumericalError(f"The {name} contains NaN values; check the inputs and kernel.")
    scale = matrix.diagonal(dim1=-2, dim2=-1).abs().mean().clamp_min(torch.finfo(matrix.dtype).tiny)
    jitter = JITTER.get(matrix.dtype, 1e-6) * float(scale)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            chol = psd_safe_cholesky(matrix, jitter=jitter, max_tries=max_tries)
        except (NotPSDError, NanError) as exc:
            raise NumericalError(
                f"Cholesky factorisation of the {name} ({tuple(matrix.shape)}) failed even with "
                f"jitter up to {jitter * 10 ** (max_tries - 1):.1e}: the matrix is not positive "
                "definite. Increase `noise`, or check for duplicated inputs."
            ) from exc
    added = len(caught)
    warnings.warn(
        f"The {name} ({tuple(matrix.shape)}) was not numerically positive definite: added jitter "
        f"of {jitter * 10 ** (added - 1):.1e} to its diagonal (on top of the given noise).",
        NumericalWarning,
        stacklevel=3,
    )
    return chol
