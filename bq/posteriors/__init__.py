"""Posteriors: one protocol (:class:`Posterior`) for the integral, gradient, marginal and warped
posteriors, and the code for their quantiles and draws, written once.

Every posterior has ``mean``, ``variance``, ``stddev``, ``covariance``, ``covariance_operator``,
``interval(level)`` (alias ``confidence_interval``), ``sample(sample_shape, generator=)`` and
``cdf(value)``.
"""

from __future__ import annotations

from bq.posteriors.base import Posterior
from bq.posteriors.integral import IntegralPosterior
from bq.posteriors.quantiles import (
    bisect_quantiles,
    check_level,
    half_width,
    normal_cdf,
    student_t_cdf,
    student_t_quantile,
)
from bq.posteriors.sampling import (
    as_sample_shape,
    cholesky_root,
    eigen_root,
    gaussian_draws,
    student_t_draws,
    student_t_scale,
)

__all__ = [
    "IntegralPosterior",
    "Posterior",
    "as_sample_shape",
    "bisect_quantiles",
    "check_level",
    "cholesky_root",
    "eigen_root",
    "gaussian_draws",
    "half_width",
    "normal_cdf",
    "student_t_cdf",
    "student_t_draws",
    "student_t_quantile",
    "student_t_scale",
]
