"""The posterior of an integral (:class:`IntegralPosterior`); it lives in :mod:`bq.posteriors`
with the protocol every posterior follows, and is importable from here as before."""

from __future__ import annotations

from bq.posteriors import IntegralPosterior, Posterior

__all__ = ["IntegralPosterior", "Posterior"]
