"""Products of measures on consecutive blocks of coordinates."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import UnsupportedError
from bq.measures.base import Measure, check_measure_sequence, normalize_dims
from bq.validation import broadcast_batch


class ProductMeasure(Measure):
    r"""The product :math:`\nu = \nu_1 \otimes \dots \otimes \nu_G` of measures on consecutive
    blocks of coordinates: factor :math:`g` lives on the next ``factors[g].dim`` coordinates.

    A 1-d Gaussian on coordinate 0 times Lebesgue measure on an interval for coordinate 1, say.
    Its mass is the product of the factors' masses, its draws concatenate the factors' draws, its
    weights multiply theirs. ``ProductKernel`` s over the factors' blocks (``active_dims``) have
    its embeddings whenever each part has one under its factor (``bq.embeddings.composite``), and
    so does ``RBFKernel`` (which is such a product) over Gaussian and box factors
    (``bq.embeddings.rbf``).

    Args:
        factors: a non-empty sequence of scalar measures with the same dtype and device, whose
            batch shapes broadcast.

    Example:
        >>> import torch
        >>> from bq.measures import GaussianMeasure, UniformMeasure
        >>> gauss = GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)
        >>> nu = ProductMeasure([gauss, UniformMeasure([0.0], [2.0])])
        >>> nu.dim, float(nu.mass), nu.blocks
        (2, 2.0, [[0], [1]])
    """

    def __init__(self, factors: Sequence[Measure]) -> None:
        factors = check_measure_sequence(factors, "factors", same_dim=False)
        shapes = [f.batch_shape for f in factors]
        names = [f"factors[{i}]" for i in range(len(factors))]
        broadcast_batch(*shapes, names=names)
        self.factors = factors

    # --- properties -----------------------------------------------------------------------------
    @property
    def blocks(self) -> list[list[int]]:
        """The coordinates of each factor, in order."""
        out, start = [], 0
        for factor in self.factors:
            out.append(list(range(start, start + factor.dim)))
            start += factor.dim
        return out

    @property
    def dim(self) -> int:
        return sum(f.dim for f in self.factors)

    @property
    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(*(f.batch_shape for f in self.factors))

    @property
    def dtype(self) -> torch.dtype:
        return self.factors[0].dtype

    @property
    def device(self) -> torch.device:
        return self.factors[0].device

    @property
    def mass(self) -> Tensor:
        mass = self.factors[0].mass
        for factor in self.factors[1:]:
            mass = mass * factor.mass
        return mass.expand(self.batch_shape)

    @property
    def has_constant_weights(self) -> bool:
        return all(f.has_constant_weights for f in self.factors)

    # --- methods --------------------------------------------------------------------------------
    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        num_samples = self._check_sample_args(num_samples, generator)
        batch = self.batch_shape
        draws = [
            f.sample(num_samples, generator).expand(*batch, num_samples, f.dim)
            for f in self.factors
        ]
        return torch.cat(draws, -1)

    def weights(self, x: Tensor) -> Tensor:
        self._check_points(x)
        out = None
        for factor, part in zip(self.factors, self._split(x), strict=True):
            w = factor.weights(part)
            out = w if out is None else out * w
        return out

    def log_density(self, x: Tensor) -> Tensor:
        self._check_points(x)
        terms = [f.log_density(p) for f, p in zip(self.factors, self._split(x), strict=True)]
        return torch.stack(torch.broadcast_tensors(*terms)).sum(0)

    def first_moment(self) -> Tensor:
        """Block :math:`g` of :math:`\\int x \\, d\\nu`: the factor's first moment times the other
        factors' masses."""
        masses = [f.mass for f in self.factors]
        parts = []
        for g, factor in enumerate(self.factors):
            part = factor.first_moment()
            for h, mass in enumerate(masses):
                if h != g:
                    part = part * mass.unsqueeze(-1)
            parts.append(part.expand(*self.batch_shape, factor.dim))
        return torch.cat(parts, -1)

    def affine(self, scale, shift) -> ProductMeasure:
        scale, shift = self._check_affine(scale, shift)
        factors = tuple(
            f.affine(s, t)
            for f, s, t in zip(self.factors, self._split(scale), self._split(shift), strict=True)
        )
        return self._replace(factors=factors)

    def marginal(self, dims: Sequence[int] | Tensor) -> Measure:
        """The factor of the product on ``dims``: ``dims`` is cut into runs of consecutive entries
        that belong to one factor; a run with all of a factor's coordinates in order is that
        factor, another run is the factor's own marginal, and several runs make a product
        (one run alone is returned as it is). A factor whose coordinates are split into
        several runs (``[0, 2, 1]`` with the blocks ``[0, 1], [2]``) has no such form."""
        dims = normalize_dims(dims, self.dim)
        owner = [g for g, block in enumerate(self.blocks) for _ in block]
        runs: list[tuple[int, list[int]]] = []
        for d in dims:
            if runs and runs[-1][0] == owner[d]:
                runs[-1][1].append(d)
            else:
                runs.append((owner[d], [d]))
        seen = [g for g, _ in runs]
        if len(set(seen)) != len(seen):
            raise UnsupportedError(
                f"ProductMeasure.marginal({dims}) splits the coordinates of a factor into "
                f"separate runs (factor blocks {self.blocks}); order `dims` by factor."
            )
        pieces = []
        for g, coordinates in runs:
            factor, block = self.factors[g], self.blocks[g]
            local = [d - block[0] for d in coordinates]
            pieces.append(factor if coordinates == block else factor.marginal(local))
        return pieces[0] if len(pieces) == 1 else self._replace(factors=tuple(pieces))

    def factorizes(self, groups: Sequence[Sequence[int]]) -> bool:
        """True when each factor factorises over its pieces of the ``groups``: a group made of
        whole factor blocks always does; a group inside one factor needs that factor to
        factorise over the split."""
        groups = [normalize_dims(group, self.dim, "groups") for group in groups]
        flat = [d for group in groups for d in group]
        if len(flat) != len(set(flat)):
            return False
        for factor, block in zip(self.factors, self.blocks, strict=True):
            pieces = [[d - block[0] for d in g if d in block] for g in groups]
            pieces = [p for p in pieces if p]
            if not pieces or (len(pieces) == 1 and sorted(pieces[0]) == list(range(factor.dim))):
                continue
            if not factor.factorizes(pieces):
                return False
        return True

    def _split(self, x: Tensor) -> list[Tensor]:
        """``x`` (``... x D``) cut into the factors' blocks of coordinates."""
        return list(torch.split(x, [f.dim for f in self.factors], dim=-1))

    def __repr__(self) -> str:
        parts = ", ".join(f"{type(f).__name__}(dim={f.dim})" for f in self.factors)
        return (
            f"{type(self).__name__}(dim={self.dim}, factors=[{parts}], "
            f"batch_shape={tuple(self.batch_shape)})"
        )
