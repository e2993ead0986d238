"""Embeddings of GPyTorch's composite kernels, for any measure their parts support.

* ``ScaleKernel``: :math:`s^2` times the base kernel's embeddings.
* ``AdditiveKernel`` (``k1 + k2``): sums of the parts' embeddings.
* ``ProductKernel`` (``k1 * k2``) over disjoint ``active_dims``, under a measure that factorises
  over those coordinates (a diagonal Gaussian, a box, a ``ProductMeasure`` whose factors' blocks
  the parts' ``active_dims`` follow): products of the parts' embeddings.

Each also gives the cross terms :math:`\\iint k \\, d\\nu \\, d\\nu'` between two measures from its
parts' (what a mixture's :math:`Z_0` needs).
"""

from __future__ import annotations

import torch
from gpytorch.kernels import AdditiveKernel, MaternKernel, ProductKernel, RBFKernel, ScaleKernel
from torch import Tensor

from bq.embeddings.registry import (
    Embedding,
    check_pair,
    cross_variance,
    embedded_cross_variance,
    get_embedding,
    initial_variance,
    kernel_mean,
    register_embedding,
)
from bq.exceptions import UnsupportedError
from bq.measures import GaussianMeasure, Measure, ProductMeasure, UniformMeasure
from bq.measures.base import normalize_dims


def _outputscale(kernel: ScaleKernel, like: Tensor, trailing: int) -> Tensor:
    scale = kernel.outputscale.to(dtype=like.dtype, device=like.device)
    return scale.reshape(*scale.shape, *([1] * trailing))


@register_embedding(ScaleKernel, Measure)
class ScaleEmbedding(Embedding):
    """``ScaleKernel(base)``: the base kernel's embeddings times the output scale."""

    # GPyTorch's ScaleKernel takes over its base kernel's active_dims and calls the base kernel's
    # forward on inputs already restricted, so the base is embedded without restricting again.
    def check(self, kernel: ScaleKernel, measure: Measure) -> None:
        get_embedding(kernel.base_kernel, measure)

    def kernel_mean(self, kernel: ScaleKernel, measure: Measure, x: Tensor) -> Tensor:
        z = get_embedding(kernel.base_kernel, measure).kernel_mean(kernel.base_kernel, measure, x)
        return z * _outputscale(kernel, z, 2)

    def initial_variance(self, kernel: ScaleKernel, measure: Measure) -> Tensor:
        base = kernel.base_kernel
        z0 = get_embedding(base, measure).initial_variance(base, measure)
        return z0 * _outputscale(kernel, z0, 2)

    def cross_variance(self, kernel: ScaleKernel, measure: Measure, other: Measure) -> Tensor:
        cross = embedded_cross_variance(kernel.base_kernel, measure, other)
        return cross * _outputscale(kernel, cross, 2)

    def kernel_mean_and_initial_variance(
        self, kernel: ScaleKernel, measure: Measure, x: Tensor
    ) -> tuple[Tensor, Tensor]:
        # The base kernel's pair in one call, and the output scale once.
        base = kernel.base_kernel
        embedding = get_embedding(base, measure)
        z, z0 = embedding.kernel_mean_and_initial_variance(base, measure, x)
        if z.dtype != z0.dtype or z.device != z0.device:
            return z * _outputscale(kernel, z, 2), z0 * _outputscale(kernel, z0, 2)
        scale = _outputscale(kernel, z, 2)
        return z * scale, z0 * scale

    def examples(self):
        kernel = ScaleKernel(RBFKernel(ard_num_dims=2)).double()
        kernel.outputscale = 2.5
        kernel.base_kernel.lengthscale = torch.tensor([0.8, 0.4], dtype=torch.float64)
        return [(kernel, GaussianMeasure(torch.ones(2, dtype=torch.float64), [0.5, 2.0]))]


@register_embedding(AdditiveKernel, Measure)
class AdditiveEmbedding(Embedding):
    """``k1 + k2 + ...``: embeddings add."""

    def check(self, kernel: AdditiveKernel, measure: Measure) -> None:
        for part in kernel.kernels:
            check_pair(part, measure)

    def kernel_mean(self, kernel: AdditiveKernel, measure: Measure, x: Tensor) -> Tensor:
        terms = [kernel_mean(part, measure, x) for part in kernel.kernels]
        return torch.stack(torch.broadcast_tensors(*terms)).sum(0)

    def initial_variance(self, kernel: AdditiveKernel, measure: Measure) -> Tensor:
        terms = [initial_variance(part, measure) for part in kernel.kernels]
        return torch.stack(torch.broadcast_tensors(*terms)).sum(0)

    def cross_variance(self, kernel: AdditiveKernel, measure: Measure, other: Measure) -> Tensor:
        terms = [cross_variance(part, measure, other) for part in kernel.kernels]
        return torch.stack(torch.broadcast_tensors(*terms)).sum(0)

    def examples(self):
        k1 = RBFKernel(active_dims=[0]).double()
        k2 = ScaleKernel(RBFKernel(active_dims=[1])).double()
        k2.outputscale = 0.5
        k1.lengthscale, k2.base_kernel.lengthscale = 0.6, 1.4
        k3 = RBFKernel(ard_num_dims=2).double()
        k3.lengthscale = torch.tensor([2.0, 3.0], dtype=torch.float64)
        return [(k1 + k2 + k3, UniformMeasure([0.0, 0.0], [2.0, 1.0]))]


