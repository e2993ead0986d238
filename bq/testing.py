"""Helpers for checking a new embedding: closed form against seeded Monte Carlo.

``check_embedding(kernel, measure)`` is what the test suite runs over every registered pair; call
it in your own tests when you add a pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from gpytorch.kernels import Kernel
from torch import Tensor

from bq.embeddings import initial_variance, kernel_mean
from bq.measures import Measure

__all__ = ["EmbeddingCheck", "check_embedding", "gaussian_bandit_scores"]


@dataclass(frozen=True)
class EmbeddingCheck:
    """Closed-form embeddings beside their Monte Carlo estimates and standard errors."""

    z: Tensor
    z_mc: Tensor
    z_stderr: Tensor
    z0: Tensor
    z0_mc: Tensor
    z0_stderr: Tensor
    num_sigmas: float
    atol: float

    @property
    def z_error(self) -> Tensor:
        """``|Z - Z_mc|`` in units of the Monte Carlo standard error (plus ``atol``)."""
        return (self.z - self.z_mc).abs() / (self.z_stderr + self.atol)

    @property
    def z0_error(self) -> Tensor:
        return (self.z0 - self.z0_mc).abs() / (self.z0_stderr + self.atol)

    @property
    def passed(self) -> bool:
        return bool(
            (self.z_error <= self.num_sigmas).all() and (self.z0_error <= self.num_sigmas).all()
        )

    def __str__(self) -> str:
        return (
            f"EmbeddingCheck(passed={self.passed}, worst Z error {self.z_error.max():.2f} sigma, "
            f"Z0 {self.z0.flatten().tolist()} vs Monte Carlo {self.z0_mc.flatten().tolist()} "
            f"+- {self.z0_stderr.flatten().tolist()})"
        )


def _mc_mean(values: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    n = values.shape[dim]
    return values.mean(dim), values.std(dim) / n**0.5


def check_embedding(
    kernel: Kernel,
    measure: Measure,
    x: Tensor | None = None,
    *,
    num_samples: int = 40_000,
    generator: torch.Generator | None = None,
    samples: Tensor | None = None,
    num_sigmas: float = 4.5,
    atol: float = 1e-10,
    raise_on_failure: bool = True,
) -> EmbeddingCheck:
    """Compare the closed-form ``Z`` and ``Z0`` of ``(kernel, measure)`` with Monte Carlo.

    ``Z(x)`` is estimated by :math:`\\frac1N \\sum_i k(x, s_i) w(s_i)` and ``Z0`` by
    :math:`\\frac1N \\sum_i k(s_i, s'_i) w(s_i) w(s'_i)^\\top` over independent draws ``s``, ``s'``
    of the measure's sampling law with weights ``w = measure.weights``. Each closed form must lie
    within ``num_sigmas`` Monte Carlo standard errors (plus ``atol``).

    Args:
        kernel: a GPyTorch kernel.
        measure: a measure it has an embedding for.
        x: ``M x D`` points at which ``Z`` is checked; by default 8 draws of the measure and 2
            points off its bulk.
        num_samples: Monte Carlo sample size (``2 * num_samples`` draws for ``Z0``).
        generator: random generator (seeded 0 when omitted, so the check is repeatable).
        samples: ``... x 2N x D`` draws to use instead of ``measure.sample`` (for a measure known
            only through samples, e.g. scores of a policy); the first half estimates ``Z``.
        num_sigmas: tolerance in standard errors.
        atol: absolute tolerance added to the standard errors.
        raise_on_failure: raise ``AssertionError`` when the check fails.

    Returns:
        An :class:`EmbeddingCheck`.
    """
    if generator is None:
        generator = torch.Generator(device=measure.device).manual_seed(0)
    if samples is None:
        samples = measure.sample(2 * num_samples, generator=generator)
    half = samples.shape[-2] // 2
    s1, s2 = samples[..., :half, :], samples[..., half : 2 * half, :]
    w1, w2 = measure.weights(s1), measure.weights(s2)  # ... x N (x m)
    if w1.dim() == s1.dim() - 1:  # scalar measure: add the component axis
        w1, w2 = w1.unsqueeze(-1), w2.unsqueeze(-1)
    if x is None:
        draws = measure.sample(10, generator=generator)
        x = torch.cat([draws[..., :8, :], 3.0 * draws[..., 8:, :]], dim=-2)
    with torch.no_grad():
        z = kernel_mean(kernel, measure, x)
        z0 = initial_variance(kernel, measure)
        kxs = kernel(x, s1).to_dense()  # ... x M x N
        z_terms = kxs.unsqueeze(-1) * w1.unsqueeze(-3)  # ... x M x N x m
        z_mc, z_se = _mc_mean(z_terms, -2)
        kss = kernel(s1, s2, diag=True)  # ... x N
        z0_terms = kss[..., None, None] * w1.unsqueeze(-1) * w2.unsqueeze(-2)  # ... x N x m x m
        z0_mc, z0_se = _mc_mean(z0_terms, -3)
    result = EmbeddingCheck(z, z_mc, z_se, z0, z0_mc, z0_se, num_sigmas, atol)
    if raise_on_failure and not result.passed:
        raise AssertionError(
            f"Embedding of {type(kernel).__name__} under {type(measure).__name__} disagrees with "
            f"Monte Carlo: {result}"
        )
    return result


def gaussian_bandit_scores(num_samples: int, generator: torch.Generator | None = None) -> Tensor:
    """Scores ``[a, a^2 - 1]`` of ``a ~ N(0, 1)`` with parameters (mean, std) at (0, 1).

    A non-Gaussian law with ``E[u] = 0`` and ``E[u u^T] = diag(1, 2)``: a sampler for checking
    Fisher-kernel embeddings (``ScoreMeasure(fisher, sampler=gaussian_bandit_scores)``).
    """
    a = torch.randn(num_samples, 1, dtype=torch.float64, generator=generator)
    return torch.cat([a, a.square() - 1], dim=-1)
