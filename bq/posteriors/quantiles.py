"""Quantiles and distribution functions of the posterior laws: normal, Student-t and mixtures.

Every interval of the project's posteriors comes from these few functions: a central interval of
a Gaussian or a Student-t law in closed form (:func:`half_width`), and the quantiles of any law
with a distribution function by bisection (:func:`bisect_quantiles`, used for mixtures).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.validation import check_real

__all__ = [
    "bisect_quantiles",
    "check_level",
    "half_width",
    "normal_cdf",
    "student_t_cdf",
    "student_t_quantile",
]

#: most halvings of a bisection bracket: enough to reach the resolution of float64 from any
#: finite bracket
MAX_BISECTIONS = 2100


def check_level(level) -> float:
    """``level`` as a float in the open interval (0, 1), the probability of an interval.

    Raises:
        InputDataError: ``level`` is not a finite real number in (0, 1).
    """
    value = check_real(level, "level")
    if not 0.0 < value < 1.0:
        raise InputDataError(f"Expected `level` in the open interval (0, 1), got {level!r}.")
    return value


def student_t_quantile(df, prob) -> Tensor:
    """Quantiles of the standard Student-t law with ``df`` degrees of freedom, in float64.

    Args:
        df: degrees of freedom, a number or an array (broadcast against ``prob``).
        prob: probabilities, a number, an array or a tensor.

    Returns:
        The quantiles as a float64 tensor on the CPU.
    """
    from scipy.special import stdtrit  # scipy takes a second to import

    return torch.as_tensor(stdtrit(_numpy(df), _numpy(prob)), dtype=torch.float64, device="cpu")


def student_t_cdf(df, value: Tensor) -> Tensor:
    """The standard Student-t distribution function at ``value``, in ``value``'s dtype and
    device."""
    from scipy.special import stdtr

    probs = stdtr(_numpy(df), value.detach().cpu().numpy())
    return torch.as_tensor(probs, dtype=value.dtype, device=value.device)


def normal_cdf(value: Tensor) -> Tensor:
    r"""The standard normal distribution function :math:`\Phi`, elementwise."""
    return 0.5 * torch.special.erfc(-value / math.sqrt(2.0))


def half_width(level: float, df=None, *, like: Tensor) -> Tensor:
    r"""Half-width of the central ``level`` interval of a law with unit variance.

    A Gaussian's is :math:`\sqrt 2 \, \mathrm{erf}^{-1}(\text{level})` (1.645 at 90 %); a
    Student-t's is its :math:`(1 + \text{level}) / 2` quantile times
    :math:`\sqrt{(\nu - 2) / \nu}`, the t of variance one.

    Args:
        level: the probability of the interval, in (0, 1) (see :func:`check_level`).
        df: ``None`` for a Gaussian, else the degrees of freedom (above 2): a number or a tensor.
        like: the result takes its dtype and device.

    Returns:
        A 0-d tensor, or one value per entry of ``df``.
    """
    if df is None:
        from scipy.special import erfinv

        q = math.sqrt(2.0) * float(erfinv(level))
        return torch.tensor(q, dtype=like.dtype, device=like.device)
    nu = torch.as_tensor(df, dtype=torch.float64, device="cpu")  # SciPy's quantile, on the host
    q = student_t_quantile(nu, 0.5 + level / 2)
    q = q * ((nu - 2) / nu).sqrt()  # the t's scale from its standard deviation
    return q.to(dtype=like.dtype, device=like.device)


def bisect_quantiles(
    cdf: Callable[[Tensor], Tensor], probs: Tensor, low: Tensor, high: Tensor
) -> Tensor:
    """Quantiles of a continuous law at ``probs`` by bisection of its distribution function.

    The bracket halves until its ends agree to four machine epsilons (relative), or at most
    :data:`MAX_BISECTIONS` times.

    Args:
        cdf: the distribution function, evaluated at a tensor shaped like ``probs``.
        probs: the probabilities.
        low: lower ends of the bracket (``cdf(low) <= probs``), shaped like ``probs``.
        high: upper ends (``cdf(high) >= probs``).

    Returns:
        The quantiles, shaped like ``probs``: the middle of the final brackets.
    """
    eps = torch.finfo(low.dtype).eps
    for _ in range(MAX_BISECTIONS):
        if bool(((high - low) <= 4 * eps * torch.maximum(low.abs(), high.abs())).all()):
            break
        mid = 0.5 * (low + high)
        below = cdf(mid) < probs
        low, high = torch.where(below, mid, low), torch.where(below, high, mid)
    return 0.5 * (low + high)


def _numpy(value):
    if isinstance(value, Tensor):
        return value.detach().cpu().numpy()
    return value
