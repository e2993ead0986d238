"""Named kernels of the BQ layer (stock GPyTorch kernels work as they are)."""

from bq.kernels.bayes_hermite import BayesHermiteKernel

__all__ = ["BayesHermiteKernel"]
