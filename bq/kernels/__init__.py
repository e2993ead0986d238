"""Named kernels of the BQ layer (stock GPyTorch kernels work as they are)."""

from bq.kernels.bayes_hermite import BayesHermiteKernel
from bq.kernels.fisher import FisherKernel, QuadraticFisherKernel
from bq.kernels.nystrom import NystromKernel

__all__ = ["BayesHermiteKernel", "FisherKernel", "NystromKernel", "QuadraticFisherKernel"]
