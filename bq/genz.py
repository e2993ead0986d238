"""Genz's test integrands on the unit cube, with their exact integrals under the uniform measure.

The six families of Genz (1984), standard in numerical integration and Bayesian quadrature:
``oscillatory``, ``product_peak``, ``corner_peak``, ``gaussian``, ``continuous`` and
``discontinuous``. Each takes a shape vector ``a`` (positive, its size sets the difficulty) and a
shift ``u`` in ``[0, 1]^D``; :func:`genz` returns the integrand and its exact integral over
``[0, 1]^D``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from fractions import Fraction

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.validation import as_tensor, check_finite

__all__ = ["GENZ_FAMILIES", "genz"]

#: the largest dimension of the corner peak's exact integral (a sum over the 2^D corners)
MAX_CORNER_DIM = 12

GENZ_FAMILIES = (
    "oscillatory",
    "product_peak",
    "corner_peak",
    "gaussian",
    "continuous",
    "discontinuous",
)


def genz(family: str, a, u) -> tuple[Callable[[Tensor], Tensor], float]:
    """``(f, exact)``: the Genz integrand of ``family`` with shape ``a`` and shift ``u`` (both of
    size ``D``), a function of ``... x D`` points, and its integral over ``[0, 1]^D``."""
    if family not in GENZ_FAMILIES:
        raise InputDataError(f"Expected `family` to be one of {GENZ_FAMILIES}, got {family!r}.")
    a = check_finite(as_tensor(a, "a", dtype=torch.float64), "a")
    u = check_finite(as_tensor(u, "u", dtype=torch.float64), "u")
    if a.dim() != 1 or u.shape != a.shape or a.numel() == 0:
        raise InputDataError(
            f"Expected `a` and `u` as vectors of one size D >= 1, got {tuple(a.shape)} and "
            f"{tuple(u.shape)}."
        )
    if not bool((a > 0).all()):
        raise InputDataError(f"Expected `a` > 0 entrywise, got {a.tolist()}.")
    if not bool(((u >= 0) & (u <= 1)).all()):
        raise InputDataError(f"Expected `u` in [0, 1]^D, got {u.tolist()}.")
    return _FAMILIES[family](a, u)


def _oscillatory(a, u):
    def f(x):
        return torch.cos(2 * math.pi * u[0] + (x * a.to(x)).sum(-1))

    # Re of exp(2 pi i u_1) prod_k (exp(i a_k) - 1) / (i a_k)
    value = complex(math.cos(2 * math.pi * u[0]), math.sin(2 * math.pi * u[0]))
    for ak in a.tolist():
        value *= (complex(math.cos(ak), math.sin(ak)) - 1) / complex(0, ak)
    return f, value.real


def _product_peak(a, u):
    def f(x):
        return (1.0 / (a.to(x) ** -2 + (x - u.to(x)) ** 2)).prod(-1)

    parts = a * (torch.atan(a * (1 - u)) + torch.atan(a * u))
    return f, float(parts.prod())


def _corner_peak(a, u):
    d = a.numel()

    def f(x):
        return (1 + (x * a.to(x)).sum(-1)) ** (-(d + 1))

    if d > MAX_CORNER_DIM:
        raise InputDataError(
            f"The corner peak's exact integral sums 2^D terms; expected D <= {MAX_CORNER_DIM}, "
            f"got {d}."
        )
    # inclusion-exclusion over the cube's corners, in exact rational arithmetic: the
    # alternating sum cancels for small `a`
    coefficients = [Fraction(ak) for ak in a.tolist()]
    total = Fraction(0)
    for corner in itertools.product((0, 1), repeat=d):
        s = sum((ak for c, ak in zip(corner, coefficients, strict=True) if c), Fraction(0))
        total += (-1) ** sum(corner) / (1 + s)
    return f, float(total / (math.factorial(d) * math.prod(coefficients)))


def _gaussian(a, u):
    def f(x):
        return torch.exp(-((a.to(x) * (x - u.to(x))) ** 2).sum(-1))

    parts = math.sqrt(math.pi) / (2 * a) * (torch.erf(a * (1 - u)) + torch.erf(a * u))
    return f, float(parts.prod())


def _continuous(a, u):
    def f(x):
        return torch.exp(-(a.to(x) * (x - u.to(x)).abs()).sum(-1))

    parts = (2 - torch.exp(-a * u) - torch.exp(-a * (1 - u))) / a
    return f, float(parts.prod())


def _discontinuous(a, u):
    d = a.numel()
    cut = u.clone()
    if d > 2:
        cut[2:] = 1.0  # only the first two coordinates cut

    def f(x):
        inside = (x <= cut.to(x)).all(-1)
        return torch.where(inside, torch.exp((x * a.to(x)).sum(-1)), 0.0)

    parts = (torch.exp(a * cut) - 1) / a
    return f, float(parts.prod())


_FAMILIES = {
    "oscillatory": _oscillatory,
    "product_peak": _product_peak,
    "corner_peak": _corner_peak,
    "gaussian": _gaussian,
    "continuous": _continuous,
    "discontinuous": _discontinuous,
}
