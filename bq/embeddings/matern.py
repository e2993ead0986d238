r"""Matern kernel embeddings on an interval; products over ``active_dims`` give boxes.

GPyTorch's ``MaternKernel`` with smoothness :math:`\nu \in \{1/2, 3/2, 5/2\}` is, in one
dimension with :math:`c = \sqrt{2\nu} / \ell` and :math:`s = |x - x'|`,
:math:`e^{-cs}`, :math:`(1 + cs)\, e^{-cs}` and :math:`(1 + cs + c^2 s^2 / 3)\, e^{-cs}`. Its
sample paths are :math:`\lceil \nu \rceil - 1` times differentiable, which suits integrands
with kinks that the RBF kernel's infinitely smooth paths cannot follow.

Under Lebesgue measure on :math:`[a, b]` (or the uniform law), with
:math:`F(d) = \int_0^d k(s)\, ds` extended to an odd function,
:math:`Z(x) = F(b - x) - F(a - x)`, and with :math:`w = b - a`,
:math:`Z_0 = 2 \int_0^w F(u)\, du`:

* :math:`\nu = 1/2`: :math:`F(d) = (1 - e^{-cd}) / c`,
  :math:`Z_0 = 2 [w / c - (1 - e^{-cw}) / c^2]`;
* :math:`\nu = 3/2`: :math:`F(d) = 2/c - e^{-cd} (2/c + d)`,
  :math:`Z_0 = 2 [2w/c - (3 - e^{-cw}(3 + cw)) / c^2]`;
* :math:`\nu = 5/2`: :math:`F(d) = 8/(3c) - e^{-cd} (8/(3c) + 5d/3 + c d^2/3)`,
  :math:`Z_0 = 2 [8w/(3c) - (15 - e^{-cw}(15 + 7cw + c^2 w^2)) / (3c^2)]`.

The radial Matern kernel in several dimensions has no such closed form on a box; a
``ProductKernel`` of one-dimensional Matern kernels (one per ``active_dims`` entry) does, through
the composite embeddings.
"""

from __future__ import annotations

import math

import torch
from gpytorch.kernels import MaternKernel
from torch import Tensor

from bq.embeddings.registry import Embedding, register_embedding
from bq.exceptions import UnsupportedError
from bq.measures import UniformMeasure


def _rate(kernel: MaternKernel, like: Tensor) -> Tensor:
    """:math:`c = \\sqrt{2 \\nu} / \\ell` (``kernel_batch x 1``) in ``like``'s dtype."""
    ell = kernel.lengthscale.to(dtype=like.dtype, device=like.device).squeeze(-2)
    return math.sqrt(2 * kernel.nu) / ell


def _primitive(nu: float, c: Tensor, d: Tensor) -> Tensor:
    """The odd extension of :math:`F(d) = \\int_0^d k(s) ds` (``d`` of any sign)."""
    a = d.abs()
    e = torch.exp(-c * a)
    if nu == 0.5:
        f = -torch.expm1(-c * a) / c
    elif nu == 1.5:
        f = 2 / c - e * (2 / c + a)
    else:
        f = 8 / (3 * c) - e * (8 / (3 * c) + 5 * a / 3 + c * a.square() / 3)
    return torch.sign(d) * f


def _double_integral(nu: float, c: Tensor, w: Tensor) -> Tensor:
    """:math:`\\int_a^b \\int_a^b k = 2 \\int_0^w F`, for the width ``w = b - a``."""
    cw = c * w
    e = torch.exp(-cw)
    if nu == 0.5:
        inner = w / c + torch.expm1(-cw) / c.square()
    elif nu == 1.5:
        inner = 2 * w / c - (3 - e * (3 + cw)) / c.square()
    else:
        inner = 8 * w / (3 * c) - (15 - e * (15 + 7 * cw + cw.square())) / (3 * c.square())
    return 2 * inner


@register_embedding(MaternKernel, UniformMeasure)
class MaternUniformEmbedding(Embedding):
    """The one-dimensional Matern kernel (nu = 1/2, 3/2, 5/2) under Lebesgue measure or the
    uniform law on an interval."""

    def check(self, kernel: MaternKernel, measure: UniformMeasure) -> None:
        if kernel.lengthscale.shape[-1] != 1:
            raise UnsupportedError(
                f"No closed-form embedding for kernel MaternKernel with "
                f"{kernel.lengthscale.shape[-1]} lengthscales under measure UniformMeasure: use "
                f"one-dimensional MaternKernels (one lengthscale each, active_dims=[d])."
            )
        if measure.dim != 1:
            raise UnsupportedError(
                f"No closed-form embedding for kernel MaternKernel under measure UniformMeasure "
                f"on R^{measure.dim}: the Matern kernel has one on an interval only. Use a "
                f"ProductKernel of one-dimensional MaternKernels with active_dims=[0], [1], ... "
                f"for product Matern on a box."
            )

    def kernel_mean(self, kernel: MaternKernel, measure: UniformMeasure, x: Tensor) -> Tensor:
        self.check(kernel, measure)
        # in float64 whatever the inputs' dtype: the closed forms cancel for long lengthscales
        xd = x.double()
        c = _rate(kernel, xd).unsqueeze(-2)  # kernel_batch x 1 x 1
        lower, upper = measure.lower.to(xd).unsqueeze(-2), measure.upper.to(xd).unsqueeze(-2)
        z = _primitive(kernel.nu, c, upper - xd) - _primitive(kernel.nu, c, lower - xd)
        if measure.normalized:
            z = z / measure.volume.to(xd).unsqueeze(-1).unsqueeze(-1)
        return z.to(x.dtype)  # ... x M x 1

    def initial_variance(self, kernel: MaternKernel, measure: UniformMeasure) -> Tensor:
        self.check(kernel, measure)
        lower, upper = measure.lower.double(), measure.upper.double()
        c = _rate(kernel, lower)
        z0 = _double_integral(kernel.nu, c, upper - lower)[..., 0]
        if measure.normalized:
            z0 = z0 / measure.volume.double().square()
        return z0[..., None, None].to(measure.lower.dtype)

    def examples(self):
        out = []
        for nu, ell, box in ((0.5, 0.4, ([-1.0], [2.0])), (1.5, 0.7, ([0.0], [1.0])),
                             (2.5, 0.3, ([0.5], [3.0]))):  # fmt: skip
            kernel = MaternKernel(nu=nu).double()
            kernel.lengthscale = torch.tensor([ell], dtype=torch.float64)
            out.append((kernel, UniformMeasure(*box, normalized=nu == 1.5)))
        return out
