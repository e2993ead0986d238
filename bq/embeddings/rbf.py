"""RBF (squared-exponential) kernel embeddings: Bayes-Hermite quadrature and boxes.

With :math:`k(x, x') = \\exp(-\\tfrac12 (x - x')^\\top \\Lambda^{-1} (x - x'))`,
:math:`\\Lambda = \\mathrm{diag}(\\ell^2)` (GPyTorch's ``RBFKernel``; wrap it in ``ScaleKernel`` for
an output scale):

* Gaussian :math:`\\mathcal{N}(\\mu, \\Sigma)` (O'Hagan 1991):
  :math:`Z(x) = |I + \\Lambda^{-1}\\Sigma|^{-1/2} \\exp(-\\tfrac12 (x-\\mu)^\\top (\\Lambda +
  \\Sigma)^{-1} (x-\\mu))` and :math:`Z_0 = |I + 2\\Lambda^{-1}\\Sigma|^{-1/2}`.
* Lebesgue on :math:`[a, b]`, per coordinate:
  :math:`\\ell\\sqrt{\\pi/2}\\,[\\mathrm{erf}(\\tfrac{b - x}{\\sqrt2 \\ell}) -
  \\mathrm{erf}(\\tfrac{a - x}{\\sqrt2 \\ell})]` and, with :math:`w = b - a`,
  :math:`\\sqrt{2\\pi}\\,\\ell w\\,\\mathrm{erf}(\\tfrac{w}{\\sqrt2 \\ell}) +
  2\\ell^2(e^{-w^2/2\\ell^2} - 1)`; products over coordinates.
* Cross terms between two measures (for mixtures): two Gaussians (the kernel mean of
  :math:`\\mathcal{N}(\\mu', \\Sigma + \\Sigma')` at :math:`\\mu`), two boxes (per coordinate, a
  second primitive of the kernel at the four corner differences), a diagonal Gaussian and a box
  (erf products with the variances :math:`\\ell^2 + \\sigma^2`).
* A ``ProductMeasure`` of Gaussian, box, product and mixture factors: products of the blocks'
  forms with each block's lengthscales.
"""

from __future__ import annotations

import math

import torch
from gpytorch.kernels import RBFKernel
from torch import Tensor

from bq.embeddings.mixture import MixtureEmbedding
from bq.embeddings.registry import Embedding, get_embedding, register_embedding
from bq.exceptions import InputDataError, UnsupportedError
from bq.measures import GaussianMeasure, MixtureMeasure, ProductMeasure, UniformMeasure


def squared_lengthscales(kernel: RBFKernel, dim: int, like: Tensor) -> Tensor:
    """The kernel's squared lengthscales as a ``kernel_batch x D`` tensor in ``like``'s dtype."""
    ell = kernel.lengthscale.to(dtype=like.dtype, device=like.device).squeeze(-2)
    if ell.shape[-1] not in (1, dim):
        raise InputDataError(
            f"{type(kernel).__name__} has {ell.shape[-1]} lengthscales but the measure lives on "
            f"R^{dim}; set ard_num_dims={dim} (or active_dims) to match."
        )
    return ell.square().expand(*ell.shape[:-1], dim)


@register_embedding(RBFKernel, GaussianMeasure)
class RBFGaussianEmbedding(Embedding):
    """Bayes-Hermite quadrature: the RBF kernel under a Gaussian measure."""

    def kernel_mean(self, kernel: RBFKernel, measure: GaussianMeasure, x: Tensor) -> Tensor:
        return _gaussian_kernel_mean(squared_lengthscales(kernel, measure.dim, x), measure, x)

    def initial_variance(self, kernel: RBFKernel, measure: GaussianMeasure) -> Tensor:
        lam = squared_lengthscales(kernel, measure.dim, measure.mean)
        return _gaussian_initial_variance(lam, measure)

    def kernel_mean_and_initial_variance(
        self, kernel: RBFKernel, measure: GaussianMeasure, x: Tensor
    ) -> tuple[Tensor, Tensor]:
        # The squared lengthscales once, when the points and the measure share dtype and device.
        if x.dtype != measure.mean.dtype or x.device != measure.mean.device:
            return super().kernel_mean_and_initial_variance(kernel, measure, x)
        lam = squared_lengthscales(kernel, measure.dim, x)
        return _gaussian_kernel_mean(lam, measure, x), _gaussian_initial_variance(lam, measure)

    def cross_variance(self, kernel: RBFKernel, measure: GaussianMeasure, other) -> Tensor:
        """Another Gaussian (the kernel mean of :math:`\\mathcal{N}(\\mu', \\Sigma + \\Sigma')` at
        :math:`\\mu`), or a box when this Gaussian's covariance is diagonal (erf products)."""
        partner = type(get_embedding(kernel, other))
        lam = squared_lengthscales(kernel, measure.dim, measure.mean)
        if partner is RBFGaussianEmbedding:
            return _gaussian_cross(lam, measure, other)
        if partner is RBFUniformEmbedding and measure.is_diagonal:
            return _gaussian_box_cross(lam, measure, other)
        return super().cross_variance(kernel, measure, other)

    def examples(self):
        full = torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=torch.float64)
        return [
            (RBFKernel(), GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=2), [0.7, 1.3]),
                GaussianMeasure(torch.tensor([0.2, -0.4], dtype=torch.float64), full),
            ),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=3), [0.5, 1.0, 2.0]),
                GaussianMeasure(torch.zeros(3, dtype=torch.float64), [0.3, 1.0, 2.0]),
            ),
        ]


