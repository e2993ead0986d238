"""Closed-form kernel embeddings, one registry for every (kernel, measure) pair.

The built-in pairs: ``RBFKernel`` under ``GaussianMeasure`` (Bayes-Hermite) and
``UniformMeasure``; the one-dimensional ``MaternKernel`` (nu = 1/2, 3/2, 5/2) under
``UniformMeasure``; the Fisher kernels under the score measure and its gradient measure
(Bayesian policy gradient, Models 1 and 2); ``ScaleKernel``, ``AdditiveKernel`` and
``ProductKernel`` under any measure their parts support; ``NystromKernel`` under any measure its
base kernel supports.
"""

# Importing the modules registers their embeddings.
from bq.embeddings import composite, fisher, matern, nystrom, rbf  # noqa: F401
from bq.embeddings.registry import (
    Embedding,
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
    "feature_mean",
    "get_embedding",
    "initial_variance",
    "kernel_mean",
    "register_embedding",
    "register_unsupported",
    "registered_embeddings",
    "supported_pairs",
]
