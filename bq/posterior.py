"""The posterior of an integral: a Gaussian over a ``d x m`` array of integrals."""

from __future__ import annotations

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.validation import check_generator, check_int, check_real

__all__ = ["IntegralPosterior"]


class IntegralPosterior:
    r"""Gaussian posterior of :math:`\rho = \int f \, d\nu` for ``d`` outputs and ``m`` components.

    Outputs are independent a posteriori (DESIGN section 1), so the posterior is stored as a mean
    ``batch x d x m`` and one ``m x m`` covariance per output (``batch x d' x m x m``, ``d'`` is 1
    when every output shares it). The public shapes drop the axes a scalar problem does not have:
    ``event_shape = output_shape + component_shape`` where ``output_shape`` is ``()`` for a
    single-output integrand given as ``... x M`` values and ``component_shape`` is the measure's
    ``event_shape``.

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
    def dtype(self) -> torch.dtype:
        return self._mean.dtype

    @property
    def device(self) -> torch.device:
        return self._mean.device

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
    def stddev(self) -> Tensor:
        return self.variance.sqrt()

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

    # --- derived --------------------------------------------------------------------------------
    def confidence_interval(self, level: float = 0.95) -> tuple[Tensor, Tensor]:
        """Equal-tailed marginal credible interval of each entry.

        Args:
            level: the probability of the interval, in the open interval (0, 1).

        Returns:
            ``(lower, upper)``, each ``batch_shape + event_shape``.
        """
        value = check_real(level, "level")
        if not 0.0 < value < 1.0:
            raise InputDataError(f"Expected `level` in the open interval (0, 1), got {level!r}.")
        level = value
        normal = torch.distributions.Normal(0.0, 1.0)
        z = float(normal.icdf(torch.tensor(0.5 + level / 2)))
        return self.mean - z * self.stddev, self.mean + z * self.stddev

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = (),
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Draws of the integral, ``sample_shape + batch_shape + event_shape``.

        Args:
            sample_shape: the shape of the draws, a sequence of non-negative integers (or one
                integer ``n`` for ``(n,)``).
            generator: random generator.
        """
        sample_shape = _sample_shape(sample_shape)
        check_generator(generator)
        cov = self.output_covariance
        eye = torch.eye(cov.shape[-1], dtype=self.dtype, device=self.device)
        scale = cov.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)[..., None, None]
        root, info = torch.linalg.cholesky_ex(cov + 1e-12 * scale * eye)
        if (info > 0).any():  # positive semi-definite: fall back on an eigen-decomposition root
            evals, evecs = torch.linalg.eigh(cov)
            root = evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)
        eps = torch.randn(
            (*sample_shape, *self._mean.shape, 1),
            dtype=self.dtype,
            device=self.device,
            generator=generator,
        )
        draws = self._mean + (root @ eps).squeeze(-1)
        return draws.reshape(sample_shape + self.batch_shape + self.event_shape)

    def __repr__(self) -> str:
        return (
            f"IntegralPosterior(batch_shape={tuple(self.batch_shape)}, "
            f"event_shape={tuple(self.event_shape)})"
        )


def _sample_shape(value) -> torch.Size:
    """``sample_shape`` as a ``torch.Size`` of integers >= 0 (an integer ``n`` is ``(n,)``)."""
    scalar = isinstance(value, Tensor) and value.dim() == 0
    if scalar or not isinstance(value, Tensor | tuple | list):
        value = (value,)
    try:
        return torch.Size([check_int(n, "sample_shape", minimum=0) for n in value])
    except InputDataError as exc:
        raise InputDataError(
            f"Expected `sample_shape` to be a sequence of integers >= 0, got {value!r}."
        ) from exc
