"""The posterior of an integral: a Gaussian over a ``d x m`` array of integrals."""

from __future__ import annotations

import torch
from linear_operator.operators import BlockDiagLinearOperator, DenseLinearOperator, LinearOperator
from torch import Tensor

from bq.posteriors.base import Posterior
from bq.posteriors.sampling import cholesky_root, gaussian_draws

__all__ = ["IntegralPosterior"]


class IntegralPosterior(Posterior):
    r"""Gaussian posterior of :math:`\rho = \int f \, d\nu` for ``d`` outputs and ``m`` components.

    Outputs are independent a posteriori (DESIGN section 1), so the posterior is stored as a mean
    ``batch x d x m`` and one ``m x m`` covariance per output (``batch x d' x m x m``, ``d'`` is 1
    when every output shares it). The public shapes drop the axes a scalar problem does not have:
    ``event_shape = output_shape + component_shape`` where ``output_shape`` is ``()`` for a
    single-output integrand given as ``... x M`` values and ``component_shape`` is the measure's
    ``event_shape``. It follows the :class:`~bq.posteriors.Posterior` protocol: ``mean``,
    ``variance``, ``covariance``, ``covariance_operator`` (block diagonal over the outputs),
    ``interval`` (Gaussian, 95 % by default), ``cdf`` and ``sample``.

    Args:
        mean: ``batch x d x m`` posterior mean.
        output_covariance: ``batch x d' x m x m`` covariance of each output's integral.
        output_shape: ``()`` or ``(d,)``.
        component_shape: ``()`` or ``(m,)``.
    """

    def __init__(
        self,
        mean: Tensor,
        output_covariance: Tensor,
        output_shape: torch.Size | tuple[int, ...],
        component_shape: torch.Size | tuple[int, ...],
    ) -> None:
        self._mean = mean
        self._cov = output_covariance
        self.output_shape = torch.Size(output_shape)
        self.component_shape = torch.Size(component_shape)

    # --- shapes ---------------------------------------------------------------------------------
    @property
    def batch_shape(self) -> torch.Size:
        return self._mean.shape[:-2]

    @property
    def event_shape(self) -> torch.Size:
        return self.output_shape + self.component_shape

    @property
    def num_outputs(self) -> int:
        return self._mean.shape[-2]

    @property
    def num_components(self) -> int:
        return self._mean.shape[-1]

    def _public(self, t: Tensor) -> Tensor:
        return t.reshape(self.batch_shape + self.event_shape)

    # --- moments --------------------------------------------------------------------------------
    @property
    def mean(self) -> Tensor:
        """Posterior mean, ``batch_shape + event_shape``."""
        return self._public(self._mean)

    @property
    def output_covariance(self) -> Tensor:
        """Per-output ``m x m`` covariances, ``batch x d x m x m`` (expanded over outputs)."""
        shape = (*self.batch_shape, self.num_outputs, self.num_components, self.num_components)
        return self._cov.expand(shape)

    @property
    def variance(self) -> Tensor:
        """Posterior variance of each entry, ``batch_shape + event_shape``; never negative."""
        var = self.output_covariance.diagonal(dim1=-2, dim2=-1)
        return self._public(var)

    @property
    def covariance_matrix(self) -> Tensor:
        """Joint covariance of the flattened integral, ``batch x N x N`` with ``N = d * m``."""
        d = self.num_outputs
        eye = torch.eye(d, dtype=self.dtype, device=self.device)
        joint = eye[:, None, :, None] * self.output_covariance.unsqueeze(-2)  # ... d m d m
        n = d * self.num_components
        return joint.reshape(*self.batch_shape, n, n)

    @property
    def covariance(self) -> Tensor:
        """Joint covariance, ``batch_shape + event_shape + event_shape``.

        For a scalar integral this is the variance; for ``event_shape = (n,)`` an ``n x n`` matrix.
        """
        return self.covariance_matrix.reshape(
            self.batch_shape + self.event_shape + self.event_shape
        )

    @property
    def covariance_operator(self) -> LinearOperator:
        """The joint covariance as a block-diagonal operator, one ``m x m`` block per output:
        ``batch x N x N`` with ``N = d * m``."""
        return BlockDiagLinearOperator(DenseLinearOperator(self.output_covariance), block_dim=-3)

    def affine(self, scale: Tensor, offset: Tensor) -> IntegralPosterior:
        r"""The posterior of :math:`a \rho + b`: mean :math:`a E[\rho] + b`, covariance
        :math:`a^2 \mathrm{Cov}[\rho]`.

        Args:
            scale: :math:`a`, one number per problem: broadcastable to ``batch_shape``.
            offset: :math:`b`, broadcastable to ``batch_shape + event_shape``.
        """
        scale = torch.as_tensor(scale, dtype=self.dtype, device=self.device)
        offset = torch.as_tensor(offset, dtype=self.dtype, device=self.device)
        batch = torch.broadcast_shapes(scale.shape, self.batch_shape)
        offset = offset.expand(batch + self.event_shape)
        d, m = self.num_outputs, self.num_components
        mean = scale[..., None, None] * self._mean + offset.reshape(*batch, d, m)
        cov = scale[..., None, None, None] ** 2 * self._cov
        return IntegralPosterior(mean, cov, self.output_shape, self.component_shape)

    # --- draws ----------------------------------------------------------------------------------
    def centred_draws(
        self, sample_shape: torch.Size, generator: torch.Generator | None = None
    ) -> Tensor:
        """Centred Gaussian draws, ``sample_shape + batch_shape + event_shape``: one Cholesky
        root per output's covariance (an eigen-decomposition where it is only semi-definite)."""
        draws = gaussian_draws(self._cov, self._mean, sample_shape, generator, factor=cholesky_root)
        return draws.reshape(sample_shape + self.batch_shape + self.event_shape)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(batch_shape={tuple(self.batch_shape)}, "
            f"event_shape={tuple(self.event_shape)})"
        )
