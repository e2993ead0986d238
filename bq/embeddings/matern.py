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

Under a Gaussian :math:`N(\mu, \sigma^2)`, with :math:`k(s) = p(s)\, e^{-cs}` and
:math:`D = X - x \sim N(m, \sigma^2)`, :math:`m = \mu - x`,
:math:`Z(x) = H(m) + H(-m)` for the one-sided part
:math:`H(m) = E[p(D)\, e^{-cD}\, 1\{D > 0\}]`. Completing the square,
:math:`e^{-ct} \varphi_{m, \sigma}(t) = e^{A} \varphi_{m', \sigma}(t)` with
:math:`m' = m - c \sigma^2` and :math:`A = -cm + c^2 \sigma^2 / 2`, so :math:`H` is
:math:`e^{A}` times truncated moments of :math:`T \sim N(m', \sigma^2)`; with
:math:`z = m' / \sigma`, :math:`P = e^{A} \Phi(z)` and
:math:`Q = e^{A} \varphi(z) = e^{-m^2 / 2 \sigma^2} / \sqrt{2 \pi}`:

.. math::
    E[1] \to P, \qquad E[T] \to m' P + \sigma Q, \qquad
    E[T^2] \to (m'^2 + \sigma^2) P + m' \sigma Q,

and :math:`H = \sum_k a_k E[T^k]` for the coefficients :math:`a` of :math:`p`
(:math:`1`; :math:`1, c`; :math:`1, c, c^2/3`). For :math:`z < 0` the product
:math:`e^{A} \Phi(z) = e^{-m^2 / 2\sigma^2}\, \mathrm{erfcx}(-z / \sqrt 2) / 2` is computed
through the scaled complementary error function, which neither overflows nor underflows for
short lengthscales. Two independent draws differ by :math:`N(0, 2 \sigma^2)`, so
:math:`Z_0 = 2 H(0)` with :math:`\sigma^2 \to 2 \sigma^2`.

The radial Matern kernel in several dimensions has no such closed forms on a box or under a
Gaussian; a ``ProductKernel`` of one-dimensional Matern kernels (one per ``active_dims`` entry)
does, on a box or under a diagonal Gaussian, through the composite embeddings.
"""

from __future__ import annotations

import math

import torch
from gpytorch.kernels import MaternKernel
from torch import Tensor

from bq.embeddings.registry import Embedding, get_embedding, register_embedding
from bq.exceptions import UnsupportedError
from bq.measures import GaussianMeasure, UniformMeasure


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
        _check_one_dimensional(kernel, measure, "UniformMeasure")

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


#: above this :math:`t`, the integrals :math:`I_k(t)` come from their asymptotic series
_ASYMPTOTIC = 12.0
_TERMS = 30


def _mills_integrals(t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    r""":math:`I_k(t) = \int_0^\infty u^k e^{-ut - u^2/2}\, du` for :math:`k = 0, 1, 2` and
    :math:`t \ge 0`: :math:`I_0` is Mills' ratio, :math:`\sqrt{\pi/2}\, \mathrm{erfcx}(t /
    \sqrt 2)`, and :math:`I_1 = 1 - t I_0`, :math:`I_2 = I_0 - t I_1` (by parts) up to
    :data:`_ASYMPTOTIC`, where the recurrence has lost at most a factor :math:`t^4` of its
    precision; beyond it the asymptotic series
    :math:`\sum_j (-1/2)^j (k + 2j)! / (j!\, t^{k + 2j + 1})`, whose terms fall fast there."""
    big = t > _ASYMPTOTIC
    small = torch.where(big, _ASYMPTOTIC, t)
    i0 = math.sqrt(math.pi / 2) * torch.special.erfcx(small / math.sqrt(2))
    i1 = 1 - small * i0
    i2 = i0 - small * i1
    inv = 1 / torch.where(big, t, _ASYMPTOTIC)
    series = []
    for k in range(3):
        term = math.factorial(k) * inv ** (k + 1)
        total = term
        for j in range(_TERMS):
            term = term * (-0.5 / (j + 1)) * (k + 2 * j + 1) * (k + 2 * j + 2) * inv.square()
            total = total + term
        series.append(total)
    return tuple(torch.where(big, s, r) for s, r in zip(series, (i0, i1, i2), strict=True))


def _one_sided(nu: float, c: Tensor, m: Tensor, sd: Tensor) -> Tensor:
    r""":math:`H(m) = E[p(D)\, e^{-cD}\, 1\{D > 0\}]` for :math:`D \sim N(m, sd^2)`.

    With :math:`M_k = e^{A} E[T^k 1\{T > 0\}]`, :math:`H = M_0 + c M_1 + c^2 M_2 / 3`
    (as far as :math:`p` goes). For :math:`z \ge 0` (then :math:`A \le 0`) the truncated
    moments have no cancellation; for :math:`z = -t < 0`,
    :math:`M_k = sd^k\, Q\, I_k(t)` (:func:`_mills_integrals`), which stays accurate however
    short the lengthscale."""
    r = m / sd
    z = r - c * sd
    neg = z < 0
    q = torch.exp(-0.5 * r.square()) / math.sqrt(2 * math.pi)  # e^A phi(z)
    # z >= 0: P = e^A Phi(z), and the moments of T ~ N(m', sd^2) truncated to T > 0
    a = torch.where(neg, 0.0, -c * m + 0.5 * (c * sd).square())
    zp = torch.where(neg, 0.0, z)
    p = torch.exp(a) * torch.special.ndtr(zp)
    shifted = sd * zp
    upper = (p, shifted * p + sd * q, (shifted.square() + sd.square()) * p + shifted * sd * q)
    # z < 0: through I_k(t)
    lower = _mills_integrals(torch.where(neg, -z, 0.0))
    moments = [
        torch.where(neg, sd**k * q * low, up)
        for k, (low, up) in enumerate(zip(lower, upper, strict=True))
    ]
    h = moments[0]
    if nu >= 1.5:
        h = h + c * moments[1]
    if nu == 2.5:
        h = h + c.square() / 3 * moments[2]
    return h


def _check_one_dimensional(kernel: MaternKernel, measure, name: str) -> None:
    if kernel.lengthscale.shape[-1] != 1:
        raise UnsupportedError(
            f"No closed-form embedding for kernel MaternKernel with "
            f"{kernel.lengthscale.shape[-1]} lengthscales under measure {name}: use "
            f"one-dimensional MaternKernels (one lengthscale each, active_dims=[d])."
        )
    if measure.dim != 1:
        raise UnsupportedError(
            f"No closed-form embedding for kernel MaternKernel under measure {name} on "
            f"R^{measure.dim}: the Matern kernel has one in one dimension only. Use a "
            f"ProductKernel of one-dimensional MaternKernels with active_dims=[0], [1], ... "
            f"(product Matern; under a Gaussian, its covariance must be diagonal)."
        )


@register_embedding(MaternKernel, GaussianMeasure)
class MaternGaussianEmbedding(Embedding):
    r"""The one-dimensional Matern kernel (nu = 1/2, 3/2, 5/2) under a Gaussian
    :math:`N(\mu, \sigma^2)`, through :func:`torch.special.erfcx`."""

    def check(self, kernel: MaternKernel, measure: GaussianMeasure) -> None:
        _check_one_dimensional(kernel, measure, "GaussianMeasure")

    def kernel_mean(self, kernel: MaternKernel, measure: GaussianMeasure, x: Tensor) -> Tensor:
        self.check(kernel, measure)
        xd = x.double()
        c = _rate(kernel, xd).unsqueeze(-2)  # kernel_batch x 1 x 1
        mean = measure.mean.to(xd).unsqueeze(-2)  # ... x 1 x 1
        sd = measure.covariance_matrix.to(xd)[..., 0, :1].sqrt().unsqueeze(-2)
        m = mean - xd
        z = _one_sided(kernel.nu, c, m, sd) + _one_sided(kernel.nu, c, -m, sd)
        return z.to(x.dtype)  # ... x M x 1

    def initial_variance(self, kernel: MaternKernel, measure: GaussianMeasure) -> Tensor:
        self.check(kernel, measure)
        var = measure.covariance_matrix.double()[..., 0, :1]  # ... x 1
        c = _rate(kernel, var)
        sd = (2 * var).sqrt()
        z0 = 2 * _one_sided(kernel.nu, c, torch.zeros_like(sd), sd)[..., 0]
        return z0[..., None, None].to(measure.mean.dtype)

    def cross_variance(self, kernel: MaternKernel, measure: GaussianMeasure, other) -> Tensor:
        """Another Gaussian :math:`N(\\mu', \\sigma'^2)`: the difference of independent draws is
        :math:`N(\\mu' - \\mu, \\sigma^2 + \\sigma'^2)`, so the cross term is the kernel mean of
        :math:`N(\\mu', \\sigma^2 + \\sigma'^2)` at :math:`\\mu`."""
        if type(get_embedding(kernel, other)) is not MaternGaussianEmbedding:
            return super().cross_variance(kernel, measure, other)
        self.check(kernel, measure)
        x = measure.mean.double().unsqueeze(-2)  # b x 1 x 1
        c = _rate(kernel, x).unsqueeze(-2)  # kernel_batch x 1 x 1
        var = measure.covariance_matrix.double()[..., 0, :1]
        var = var + other.covariance_matrix.double()[..., 0, :1]
        sd = var.sqrt().unsqueeze(-2)
        m = other.mean.double().unsqueeze(-2) - x
        cross = _one_sided(kernel.nu, c, m, sd) + _one_sided(kernel.nu, c, -m, sd)
        return cross.to(measure.mean.dtype)  # ... x 1 x 1

    def examples(self):
        out = []
        for nu, ell, mean, var in ((0.5, 0.4, 0.3, 2.0), (1.5, 1.3, -1.0, 0.5),
                                   (2.5, 0.2, 2.0, 1.5)):  # fmt: skip
            kernel = MaternKernel(nu=nu).double()
            kernel.lengthscale = torch.tensor([ell], dtype=torch.float64)
            out.append((kernel, GaussianMeasure([mean], [var])))
        return out