def _gaussian_kernel_mean(lam: Tensor, measure: GaussianMeasure, x: Tensor) -> Tensor:
    """Bayes-Hermite :math:`Z(x)` for squared lengthscales ``lam`` (``kernel_batch x D``)."""
    return _convolution(lam, measure.mean, measure.covariance, measure.is_diagonal, x)


def _convolution(lam: Tensor, mean: Tensor, covariance: Tensor, diagonal: bool, x: Tensor):
    """:math:`\\int k(x, x') \\, d\\mathcal{N}(x'; \\mu, \\Sigma)` at ``x`` (``... x M x D``):
    ``... x M x 1``; ``covariance`` is variances (``diagonal``) or matrices."""
    mu = mean.to(x).unsqueeze(-2)  # mb x 1 x D
    diff = x - mu  # ... x M x D
    if diagonal:
        s = lam + covariance.to(x)  # b x D
        quad = (diff.square() / s.unsqueeze(-2)).sum(-1)
        log_det = (s.log() - lam.log()).sum(-1)
    else:
        s = covariance.to(x) + torch.diag_embed(lam)  # b x D x D
        chol = torch.linalg.cholesky(s)
        sol = torch.linalg.solve_triangular(chol, diff.mT, upper=False)  # ... x D x M
        quad = sol.square().sum(-2)
        log_det = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1) - lam.log().sum(-1)
    return torch.exp(-0.5 * quad - 0.5 * log_det.unsqueeze(-1)).unsqueeze(-1)


def _gaussian_initial_variance(lam: Tensor, measure: GaussianMeasure) -> Tensor:
    """Bayes-Hermite :math:`Z_0` for squared lengthscales ``lam``."""
    if measure.is_diagonal:
        log_det = torch.log1p(2 * measure.covariance / lam).sum(-1)
    else:
        s = 2 * measure.covariance + torch.diag_embed(lam)
        log_det = torch.linalg.slogdet(s)[1] - lam.log().sum(-1)
    return torch.exp(-0.5 * log_det)[..., None, None]


def _erf_mass(x: Tensor, lower: Tensor, upper: Tensor, ell: Tensor) -> Tensor:
    """Per-coordinate integral of exp(-(x - t)^2 / (2 l^2)) over t in [lower, upper]."""
    r2 = math.sqrt(2.0)
    return (
        ell
        * math.sqrt(math.pi / 2)
        * (torch.erf((upper - x) / (r2 * ell)) - torch.erf((lower - x) / (r2 * ell)))
    )


@register_embedding(RBFKernel, UniformMeasure)
class RBFUniformEmbedding(Embedding):
    """The RBF kernel under Lebesgue measure (or the uniform law) on a box."""

    def kernel_mean(self, kernel: RBFKernel, measure: UniformMeasure, x: Tensor) -> Tensor:
        ell = squared_lengthscales(kernel, measure.dim, x).sqrt()
        return _box_kernel_mean(ell, measure, x).unsqueeze(-1)

    def initial_variance(self, kernel: RBFKernel, measure: UniformMeasure) -> Tensor:
        ell = squared_lengthscales(kernel, measure.dim, measure.lower).sqrt()
        return _box_initial_variance(ell, measure)[..., None, None]

    def cross_variance(self, kernel: RBFKernel, measure: UniformMeasure, other) -> Tensor:
        """Two boxes (Lebesgue or uniform, each its own); a diagonal Gaussian is answered by
        :meth:`RBFGaussianEmbedding.cross_variance`."""
        if type(get_embedding(kernel, other)) is not RBFUniformEmbedding:
            return super().cross_variance(kernel, measure, other)
        ell = squared_lengthscales(kernel, measure.dim, measure.lower).sqrt()
        return _box_box_cross(ell, measure, other)[..., None, None]

    def examples(self):
        return [
            (
                _with_lengthscale(RBFKernel(), [0.4]),
                UniformMeasure([-1.0], [2.0]),
            ),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=2), [0.3, 1.5]),
                UniformMeasure([0.0, -1.0], [1.0, 1.0], normalized=True),
            ),
        ]