@register_embedding(ProductKernel, Measure)
class ProductEmbedding(Embedding):
    """``k1 * k2 * ...`` on disjoint ``active_dims``, under a measure that factorises over them.

    With :math:`\\nu` a product over the coordinate groups and :math:`Z_g` the embedding of factor
    :math:`g` under the whole :math:`\\nu`, :math:`Z = \\prod_g Z_g / \\nu(X)^{G-1}` and
    :math:`Z_0 = \\prod_g Z_{0,g} / \\nu(X)^{2(G-1)}`.
    """

    def check(self, kernel: ProductKernel, measure: Measure) -> None:
        for part in kernel.kernels:
            check_pair(part, measure)

    def _check(self, kernel: ProductKernel, measure: Measure) -> None:
        groups = self._groups(kernel, measure)
        if measure.num_components != 1 or not measure.factorizes(groups):
            raise UnsupportedError(
                f"ProductKernel embedding under {type(measure).__name__}: the measure does not "
                f"factorise over the factors' coordinate groups {groups} (use a diagonal "
                "covariance or a box)."
            )

    def _groups(self, kernel: ProductKernel, measure: Measure) -> list[list[int]]:
        groups = []
        for part in kernel.kernels:
            if part.active_dims is None:
                groups.append(list(range(measure.dim)))
            else:
                groups.append(normalize_dims(part.active_dims, measure.dim, "active_dims"))
        flat = [d for g in groups for d in g]
        if len(flat) != len(set(flat)):
            raise UnsupportedError(
                f"ProductKernel embeddings need factors on disjoint active_dims, got {groups}."
            )
        return groups

    def kernel_mean(self, kernel: ProductKernel, measure: Measure, x: Tensor) -> Tensor:
        self._check(kernel, measure)
        z = None
        for part in kernel.kernels:
            term = kernel_mean(part, measure, x)
            z = term if z is None else z * term
        return z / _mass(measure, z, len(kernel.kernels) - 1)

    def initial_variance(self, kernel: ProductKernel, measure: Measure) -> Tensor:
        self._check(kernel, measure)
        z0 = None
        for part in kernel.kernels:
            term = initial_variance(part, measure)
            z0 = term if z0 is None else z0 * term
        return z0 / _mass(measure, z0, 2 * (len(kernel.kernels) - 1))

    def cross_variance(self, kernel: ProductKernel, measure: Measure, other: Measure) -> Tensor:
        """With both measures products over the factors' groups,
        :math:`\\prod_g C_g / (\\nu(X) \\nu'(X))^{G-1}`, where :math:`C_g` is factor
        :math:`g`'s cross term of the two push-forwards."""
        self._check(kernel, measure)
        self._check(kernel, other)
        cross = None
        for part in kernel.kernels:
            term = cross_variance(part, measure, other)
            cross = term if cross is None else cross * term
        power = len(kernel.kernels) - 1
        return cross / (_mass(measure, cross, power) * _mass(other, cross, power))

    def examples(self):
        k1 = RBFKernel(active_dims=[0]).double()
        k2 = RBFKernel(active_dims=[2], ard_num_dims=1).double()
        k1.lengthscale, k2.lengthscale = 0.5, 1.2
        return [
            (
                k1 * k2,
                GaussianMeasure(
                    torch.tensor([0.0, 1.0, -0.5], dtype=torch.float64), [1.0, 0.4, 0.7]
                ),
            ),
            (k1 * k2, UniformMeasure([0.0, 0.0, -1.0], [1.0, 3.0, 1.0])),
            _gaussian_times_interval(),
        ]


def _gaussian_times_interval() -> tuple[ProductKernel, ProductMeasure]:
    """A product of 1-d kernels under the product of a 1-d Gaussian and an interval."""
    scaled = ScaleKernel(RBFKernel(active_dims=[0])).double()
    scaled.outputscale, scaled.base_kernel.lengthscale = 1.5, 0.7
    matern = MaternKernel(nu=1.5, active_dims=[1]).double()
    matern.lengthscale = 0.6
    gauss = GaussianMeasure(torch.tensor([0.3], dtype=torch.float64), 0.8)
    return scaled * matern, ProductMeasure([gauss, UniformMeasure([-1.0], [1.0])])


def _mass(measure: Measure, like: Tensor, power: int) -> Tensor:
    mass = measure.mass.to(like).reshape(*measure.batch_shape, 1, 1)
    return mass**power
