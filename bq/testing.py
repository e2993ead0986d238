"""Helpers for checking a new embedding: closed form against seeded Monte Carlo.

``check_embedding(kernel, measure)`` is what the test suite runs over every registered pair; call
it in your own tests when you add a pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from gpytorch.kernels import Kernel
from linear_operator import to_dense
from torch import Tensor

from bq.embeddings import initial_variance, kernel_mean
from bq.embeddings.registry import check_pair
from bq.exceptions import InputDataError
from bq.measures import Measure, gaussian_bandit_scores
from bq.validation import as_tensor, check_finite, check_generator, check_int, check_real

__all__ = ["EmbeddingCheck", "check_embedding", "gaussian_bandit_scores"]


@dataclass(frozen=True)
class EmbeddingCheck:
    """Closed-form embeddings beside their Monte Carlo estimates and standard errors.

    ``Z0`` is compared with two estimates: ``z0_mc``, the average of
    :math:`k(s, s') w(s) w(s')^\\top` over independent pairs (independent of ``Z``), and
    ``z0_of_z``, the average of :math:`w(s) Z(s)^\\top` with the closed-form ``Z``
    (:math:`Z_0 = \\int Z \\, d\\nu`: a much smaller variance, and it ties ``Z0`` to ``Z``).
    """

    x: Tensor
    z: Tensor
    z_mc: Tensor
    z_stderr: Tensor
    z0: Tensor
    z0_mc: Tensor
    z0_stderr: Tensor
    z0_of_z: Tensor
    z0_of_z_stderr: Tensor
    num_sigmas: float
    atol: float

    def _error(self, closed: Tensor, mc: Tensor, stderr: Tensor) -> Tensor:
        roundoff = 100 * torch.finfo(closed.dtype).eps * closed.abs().double()
        return (closed.double() - mc).abs() / (stderr + self.atol + roundoff)

    @property
    def z_error(self) -> Tensor:
        """``|Z - Z_mc|`` in units of the Monte Carlo standard error (plus ``atol``)."""
        return self._error(self.z, self.z_mc, self.z_stderr)

    @property
    def z0_error(self) -> Tensor:
        """``|Z0 - Z0_mc|`` in standard errors, for the estimate from independent pairs."""
        return self._error(self.z0, self.z0_mc, self.z0_stderr)

    @property
    def z0_of_z_error(self) -> Tensor:
        """``|Z0 - mean(w Z^T)|`` in standard errors, for the estimate through ``Z``."""
        return self._error(self.z0, self.z0_of_z, self.z0_of_z_stderr)

    @property
    def num_entries(self) -> int:
        """How many entries are compared (the multiplicity behind :attr:`num_sigmas`)."""
        return self.z.numel() + 2 * self.z0.numel()

    @property
    def passed(self) -> bool:
        worst = max(
            float(self.z_error.max()), float(self.z0_error.max()), float(self.z0_of_z_error.max())
        )
        return worst <= self.num_sigmas

    def __str__(self) -> str:
        return (
            f"EmbeddingCheck(passed={self.passed}, worst Z error {self.z_error.max():.2f} sigma, "
            f"Z0 {self.z0.flatten().tolist()} vs Monte Carlo {self.z0_mc.flatten().tolist()} "
            f"+- {self.z0_stderr.flatten().tolist()} and through Z "
            f"{self.z0_of_z.flatten().tolist()} +- {self.z0_of_z_stderr.flatten().tolist()}; "
            f"tolerance {self.num_sigmas:.2f} sigma over {self.num_entries} entries)"
        )


def _mc_mean(values: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    values = values.double()
    n = values.shape[dim]
    return values.mean(dim), values.std(dim) / n**0.5


def bonferroni_sigmas(significance: float, num_entries: int) -> float:
    """The two-sided normal quantile for ``num_entries`` comparisons at family-wise level
    ``significance``: each entry is allowed ``significance / num_entries``."""
    tail = torch.tensor(significance / (2 * num_entries), dtype=torch.float64)
    return float(-math.sqrt(2.0) * torch.special.erfinv(2 * tail - 1))


def _bulk_points(candidates: Tensor, reference: Tensor, num_points: int) -> Tensor:
    """``num_points`` of the ``candidates`` (``... x C x D``) inside the bulk of ``reference``.

    Candidates are ranked by their Mahalanobis distance in the reference sample's mean and
    covariance, and points are taken at evenly spaced ranks between the 10 % and 70 % quantiles:
    some near the centre, some a little away from it, none in the tails, where the Monte Carlo
    terms :math:`k(x, s)` are rare large values and their standard error is unreliable.
    """
    ref = reference.double()
    centre = ref.mean(-2, keepdim=True)
    dev = ref - centre
    cov = dev.mT @ dev / (ref.shape[-2] - 1)
    diff = candidates.double() - centre
    dist = ((diff @ torch.linalg.pinv(cov, hermitian=True)) * diff).sum(-1)  # ... x C
    order = dist.argsort(-1)
    count = candidates.shape[-2]
    ranks = torch.linspace(0.1 * (count - 1), 0.7 * (count - 1), num_points).round().long()
    index = order[..., ranks.to(order.device)]
    return candidates.gather(-2, index.unsqueeze(-1).expand(*index.shape, candidates.shape[-1]))


def check_embedding(
    kernel: Kernel,
    measure: Measure,
    x: Tensor | None = None,
    *,
    num_samples: int = 400_000,
    generator: torch.Generator | None = None,
    samples: Tensor | None = None,
    num_points: int = 8,
    significance: float = 1e-6,
    num_sigmas: float | None = None,
    atol: float = 1e-10,
    raise_on_failure: bool = True,
) -> EmbeddingCheck:
    """Compare the closed-form ``Z`` and ``Z0`` of ``(kernel, measure)`` with Monte Carlo.

    ``Z(x)`` is estimated by :math:`\\frac1N \\sum_i k(x, s_i) w(s_i)` and ``Z0`` twice: by
    :math:`\\frac1N \\sum_i k(s_i, s'_i) w(s_i) w(s'_i)^\\top` over independent pairs, and by
    :math:`\\frac1N \\sum_i w(s'_i) Z(s'_i)^\\top` with the closed-form ``Z``
    (:math:`Z_0 = \\int Z \\, d\\nu`), where ``s``, ``s'`` are draws of the measure's sampling law
    and ``w = measure.weights``. Every entry must lie within ``num_sigmas`` Monte Carlo standard
    errors (plus ``atol`` and a round-off allowance of 100 ``eps`` relative).

    By default ``num_sigmas`` is the Bonferroni-corrected normal quantile for all the compared
    entries at family-wise level ``significance``, so a correct closed form fails with
    probability about ``significance`` whatever the seed; with 400 000 draws and points in the
    bulk of the measure a 5 % error in ``Z`` or ``Z0`` of the registered pairs fails at every seed
    tried (``docs/scripts/embedding_check_power.py``).

    Args:
        kernel: a GPyTorch kernel.
        measure: a measure it has an embedding for.
        x: ``... x M x D`` points at which ``Z`` is checked; by default ``num_points`` draws of
            the measure inside its bulk (between the 10 % and 70 % quantiles of the Mahalanobis
            distance), where the Monte Carlo terms are well behaved.
        num_samples: Monte Carlo sample size ``N`` (``2 N`` draws in all), at least 2.
        generator: random generator (seeded 0 when omitted, so the check is repeatable).
        samples: ``... x 2N x D`` draws to use instead of ``measure.sample`` (for a measure known
            only through samples, e.g. scores of a policy); without ``x``, the points are taken
            from ``8 * num_points`` extra draws at the end, which the Monte Carlo leaves out.
        num_points: how many points to choose when ``x`` is not given.
        significance: family-wise probability that a correct closed form fails, in (0, 1).
        num_sigmas: a fixed tolerance in standard errors instead of the Bonferroni one.
        atol: absolute tolerance added to the standard errors.
        raise_on_failure: raise ``AssertionError`` when the check fails.

    Returns:
        An :class:`EmbeddingCheck`.
    """
    check_pair(kernel, measure)  # their types, and a closed form for the pair
    num_samples, num_points, significance, num_sigmas, atol = _checked_options(
        num_samples, num_points, significance, num_sigmas, atol, raise_on_failure
    )
    check_generator(generator)
    if x is not None:
        x = _checked_points(x, "x", measure, min_rows=1)
    if generator is None:
        generator = torch.Generator(device=measure.device).manual_seed(0)
    x, s1, s2 = _draw(measure, x, samples, num_samples, num_points, generator)
    estimates = _estimates(kernel, measure, x, s1, s2)
    if num_sigmas is None:
        num_sigmas = bonferroni_sigmas(
            significance, estimates["z"].numel() + 2 * estimates["z0"].numel()
        )
    result = EmbeddingCheck(x=x, **estimates, num_sigmas=float(num_sigmas), atol=atol)
    if raise_on_failure and not result.passed:
        raise AssertionError(
            f"Embedding of {type(kernel).__name__} under {type(measure).__name__} disagrees with "
            f"Monte Carlo: {result}"
        )
    return result


def _checked_options(
    num_samples, num_points, significance, num_sigmas, atol, raise_on_failure
) -> tuple[int, int, float, float | None, float]:
    """The numeric options of :func:`check_embedding`, checked in the order they are listed."""
    num_samples = check_int(num_samples, "num_samples", minimum=2)
    num_points = check_int(num_points, "num_points", minimum=1)
    significance = check_real(significance, "significance", minimum=0.0, strict=True)
    if significance >= 1.0:
        raise InputDataError(
            f"Expected `significance` in the open interval (0, 1), got {significance!r}."
        )
    if num_sigmas is not None:
        num_sigmas = check_real(num_sigmas, "num_sigmas", minimum=0.0, strict=True)
    atol = check_real(atol, "atol", minimum=0.0)
    if not isinstance(raise_on_failure, bool):
        raise InputDataError(f"Expected `raise_on_failure` to be a bool, got {raise_on_failure!r}.")
    return num_samples, num_points, significance, num_sigmas, atol


def _draw(
    measure: Measure,
    x: Tensor | None,
    samples: Tensor | None,
    num_samples: int,
    num_points: int,
    generator: torch.Generator,
) -> tuple[Tensor, Tensor, Tensor]:
    """The check points and the two independent halves ``s1``, ``s2`` of the Monte Carlo sample.

    Draws ``2 N`` samples of ``measure`` and then, without ``x``, ``8 * num_points`` candidates;
    given ``samples``, the candidates are the last ``8 * num_points`` rows of it.
    """
    num_candidates = 8 * num_points
    if samples is None:
        samples = measure.sample(2 * num_samples, generator=generator)
        if x is None:
            candidates = measure.sample(num_candidates, generator=generator)
    else:
        extra = num_candidates if x is None else 0
        samples = _checked_points(samples, "samples", measure, min_rows=4 + extra)
        if x is None:
            samples, candidates = samples[..., :-extra, :], samples[..., -extra:, :]
    half = samples.shape[-2] // 2
    s1, s2 = samples[..., :half, :], samples[..., half : 2 * half, :]
    if x is None:
        x = _bulk_points(candidates, s1, num_points)
    return x, s1, s2


def _estimates(
    kernel: Kernel, measure: Measure, x: Tensor, s1: Tensor, s2: Tensor
) -> dict[str, Tensor]:
    """Closed-form ``Z`` and ``Z0`` with their Monte Carlo estimates, by EmbeddingCheck field."""
    w1, w2 = measure.weights(s1), measure.weights(s2)  # ... x N (x m)
    if w1.dim() == s1.dim() - 1:  # scalar measure: add the component axis
        w1, w2 = w1.unsqueeze(-1), w2.unsqueeze(-1)
    with torch.no_grad():
        z = kernel_mean(kernel, measure, x)
        z0 = initial_variance(kernel, measure)
        kxs = to_dense(kernel(x, s1))  # ... x M x N
        z_mc, z_se = _mc_mean(kxs.unsqueeze(-1) * w1.unsqueeze(-3), -2)  # terms ... x M x N x m
        kss = to_dense(kernel(s1, s2, diag=True))  # ... x N
        pair_terms = kss[..., None, None] * w1.unsqueeze(-1) * w2.unsqueeze(-2)  # ... x N x m x m
        z0_mc, z0_se = _mc_mean(pair_terms, -3)
        z_at_s2 = kernel_mean(kernel, measure, s2)  # ... x N x m
        z0_z, z0_z_se = _mc_mean(w2.unsqueeze(-1) * z_at_s2.unsqueeze(-2), -3)
    return {
        "z": z,
        "z_mc": z_mc,
        "z_stderr": z_se,
        "z0": z0,
        "z0_mc": z0_mc,
        "z0_stderr": z0_se,
        "z0_of_z": z0_z,
        "z0_of_z_stderr": z0_z_se,
    }


def _checked_points(value, name: str, measure: Measure, min_rows: int) -> Tensor:
    points = check_finite(as_tensor(value, name, dtype=measure.dtype), name)
    if points.dim() < 2 or points.shape[-1] != measure.dim or points.shape[-2] < min_rows:
        raise InputDataError(
            f"Expected `{name}` of shape `... x N x {measure.dim}` with N >= {min_rows} for a "
            f"measure on R^{measure.dim}, got shape {tuple(points.shape)}."
        )
    return points