def _box_kernel_mean(ell: Tensor, measure: UniformMeasure, x: Tensor) -> Tensor:
    """:math:`Z(x)` on a box for lengthscales ``ell`` (``kernel_batch x D``): ``... x M``."""
    lower, upper = measure.lower.to(x).unsqueeze(-2), measure.upper.to(x).unsqueeze(-2)
    z = _erf_mass(x, lower, upper, ell.unsqueeze(-2)).prod(-1)
    if measure.normalized:
        z = z / measure.volume.to(x).unsqueeze(-1)
    return z


def _box_initial_variance(ell: Tensor, measure: UniformMeasure) -> Tensor:
    """:math:`Z_0` on a box for lengthscales ``ell``: ``batch``."""
    w = measure.upper - measure.lower
    per_dim = math.sqrt(2 * math.pi) * ell * w * torch.erf(w / (math.sqrt(2.0) * ell))
    per_dim = per_dim + 2 * ell.square() * torch.expm1(-0.5 * (w / ell).square())
    z0 = per_dim.prod(-1)
    if measure.normalized:
        z0 = z0 / measure.volume.square()
    return z0


def _second_primitive(u: Tensor, ell: Tensor) -> Tensor:
    """:math:`g(u) = \\ell\\sqrt{\\pi/2}\\, u\\, \\mathrm{erf}(u / \\sqrt2 \\ell) +
    \\ell^2 e^{-u^2 / 2\\ell^2}`, with :math:`g'' = e^{-u^2 / 2\\ell^2}`."""
    scaled = u / (math.sqrt(2.0) * ell)
    return ell * math.sqrt(math.pi / 2) * u * torch.erf(scaled) + ell.square() * torch.exp(
        -scaled.square()
    )


def _box_box_cross(ell: Tensor, box: UniformMeasure, other: UniformMeasure) -> Tensor:
    """:math:`\\int_{[a, b]} \\int_{[a', b']} k`: per coordinate
    :math:`g(b - a') - g(b - b') - g(a - a') + g(a - b')`; ``batch``."""
    a, b = box.lower, box.upper
    a2, b2 = other.lower.to(a), other.upper.to(a)
    g = _second_primitive
    per_dim = g(b - a2, ell) - g(b - b2, ell) - g(a - a2, ell) + g(a - b2, ell)
    cross = per_dim.prod(-1)
    for measure in (box, other):
        if measure.normalized:
            cross = cross / measure.volume.to(a)
    return cross


def _gaussian_cross(lam: Tensor, measure: GaussianMeasure, other: GaussianMeasure) -> Tensor:
    """:math:`\\iint k \\, d\\mathcal{N}(\\mu, \\Sigma) \\, d\\mathcal{N}(\\mu', \\Sigma')`: the
    kernel mean of :math:`\\mathcal{N}(\\mu', \\Sigma + \\Sigma')` at :math:`\\mu`:
    ``... x 1 x 1``."""
    x = measure.mean.unsqueeze(-2)  # b x 1 x D
    if measure.is_diagonal and other.is_diagonal:
        covariance, diagonal = measure.covariance + other.covariance.to(x), True
    else:
        covariance, diagonal = measure.covariance_matrix + other.covariance_matrix.to(x), False
    return _convolution(lam, other.mean, covariance, diagonal, x)


def _gaussian_box_cross(lam: Tensor, measure: GaussianMeasure, box: UniformMeasure) -> Tensor:
    """:math:`\\iint k \\, d\\mathcal{N}(\\mu, \\mathrm{diag}\\, \\sigma^2) \\, d\\lambda_{[a, b]}`:
    per coordinate :math:`\\sqrt{\\ell^2 / s^2}\\, \\int_a^b e^{-(t - \\mu)^2 / 2 s^2} dt` with
    :math:`s^2 = \\ell^2 + \\sigma^2`; ``... x 1 x 1``."""
    mean = measure.mean
    s2 = lam + measure.covariance
    lower, upper = box.lower.to(mean), box.upper.to(mean)
    cross = ((lam / s2).sqrt() * _erf_mass(mean, lower, upper, s2.sqrt())).prod(-1)
    if box.normalized:
        cross = cross / box.volume.to(mean)
    return cross[..., None, None]


