"""The posterior of a policy gradient."""

from __future__ import annotations

import torch
from torch import Tensor

from bq._validation import spd_defect
from bq.exceptions import InputDataError, NumericalError


class GradientPosterior:
    r"""Gaussian belief about the gradient :math:`\nabla_\theta \eta(\theta)`.

    Args:
        mean: ``batch x n`` posterior mean.
        covariance: ``batch x n x n`` posterior covariance.
        fisher: ``batch x n x n`` Fisher information used for the natural gradient, if known.
        num_paths: the number of paths the estimate used.
        prior_variance: ``batch x n`` prior variance of each gradient component (the scale the
            posterior covariance shrinks from), when the estimator has a prior.
    """

    def __init__(
        self,
        mean: Tensor,
        covariance: Tensor,
        fisher: Tensor | None = None,
        num_paths: int | None = None,
        prior_variance: Tensor | None = None,
    ) -> None:
        self.mean = mean
        self.covariance = covariance
        self.fisher = fisher
        self.num_paths = num_paths
        self.prior_variance = prior_variance

    @property
    def batch_shape(self) -> torch.Size:
        return self.mean.shape[:-1]

    @property
    def variance(self) -> Tensor:
        return self.covariance.diagonal(dim1=-2, dim2=-1).clamp_min(0.0)

    @property
    def stddev(self) -> Tensor:
        return self.variance.sqrt()

    @property
    def natural(self) -> GradientPosterior:
        r"""The natural gradient :math:`G^{-1} g`, with covariance :math:`G^{-1} \Sigma G^{-1}`."""
        if self.fisher is None:
            raise InputDataError(
                "This gradient `posterior` has no Fisher information (`fisher`) for a natural "
                "step; give the estimator `fisher=` (or a Fisher source to `bq.pg.optimize`)."
            )
        fisher = self.fisher
        n = self.mean.shape[-1]
        if fisher.dim() < 2 or fisher.shape[-2:] != (n, n):
            raise InputDataError(
                f"Expected the posterior's `fisher` of shape `batch x {n} x {n}`, got "
                f"{tuple(fisher.shape)}."
            )
        fisher = fisher.to(self.mean)
        if not torch.isfinite(fisher).all():
            defect = "non-finite entries"
        else:
            defect = spd_defect(0.5 * (fisher + fisher.mT))
        if defect is None:
            chol, info = torch.linalg.cholesky_ex(fisher)
            if (info > 0).any():
                defect = "a failed Cholesky factorisation"
        if defect is not None:
            raise NumericalError(
                f"Cannot take the natural gradient: the Fisher information `fisher` has {defect}."
            )
        mean = torch.cholesky_solve(self.mean.unsqueeze(-1), chol).squeeze(-1)
        half = torch.cholesky_solve(self.covariance, chol)
        cov = torch.cholesky_solve(half.mT, chol)
        return GradientPosterior(mean, 0.5 * (cov + cov.mT), self.fisher, self.num_paths)

    def direction_confidence(self) -> Tensor:
        r"""How sure the posterior is of the gradient's direction (``batch``).

        :math:`z = \|m\|^2 / \sqrt{m^\top \Sigma m}` standardises the inner product of the
        true gradient with the mean :math:`m`; :math:`\Phi(z)` is the posterior probability that
        a step along the mean goes uphill.
        """
        m = self.mean.unsqueeze(-1)
        spread = (m.mT @ self.covariance @ m)[..., 0, 0].clamp_min(1e-300).sqrt()
        return self.mean.square().sum(-1) / spread

    def sample(self, sample_shape=(), generator: torch.Generator | None = None) -> Tensor:
        """Draws of the gradient, ``sample_shape x batch x n``."""
        evals, evecs = torch.linalg.eigh(self.covariance)
        root = evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)
        eps = torch.randn(
            (*sample_shape, *self.mean.shape, 1),
            dtype=self.mean.dtype,
            device=self.mean.device,
            generator=generator,
        )
        return self.mean + (root @ eps).squeeze(-1)

    def __repr__(self) -> str:
        return f"GradientPosterior(batch_shape={tuple(self.batch_shape)}, n={self.mean.shape[-1]})"
