"""Closed-form kernel embeddings, one registry for every (kernel, measure) pair.

The built-in pairs: ``RBFKernel`` under ``GaussianMeasure`` (Bayes-Hermite) and
``UniformMeasure``; the one-dimensional ``MaternKernel`` (nu = 1/2, 3/2, 5/2) under
``UniformMeasure``; the Fisher kernels under the score measure and its gradient measure
(Bayesian policy gradient, Models 1 and 2); ``ScaleKernel``, ``AdditiveKernel`` and
``ProductKernel`` under any measure their parts support; ``NystromKernel`` under any measure its
base kernel supports; every kernel under an ``EmpiricalMeasure`` (weighted kernel sums); every
kernel under a ``MixtureMeasure`` whose components it has embeddings and cross terms under; the
product kernels and ``RBFKernel`` under a ``ProductMeasure``.
"""

# Importing the modules registers their embeddings.
from bq.embeddings import (  # noqa: F401
    composite,
    empirical,
    fisher,
    matern,
    mixture,
    nystrom,
    product,
    rbf,
)
from bq.embeddings.registry import (
    Embedding,
    cross_variance,
    embedded_cross_variance,
    feature_mean,
    get_embedding,
    initial_variance,
    kernel_mean,
    register_embedding,
    register_unsupported,
    registered_embeddings,
    supported_pairs,
)

__all__ = [
    "Embedding",
    "cross_variance",
    "embedded_cross_variance",
    "feature_mean",
    "get_embedding",
    "initial_variance",
    "kernel_mean",
    "register_embedding",
    "register_unsupported",
    "registered_embeddings",
    "supported_pairs",
]
