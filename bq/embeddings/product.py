"""Kernels under a :class:`~bq.measures.ProductMeasure`, beyond the product kernels.

A product measure meets a kernel through one of three entries:

* ``ProductKernel`` over the factors' coordinate blocks (``active_dims``): the composite entry
  (``bq.embeddings.composite``), which asks each part for its embedding under its factor;
* ``RBFKernel`` over Gaussian and box factors: ``bq.embeddings.rbf`` (the RBF kernel is a product
  over coordinates);
* any other kernel: this entry, which covers a product of one factor (that factor's embeddings)
  and otherwise says which kernels to use.
"""

from __future__ import annotations

import torch
from gpytorch.kernels import Kernel, MaternKernel
from torch import Tensor

from bq.embeddings.registry import (
    Embedding,
    embedded_cross_variance,
    get_embedding,
    register_embedding,
)
from bq.exceptions import UnsupportedError
from bq.measures import Measure, ProductMeasure, UniformMeasure


@register_embedding(Kernel, ProductMeasure)
class ProductMeasureEmbedding(Embedding):
    """Any kernel under a product of one factor: the factor's own embeddings."""

    def check(self, kernel: Kernel, measure: ProductMeasure) -> None:
        if len(measure.factors) != 1:
            names = ", ".join(type(f).__name__ for f in measure.factors)
            raise UnsupportedError(
                f"No closed-form embedding for kernel {type(kernel).__name__} under measure "
                f"ProductMeasure of [{names}]: a product of several factors takes a "
                "ProductKernel of kernels with active_dims on the factors' coordinate blocks "
                f"{measure.blocks}, or an RBFKernel over Gaussian and box factors."
            )
        get_embedding(kernel, measure.factors[0])

    def kernel_mean(self, kernel: Kernel, measure: ProductMeasure, x: Tensor) -> Tensor:
        factor = measure.factors[0]
        return get_embedding(kernel, factor).kernel_mean(kernel, factor, x)

    def initial_variance(self, kernel: Kernel, measure: ProductMeasure) -> Tensor:
        factor = measure.factors[0]
        return get_embedding(kernel, factor).initial_variance(kernel, factor)

    def cross_variance(self, kernel: Kernel, measure: ProductMeasure, other: Measure) -> Tensor:
        self.check(kernel, measure)
        return embedded_cross_variance(kernel, measure.factors[0], other)

    def examples(self):
        matern = MaternKernel(nu=1.5).double()
        matern.lengthscale = torch.tensor([0.5], dtype=torch.float64)
        return [(matern, ProductMeasure([UniformMeasure([-1.0], [1.5])]))]
