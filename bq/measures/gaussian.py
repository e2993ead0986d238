"""Gaussian probability measure N(mean, covariance)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.measures.base import Measure, normalize_dims
from bq.validation import as_tensor, broadcast_shapes, check_finite, check_positive, check_spd


class GaussianMeasure(Measure):
    r"""The Gaussian probability measure :math:`\mathcal{N}(\mu, \Sigma)` on :math:`\mathbb{R}^D`.

    Args:
        mean: ``batch x D`` mean :math:`\mu`.
        covariance: the covariance :math:`\Sigma` (not a standard deviation): a ``batch x D x D``
            symmetric positive definite matrix, a ``batch x D`` tensor of variances (diagonal
            covariance), or a positive number (:math:`\sigma^2 I`). A tensor whose last two
            dimensions are ``D x D`` is always read as full covariance matrices.

    Example:
        >>> import torch
        >>> nu = GaussianMeasure(torch.zeros(2), torch.tensor([1.0, 0.5], dtype=torch.float64))
        >>> nu.sample(4, generator=torch.Generator().manual_seed(0)).shape
        torch.Size([4, 2])
    """

    def __init__(self, mean, covariance) -> None:
        for value, name in ((mean, "mean"), (covariance, "covariance")):
            if isinstance(value, bool):
                raise InputDataError(
                    f"Expected `{name}` to be a tensor or a number, got {value!r}."
                )
        mean = check_finite(as_tensor(mean, "mean"), "mean")
        if mean.dim() == 0:
            mean = mean.unsqueeze(0)
        if mean.shape[-1] == 0:
            raise InputDataError(
                f"Expected `mean` of shape `batch x D` with D >= 1, got {tuple(mean.shape)}."
            )
        cov = as_tensor(covariance, "covariance", dtype=mean.dtype, device=mean.device)
        scalar = cov.dim() == 0
        if scalar:
            check_positive(cov, "covariance")
            cov = cov.expand(mean.shape).clone()
        d = mean.shape[-1]
        if scalar or cov.dim() == 1 or cov.shape[-2:] != (d, d):
            if cov.shape[-1] != mean.shape[-1]:
                raise InputDataError(
                    f"Expected `covariance` of shape `... x {d}` (variances) or `... x {d} x {d}` "
                    f"(matrices) to match `mean` {tuple(mean.shape)}, got {tuple(cov.shape)}."
                )
            check_positive(cov, "covariance")
            self._diagonal = True
        else:
            if cov.shape[-2:] != (mean.shape[-1], mean.shape[-1]):
                raise InputDataError(
                    f"Expected a full `covariance` of shape `... x {mean.shape[-1]} x "
                    f"{mean.shape[-1]}` to match `mean` {tuple(mean.shape)}, got "
                    f"{tuple(cov.shape)}."
                )
            check_spd(cov, "covariance")
            cov = 0.5 * (cov + cov.mT)
            self._diagonal = False
        self.mean = mean
        self.covariance = cov
        try:
            self.batch_shape  # noqa: B018 (the shapes must broadcast)
        except RuntimeError as exc:
            raise InputDataError(
                f"The batch shapes of `mean` {tuple(mean.shape)} and `covariance` "
                f"{tuple(cov.shape)} do not broadcast."
            ) from exc

    # --- properties -----------------------------------------------------------------------------
    @property
    def is_diagonal(self) -> bool:
        """Whether the covariance is stored as a vector of variances."""
        return self._diagonal

    @property
    def dim(self) -> int:
        return self.mean.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        cov_batch = self.covariance.shape[:-1] if self._diagonal else self.covariance.shape[:-2]
        return broadcast_shapes(self.mean.shape[:-1], cov_batch)

    @property
    def dtype(self) -> torch.dtype:
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        return self.mean.device

    @property
    def mass(self) -> Tensor:
        return torch.ones(self.batch_shape, dtype=self.dtype, device=self.device)

    @property
    def covariance_matrix(self) -> Tensor:
        """The covariance as a dense ``batch x D x D`` matrix."""
        return torch.diag_embed(self.covariance) if self._diagonal else self.covariance

    @property
    def scale_tril(self) -> Tensor:
        """Lower Cholesky factor of the covariance."""
        if self._diagonal:
            return torch.diag_embed(self.covariance.sqrt())
        return torch.linalg.cholesky(self.covariance)

    # --- methods --------------------------------------------------------------------------------
    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        num_samples = self._check_sample_args(num_samples, generator)
        shape = (*self.batch_shape, num_samples, self.dim)
        eps = torch.randn(shape, dtype=self.dtype, device=self.device, generator=generator)
        if self._diagonal:
            noise = eps * self.covariance.sqrt().unsqueeze(-2)
        else:
            noise = eps @ self.scale_tril.mT
        return self.mean.unsqueeze(-2) + noise

    def log_density(self, x: Tensor) -> Tensor:
        self._check_points(x)
        diff = x - self.mean
        if self._diagonal:
            quad = (diff.square() / self.covariance).sum(-1)
            logdet = self.covariance.log().sum(-1)
        else:
            chol = torch.linalg.cholesky(self.covariance)
            sol = torch.linalg.solve_triangular(chol, diff.unsqueeze(-1), upper=False).squeeze(-1)
            quad = sol.square().sum(-1)
            logdet = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        return -0.5 * (quad + logdet + self.dim * math.log(2 * math.pi))

    def first_moment(self) -> Tensor:
        return self.mean.expand(*self.batch_shape, self.dim)

    def affine(self, scale, shift) -> GaussianMeasure:
        scale, shift = self._check_affine(scale, shift)
        if self._diagonal:
            covariance = self.covariance * scale**2
        else:
            covariance = self.covariance * scale.unsqueeze(-1) * scale.unsqueeze(-2)
        return self._replace(mean=self.mean * scale + shift, covariance=covariance)

    def marginal(self, dims: Sequence[int] | Tensor) -> GaussianMeasure:
        idx = torch.tensor(normalize_dims(dims, self.dim), device=self.device)
        mean = self.mean.index_select(-1, idx)
        if self._diagonal:
            return self._replace(mean=mean, covariance=self.covariance.index_select(-1, idx))
        cov = self.covariance.index_select(-1, idx).index_select(-2, idx)
        return self._replace(mean=mean, covariance=cov)

    def factorizes(self, groups: Sequence[Sequence[int]]) -> bool:
        if self._diagonal:
            return True
        owner = torch.full((self.dim,), -1, dtype=torch.long)
        for g, group in enumerate(groups):
            owner[normalize_dims(group, self.dim, "groups")] = g
        cross = owner.unsqueeze(0) != owner.unsqueeze(1)
        cross &= (owner.unsqueeze(0) >= 0) | (owner.unsqueeze(1) >= 0)
        return bool((self.covariance[..., cross.to(self.device)] == 0).all())

    def __repr__(self) -> str:
        kind = "diagonal" if self._diagonal else "full"
        batch = tuple(self.batch_shape)
        return f"{type(self).__name__}(dim={self.dim}, covariance={kind}, batch_shape={batch})"
