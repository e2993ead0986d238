"""Genz's test integrands: the closed-form integrals against seeded Monte Carlo."""

from __future__ import annotations

import pytest
import torch

from bq.genz import GENZ_FAMILIES, genz


@pytest.mark.parametrize("family", GENZ_FAMILIES)
@pytest.mark.parametrize("dim", [1, 2, 4])
def test_exact_integral_matches_monte_carlo(family, dim):
    gen = torch.Generator().manual_seed(dim)
    a = 0.5 + 4 * torch.rand(dim, dtype=torch.float64, generator=gen)
    u = torch.rand(dim, dtype=torch.float64, generator=gen)
    f, exact = genz(family, a, u)
    x = torch.rand(400_000, dim, dtype=torch.float64, generator=gen)
    values = f(x)
    stderr = values.std().item() / 400_000**0.5
    assert abs(values.mean().item() - exact) < 5 * stderr + 1e-12, (family, dim)


def test_corner_peak_is_exact_for_small_shapes():
    # the alternating sum over corners cancels in floating point; the integrand lies in (0, 1]
    _, exact = genz("corner_peak", [1e-4] * 4, [0.5] * 4)
    expected = 1 - 5 * 1e-4 * 4 / 2  # (1 + a.x)^-5 to first order in a, E[x_i] = 1/2
    assert abs(exact - expected) < 1e-6


def test_integrands_are_batched_and_keep_the_dtype():
    f, _ = genz("gaussian", [1.0, 2.0], [0.3, 0.7])
    x = torch.rand(3, 5, 2)
    assert f(x).shape == (3, 5) and f(x).dtype == torch.float32
