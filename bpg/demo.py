"""The Bayesian-quadrature demo: Bayes-Hermite quadrature against Monte Carlo on one sample."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

import bq


@dataclass(frozen=True)
class DemoConfig:
    """Settings of the quadrature demo."""

    sample_sizes: tuple[int, ...] = (10, 20, 40, 80)
    seed: int = 0
    variances: tuple[float, float] = (1.0, 0.5)


def integrand(x: Tensor) -> Tensor:
    """``f(x) = exp(-x1^2 / 2) cos(2 x2) + sin(x1 + x2)``, a smooth test function on R^2."""
    return torch.exp(-0.5 * x[..., 0] ** 2) * torch.cos(2 * x[..., 1]) + torch.sin(x.sum(-1))


def true_integral(variances: tuple[float, float]) -> float:
    """``E[f(X)]`` for ``X ~ N(0, diag(variances))``, in closed form."""
    s1, s2 = variances
    return math.exp(-2 * s2) / math.sqrt(1 + s1)


def run(config: DemoConfig = DemoConfig()) -> list[dict]:
    """Integrate :func:`integrand` by BQ and by Monte Carlo on the same points, per sample size."""
    measure = bq.measures.GaussianMeasure(
        torch.zeros(2, dtype=torch.float64), torch.tensor(config.variances, dtype=torch.float64)
    )
    truth = true_integral(config.variances)
    rows = []
    for n in config.sample_sizes:
        generator = torch.Generator().manual_seed(config.seed + n)
        x = measure.sample(n, generator=generator)
        y = integrand(x)
        kernel = bq.kernels.BayesHermiteKernel(dim=2)
        post = bq.integrate_fitted(kernel, measure, x, y)
        rows.append(
            {
                "n": n,
                "variances": tuple(config.variances),
                "truth": truth,
                "bq_mean": post.mean.item(),
                "bq_std": post.stddev.item(),
                "mc_mean": y.mean().item(),
                "mc_std": (y.std() / math.sqrt(n)).item(),
            }
        )
    return rows


def format_table(rows: list[dict]) -> str:
    """The demo's results as a plain-text table."""
    lines = [
        "Bayes-Hermite quadrature vs Monte Carlo: E[f(X)], X ~ N(0, diag"
        f"{rows[0]['variances']}), truth {rows[0]['truth']:.5f}",
        f"{'N':>5}  {'BQ mean +- std':>22}  {'|error|':>9}  "
        f"{'MC mean +- s.e.':>22}  {'|error|':>9}",
    ]
    for r in rows:
        lines.append(
            f"{r['n']:>5}  {r['bq_mean']:>10.5f} +- {r['bq_std']:<8.5f}  "
            f"{abs(r['bq_mean'] - r['truth']):>9.2e}  "
            f"{r['mc_mean']:>10.5f} +- {r['mc_std']:<8.5f}  {abs(r['mc_mean'] - r['truth']):>9.2e}"
        )
    return "\n".join(lines)