@register_embedding(RBFKernel, ProductMeasure)
class RBFProductEmbedding(Embedding):
    """The RBF kernel under a product of Gaussian, box, product and mixture factors.

    The RBF kernel is itself a product over coordinates,
    :math:`k(x, x') = \\prod_g k_g(x_g, x'_g)` with each block's lengthscales, so under
    :math:`\\nu = \\otimes_g \\nu_g` its embeddings are the products of the blocks' Bayes-Hermite
    and erf forms: :math:`Z(x) = \\prod_g Z_g(x_g)`, :math:`Z_0 = \\prod_g Z_{0, g}`. One ARD
    ``RBFKernel`` on all coordinates therefore needs no rewriting as a ``ProductKernel``. A factor
    may itself be a product, or a mixture of such factors (what the affine push-forward of a box's
    Lebesgue measure is), whose cross terms are the RBF ones between Gaussians and boxes. Other
    factors (point masses) are not covered here: write the kernel as a ``ProductKernel`` of
    ``RBFKernel`` s with ``active_dims`` on the factors' blocks, whose parts then meet each factor
    alone (``bq.embeddings.composite``).
    """

    def check(self, kernel: RBFKernel, measure: ProductMeasure) -> None:
        for factor in measure.factors:
            if not _is_rbf_factor(kernel, factor):
                raise UnsupportedError(
                    "No closed-form embedding for kernel RBFKernel under a ProductMeasure with "
                    f"the factor {type(factor).__name__}: RBFKernel takes Gaussian, box, product "
                    "and mixture factors of those. Use a ProductKernel of RBFKernels with "
                    "active_dims on the factors' coordinate blocks."
                )

    def kernel_mean(self, kernel: RBFKernel, measure: ProductMeasure, x: Tensor) -> Tensor:
        lam = squared_lengthscales(kernel, measure.dim, x)
        return _factor_kernel_mean(lam, measure, x).unsqueeze(-1)

    def initial_variance(self, kernel: RBFKernel, measure: ProductMeasure) -> Tensor:
        like = torch.empty(0, dtype=measure.dtype, device=measure.device)
        lam = squared_lengthscales(kernel, measure.dim, like)
        return _factor_initial_variance(lam, measure)[..., None, None]

    def cross_variance(self, kernel: RBFKernel, measure: ProductMeasure, other) -> Tensor:
        """Another product over the same blocks, a diagonal Gaussian, a box or a mixture of
        those: block by block (:func:`_block_cross`)."""
        like = torch.empty(0, dtype=measure.dtype, device=measure.device)
        lam = squared_lengthscales(kernel, measure.dim, like)
        return _block_cross(lam, measure, other)[..., None, None]

    def examples(self):
        gauss = GaussianMeasure(torch.tensor([0.5], dtype=torch.float64), 0.7)
        plane = GaussianMeasure(
            torch.tensor([0.0, 1.0], dtype=torch.float64),
            torch.tensor([[1.0, 0.4], [0.4, 0.6]], dtype=torch.float64),
        )
        box = UniformMeasure([-1.0], [1.5], normalized=True)
        mixture = MixtureMeasure([0.5, 2.0], [gauss, UniformMeasure([0.0], [2.0])])
        return [
            (
                _with_lengthscale(RBFKernel(ard_num_dims=2), [0.8, 0.5]),
                ProductMeasure([gauss, UniformMeasure([0.0], [2.0])]),
            ),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=3), [1.2, 0.6, 0.9]),
                ProductMeasure([plane, box]),
            ),
            (
                _with_lengthscale(RBFKernel(ard_num_dims=2), [0.6, 1.1]),
                ProductMeasure([mixture, box]),
            ),
        ]


def _is_rbf_factor(kernel: RBFKernel, factor) -> bool:
    """Whether the RBF forms cover ``factor``: a Gaussian or a box (with the plain entries), or a
    product or a mixture of such factors."""
    kind = type(get_embedding(kernel, factor))
    if kind is RBFProductEmbedding:
        return all(_is_rbf_factor(kernel, f) for f in factor.factors)
    if kind is MixtureEmbedding:
        return all(_is_rbf_factor(kernel, c) for c in factor.components)
    return kind in (RBFGaussianEmbedding, RBFUniformEmbedding)


