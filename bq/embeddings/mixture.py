"""Embeddings under a mixture :math:`\\nu = \\sum_i w_i \\nu_i`, from the components'.

For any kernel whose embeddings exist under every component,

.. math::
    Z(x) = \\sum_i w_i Z_i(x), \\qquad
    Z_0 = \\sum_{i, j} w_i w_j \\iint k \\, d\\nu_i \\, d\\nu_j^\\top,

where the diagonal terms are the components' :math:`Z_{0, i}` and the cross terms come from
:func:`~bq.embeddings.registry.embedded_cross_variance`: closed forms for the RBF kernel between
Gaussians and boxes, the one-dimensional Matern kernel between Gaussians, any kernel against an
empirical measure, and the composite kernels (scale, sum, product, Nystrom) through their parts.
A pair of components without a cross term makes :math:`Z_0` an ``UnsupportedError`` naming both.

Lookup order: the kernel's MRO is walked first, so ``ScaleKernel``, ``AdditiveKernel`` and
``NystromKernel`` keep their own entries (registered for every ``Measure``) and reach the mixture
through their parts, with the same result. ``ProductKernel`` s get the mixture's entry
(``ProductKernelMixtureEmbedding``): a mixture is no product measure, but each of its
components may be.
"""

from __future__ import annotations

import torch
from gpytorch.kernels import Kernel, MaternKernel, ProductKernel, RBFKernel
from torch import Tensor

from bq.embeddings.registry import (
    Embedding,
    embedded_cross_variance,
    get_embedding,
    register_embedding,
)
from bq.measures import EmpiricalMeasure, GaussianMeasure, MixtureMeasure, UniformMeasure

F64 = torch.float64


def _weight(measure: MixtureMeasure, index: int, like: Tensor) -> Tensor:
    """Weight ``index`` of the mixture (``batch``) shaped to scale a ``... x a x b`` result."""
    weight = measure.component_weights[..., index].to(like)
    return weight.reshape(*weight.shape, 1, 1)


@register_embedding(Kernel, MixtureMeasure)
class MixtureEmbedding(Embedding):
    """Any kernel under a mixture whose components it has embeddings under."""

    def check(self, kernel: Kernel, measure: MixtureMeasure) -> None:
        for component in measure.components:
            get_embedding(kernel, component)

    def kernel_mean(self, kernel: Kernel, measure: MixtureMeasure, x: Tensor) -> Tensor:
        z = None
        for i, component in enumerate(measure.components):
            term = get_embedding(kernel, component).kernel_mean(kernel, component, x)
            term = term * _weight(measure, i, term)
            z = term if z is None else z + term
        return z

    def initial_variance(self, kernel: Kernel, measure: MixtureMeasure) -> Tensor:
        components = measure.components
        z0 = None
        for i, first in enumerate(components):
            for j in range(i, len(components)):
                if i == j:
                    term = get_embedding(kernel, first).initial_variance(kernel, first)
                else:
                    term = embedded_cross_variance(kernel, first, components[j])
                    term = term + term.mT
                term = term * _weight(measure, i, term) * _weight(measure, j, term)
                z0 = term if z0 is None else z0 + term
        return z0

    def cross_variance(self, kernel: Kernel, measure: MixtureMeasure, other) -> Tensor:
        """:math:`\\sum_i w_i \\iint k \\, d\\nu_i \\, d\\nu'^\\top`."""
        cross = None
        for i, component in enumerate(measure.components):
            term = embedded_cross_variance(kernel, component, other)
            term = term * _weight(measure, i, term)
            cross = term if cross is None else cross + term
        return cross

    def examples(self):
        rbf = RBFKernel().double()
        rbf.lengthscale = 0.6
        one_d = MixtureMeasure(
            [0.3, 0.7], [GaussianMeasure([-1.0], [0.5]), GaussianMeasure([1.5], [0.8])]
        )
        ard = RBFKernel(ard_num_dims=2).double()
        ard.lengthscale = torch.tensor([0.7, 1.2], dtype=F64)
        full = torch.tensor([[1.0, 0.4], [0.4, 0.7]], dtype=F64)
        two_d = MixtureMeasure(
            [0.5, 1.5],
            [GaussianMeasure([0.0, 0.0], full), GaussianMeasure([1.0, -1.0], [0.3, 0.6])],
        )
        matern = MaternKernel(nu=2.5).double()
        matern.lengthscale = 0.9
        return [(rbf, one_d), (ard, two_d), (ard, _mixed()), (matern, one_d)]


def _mixed() -> MixtureMeasure:
    """A Gaussian, Lebesgue measure on a box and point masses, mixed (every RBF cross term)."""
    points = torch.randn(12, 2, dtype=F64, generator=torch.Generator().manual_seed(3))
    components = [
        GaussianMeasure([0.5, 0.0], [0.4, 1.0]),
        UniformMeasure([-1.0, -0.5], [1.0, 1.5]),
        EmpiricalMeasure(points),
    ]
    return MixtureMeasure([1.0, 0.25, 0.5], components)


@register_embedding(ProductKernel, MixtureMeasure)
class ProductKernelMixtureEmbedding(MixtureEmbedding):
    """A ``ProductKernel`` under a mixture: the mixture of the product's embeddings under each
    component (each component a product over the parts' ``active_dims``)."""

    def examples(self):
        k1, k2 = RBFKernel(active_dims=[0]).double(), RBFKernel(active_dims=[1]).double()
        k1.lengthscale, k2.lengthscale = 0.5, 1.1
        mixture = MixtureMeasure(
            [0.6, 0.4],
            [GaussianMeasure([0.0, 0.5], [1.0, 0.3]), GaussianMeasure([1.0, -0.5], [0.5, 0.8])],
        )
        return [(k1 * k2, mixture)]
