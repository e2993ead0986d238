"""Exceptions and warnings of the BQ layer.

The hierarchy is small on purpose:

* :class:`InputDataError` (a ``ValueError``): an argument has the wrong shape, a non-finite value,
  a negative noise, a covariance that is not symmetric positive definite, ...
* :class:`UnsupportedError` (a ``TypeError``): a kernel-measure pair without a closed-form
  embedding, or an option a class does not implement.
* :class:`NumericalError` (an ``ArithmeticError``): a factorisation that fails even with jitter.
* :class:`NumericalWarning`: jitter had to be added to a kernel matrix.
"""

from __future__ import annotations

from linear_operator.utils.warnings import NumericalWarning as _LONumericalWarning

__all__ = ["BQError", "InputDataError", "NumericalError", "NumericalWarning", "UnsupportedError"]


class BQError(Exception):
    """Base class of every error raised by this package."""


class InputDataError(BQError, ValueError):
    """An argument has a wrong shape or value; the message names it, the expected and the actual."""


class UnsupportedError(BQError, TypeError):
    """A combination (e.g. a kernel-measure pair) that has no implementation."""


class NumericalError(BQError, ArithmeticError):
    """A numerical failure, such as a Cholesky factorisation that fails even with jitter."""


class NumericalWarning(_LONumericalWarning):
    """Jitter was added to a matrix before factorising it (subclass of linear_operator's)."""