def _split(lam: Tensor, measure: ProductMeasure, x: Tensor | None = None):
    dims = [f.dim for f in measure.factors]
    parts = [lam.split(dims, -1)] + ([] if x is None else [x.split(dims, -1)])
    return zip(measure.factors, *parts, strict=True)


def _factor_kernel_mean(lam: Tensor, factor, x: Tensor) -> Tensor:
    """:math:`Z(x)` of one factor for squared lengthscales ``lam`` (``... x d``): ``... x M``."""
    if isinstance(factor, GaussianMeasure):
        return _gaussian_kernel_mean(lam, factor, x).squeeze(-1)
    if isinstance(factor, UniformMeasure):
        return _box_kernel_mean(lam.sqrt(), factor, x)
    if isinstance(factor, MixtureMeasure):
        terms = [
            factor.component_weights[..., i, None].to(x) * _factor_kernel_mean(lam, c, x)
            for i, c in enumerate(factor.components)
        ]
        return torch.stack(torch.broadcast_tensors(*terms)).sum(0)
    z = None
    for part, lam_g, x_g in _split(lam, factor, x):
        term = _factor_kernel_mean(lam_g, part, x_g)
        z = term if z is None else z * term
    return z


def _factor_initial_variance(lam: Tensor, factor) -> Tensor:
    """:math:`Z_0` of one factor for squared lengthscales ``lam``: ``batch``."""
    if isinstance(factor, GaussianMeasure):
        return _gaussian_initial_variance(lam, factor)[..., 0, 0]
    if isinstance(factor, UniformMeasure):
        return _box_initial_variance(lam.sqrt(), factor)
    if isinstance(factor, MixtureMeasure):  # sum_ij w_i w_j of the components' cross terms
        return _block_cross(lam, factor, factor)
    z0 = None
    for part, lam_g in _split(lam, factor):
        term = _factor_initial_variance(lam_g, part)
        z0 = term if z0 is None else z0 * term
    return z0


def _block_cross(lam: Tensor, first, second) -> Tensor:
    r"""The RBF cross term :math:`\iint k \, d\nu \, d\nu'` of two factors on the same
    coordinates: Gaussians and boxes in closed form, mixtures as their weighted sums, products
    block by block (the other measure split into the same blocks by its marginals): ``batch``."""
    for a, b in ((first, second), (second, first)):
        if isinstance(a, MixtureMeasure):
            terms = [
                a.component_weights[..., i] * _block_cross(lam, c, b)
                for i, c in enumerate(a.components)
            ]
            return torch.stack(torch.broadcast_tensors(*terms)).sum(0)
    for a, b in ((first, second), (second, first)):
        if isinstance(a, ProductMeasure) and _splits_into(b, a):
            value = None
            for (part, lam_g), dims in zip(_split(lam, a), a.blocks, strict=True):
                other = b.marginal(dims) if not isinstance(b, ProductMeasure) else _part_of(b, dims)
                term = _block_cross(lam_g, part, other)
                value = term if value is None else value * term
            return value
        if isinstance(a, GaussianMeasure) and isinstance(b, GaussianMeasure):
            return _gaussian_cross(lam, a, b)[..., 0, 0]
        if isinstance(a, GaussianMeasure) and isinstance(b, UniformMeasure) and a.is_diagonal:
            return _gaussian_box_cross(lam, a, b)[..., 0, 0]
        if isinstance(a, UniformMeasure) and isinstance(b, UniformMeasure):
            return _box_box_cross(lam.sqrt(), a, b)
    raise UnsupportedError(
        f"No closed-form cross term for kernel RBFKernel between measures {type(first).__name__} "
        f"and {type(second).__name__} (RBF has them between Gaussians, between boxes, between a "
        "diagonal Gaussian and a box, and between mixtures and products of those)."
    )


def _splits_into(measure, product: ProductMeasure) -> bool:
    """Whether ``measure`` is a product over the coordinate blocks of ``product``."""
    if isinstance(measure, ProductMeasure):
        return [list(b) for b in measure.blocks] == [list(b) for b in product.blocks]
    if isinstance(measure, GaussianMeasure):
        return measure.is_diagonal
    return isinstance(measure, UniformMeasure)


def _part_of(product: ProductMeasure, dims) -> object:
    """The factor of ``product`` on the coordinate block ``dims`` (one of its blocks)."""
    for factor, block in zip(product.factors, product.blocks, strict=True):
        if list(block) == list(dims):
            return factor
    raise UnsupportedError(f"No factor of the ProductMeasure on the coordinates {list(dims)}.")


def _with_lengthscale(kernel, values):
    kernel.lengthscale = torch.tensor(values, dtype=torch.float64)
    return kernel.double()
