"""Closed-form kernel embeddings, one registry for every (kernel, measure) pair.

The built-in pairs: ``RBFKernel`` under ``GaussianMeasure`` (Bayes-Hermite) and
``UniformMeasure``; ``ScaleKernel``, ``AdditiveKernel`` and ``ProductKernel`` under any measure
their parts support.
"""

# Importing the modules registers their embeddings.
from bq.embeddings import composite, rbf  # noqa: F401
from bq.embeddings.registry import (
    Embedding,
    get_embedding,
    initial_variance,
    kernel_mean,
    register_embedding,
    registered_embeddings,
    supported_pairs,
)

__all__ = [
    "Embedding",
    "get_embedding",
    "initial_variance",
    "kernel_mean",
    "register_embedding",
    "registered_embeddings",
    "supported_pairs",
]
