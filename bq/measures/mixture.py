"""Mixtures of measures: positive combinations :math:`\\nu = \\sum_i w_i \\nu_i`."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.measures.base import (
    Measure,
    check_measure_sequence,
    draw_categories,
    normalize_dims,
)
from bq.validation import as_tensor, broadcast_batch, check_finite


class MixtureMeasure(Measure):
    r"""A positive combination :math:`\nu = \sum_{i=1}^K w_i \nu_i` of measures on
    :math:`\mathbb{R}^D`.

    The weights need not sum to one: the mixture's mass is :math:`\sum_i w_i \nu_i(\mathbb{R}^D)`.
    Its sampling law :math:`P` picks component :math:`i` with probability proportional to
    :math:`w_i \nu_i(\mathbb{R}^D)` and then draws from that component's law; when every component
    is a multiple of its own law (constant :meth:`weights`, as Gaussians, boxes, empirical and
    product measures are), :math:`\nu` is the constant :attr:`mass` times :math:`P`. Every kernel
    whose embeddings exist under the components has the mixture's (``bq.embeddings.mixture``:
    :math:`Z = \sum_i w_i Z_i`, and :math:`Z_0` needs the cross terms
    :math:`\iint k \, d\nu_i \, d\nu_j`).

    Args:
        weights: the ``K`` positive weights :math:`w_i`, a ``batch x K`` tensor or a sequence of
            numbers (converted to the components' dtype and device).
        components: a non-empty sequence of ``K`` scalar measures on the same :math:`\mathbb{R}^D`,
            with the same dtype and device; their batch shapes broadcast with the weights'.

    Example:
        >>> import torch
        >>> from bq.measures import GaussianMeasure
        >>> one = GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)
        >>> two = GaussianMeasure(torch.ones(1, dtype=torch.float64), 0.5)
        >>> nu = MixtureMeasure([0.25, 0.5], [one, two])
        >>> float(nu.mass), nu.sample(3, generator=torch.Generator().manual_seed(0)).shape
        (0.75, torch.Size([3, 1]))
    """

    def __init__(self, weights, components: Sequence[Measure]) -> None:
        components = check_measure_sequence(components, "components", same_dim=True)
        first = components[0]
        if isinstance(weights, bool):
            raise InputDataError(f"Expected `weights` to be a tensor or numbers, got {weights!r}.")
        weights = as_tensor(weights, "weights", dtype=first.dtype, device=first.device)
        weights = check_finite(weights, "weights")
        if weights.dim() == 0:
            weights = weights.unsqueeze(0)
        if weights.shape[-1] != len(components):
            raise InputDataError(
                f"Expected `weights` of shape `batch x {len(components)}` (one per component), "
                f"got shape {tuple(weights.shape)}."
            )
        if not (weights > 0).all():
            raise InputDataError(
                f"Expected `weights` > 0 everywhere, got a minimum of {weights.min().item():.3g}."
            )
        names = ["weights", *(f"components[{i}]" for i in range(len(components)))]
        shapes = [weights.shape[:-1], *(c.batch_shape for c in components)]
        broadcast_batch(*shapes, names=names)
        self.component_weights = weights
        self.components = components

    # --- properties -----------------------------------------------------------------------------
    @property
    def num_mixture_components(self) -> int:
        """``K``, the number of measures mixed."""
        return len(self.components)

    @property
    def dim(self) -> int:
        return self.components[0].dim

    @property
    def batch_shape(self) -> torch.Size:
        shapes = [self.component_weights.shape[:-1], *(c.batch_shape for c in self.components)]
        return torch.broadcast_shapes(*shapes)

    @property
    def dtype(self) -> torch.dtype:
        return self.components[0].dtype

    @property
    def device(self) -> torch.device:
        return self.components[0].device

    @property
    def component_masses(self) -> Tensor:
        """The terms :math:`w_i \\nu_i(\\mathbb{R}^D)` of the mass: ``batch x K``."""
        masses = torch.broadcast_tensors(*(c.mass for c in self.components))
        return self.component_weights * torch.stack(masses, -1)

    @property
    def mass(self) -> Tensor:
        return self.component_masses.sum(-1).expand(self.batch_shape)

    @property
    def has_constant_weights(self) -> bool:
        return all(c.has_constant_weights for c in self.components)

    # --- methods --------------------------------------------------------------------------------
    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        num_samples = self._check_sample_args(num_samples, generator)
        terms = self.component_masses.expand(*self.batch_shape, self.num_mixture_components)
        if not (terms > 0).all():
            raise UnsupportedError(
                "MixtureMeasure.sample needs components of positive mass, got the terms "
                f"w_i * mass_i = {terms.tolist()}."
            )
        shape = (*self.batch_shape, num_samples, self.dim)
        draws = torch.stack(
            [c.sample(num_samples, generator).expand(shape) for c in self.components]
        )
        index = draw_categories(terms, num_samples, generator)  # batch x n
        index = index.unsqueeze(0).unsqueeze(-1).expand(1, *shape)
        return draws.gather(0, index).squeeze(0)

    def weights(self, x: Tensor) -> Tensor:
        if not self.has_constant_weights:
            varying = [type(c).__name__ for c in self.components if not c.has_constant_weights]
            raise UnsupportedError(
                "MixtureMeasure.weights needs components that are multiples of their sampling "
                f"laws (constant weights); {varying} have weights that vary."
            )
        return super().weights(x)

    def log_density(self, x: Tensor) -> Tensor:
        self._check_points(x)
        terms = []
        for i, component in enumerate(self.components):
            log_w = self.component_weights[..., i].log().unsqueeze(-1)  # batch x 1
            terms.append(log_w + component.log_density(x))
        return torch.logsumexp(torch.stack(torch.broadcast_tensors(*terms)), 0)

    def first_moment(self) -> Tensor:
        terms = [
            self.component_weights[..., i, None] * c.first_moment()
            for i, c in enumerate(self.components)
        ]
        return torch.stack(torch.broadcast_tensors(*terms)).sum(0)

    def affine(self, scale, shift) -> MixtureMeasure:
        scale, shift = self._check_affine(scale, shift)
        return self._replace(components=tuple(c.affine(scale, shift) for c in self.components))

    def marginal(self, dims: Sequence[int] | Tensor) -> MixtureMeasure:
        """The push-forward of the mixture onto the coordinates ``dims``: the mixture of the
        components' marginals, each weighted so that it carries its component's whole mass
        (:math:`w_i \\nu_i(\\mathbb{R}^D) / \\nu_i'(\\mathbb{R}^d)`), so the marginal keeps the
        mixture's mass (the ``active_dims`` push-forward factor is 1). A mixture is no product
        of factors (:meth:`factorizes` is false unless ``K = 1``)."""
        normalize_dims(dims, self.dim)
        subs = tuple(c.marginal(dims) for c in self.components)
        sub_masses = torch.stack(torch.broadcast_tensors(*(s.mass for s in subs)), -1)
        return self._replace(component_weights=self.component_masses / sub_masses, components=subs)

    def factorizes(self, groups: Sequence[Sequence[int]]) -> bool:
        return self.num_mixture_components == 1 and self.components[0].factorizes(groups)

    def __repr__(self) -> str:
        parts = ", ".join(type(c).__name__ for c in self.components)
        return (
            f"{type(self).__name__}(dim={self.dim}, components=[{parts}], "
            f"batch_shape={tuple(self.batch_shape)})"
        )
